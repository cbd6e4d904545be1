"""The command's contract as a new user meets it (issue 9, section 2): exit codes, usage errors in
click's words, outputs that cannot be written, what ``-o`` means, warnings (alone and in a batch, in
text and JSON), one JSON shape with a ``schema_version``, missing material libraries and textures,
progress and ``-q``/``-v``, failures remembered by content, the Python API, the README's snippets, the
demo's files and images."""
from __future__ import annotations

import io
import json
import math
import re
import shutil
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from meshes import box, uv_sphere, write_gltf, write_obj
from packs import box_pack, box_scene_file

from instlod.cli.main import main
from instlod.runtime import load_pack

ROOT = Path(__file__).resolve().parents[1]
FAST = ["--no-imposter", "--error-samples", "2000"]
#: The per-level keys every JSON document shares (docs/cli.md).
LEVEL_KEYS = {"index", "triangles", "vertices", "error_max", "error_rms", "error_max_rel", "area_ratio",
              "uv_source", "ratio", "ratio_achieved", "coverage_loss", "coverage_loss_rel", "coverage_recorded"}


def run(*args, **kw):
    return CliRunner().invoke(main, [str(a) for a in args], **kw)


def error_line(r) -> str:
    """The one stderr line of a failed command (and no traceback)."""
    assert "Traceback" not in r.output, r.output
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    return lines[0]


def write_png(path: Path, rgb=(200, 30, 30)) -> Path:
    raw = b"".join(b"\0" + bytes(rgb) * 2 for _ in range(2))

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))

    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", 2, 2, 8, 2, 0, 0, 0))
                     + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))
    return path


def scene_in(folder: Path) -> Path:
    """:func:`packs.box_scene_file` in a new ``folder``."""
    folder.mkdir()
    return box_scene_file(folder)


@pytest.fixture(scope="module")
def sphere(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("sphere")
    v, f = uv_sphere(24, 48)
    return write_obj(d / "sphere.obj", v, f)


# ----------------------------------------------------------------------------------------------
# Exit codes: usage (2), output (3), input (4), pack (5)
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("flag, value, words", [
    ("--ratios", "2", "each ratio must be a fraction of LOD0's triangles in (0, 1), not '2'"),
    ("--ratios", "0.5,x", "expected comma-separated numbers such as 0.5,0.1, not '0.5,x'"),
    ("--imposter-tile-px", "0", "0 is not in the range 8<=x<=2048."),
    ("--imposter-layout", "sparse", "'sparse' is not one of 'default', 'dense'."),
    ("--error-max-rel", "-1", "-1.0 is not in the range 0<x<10."),
    ("--error-samples", "-5", "-5 is not in the range x>=1."),
    ("--baked-texture-px", "8", "8 is not in the range 16<=x<=8192."),
    ("-j", "0", "0 is not in the range x>=1."),
])
def test_a_bad_flag_value_is_a_usage_error_in_clicks_words(sphere, tmp_path, flag, value, words):
    r = run("bake", sphere, "-o", tmp_path / "o.lodpack", flag, value)
    assert r.exit_code == 2
    assert r.stderr.strip().splitlines()[-1].endswith(words), r.stderr
    assert "Invalid value for" in r.stderr and "Traceback" not in r.output
    assert list(tmp_path.iterdir()) == []


def test_quiet_and_verbose_together_are_a_usage_error(sphere, tmp_path):
    r = run("bake", sphere, "-o", tmp_path / "o.lodpack", "-q", "-v")
    assert r.exit_code == 2 and "-q/--quiet and -v/--verbose exclude each other" in r.stderr
    assert list(tmp_path.iterdir()) == []


def _blocked(tmp_path: Path) -> Path:
    """A folder path that cannot be created: under a regular file (holds for root too)."""
    (tmp_path / "file.txt").write_text("x")
    return tmp_path / "file.txt" / "sub"


def test_render_to_an_unwritable_path_is_one_line_exit_3(tmp_path):
    scene = box_scene_file(tmp_path)
    target = _blocked(tmp_path) / "frame.png"
    r = run("render", scene, "-o", target)
    assert r.exit_code == 3
    assert error_line(r) == (f"instlod: error: {target}: cannot write the image "
                             f"({tmp_path / 'file.txt'} is not a folder)")


def test_render_to_a_format_nobody_writes_is_an_output_error(tmp_path):
    scene = box_scene_file(tmp_path)
    r = run("render", scene, "-o", tmp_path / "frame.nosuchformat")
    assert r.exit_code == 3
    assert error_line(r) == (f"instlod: error: {tmp_path / 'frame.nosuchformat'}: cannot write the image (no image "
                             f"format is written as '.nosuchformat': use .png, .exr, .tif or .jpg)")
    assert r.stdout == "" and not (tmp_path / "frame.nosuchformat").exists()


def test_an_output_folder_nobody_can_write_into_is_refused_before_the_work(tmp_path):
    # /proc accepts no new files, even from root (for whom os.access says yes everywhere)
    r = run("render", box_scene_file(tmp_path), "-o", "/proc/instlod-test/frame.png")
    assert r.exit_code == 3
    assert error_line(r) == "instlod: error: /proc/instlod-test/frame.png: cannot write the image (/proc is not writable)"
    assert r.stdout == ""


def test_bake_preview_and_bench_to_unwritable_paths_exit_3_before_working(sphere, tmp_path):
    blocked = _blocked(tmp_path)
    r = run("bake", sphere, "-o", blocked / "s.lodpack", *FAST)
    assert r.exit_code == 3
    assert error_line(r) == f"instlod: error: {blocked / 's.lodpack'}: cannot write the pack ({tmp_path / 'file.txt'} is not a folder)"
    assert r.stdout == ""  # no stage ran
    box_pack(tmp_path / "box.lodpack", n_levels=2)
    r = run("preview", tmp_path / "box.lodpack", "-o", blocked / "sheet.png")
    assert r.exit_code == 3 and error_line(r).startswith(f"instlod: error: {blocked / 'sheet.png'}: cannot write the contact sheet")
    scene = scene_in(tmp_path / "scene")
    r = run("bench", scene, "-o", blocked / "report", "--budgets", "1", "--imposter-px", "0", "--no-isolate")
    assert r.exit_code == 3 and error_line(r).startswith(f"instlod: error: {blocked / 'report'}: cannot write the folder")


def test_a_missing_pack_is_a_file_not_found_error_and_one_line_exit_5(tmp_path):
    from instlod.runtime import PackFormatError, PackNotFoundError

    with pytest.raises(FileNotFoundError) as info:
        load_pack(tmp_path / "nope.lodpack")
    assert isinstance(info.value, PackNotFoundError) and isinstance(info.value, PackFormatError)
    r = run("info", tmp_path / "nope.lodpack")
    assert r.exit_code == 5
    assert error_line(r) == f"instlod: error: {tmp_path / 'nope.lodpack'}: cannot read (No such file or directory)"


def test_the_exit_codes_are_documented_once_and_in_the_hierarchy():
    from instlod.runtime import errors

    doc = (ROOT / "docs" / "cli.md").read_text()
    for code, cls in ((3, errors.OutputError), (4, errors.InputError), (5, errors.PackFormatError),
                      (2, errors.UsageError)):
        assert cls.exit_code == code
        assert f"| {code} |" in doc
        assert re.search(rf"^{code}\s", errors.__doc__, re.M)
    assert issubclass(errors.OutputError, OSError) and issubclass(errors.PackNotFoundError, FileNotFoundError)


# ----------------------------------------------------------------------------------------------
# What -o means
# ----------------------------------------------------------------------------------------------

def test_one_input_into_a_folder_ending_in_a_slash_creates_it(sphere, tmp_path):
    r = run("bake", sphere, "-o", str(tmp_path / "out") + "/", *FAST, "-q")
    assert r.exit_code == 0, r.output
    assert (tmp_path / "out" / "sphere.lodpack").is_file()
    load_pack(tmp_path / "out" / "sphere.lodpack")


def test_two_inputs_and_a_lodpack_output_are_a_usage_error(sphere, tmp_path):
    v, f = box()
    other = write_obj(tmp_path / "box.obj", v, f)
    r = run("bake", sphere, other, "-o", tmp_path / "two.lodpack")
    assert r.exit_code == 2
    assert r.stderr.strip().splitlines()[-1] == (
        f"Error: -o {tmp_path / 'two.lodpack'}: 2 inputs need an output folder (such as out/), not a file")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["box.obj"]


def test_a_batch_where_every_asset_fails_leaves_no_output_folder(tmp_path):
    (tmp_path / "src").mkdir()
    (tmp_path / "src" / "bad.obj").write_text("this is not a mesh\n")
    (tmp_path / "src" / "empty.stl").write_bytes(b"")
    r = run("bake", tmp_path / "src", "-o", str(tmp_path / "out") + "/", *FAST)
    assert r.exit_code == 6
    assert not (tmp_path / "out").exists()
    # an output folder that already existed stays
    (tmp_path / "kept").mkdir()
    r = run("bake", tmp_path / "src", "-o", str(tmp_path / "kept") + "/", *FAST)
    assert r.exit_code == 6 and (tmp_path / "kept").is_dir()


def test_an_unsupported_or_missing_file_named_in_a_batch_fails_alone_in_the_words_of_a_single_bake(sphere, tmp_path):
    fbx = tmp_path / "mesh.fbx"
    fbx.write_text("Kaydara FBX Binary")
    missing = tmp_path / "gone.obj"
    r = run("bake", sphere, fbx, missing, "-o", str(tmp_path / "out") + "/", *FAST, "--json")
    assert r.exit_code == 6, r.output
    doc = json.loads(r.stdout)
    by_name = {Path(a["source"]).name: a for a in doc["assets"]}
    assert by_name["sphere.obj"]["status"] == "ok" and (tmp_path / "out" / "sphere.lodpack").is_file()
    for path in (fbx, missing):
        rec = by_name[path.name]
        assert rec["status"] == "failed" and rec["output"] is None
        alone = run("bake", path, "-o", tmp_path / "alone.lodpack", *FAST)
        assert alone.exit_code == 4
        assert error_line(alone) == f"instlod: error: {rec['error']}"
    assert by_name["mesh.fbx"]["error"] == (f"{fbx}: unsupported file type '.fbx' "
                                            f"(expected one of .glb, .gltf, .obj, .ply, .stl)")
    assert by_name["gone.obj"]["error"] == f"{missing}: no such file"


def test_the_same_bad_file_gets_the_same_words_alone_and_in_a_batch(tmp_path):
    (tmp_path / "src").mkdir()
    bad = tmp_path / "src" / "nan.obj"
    bad.write_text("v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n")
    v, f = box()
    write_obj(tmp_path / "src" / "box.obj", v, f)
    alone = run("bake", bad, "-o", tmp_path / "x.lodpack", *FAST)
    batch = run("bake", tmp_path / "src", "-o", str(tmp_path / "out") + "/", *FAST, "--json")
    rec = next(a for a in json.loads(batch.stdout)["assets"] if a["source"] == str(bad))
    assert error_line(alone) == f"instlod: error: {rec['error']}" == \
        f"instlod: error: {bad}: 1 vertex positions are NaN or infinite"


# ----------------------------------------------------------------------------------------------
# Requested levels, warnings, --ratios with --error-max-rel
# ----------------------------------------------------------------------------------------------

def test_a_level_the_decimator_did_not_deliver_is_recorded_and_warned(tmp_path):
    out = tmp_path / "tree.lodpack"
    r = run("bake", ROOT / "assets" / "tree.glb", "-o", out, *FAST, "--json")
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    lv = doc["levels"]
    assert [x["ratio"] for x in lv] == [1.0, 0.5, 0.1]
    assert lv[2]["ratio_achieved"] == lv[2]["triangles"] / lv[0]["triangles"] and lv[2]["ratio_achieved"] > 0.4
    src = ROOT / "assets" / "tree.glb"
    expected = [f"{src}: LOD{i} keeps {lv[i]['ratio_achieved']:.1%} of LOD0's triangles (ratio {lv[i]['ratio']:g} "
                f"requested): the decimator could not reduce it further" for i in (1, 2)]
    assert doc["warnings"] == expected
    assert [line for line in r.stderr.splitlines() if "warning" in line] == [f"instlod: warning: {w}" for w in expected]
    info = json.loads(run("info", out, "--json").stdout)
    assert info["levels"] == lv  # the same shape and figures, read back from the pack
    table = run("info", out).stdout
    assert f"{lv[2]['ratio_achieved']:.1%} (10%)" in table


def test_ratios_too_small_for_the_mesh_and_a_hull_adding_nothing_are_warnings(sphere, tmp_path):
    v, f = box()
    small = write_obj(tmp_path / "box.obj", v, f)
    r = run("bake", small, "-o", tmp_path / "box.lodpack", *FAST, "--json")
    assert json.loads(r.stdout)["warnings"] == [
        f"{small}: ratios 0.5, 0.1 not baked: 6 triangles would be below the minimum of 12"]
    r = run("bake", sphere, "-o", tmp_path / "s.lodpack", *FAST, "--hull", "--json")
    doc = json.loads(r.stdout)
    n_last = doc["levels"][-1]["triangles"]
    assert len(doc["levels"]) == 3
    assert len(doc["warnings"]) == 1 and re.fullmatch(
        rf"{re.escape(str(sphere))}: --hull added no level: the convex hull has \d+ triangles, not fewer than "
        rf"90% of LOD2's {n_last}", doc["warnings"][0]), doc["warnings"]
    assert "--hull added no level" in r.stderr


def test_ratios_with_error_max_rel_stop_at_the_first_level_over_the_limit(sphere, tmp_path):
    free = json.loads(run("bake", sphere, "-o", tmp_path / "a.lodpack", *FAST, "--ratios", "0.5,0.25,0.1",
                          "--json").stdout)
    rel = [lv["error_max_rel"] for lv in free["levels"]]
    assert rel[1] < rel[2] < rel[3]
    limit = (rel[2] + rel[3]) / 2
    r = run("bake", sphere, "-o", tmp_path / "b.lodpack", *FAST, "--ratios", "0.5,0.25,0.1",
            "--error-max-rel", f"{limit:.6f}", "--json")
    doc = json.loads(r.stdout)
    assert [lv["ratio"] for lv in doc["levels"]] == [1.0, 0.5, 0.25]
    assert [lv["triangles"] for lv in doc["levels"]] == [lv["triangles"] for lv in free["levels"][:3]]
    assert doc["warnings"] == [f"{sphere}: ratio 0.1 not baked: at ratio 0.1 the measured error_max is "
                               f"{rel[3]:.2%} of the radius, over --error-max-rel {float(f'{limit:.6f}'):g}"]
    # alone, --error-max-rel halves the count while the limit holds; the pack says no ratios were asked
    alone = json.loads(run("bake", sphere, "-o", tmp_path / "c.lodpack", *FAST, "--error-max-rel", "0.02",
                           "--json").stdout)
    assert [lv["ratio"] for lv in alone["levels"]][:3] == [1.0, 0.5, 0.25] and alone["warnings"] == []
    assert load_pack(tmp_path / "c.lodpack").manifest["settings"]["ratios"] is None


# ----------------------------------------------------------------------------------------------
# Missing material libraries and textures: load the geometry, warn
# ----------------------------------------------------------------------------------------------

def test_an_obj_whose_mtllib_is_missing_bakes_with_the_default_material_and_one_warning(tmp_path):
    v, f = uv_sphere(8, 16)
    src = write_obj(tmp_path / "a.obj", v, f, mtl="a.mtl", material="steel")
    r = run("bake", src, "-o", tmp_path / "a.lodpack", *FAST, "--json")
    assert r.exit_code == 0, r.output
    warning = f"{src}: material library 'a.mtl' is missing: default material used"
    assert json.loads(r.stdout)["warnings"] == [warning]
    assert [line for line in r.stderr.splitlines() if "warning" in line] == [f"instlod: warning: {warning}"]
    pack = load_pack(tmp_path / "a.lodpack")
    assert [m.name for m in pack.materials] == ["default"] and pack.materials[0].texture_blob is None
    assert pack.levels[0].triangles == len(f)


def test_a_missing_texture_is_a_warning_for_obj_and_gltf_and_the_batch_still_keys_and_caches_it(tmp_path):
    v, f = uv_sphere(16, 32)
    vt = np.column_stack([(np.arctan2(v[:, 2], v[:, 0]) / (2 * np.pi)) % 1.0, v[:, 1] * 0.5 + 0.5])
    src = tmp_path / "src"
    src.mkdir()
    obj = write_obj(src / "t.obj", v, f, vt=vt, mtl="t.mtl", material="skin")
    (src / "t.mtl").write_text("newmtl skin\nKd 1 1 1\nmap_Kd tex/skin.png\n")
    g = write_gltf(src / "g.gltf", [(v, f, 0)], [{"mesh": 0}], [(1, 1, 1, 1)])
    doc = json.loads(g.read_text())
    doc["images"] = [{"uri": "wood.png"}]
    g.write_text(json.dumps(doc))
    alone = run("bake", obj, "-o", tmp_path / "t.lodpack", *FAST, "--json")
    assert alone.exit_code == 0 and json.loads(alone.stdout)["warnings"] == [
        f"{obj}: texture 'tex/skin.png' is missing: loaded without it"]
    r = run("bake", src, "-o", str(tmp_path / "out") + "/", *FAST, "--json")
    assert r.exit_code == 0, r.output
    recs = {Path(a["source"]).name: a for a in json.loads(r.stdout)["assets"]}
    assert recs["t.obj"]["warnings"] == [f"{obj}: texture 'tex/skin.png' is missing: loaded without it"]
    assert recs["g.gltf"]["warnings"] == [f"{g}: texture 'wood.png' is missing: loaded without it"]
    assert all(a["status"] == "ok" and a["cache_key"] for a in recs.values())
    again = json.loads(run("bake", src, "-o", str(tmp_path / "out") + "/", *FAST, "--json").stdout)
    assert {a["status"] for a in again["assets"]} == {"cached"}
    assert {Path(a["source"]).name: a["warnings"] for a in again["assets"]} == \
        {n: a["warnings"] for n, a in recs.items()}  # a cached asset keeps its bake's warnings
    write_png(src / "wood.png")  # the missing dependency appears: the key changes, it is baked again
    third = json.loads(run("bake", src, "-o", str(tmp_path / "out") + "/", *FAST, "--json").stdout)
    g_rec = next(a for a in third["assets"] if a["source"].endswith("g.gltf"))
    assert g_rec["status"] == "ok" and g_rec["reason"] == "wood.png changed" and g_rec["warnings"] == []


# ----------------------------------------------------------------------------------------------
# Batches carry warnings; one JSON shape with a schema_version
# ----------------------------------------------------------------------------------------------

def test_a_batch_carries_each_bakes_warnings_in_text_and_json(tmp_path):
    (tmp_path / "src").mkdir()
    shutil.copy(ROOT / "assets" / "tree.glb", tmp_path / "src" / "tree.glb")
    single = json.loads(run("bake", tmp_path / "src" / "tree.glb", "-o", tmp_path / "t.lodpack", *FAST,
                            "--json").stdout)
    assert single["warnings"]
    r = run("bake", tmp_path / "src", "-o", str(tmp_path / "out") + "/", *FAST, "--json")
    rec = json.loads(r.stdout)["assets"][0]
    assert rec["warnings"] == single["warnings"]
    assert json.loads(r.stdout)["summary"]["warnings"] == len(single["warnings"])
    text = run("bake", tmp_path / "src", "-o", str(tmp_path / "out2") + "/", *FAST)
    assert [line for line in text.stdout.splitlines() if line.startswith("warning: ")] == \
        [f"warning: {w}" for w in single["warnings"]]


def test_every_json_document_has_a_schema_version_and_one_per_level_shape(sphere, tmp_path):
    bake = json.loads(run("bake", sphere, "-o", tmp_path / "s.lodpack", *FAST, "--json").stdout)
    info = json.loads(run("info", tmp_path / "s.lodpack", "--json").stdout)
    (tmp_path / "src").mkdir()
    shutil.copy(sphere, tmp_path / "src" / "sphere.obj")
    batch = json.loads(run("bake", tmp_path / "src", "-o", str(tmp_path / "out") + "/", *FAST, "--json").stdout)
    scene = scene_in(tmp_path / "scene")
    render = json.loads(run("render", scene, "-o", tmp_path / "f.png", "--json").stdout)
    bench = json.loads(run("bench", scene, "--budgets", "1", "--imposter-px", "0", "--width", "16", "--height",
                           "8", "--frames", "1", "--accuracy-frames", "1", "--no-isolate", "--json").stdout)
    import instlod

    for doc in (bake, info, batch, render, bench):
        assert doc["schema_version"] == 1 and doc["instlod"] == instlod.__version__
    rec = batch["assets"][0]
    for levels in (bake["levels"], info["levels"], rec["levels"]):
        assert [set(lv) for lv in levels] == [LEVEL_KEYS] * 3
    assert bake["levels"] == info["levels"] == rec["levels"]  # same bytes in: same figures out
    for seconds in (bake["seconds"], rec["seconds"], batch["summary"]["seconds"]):
        assert isinstance(seconds, dict) and seconds["total"] > 0
    assert {"load", "levels", "decimate", "measure", "reunwrap", "write"} <= set(bake["seconds"]) & set(rec["seconds"])
    assert isinstance(bench["rows"], list) and bench["run"]["width"] == 16
    cached = json.loads(run("bake", tmp_path / "src", "-o", str(tmp_path / "out") + "/", *FAST, "--json").stdout)
    assert cached["assets"][0]["status"] == "cached" and cached["assets"][0]["levels"] == rec["levels"]
    assert set(cached["assets"][0]["seconds"]) == {"total"}


# ----------------------------------------------------------------------------------------------
# Progress: stage lines, a bar on a terminal, -q and -v
# ----------------------------------------------------------------------------------------------

class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_the_reporter_draws_a_bar_on_a_terminal_and_only_stage_lines_elsewhere():
    from instlod.cli.progress import Reporter

    for stream, bar in ((_Tty(), True), (io.StringIO(), False)):
        rep = Reporter(0, stream)
        rep.step("LOD1: measure error", 1, 4)
        rep.stage("LOD1", 1.5, "100 triangles")
        rep.close()
        text = stream.getvalue()
        assert ("[" in text and "1/4  LOD1: measure error" in text) is bar
        assert text.endswith("  LOD1         1.50 s  100 triangles\n")
    quiet = _Tty()
    rep = Reporter(-1, quiet)
    rep.step("x", 0, 1)
    rep.stage("load", 1.0, "")
    rep.warn("w")
    assert quiet.getvalue() == "instlod: warning: w\n"


def test_bake_stage_lines_quiet_and_verbose(sphere, tmp_path):
    r = run("bake", sphere, "-o", tmp_path / "a.lodpack", *FAST)
    assert [line.split()[0] for line in r.stderr.splitlines()] == ["load", "LOD1", "LOD2", "coverage", "write"]
    assert all(re.search(r"; decimate \d+\.\d\d s, measure \d+\.\d\d s$", line)
               for line in r.stderr.splitlines() if line.strip().startswith("LOD"))
    r = run("bake", sphere, "-o", tmp_path / "b.lodpack", *FAST, "-q")
    assert r.exit_code == 0 and r.stderr == ""
    r = run("bake", sphere, "-o", tmp_path / "c.lodpack", *FAST, "-v")
    assert "  hygiene: input triangles 2208, merged vertices 0" in r.stderr


def test_re_unwrap_time_is_in_the_stage_lines(tmp_path):
    v, f = uv_sphere(12, 24)
    vt = np.column_stack([(np.arctan2(v[:, 2], v[:, 0]) / (2 * np.pi)) % 1.0, v[:, 1] * 0.5 + 0.5])
    src = write_obj(tmp_path / "t.obj", v, f, vt=vt, mtl="t.mtl", material="skin")
    (tmp_path / "t.mtl").write_text("newmtl skin\nmap_Kd skin.png\n")
    write_png(tmp_path / "skin.png")
    r = run("bake", src, "-o", tmp_path / "t.lodpack", *FAST, "--reunwrap", "always", "--baked-texture-px", "64",
            "--json")
    assert r.exit_code == 0, r.output
    lod_lines = [line for line in r.stderr.splitlines() if line.strip().startswith("LOD")]
    assert lod_lines and all(re.search(r", re-unwrap \d+\.\d\d s$", line) for line in lod_lines), r.stderr
    assert json.loads(r.stdout)["seconds"]["reunwrap"] > 0


def test_render_preview_and_bench_take_quiet_and_verbose(tmp_path):
    scene = box_scene_file(tmp_path)
    r = run("render", scene, "-o", tmp_path / "f.png", "-v")
    assert r.exit_code == 0 and re.search(r"^  select .* ms, build .* ms, trace .* ms \(.* rays\)$", r.stderr, re.M)
    assert run("render", scene, "-o", tmp_path / "f.png", "-q").stderr == ""
    r = run("preview", tmp_path / "box.lodpack", "-o", tmp_path / "s.png", "--size", "32", "-v")
    assert r.exit_code == 0 and "rendered 2 levels at 32 px" in r.stderr
    args = ["bench", scene, "--budgets", "1", "--imposter-px", "0", "--width", "16", "--height", "8", "--frames",
            "1", "--accuracy-frames", "1", "--no-isolate"]
    quiet = run(*args, "-q").stderr.splitlines()  # -q: no progress; a coverage warning still shows
    assert all(line.startswith(f"instlod: warning: {scene}: 1 px / 0 px") for line in quiet), quiet
    assert "coverage_bias" in run(*args, "-v").stderr


def test_bench_without_matplotlib_writes_the_table_and_a_note(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib -> ImportError
    scene = box_scene_file(tmp_path)
    r = run("bench", scene, "--budgets", "1", "--imposter-px", "0", "--width", "16", "--height", "8", "--frames",
            "1", "--accuracy-frames", "1", "--no-isolate", "-o", tmp_path / "b", "-q")
    assert r.exit_code == 0, r.output
    assert r.stderr.strip().splitlines()[-1] == "instlod: note: no plot: matplotlib is not installed (pip install matplotlib)"
    assert all(line.startswith("instlod: warning: ") for line in r.stderr.strip().splitlines()[:-1])
    assert sorted(p.name for p in (tmp_path / "b").iterdir()) == ["run.json", "tradeoff.json", "tradeoff.md"]
    assert "Targets" not in r.stdout


# ----------------------------------------------------------------------------------------------
# Failures remembered by content
# ----------------------------------------------------------------------------------------------

def _counting_bake(src, out, settings):
    """The real bake, counting its calls per source (a ``.calls`` file beside it)."""
    from instlod.bake.pipeline import bake_file

    calls = Path(src).with_suffix(".calls")
    calls.write_text(calls.read_text() + "x" if calls.exists() else "x")
    return bake_file(src, out, settings)


def test_an_unchanged_failing_asset_is_not_baked_again_until_it_changes_or_force(tmp_path):
    from instlod.bake.batch import run_batch
    from instlod.bake.pipeline import BakeSettings

    settings = BakeSettings(imposter=False, hausdorff_samples=2000)
    src = tmp_path / "src"
    src.mkdir()
    v, f = box()
    write_obj(src / "good.obj", v, f)
    (src / "bad.obj").write_text("this is not a mesh\n")
    kw = dict(progress=False, echo=lambda s: None, bake_fn=f"{__name__}:_counting_bake")
    first = run_batch([src], tmp_path / "out", settings, **kw)
    second = run_batch([src], tmp_path / "out", settings, **kw)
    assert [(r.status, r.cache_hit) for r in second.records] == [("failed", True), ("cached", True)]
    bad1, bad2 = first.records[0], second.records[0]
    assert bad2.error == bad1.error == f"{src / 'bad.obj'}: contains no triangles (empty mesh)"
    assert bad2.reason == "failed before with the same content (--force retries it)"
    assert second.exit_code == 6
    assert (src / "bad.calls").read_text() == "x" and (src / "good.calls").read_text() == "x"
    forced = run_batch([src], tmp_path / "out", settings, force=True, **kw)
    assert forced.records[0].status == "failed" and not forced.records[0].cache_hit
    assert (src / "bad.calls").read_text() == "xx"
    write_obj(src / "bad.obj", v, f)  # fixed: baked, and the failure is forgotten
    fixed = run_batch([src], tmp_path / "out", settings, **kw)
    assert fixed.records[0].status == "ok" and fixed.exit_code == 0
    assert not (tmp_path / "out" / ".instlod-cache" / "bad.lodpack.failed.json").exists()


# ----------------------------------------------------------------------------------------------
# The Python API
# ----------------------------------------------------------------------------------------------

def test_version_write_image_and_a_short_frame_summary(tmp_path):
    import instlod
    from instlod import runtime
    from instlod.runtime.scenefile import load_scene_file

    assert re.fullmatch(r"\d+\.\d+\.\d+", instlod.__version__)
    assert runtime.write_image is runtime.render.__globals__["write_image"]
    sf = load_scene_file(box_scene_file(tmp_path))
    frame = sf.scene.render(sf.camera, lod=sf.lod)
    text = repr(frame)
    assert str(frame) == text and "\n" not in text and len(text) < 200
    assert re.fullmatch(r"RenderResult\(48x32; 27 instances; levels \d+/\d+ \+ \d+ imposters; coverage \d+\.\d%; "
                        r"[\d,]+ triangles; update [\d.]+ ms, build [\d.]+ ms, trace [\d.]+ ms\)", text), text
    runtime.write_image(tmp_path / "f.png", runtime.render.__globals__["to_srgb8"](frame.image))
    assert (tmp_path / "f.png").stat().st_size > 0


# ----------------------------------------------------------------------------------------------
# The README's snippets, make demo's folder, the demo's images
# ----------------------------------------------------------------------------------------------

def readme_python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), re.S)


def test_every_python_block_of_the_readme_runs_as_written_after_make_demo(tmp_path):
    """From a copy of the layout ``make demo`` leaves (its packs in out/; the tower without imposter and
    with fewer error samples, for time), each block in a fresh interpreter at the repository root."""
    blocks = readme_python_blocks()
    assert len(blocks) >= 2
    (tmp_path / "out").mkdir()
    r = run("bake", ROOT / "assets" / "tower.glb", "-o", tmp_path / "out" / "tower.lodpack", *FAST, "-q")
    assert r.exit_code == 0, r.output
    for i, code in enumerate(blocks):
        res = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=120)
        assert res.returncode == 0, f"README python block {i + 1} failed:\n{code}\n{res.stderr[-3000:]}"
    assert (tmp_path / "out" / "towers.png").is_file()


def test_make_demo_writes_into_out_and_the_demo_scene_points_there():
    make = (ROOT / "Makefile").read_text()
    demo = make[make.index("\ndemo:"):make.index("\ntest:")]
    assert "build/" not in demo and "out/tower.lodpack" in demo and "out/demo-lod.png" in demo
    scene = json.loads((ROOT / "assets" / "demo_scene.json").read_text())
    assert scene["packs"] == {k: f"../out/{k}.lodpack" for k in ("tower", "tree", "house")}
    assert "out/" in (ROOT / ".gitignore").read_text().split()


def test_the_demo_camera_sees_the_instances_fall_off_from_near_to_far():
    """The demo's instances fill the frame from near (the lower half) to the horizon, not a thin band
    at the horizon over bare terrain: their projected feet cover the rows evenly enough."""
    from instlod.runtime.scenefile import load_scene_file  # noqa: F401 (the same camera the file gives)
    from instlod.runtime.camera import Camera

    doc = json.loads((ROOT / "assets" / "demo_scene.json").read_text())
    cam = doc["camera"]
    camera = Camera.look_at(cam["position"], cam["look_at"], width=cam["width"], height=cam["height"],
                            fov_y_deg=cam["fov_y_deg"])
    feet = np.concatenate([np.load(ROOT / "assets" / g["positions_file"]) for g in doc["instances"]])
    ground = np.load(ROOT / "assets" / doc["terrain"]["heights_file"])
    spacing = doc["terrain"]["spacing"]
    i = np.clip(np.round(feet[:, 1] / spacing).astype(int), 0, ground.shape[0] - 1)
    j = np.clip(np.round(feet[:, 0] / spacing).astype(int), 0, ground.shape[1] - 1)
    feet[:, 2] = ground[i, j]
    col, row, depth = camera.project(feet)
    seen = (depth > 0) & (col >= 0) & (col < cam["width"]) & (row >= 0) & (row < cam["height"])
    lower_half = seen & (row >= cam["height"] / 2)
    assert seen.sum() > 500 and lower_half.sum() >= 8  # (the eye-level camera it replaces: 0)
    # the horizon is in the top quarter: most of the frame is the field, little of it sky (was: the middle)
    horizon = camera.project(np.array([[cam["position"][0], 1e7, cam["position"][2]]]))[1][0]
    assert horizon < cam["height"] / 4


def test_the_lod_colour_view_has_a_legend_with_every_colour(tmp_path):
    from instlod.cli.cmd_render import legend_entries
    from instlod.runtime.render import IMPOSTER_COLOR, LOD_COLORS, to_srgb8

    scene = box_scene_file(tmp_path)
    doc = json.loads(scene.read_text())
    doc["camera"].update(width=320, height=200)  # room for the legend
    scene.write_text(json.dumps(doc))
    r = run("render", scene, "-o", tmp_path / "f.png", "--lod-colors-out", tmp_path / "lod.png", "--json")
    per = json.loads(r.stdout)["instances_per_level"]
    entries = legend_entries(per, True)
    assert [label for label, _ in entries] == [f"LOD0  {per[0]}", f"LOD1  {per[1]}", f"imposter  {per[2]}", "terrain"]
    import OpenImageIO as oiio

    img = oiio.ImageBuf(str(tmp_path / "lod.png")).get_pixels(oiio.UINT8)
    plain = oiio.ImageBuf(str(tmp_path / "f.png")).get_pixels(oiio.UINT8)
    corner = img[:60, :30].reshape(-1, 3)
    for colour in (LOD_COLORS[0], LOD_COLORS[1], IMPOSTER_COLOR):
        assert (corner == to_srgb8(colour)).all(axis=1).any(), colour
    assert not (plain[:60, :30].reshape(-1, 3) == to_srgb8(LOD_COLORS[0])).all(axis=1).any()


def test_the_contact_sheet_says_when_each_level_takes_over_by_the_runtimes_rule(tmp_path):
    from instlod.cli.cmd_preview import REFERENCE_FOV_Y_DEG, REFERENCE_HEIGHT_PX, takeover_label, takeover_px
    from instlod.runtime.lod import LodSettings, PackLevels, ViewParams, select_levels

    pack = box_pack(tmp_path / "b.lodpack", n_levels=3, errors=[0.0, 0.01, 0.05], imposter=True)
    sizes = takeover_px(pack)
    assert sizes[0] == math.inf and sizes[-1] == LodSettings().imposter_px
    levels = PackLevels(np.array([lv.error_max for lv in pack.levels]), pack.radius, True)
    view = ViewParams(np.zeros(3), REFERENCE_HEIGHT_PX, REFERENCE_FOV_Y_DEG)
    k = REFERENCE_HEIGHT_PX / (2 * math.tan(math.radians(REFERENCE_FOV_Y_DEG) / 2))
    for lv in (1, 2):
        d = 2 * pack.radius * k / sizes[lv]  # the distance at which the sphere spans that many pixels
        got = select_levels(np.array([d * 0.999, d * 1.001]), 1.0, levels, view, LodSettings())
        assert got.tolist() == [lv - 1, lv], (lv, sizes[lv])
    assert takeover_label(sizes[1]) == f"below {sizes[1]:,.0f} px" and takeover_label(None) == "never chosen"


def test_the_trade_plot_labels_do_not_overlap():
    pytest.importorskip("matplotlib")
    from instlod.harness.plot import figure, label_boxes

    rows = [{"reference": True, "triangles": 2e7, "frame_s": 0.05, "coverage_error": 0.0, "error_px": 0,
             "imposter_px": 0, "hysteresis": 0.1},
            {"floor": True, "triangles": 2e7, "frame_s": 0.05, "coverage_error": 0.022, "error_px": 0,
             "imposter_px": 0, "hysteresis": 0.1}]
    for imp in (0, 8, 16, 32):  # close points, as on the demo scene: labels would sit on each other
        for b in (0.5, 1, 2, 4, 8):
            rows.append({"triangles": 1e5 * (40 - imp) / b ** 0.2, "frame_s": 0.05 + 0.001 * b - 0.0002 * imp,
                         "coverage_error": 0.03 + 0.001 * b + 0.0003 * imp, "error_px": b, "imposter_px": imp,
                         "hysteresis": 0.1})
    fig = figure(rows, title="t")
    boxes = label_boxes(fig)
    assert len(boxes) >= 10
    for a in range(len(boxes)):
        for b in range(a + 1, len(boxes)):
            assert not boxes[a].overlaps(boxes[b]), (a, b)
