"""The batch bake: discovery, isolation of bad assets and crashes, the content cache, crash safety,
Dask, and the source files' references.  Tiny meshes made with numpy; imposters off for speed."""
from __future__ import annotations

import json
import os
import signal
import struct
import subprocess
import sys
import time
import zlib
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from meshes import uv_sphere

from instlod.bake import cache, install, runners
from instlod.bake.batch import discover, run_batch
from instlod.bake.load import source_dependencies
from instlod.bake.pipeline import BakeSettings, bake_file
from instlod.runtime.errors import InputError, UsageError
from instlod.runtime.pack import load_pack, write_pack

SETTINGS = BakeSettings(ratios=(0.5, 0.25), imposter=False, hausdorff_samples=2000)
PY = sys.executable


# ----------------------------------------------------------------------------------------------
# Tiny sources
# ----------------------------------------------------------------------------------------------

def sphere(n: int = 10, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """The test sphere (:func:`meshes.uv_sphere`) with n - 1 bands of 2 n quads, radius ``scale``."""
    return uv_sphere(n - 1, 2 * n, radius=scale)


def write_obj(path: Path, scale: float = 1.0, mtllib: str | None = None) -> Path:
    pos, faces = sphere(scale=scale)
    lines = [f"mtllib {mtllib}"] if mtllib else []
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in pos]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    path.write_text("\n".join(lines) + "\n")
    return path


def write_ply(path: Path) -> Path:
    pos, faces = sphere(scale=2.0)
    head = (f"ply\nformat ascii 1.0\nelement vertex {len(pos)}\nproperty float x\nproperty float y\n"
            f"property float z\nelement face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n")
    body = "".join(f"{x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in pos)
    body += "".join(f"3 {a} {b} {c}\n" for a, b, c in faces)
    path.write_text(head + body)
    return path


def write_stl(path: Path) -> Path:
    pos, faces = sphere(scale=3.0)
    tri = pos[faces].astype(np.float32)
    rec = np.zeros(len(faces), dtype=[("n", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")])
    rec["v"] = tri
    path.write_bytes(b"\0" * 80 + struct.pack("<I", len(faces)) + rec.tobytes())
    return path


def write_gltf(path: Path, scale: float = 1.0, bin_uri: str | None = None) -> Path:
    """A .gltf with its geometry in an external .bin (``bin_uri``, default <stem>.bin beside it)."""
    pos, faces = sphere(scale=scale)
    pos = pos.astype("<f4")
    idx = faces.astype("<u4").reshape(-1)
    blob = pos.tobytes() + idx.tobytes()
    uri = bin_uri or path.with_suffix(".bin").name
    if bin_uri is None:
        path.with_suffix(".bin").write_bytes(blob)
    doc = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
           "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1}]}],
           "buffers": [{"uri": uri, "byteLength": len(blob)}],
           "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": pos.nbytes, "target": 34962},
                           {"buffer": 0, "byteOffset": pos.nbytes, "byteLength": idx.nbytes, "target": 34963}],
           "accessors": [{"bufferView": 0, "componentType": 5126, "count": len(pos), "type": "VEC3",
                          "min": pos.min(0).tolist(), "max": pos.max(0).tolist()},
                         {"bufferView": 1, "componentType": 5125, "count": len(idx), "type": "SCALAR"}]}
    path.write_text(json.dumps(doc))
    return path


def write_png(path: Path, rgb: tuple[int, int, int]) -> Path:
    """A 2x2 RGB PNG (no imaging library needed)."""
    raw = b"".join(b"\0" + bytes(rgb) * 2 for _ in range(2))

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))

    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", 2, 2, 8, 2, 0, 0, 0))
                     + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))
    return path


def quiet(**kw):
    return dict(progress=False, echo=lambda s: None, **kw)


def statuses(result) -> dict[str, str]:
    return {Path(r.source).name: r.status for r in result.records}


def check_pack_fully(path: Path) -> None:
    pack = load_pack(path)
    for name in pack.manifest["blobs"]:
        pack.blob(name)
    for lv in pack.levels:
        lv.positions, lv.indices


# ----------------------------------------------------------------------------------------------
# Discovery
# ----------------------------------------------------------------------------------------------

def test_discover_recurses_sorted_and_skips_hidden_and_other_types(tmp_path):
    for rel in ["b.obj", "a.glb", "sub/z.stl", "sub/deeper/c.PLY", ".hidden/x.obj", "sub/.y.obj", "notes.txt"]:
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text("")
    assets = discover([tmp_path], tmp_path / "out")
    assert [a.rel_out for a in assets] == ["a.lodpack", "b.lodpack", "sub/z.lodpack", "sub/deeper/c.lodpack"]


def test_discover_keeps_the_extension_when_stems_collide(tmp_path):
    for name in ["a.glb", "a.obj", "b.obj"]:
        (tmp_path / name).write_text("")
    assert [a.rel_out for a in discover([tmp_path], tmp_path / "out")] == \
        ["a.glb.lodpack", "a.obj.lodpack", "b.lodpack"]


def test_discover_skips_the_output_folder_and_duplicates(tmp_path):
    (tmp_path / "a.obj").write_text("")
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "old.obj").write_text("")
    assets = discover([tmp_path, tmp_path / "a.obj"], tmp_path / "out")
    assert [a.rel_out for a in assets] == ["a.lodpack"]


def test_discover_refuses_two_inputs_for_one_pack(tmp_path):
    for d in ("x", "y"):
        (tmp_path / d).mkdir()
        (tmp_path / d / "a.obj").write_text("")
    with pytest.raises(UsageError, match="would both be baked to"):
        discover([tmp_path / "x" / "a.obj", tmp_path / "y" / "a.obj"], tmp_path / "out")


def test_discover_refuses_missing_unsupported_and_empty_inputs(tmp_path):
    # a missing or unsupported file named directly fails alone (tests/test_cli_contract.py)
    (tmp_path / "a.txt").write_text("")
    assert [a.problem for a in discover([tmp_path / "nope.obj", tmp_path / "a.txt"], tmp_path / "out")] == [
        f"{tmp_path / 'nope.obj'}: no such file",
        f"{tmp_path / 'a.txt'}: unsupported file type '.txt' (expected one of .glb, .gltf, .obj, .ply, .stl)"]
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no .glb/.gltf/.obj/.ply/.stl files found"):
        discover([tmp_path / "empty"], tmp_path / "out")


def test_jobs_below_one_is_refused(tmp_path):
    write_obj(tmp_path / "a.obj")
    with pytest.raises(UsageError, match="at least 1"):
        run_batch([tmp_path / "a.obj"], tmp_path / "out", SETTINGS, jobs=0, **quiet())


# ----------------------------------------------------------------------------------------------
# A batch with a bad asset
# ----------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def bad_batch(tmp_path_factory):
    src = tmp_path_factory.mktemp("src")
    write_obj(src / "good.obj")
    write_ply(src / "round.ply")
    write_stl(src / "solid.stl")
    (src / "bad.obj").write_text("this is not a mesh\n")
    out = tmp_path_factory.mktemp("out")
    return src, out, run_batch([src], out, SETTINGS, jobs=2, **quiet())


def test_bad_asset_fails_with_its_one_line_message_and_the_others_bake(bad_batch):
    src, out, result = bad_batch
    assert statuses(result) == {"bad.obj": "failed", "good.obj": "ok", "round.ply": "ok", "solid.stl": "ok"}
    bad = next(r for r in result.records if r.status == "failed")
    assert bad.error.startswith(str(src / "bad.obj") + ": ") and "\n" not in bad.error
    assert "no triangles" in bad.error
    assert result.exit_code == 6
    assert not (out / "bad.lodpack").exists()
    for name in ("good", "round", "solid"):
        check_pack_fully(out / f"{name}.lodpack")


def test_records_carry_levels_read_back_from_the_pack(bad_batch):
    _, out, result = bad_batch
    good = next(r for r in result.records if r.source.endswith("good.obj"))
    pack = load_pack(out / "good.lodpack")
    assert [lv["triangles"] for lv in good.levels] == [lv.triangles for lv in pack.levels]
    assert good.cache_hit is False and good.reason == "not baked before" and good.seconds > 0


def test_json_report_lists_every_asset(bad_batch):
    _, _, result = bad_batch
    doc = json.loads(json.dumps(result.to_json()))
    assert doc["summary"] == {**doc["summary"], "total": 4, "ok": 3, "cached": 0, "failed": 1}
    assert doc["exit_code"] == 6
    for a in doc["assets"]:
        assert set(a) >= {"source", "output", "status", "seconds", "levels", "error", "cache_hit", "cache_key"}


def test_table_shows_each_asset_each_failure_and_the_totals(bad_batch):
    _, _, result = bad_batch
    table = result.table()
    lines = table.splitlines()
    assert lines[0].split() == ["status", "seconds", "levels", "triangles", "asset"]
    assert sum(line.startswith("failed: ") for line in lines) == 1
    assert lines[-1].startswith("4 assets in ") and lines[-1].endswith("3 baked, 0 cached, 1 failed")


def _crashing_bake(src, out, settings):
    if "crash" in Path(src).name:
        os.kill(os.getpid(), signal.SIGSEGV)
    return bake_file(src, out, settings)


def _hanging_bake(src, out, settings):
    if "hang" in Path(src).name:
        time.sleep(3600)
    return bake_file(src, out, settings)


def _buggy_bake(src, out, settings):
    raise RuntimeError("boom")


def _garbage_bake(src, out, settings):
    Path(out).write_bytes(b"LODPACK\0 but not really")


def test_a_pack_the_reader_refuses_is_never_installed(tmp_path):
    write_obj(tmp_path / "a.obj")
    out = tmp_path / "out"
    run_batch([tmp_path / "a.obj"], out, SETTINGS, **quiet())
    good = (out / "a.lodpack").read_bytes()
    r = run_batch([tmp_path / "a.obj"], out, SETTINGS, force=True, bake_fn=f"{__name__}:_garbage_bake", **quiet())
    assert r.records[0].status == "failed" and "the bake wrote a pack the reader refuses" in r.records[0].error
    assert (out / "a.lodpack").read_bytes() == good


def test_a_crashing_worker_fails_only_its_asset(tmp_path):
    write_obj(tmp_path / "crash.obj")
    write_obj(tmp_path / "fine.obj")
    r = run_batch([tmp_path], tmp_path / "out", SETTINGS, jobs=2, bake_fn=f"{__name__}:_crashing_bake", **quiet())
    assert statuses(r) == {"crash.obj": "failed", "fine.obj": "ok"}
    assert "crashed (killed by signal 11, SIGSEGV)" in r.failed[0].error
    assert r.exit_code == 6


def test_a_bake_past_its_timeout_is_stopped_and_fails(tmp_path):
    write_obj(tmp_path / "hang.obj")
    write_obj(tmp_path / "fine.obj")
    # The timeout is generous for the fine asset (a ~1 s bake) on a loaded machine; the hanging one
    # sleeps far longer than the batch takes, so only the timeout can have stopped it.
    t = time.perf_counter()
    r = run_batch([tmp_path], tmp_path / "out", SETTINGS, jobs=2, timeout_s=15,
                  bake_fn=f"{__name__}:_hanging_bake", **quiet())
    assert time.perf_counter() - t < 600
    assert statuses(r) == {"hang.obj": "failed", "fine.obj": "ok"}
    assert "took longer than 15 s" in r.failed[0].error


def test_an_internal_error_keeps_its_traceback(tmp_path):
    write_obj(tmp_path / "a.obj")
    r = run_batch([tmp_path], tmp_path / "out", SETTINGS, bake_fn=f"{__name__}:_buggy_bake", **quiet())
    rec = r.to_json()["assets"][0]
    assert rec["status"] == "failed" and "internal error (RuntimeError: boom)" in rec["error"]
    assert "Traceback" in rec["traceback"]


def test_a_source_pointing_outside_its_folder_fails_before_baking(tmp_path):
    (tmp_path / "assets").mkdir()
    (tmp_path / "secret.bin").write_bytes(b"\0" * 64)
    write_gltf(tmp_path / "assets" / "evil.gltf", bin_uri="../secret.bin")
    write_obj(tmp_path / "assets" / "fine.obj")
    r = run_batch([tmp_path / "assets"], tmp_path / "out", SETTINGS, **quiet())
    assert statuses(r) == {"evil.gltf": "failed", "fine.obj": "ok"}
    assert "points outside its folder" in r.failed[0].error


# ----------------------------------------------------------------------------------------------
# The content cache
# ----------------------------------------------------------------------------------------------

def test_second_run_is_cached_and_leaves_packs_untouched(tmp_path):
    (tmp_path / "src").mkdir()
    write_obj(tmp_path / "src" / "a.obj")
    write_gltf(tmp_path / "src" / "b.gltf")
    out = tmp_path / "out"
    first = run_batch([tmp_path / "src"], out, SETTINGS, **quiet())
    assert first.exit_code == 0 and set(statuses(first).values()) == {"ok"}
    before = {p.name: (p.stat().st_ino, p.stat().st_mtime_ns) for p in out.glob("*.lodpack")}
    second = run_batch([tmp_path / "src"], out, SETTINGS, **quiet())
    assert statuses(second) == {"a.obj": "cached", "b.gltf": "cached"}
    assert all(r.cache_hit for r in second.records)
    assert {p.name: (p.stat().st_ino, p.stat().st_mtime_ns) for p in out.glob("*.lodpack")} == before
    assert [r.levels for r in second.records] == [r.levels for r in first.records]
    assert second.exit_code == 0


def test_force_rebakes_to_identical_bytes(tmp_path):
    write_obj(tmp_path / "a.obj")
    out = tmp_path / "out"
    run_batch([tmp_path / "a.obj"], out, SETTINGS, **quiet())
    old_bytes, old_ino = (out / "a.lodpack").read_bytes(), (out / "a.lodpack").stat().st_ino
    r = run_batch([tmp_path / "a.obj"], out, SETTINGS, force=True, **quiet())
    assert r.records[0].status == "ok" and r.records[0].reason == "forced"
    assert (out / "a.lodpack").stat().st_ino != old_ino  # a new file was installed
    assert (out / "a.lodpack").read_bytes() == old_bytes  # one fresh process per asset: reproducible


def test_changing_the_bin_beside_a_gltf_rebakes_only_that_asset(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    write_gltf(src / "a.gltf")
    write_obj(src / "b.obj")
    out = tmp_path / "out"
    run_batch([src], out, SETTINGS, **quiet())
    bin_bytes = bytearray((src / "a.bin").read_bytes())
    bin_bytes[0:4] = struct.pack("<f", 0.25)  # move one vertex
    (src / "a.bin").write_bytes(bytes(bin_bytes))
    r = run_batch([src], out, SETTINGS, **quiet())
    assert statuses(r) == {"a.gltf": "ok", "b.obj": "cached"}
    assert r.records[0].reason == "a.bin changed"


def test_changed_settings_rebake_and_say_which(tmp_path):
    write_obj(tmp_path / "a.obj")
    out = tmp_path / "out"
    run_batch([tmp_path / "a.obj"], out, SETTINGS, **quiet())
    r = run_batch([tmp_path / "a.obj"], out, BakeSettings(ratios=(0.5,), imposter=False, hausdorff_samples=2000),
                  **quiet())
    assert r.records[0].status == "ok" and r.records[0].reason == "settings changed (ratios)"
    assert len(load_pack(out / "a.lodpack").levels) == 2


def test_a_pack_replaced_behind_the_cache_is_rebaked(tmp_path):
    write_obj(tmp_path / "a.obj")
    write_obj(tmp_path / "b.obj", scale=2.0)
    out = tmp_path / "out"
    run_batch([tmp_path / "a.obj"], out, SETTINGS, **quiet())
    bake_file(tmp_path / "b.obj", out / "a.lodpack", SETTINGS)  # a valid pack, but not a.obj's
    r = run_batch([tmp_path / "a.obj"], out, SETTINGS, **quiet())
    assert r.records[0].status == "ok" and r.records[0].reason == "pack changed since it was baked"


def test_a_corrupt_or_missing_pack_is_rebaked(tmp_path):
    write_obj(tmp_path / "a.obj")
    out = tmp_path / "out"
    run_batch([tmp_path / "a.obj"], out, SETTINGS, **quiet())
    (out / "a.lodpack").unlink()
    assert run_batch([tmp_path / "a.obj"], out, SETTINGS, **quiet()).records[0].reason == "pack is missing"
    (out / cache.CACHE_DIR / "a.lodpack.json").write_text("{not json")
    assert run_batch([tmp_path / "a.obj"], out, SETTINGS, **quiet()).records[0].reason == "not baked before"


def test_a_copied_output_folder_is_still_cached(tmp_path):
    import shutil

    write_obj(tmp_path / "a.obj")
    run_batch([tmp_path / "a.obj"], tmp_path / "out", SETTINGS, **quiet())
    shutil.copytree(tmp_path / "out", tmp_path / "copy")  # new inodes and mtimes, same bytes
    r = run_batch([tmp_path / "a.obj"], tmp_path / "copy", SETTINGS, **quiet())
    assert r.records[0].status == "cached"


def _obj_with_material(folder: Path) -> Path:
    write_obj(folder / "m.obj", mtllib="m.mtl")
    (folder / "m.mtl").write_text("newmtl red\nKd 1 0 0\nmap_Kd tex/red.png\n")
    (folder / "tex").mkdir()
    write_png(folder / "tex" / "red.png", (255, 0, 0))
    return folder / "m.obj"


def test_key_covers_the_mtl_and_its_textures_and_nothing_else(tmp_path):
    src = _obj_with_material(tmp_path)
    k0 = cache.compute_key(src, SETTINGS)
    assert [n for n, _ in k0.files] == ["m.mtl", "m.obj", "tex/red.png"]
    (tmp_path / "unrelated.png").write_bytes(b"x")
    assert cache.compute_key(src, SETTINGS).key == k0.key
    (tmp_path / "m.mtl").write_text("newmtl red\nKd 0.9 0 0\nmap_Kd tex/red.png\n")
    k1 = cache.compute_key(src, SETTINGS)
    assert k1.key != k0.key
    write_png(tmp_path / "tex" / "red.png", (250, 0, 0))
    k2 = cache.compute_key(src, SETTINGS)
    assert k2.key not in (k0.key, k1.key)


def test_key_covers_settings_and_version_and_survives_moving_the_folder(tmp_path):
    (tmp_path / "a").mkdir()
    src = _obj_with_material(tmp_path / "a")
    k = cache.compute_key(src, SETTINGS)
    assert cache.compute_key(src, BakeSettings(ratios=(0.5, 0.2), imposter=False, hausdorff_samples=2000)).key != k.key
    assert cache.compute_key(src, SETTINGS, version="99.0").key != k.key
    assert cache.compute_key(src, SETTINGS, libraries={**k.toolchain, "pymeshlab": "9999.1"}).key != k.key
    (tmp_path / "a").rename(tmp_path / "b")
    assert cache.compute_key(tmp_path / "b" / "m.obj", SETTINGS).key == k.key


def test_an_upgraded_library_is_named_as_the_reason(tmp_path):
    write_obj(tmp_path / "a.obj")
    key = cache.compute_key(tmp_path / "a.obj", SETTINGS)
    old = cache.compute_key(tmp_path / "a.obj", SETTINGS, libraries={**key.toolchain, "pymeshlab": "2020.1"})
    cache.write_record(tmp_path, "a.lodpack", old, {"size": 0}, source="a.obj", levels=[])
    hit, reason, _ = cache.check_hit(tmp_path, "a.lodpack", key)
    assert not hit and reason == f"toolchain changed (pymeshlab 2020.1 -> {key.toolchain['pymeshlab']})"


def test_a_dask_worker_with_other_versions_is_refused():
    key = cache.CacheKey("k", "0.1.0", {}, (), 0, {"pymeshlab": "2025.7"})
    assert runners._version_mismatch({"instlod": "0.1.0", "toolchain": {"pymeshlab": "2025.7"}}, key) == ""
    assert runners._version_mismatch({"instlod": "0.2.0", "toolchain": {}}, key) == "instlod is 0.2.0, here 0.1.0"
    assert runners._version_mismatch({"instlod": "0.1.0", "toolchain": {"pymeshlab": "2026.1"}}, key) == \
        "pymeshlab is 2026.1, here 2025.7"


def test_changing_a_texture_rebakes_end_to_end(tmp_path):
    (tmp_path / "src").mkdir()
    src = _obj_with_material(tmp_path / "src")
    out = tmp_path / "out"
    assert run_batch([src], out, SETTINGS, **quiet()).records[0].status == "ok"
    write_png(src.parent / "tex" / "red.png", (200, 0, 0))
    r = run_batch([src], out, SETTINGS, **quiet())
    assert r.records[0].status == "ok" and r.records[0].reason == "tex/red.png changed"


# ----------------------------------------------------------------------------------------------
# Source references (the check lives in instlod.bake.load.source_dependencies)
# ----------------------------------------------------------------------------------------------

def test_gltf_dependencies_are_its_bin_and_images(tmp_path):
    g = write_gltf(tmp_path / "a.gltf")
    doc = json.loads(g.read_text())
    doc["images"] = [{"uri": "img/base%20color.png"}, {"uri": "data:image/png;base64,AAAA"}]
    g.write_text(json.dumps(doc))
    deps = source_dependencies(g)
    assert [p.relative_to(tmp_path.resolve()).as_posix() for p in deps] == ["a.bin", "img/base color.png"]


@pytest.mark.parametrize("uri,problem", [
    ("../a.bin", "points outside its folder"),
    ("sub/../../a.bin", "points outside its folder"),
    ("/etc/passwd", "absolute path"),
    ("file:///etc/passwd", "a URI with a scheme"),
    ("https://example.com/a.bin", "a URI with a scheme"),
    ("C:\\\\Windows\\\\a.bin", "absolute path"),
])
def test_gltf_reference_outside_its_folder_is_refused(tmp_path, uri, problem):
    g = write_gltf(tmp_path / "a.gltf", bin_uri=uri)
    with pytest.raises(InputError, match=problem) as info:
        source_dependencies(g)
    assert str(g) in str(info.value)


def test_obj_dependencies_are_its_mtl_and_maps(tmp_path):
    src = _obj_with_material(tmp_path)
    assert [p.name for p in source_dependencies(src)] == ["m.mtl", "red.png"]


@pytest.mark.parametrize("mtllib,map_kd,problem", [
    ("../m.mtl", "red.png", "points outside its folder"),
    ("/tmp/m.mtl", "red.png", "absolute path"),
    ("m.mtl", "../../red.png", "points outside its folder"),
    ("m.mtl", "/etc/red.png", "absolute path"),
    ("m.mtl", "http://example.com/red.png", "a URI with a scheme"),
])
def test_obj_reference_outside_its_folder_is_refused(tmp_path, mtllib, map_kd, problem):
    src = write_obj(tmp_path / "a.obj", mtllib=mtllib)
    (tmp_path / "m.mtl").write_text(f"newmtl x\nmap_Kd {map_kd}\n")
    with pytest.raises(InputError, match=problem):
        source_dependencies(src)


# ----------------------------------------------------------------------------------------------
# Stale files, crash safety, concurrency
# ----------------------------------------------------------------------------------------------

def test_clean_stale_removes_old_temp_files_and_abandoned_work_folders(tmp_path):
    out = tmp_path / "out"
    (out / "sub").mkdir(parents=True)
    old = out / "sub" / "a.lodpack.tmp-x1"
    fresh = out / "b.lodpack.tmp-x2"
    keep = out / "c.lodpack"
    for p in (old, fresh, keep):
        p.write_bytes(b"x")
    os.utime(old, (time.time() - 3600, time.time() - 3600))
    dead = out / cache.CACHE_DIR / "work-dead"
    dead.mkdir(parents=True)
    (dead / ".lock").write_bytes(b"")
    (dead / "0.partial").write_bytes(b"x")
    os.utime(dead / ".lock", (time.time() - 120, time.time() - 120))
    starting = out / cache.CACHE_DIR / "work-starting"  # created, not yet locked by its batch
    starting.mkdir()
    (starting / ".lock").write_bytes(b"")
    live = install.WorkDir(out)  # held by a running batch
    try:
        assert install.clean_stale(out, older_than_s=600) == 2
        assert not old.exists() and not dead.exists()
        assert fresh.exists() and keep.exists() and live.path.exists() and starting.exists()
    finally:
        live.close()


_BATCH_SCRIPT = """
import sys
from pathlib import Path
from instlod.bake.batch import run_batch
from instlod.bake.pipeline import BakeSettings
s = BakeSettings(ratios=(0.5, 0.25), imposter=False, hausdorff_samples=2000)
r = run_batch([Path(sys.argv[1])], Path(sys.argv[2]), s, force=sys.argv[3] == "force", jobs=2, progress=False)
sys.exit(r.exit_code)
"""


def _start_batch(src: Path, out: Path, force: bool) -> subprocess.Popen:
    return subprocess.Popen([PY, "-c", _BATCH_SCRIPT, str(src), str(out), "force" if force else "-"],
                            start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def _kill_group(proc: subprocess.Popen) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.wait()


def test_sigkill_at_any_moment_leaves_the_previous_pack(tmp_path):
    src, out = tmp_path / "src", tmp_path / "out"
    src.mkdir()
    write_obj(src / "a.obj")
    write_obj(src / "b.obj", scale=2.0)
    assert run_batch([src], out, SETTINGS, **quiet()).exit_code == 0
    previous = {p.name: p.read_bytes() for p in out.glob("*.lodpack")}
    # Kill the whole process group (batch, forkserver, children) at spread-out moments, and once
    # exactly when a baked pack waits in the work folder to be installed.
    moments = [0.05, 0.3, 0.6, 0.9, 1.2, 1.6, "partial"]
    for moment in moments:
        proc = _start_batch(src, out, force=True)
        if moment == "partial":
            deadline = time.time() + 30
            while (time.time() < deadline and proc.poll() is None
                   and not list((out / cache.CACHE_DIR).glob("work-*/*.partial"))):
                time.sleep(0.001)
        else:
            time.sleep(moment)
        _kill_group(proc)
        packs = sorted(p.relative_to(out).as_posix() for p in out.rglob("*.lodpack"))
        assert packs == ["a.lodpack", "b.lodpack"], moment
        for name, data in previous.items():
            assert (out / name).read_bytes() == data, moment  # the old pack, or the identical new one
            check_pack_fully(out / name)
    r = run_batch([src], out, SETTINGS, stale_temp_seconds=0, **quiet())
    assert statuses(r) == {"a.obj": "cached", "b.obj": "cached"}
    leftovers = [p for p in out.rglob("*") if ".tmp-" in p.name or p.name.startswith("work-")]
    assert leftovers == []


_WRITER_SCRIPT = """
import sys
import numpy as np
from instlod.runtime.pack import write_pack
path = sys.argv[1]
for i in range(10**6):
    k = i % 2
    write_pack(path, {"k": k}, {"big": np.full((1 << 20,), k, np.float32)})
    if i == 0:
        print("ready", flush=True)
"""


def test_a_pack_writer_killed_mid_write_leaves_a_whole_pack(tmp_path):
    """write_pack (temp file, fsync, rename) killed at random moments: the file is always A or B."""
    target = tmp_path / "p.lodpack"
    expect = []
    for k in (0, 1):
        write_pack(tmp_path / f"{k}.lodpack", {"k": k}, {"big": np.full((1 << 20,), k, np.float32)})
        expect.append((tmp_path / f"{k}.lodpack").read_bytes())
    rng = np.random.default_rng(6)
    for delay in rng.uniform(0.0, 0.3, size=6):
        proc = subprocess.Popen([PY, "-c", _WRITER_SCRIPT, str(target)], stdout=subprocess.PIPE)
        assert proc.stdout.readline() == b"ready\n"
        time.sleep(delay)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        proc.stdout.close()
        assert target.read_bytes() in expect
        assert sorted(p.name for p in tmp_path.glob("*.lodpack")) == ["0.lodpack", "1.lodpack", "p.lodpack"]


def test_two_concurrent_batches_into_one_folder_give_valid_packs(tmp_path):
    src, out = tmp_path / "src", tmp_path / "out"
    src.mkdir()
    write_obj(src / "a.obj")
    write_stl(src / "b.stl")
    procs = [_start_batch(src, out, force=True) for _ in range(2)]
    for p in procs:
        _, err = p.communicate(timeout=120)
        assert p.returncode == 0, err.decode()
    for name in ("a.lodpack", "b.lodpack"):
        check_pack_fully(out / name)
    r = run_batch([src], out, SETTINGS, **quiet())
    assert statuses(r) == {"a.obj": "cached", "b.stl": "cached"}


# ----------------------------------------------------------------------------------------------
# The CLI and Dask
# ----------------------------------------------------------------------------------------------

def test_cli_batch_prints_json_and_exits_6_on_a_failure(tmp_path):
    from instlod.cli.main import main

    write_obj(tmp_path / "a.obj")
    (tmp_path / "bad.stl").write_bytes(b"\0" * 30)
    res = CliRunner().invoke(main, ["bake", str(tmp_path), "-o", str(tmp_path / "out") + "/", "--no-imposter",
                                    "--error-samples", "2000", "-j", "2", "--json"])
    assert res.exit_code == 6, res.output
    doc = json.loads(res.stdout)
    assert {Path(a["source"]).name: a["status"] for a in doc["assets"]} == {"a.obj": "ok", "bad.stl": "failed"}


def test_dask_is_not_imported_without_a_scheduler(tmp_path):
    write_obj(tmp_path / "a.obj")
    code = ("import sys; from pathlib import Path; from instlod.bake.batch import run_batch;"
            "from instlod.bake.pipeline import BakeSettings;"
            "r = run_batch([Path(sys.argv[1])], Path(sys.argv[2]), BakeSettings(imposter=False, "
            "hausdorff_samples=2000), progress=False);"
            "print(r.records[0].status, 'dask' in sys.modules, 'distributed' in sys.modules)")
    out = subprocess.run([PY, "-c", code, str(tmp_path / "a.obj"), str(tmp_path / "out")],
                         capture_output=True, text=True, check=True).stdout
    assert out.split() == ["ok", "False", "False"]


def test_dask_local_cluster_bakes_byte_identical_packs(tmp_path):
    distributed = pytest.importorskip("distributed")
    src = tmp_path / "src"
    (src / "sub").mkdir(parents=True)
    write_obj(src / "a.obj")
    write_gltf(src / "sub" / "b.gltf", scale=2.0)
    write_stl(src / "c.stl")
    (src / "bad.obj").write_text("garbage\n")
    local = run_batch([src], tmp_path / "local", SETTINGS, jobs=2, **quiet())
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        remote = run_batch([src], tmp_path / "dask", SETTINGS, scheduler=cluster.scheduler_address, **quiet())
        again = run_batch([src], tmp_path / "dask", SETTINGS, scheduler=cluster.scheduler_address, **quiet())
    assert statuses(remote) == statuses(local) == {"a.obj": "ok", "b.gltf": "ok", "c.stl": "ok", "bad.obj": "failed"}
    assert remote.failed[0].error == local.failed[0].error
    for rel in ("a.lodpack", "sub/b.lodpack", "c.lodpack"):
        assert (tmp_path / "dask" / rel).read_bytes() == (tmp_path / "local" / rel).read_bytes(), rel
    assert statuses(again) == {"a.obj": "cached", "b.gltf": "cached", "c.stl": "cached", "bad.obj": "failed"}
    assert remote.exit_code == 6 and remote.scheduler == cluster.scheduler_address
