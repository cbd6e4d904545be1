import os

import pytest

# Headless OpenGL for every test that renders (must be set before OpenGL is imported).
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

from instlod.runtime import native  # noqa: E402

NATIVE_OK, NATIVE_WHY = native.available()
#: The tracers run-time tests run against: the compiled one (where it is built) and the embreex one.
TRACERS = (["native"] if NATIVE_OK else []) + ["combined"]


def pytest_sessionstart(session):
    # make test / .ci/run set this: there the compiled tracer must have been built, or nothing checks it.
    if os.environ.get("INSTLOD_REQUIRE_NATIVE") == "1" and not NATIVE_OK:
        pytest.exit(f"INSTLOD_REQUIRE_NATIVE=1 but the compiled tracer is not available: {NATIVE_WHY}",
                    returncode=3)


@pytest.fixture(params=TRACERS)
def tracer(request):
    """Each tracer in turn: ``"native"`` (the compiled one) and ``"combined"`` (embreex)."""
    return request.param
