"""The tree stays readable: no source module of the project over 700 lines (issue 9).  C++ and test
files aside; a module that grows past it is split along its own sections."""
from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("bake", "runtime", "cli", "harness", "export")
MAX_LINES = 700


def test_no_source_module_is_over_700_lines():
    sizes = {str(p.relative_to(ROOT)): len(p.read_text(encoding="utf-8").splitlines())
             for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))}
    assert len(sizes) > 40  # the packages were found
    assert {name: n for name, n in sizes.items() if n > MAX_LINES} == {}
