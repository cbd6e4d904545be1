"""The five parts and their direction: the runtime stands alone, the bake and the harness never import
the command, the harness never imports the bake, the export imports the runtime alone; a regular
install holds every part."""
import ast
import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BAKE_SIDE = ["pymeshlab", "pyrender", "xatlas", "trimesh", "OpenGL", "PIL", "click"]
#: package folder -> the instlod parts (and libraries) its sources must never import.
FORBIDDEN = {
    "runtime": ["instlod.bake", "instlod.cli", "instlod.harness"] + BAKE_SIDE,
    "bake": ["instlod.cli", "instlod.harness"],
    "harness": ["instlod.bake", "instlod.cli", "pymeshlab", "pyrender", "xatlas"],
    "export": ["instlod.bake", "instlod.cli", "instlod.harness"] + BAKE_SIDE,
}


def imported_modules(path: Path) -> set[str]:
    """Every module an ``import`` or ``from ... import`` statement of ``path`` names (at any depth:
    lazy imports inside functions count)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            names.update(f"{node.module}.{a.name}" for a in node.names)
    return names


def test_the_scanner_sees_lazy_and_from_imports(tmp_path):
    p = tmp_path / "m.py"
    p.write_text("import os\ndef f():\n    from instlod.bake import batch\n    import trimesh.util\n")
    assert {"os", "instlod.bake", "instlod.bake.batch", "trimesh.util"} <= imported_modules(p)


def test_each_part_imports_only_what_its_direction_allows():
    bad = []
    for folder, forbidden in FORBIDDEN.items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            for mod in imported_modules(path):
                for f in forbidden:
                    if mod == f or mod.startswith(f + "."):
                        bad.append(f"{path.relative_to(ROOT)} imports {mod}")
    assert not bad, bad


#: The third-party modules the runtime may import (its declared dependencies; docs/architecture.md).
RUNTIME_LIBRARIES = {"numpy", "embreex", "OpenImageIO", "meshoptimizer"}


def test_the_runtime_imports_only_its_declared_dependencies():
    bad = []
    for path in sorted((ROOT / "runtime").rglob("*.py")):
        for mod in imported_modules(path):
            top = mod.split(".")[0]
            if top not in sys.stdlib_module_names and top != "instlod" and top not in RUNTIME_LIBRARIES:
                bad.append(f"{path.relative_to(ROOT)} imports {mod}")
    assert not bad, bad


def test_the_runtime_dependencies_are_declared_in_pyproject():
    import tomllib  # noqa: PLC0415

    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    names = {d.split(">")[0].split("=")[0].split("<")[0].strip().lower() for d in deps}
    assert {"numpy", "embreex", "openimageio", "meshoptimizer"} <= names


def test_importing_the_runtime_imports_no_bake_side_library():
    mods = sorted(p.stem for p in (ROOT / "runtime").glob("*.py") if p.stem != "__init__")
    code = ("import sys, importlib\n"
            f"for name in {mods!r}:\n"
            "    importlib.import_module('instlod.runtime.' + name)\n"
            f"bad = [m for m in {BAKE_SIDE!r} if m in sys.modules]\n"
            "assert not bad, bad\n")
    subprocess.run([sys.executable, "-c", code], check=True)


#: Makes the bake-side libraries (and matplotlib) look uninstalled: imports fail, find_spec says None.
_BLOCK_BAKE = """
import sys, importlib.abc, importlib.util
BLOCKED = ('pymeshlab', 'pyrender', 'xatlas', 'trimesh', 'OpenGL', 'PIL', 'matplotlib')
class _Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in BLOCKED:
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
sys.meta_path.insert(0, _Block())
_find_spec = importlib.util.find_spec
importlib.util.find_spec = lambda name, package=None: (None if name.split('.')[0] in BLOCKED
                                                        else _find_spec(name, package))
"""


def test_a_runtime_only_install_runs_info_render_bench_plan_and_export(tmp_path):
    """With every bake-side library (and matplotlib) unimportable, ``info``, ``render``, ``bench``,
    ``plan`` and ``export`` still run; ``bake`` says in one line which extra it needs."""
    from packs import box_scene_file  # noqa: PLC0415

    scene = box_scene_file(tmp_path)
    code = _BLOCK_BAKE + f"""
from click.testing import CliRunner
from instlod.cli.main import main
r = CliRunner()
for args in (["info", {str(tmp_path / 'box.lodpack')!r}],
             ["render", {str(scene)!r}, "-o", {str(tmp_path / 'f.png')!r}],
             ["plan", {str(scene)!r}, "--json"],
             ["bench", {str(scene)!r}, "--budgets", "1", "--imposter-px", "0", "--width", "16", "--height", "8",
              "--frames", "1", "--accuracy-frames", "1", "--no-isolate", "-o", {str(tmp_path / 'b')!r}],
             ["export", {str(tmp_path / 'box.lodpack')!r}, "-o", {str(tmp_path / 'box.glb')!r}, "--compress"],
             ["export", {str(scene)!r}, "-o", {str(tmp_path / 'scene.gltf')!r}]):
    res = r.invoke(main, args)
    assert res.exit_code == 0, (args[0], res.output, res.exception)
res = r.invoke(main, ["bake", "x.obj"])
assert res.exit_code == 1 and "needs the bake extra" in res.output, res.output
print("ok")
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env={"PYTHONPATH": str(ROOT / "tests"), "PATH": "/usr/bin:/bin"}, cwd=tmp_path)
    assert out.returncode == 0 and out.stdout.strip().endswith("ok"), out.stderr[-2000:]
    assert (tmp_path / "b" / "tradeoff.md").exists() and not (tmp_path / "b" / "tradeoff.png").exists()


def test_regular_wheel_holds_every_part_and_imports_from_its_install(tmp_path):
    # Built from a copy of the tracked files: setuptools writes build/ beside the sources.
    import shutil  # noqa: PLC0415

    files = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
    src = tmp_path / "src"
    for rel in filter(None, files.decode().split("\0")):
        (src / rel).parent.mkdir(parents=True, exist_ok=True)
        if (ROOT / rel).is_file():
            shutil.copy2(ROOT / rel, src / rel)
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                    "-w", str(tmp_path), str(src)], check=True)
    wheel = next(tmp_path.glob("instlod-*.whl"))
    names = set(zipfile.ZipFile(wheel).namelist())
    assert {"instlod/__init__.py", "instlod/runtime/pack.py", "instlod/runtime/__init__.py",
            "instlod/runtime/codec.py", "instlod/cli/main.py", "instlod/cli/options.py", "instlod/cli/cmd_export.py",
            "instlod/harness/tradeoff.py", "instlod/bake/pipeline.py", "instlod/export/__init__.py",
            "instlod/export/gltf.py"} <= names
    assert not any(n.startswith(("bake/", "runtime/", "cli/", "harness/", "export/", "tests/")) for n in names)
    target = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(target),
                    str(wheel)], check=True)
    out = subprocess.run([sys.executable, "-c", "import instlod, instlod.runtime as r; print(r.__file__, instlod.__version__)"],
                         cwd=tmp_path, env={"PYTHONPATH": str(target), "PATH": "/usr/bin:/bin"},
                         capture_output=True, text=True, check=True).stdout
    path, version = out.split()
    assert path.startswith(str(target))
    import instlod  # noqa: PLC0415

    assert version == instlod.__version__


def test_the_cli_arrangement_choices_are_the_runtimes():
    from instlod.cli.options import ARRANGEMENTS  # noqa: PLC0415
    from instlod.runtime.scene import ARRANGEMENTS as RUNTIME  # noqa: PLC0415

    assert tuple(ARRANGEMENTS) == tuple(RUNTIME)
