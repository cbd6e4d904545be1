"""The runtime stands alone: importing it pulls in no bake-side library; a regular install works."""
import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BAKE_SIDE = ["pymeshlab", "pyrender", "xatlas", "trimesh", "OpenGL", "click"]


def test_importing_the_runtime_imports_no_bake_side_library():
    code = ("import sys, instlod.runtime, instlod.runtime.pack\n"
            "import importlib.util\n"
            "for name in ['scene', 'lod', 'camera', 'trace', 'render', 'scenefile', 'imposter']:\n"
            "    if importlib.util.find_spec('instlod.runtime.' + name):\n"
            "        __import__('instlod.runtime.' + name)\n"
            f"bad = [m for m in {BAKE_SIDE!r} if m in sys.modules]\n"
            "assert not bad, bad\n")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_runtime_sources_never_import_bake_side_modules():
    for path in (ROOT / "runtime").glob("*.py"):
        text = path.read_text()
        for name in BAKE_SIDE + ["instlod.bake"]:
            assert f"import {name}" not in text and f"from {name}" not in text, (path.name, name)


def test_regular_wheel_holds_both_halves_and_imports_from_its_install(tmp_path):
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                    "-w", str(tmp_path), str(ROOT)], check=True)
    wheel = next(tmp_path.glob("instlod-*.whl"))
    names = set(zipfile.ZipFile(wheel).namelist())
    assert {"instlod/runtime/pack.py", "instlod/runtime/__init__.py", "instlod/bake/cli.py",
            "instlod/bake/pipeline.py"} <= names
    assert not any(n.startswith(("bake/", "runtime/", "tests/")) for n in names)
    target = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(target),
                    str(wheel)], check=True)
    out = subprocess.run([sys.executable, "-c", "import instlod.runtime as r; print(r.__file__)"],
                         cwd=tmp_path, env={"PYTHONPATH": str(target), "PATH": "/usr/bin:/bin"},
                         capture_output=True, text=True, check=True).stdout
    assert out.strip().startswith(str(target))
