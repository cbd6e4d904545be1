"""Build of the compiled tracer (``runtime/native/``), the one part of instlod that is not pure Python.

Everything else is declared in ``pyproject.toml``.  The tracer is a C++17 shared library with a plain C
ABI (loaded with ctypes by ``instlod.runtime.native``); it neither includes nor links Embree: it opens
the libembree4 of the embreex wheel at run time.  It is optional: where it cannot be built (no C++
compiler), the install still succeeds, and the runtime says once that it uses the embreex tracer.
"""
from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext


class OptionalBuildExt(build_ext):
    def build_extension(self, ext):
        try:
            super().build_extension(ext)
        except Exception as err:  # noqa: BLE001 (any compiler failure: fall back, never fail the install)
            print(f"instlod: warning: the compiled tracer was not built ({err}); "
                  f"the runtime will use the embreex tracer")

    def get_export_symbols(self, ext):
        return []  # a ctypes library: no PyInit_ function to export


setup(
    ext_modules=[Extension(
        "instlod.runtime._native",
        sources=["runtime/native/tracer.cpp", "runtime/native/emb_loader.cpp"],
        depends=["runtime/native/embree4_min.h", "runtime/native/emb_api.h"],
        language="c++",
        extra_compile_args=["-std=c++17", "-O2", "-ffp-contract=off", "-fno-math-errno", "-fvisibility=hidden", "-Wall",
                            "-Wno-unused-parameter", "-Wno-missing-field-initializers"],
        extra_link_args=["-ldl", "-lpthread"],
        optional=True,
    )],
    cmdclass={"build_ext": OptionalBuildExt},
)
