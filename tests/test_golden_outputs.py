"""Golden outputs: what the toolchain produces for fixed inputs, against stored values, with tolerances.

* the writer: the same content written today gives the bytes of ``golden/v1.1-writer.lodpack``, laid
  out as ``docs/pack-format.md`` says (a change of the format on the write side fails here; the reading
  side is ``test_golden.py``);
* a bake of a small fixed mesh (``golden/make_golden_outputs.py``): levels, triangle counts, measured
  errors, sample counts, the manifest's fields and types, LOD0's arrays, the imposter entry and atlas;
* a rendered frame of a small scene (``instlod render``): the selection's figures, and per pixel the
  instance, level, coverage, depth and colour;
* ``instlod bench`` rows and ``instlod info --json``: values, not only structure.

Regenerate with ``python tests/golden/make_golden_outputs.py`` only for an intended change of output,
saying which numbers moved and why."""
from __future__ import annotations

import hashlib
import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest

from instlod.runtime.errors import LevelNotHeldError
from instlod.runtime.pack import ALIGN, HEADER, MAGIC, canonical_json, load_pack, write_pack

GOLDEN = Path(__file__).resolve().parent / "golden"


def _module(name):
    spec = importlib.util.spec_from_file_location(name, GOLDEN / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


mg = _module("make_golden")
mgo = _module("make_golden_outputs")
STORED = json.loads((GOLDEN / "outputs.json").read_text())
ARRAYS = dict(np.load(GOLDEN / "outputs.npz"))


# ----------------------------------------------------------------------------------------------
# The writer's bytes
# ----------------------------------------------------------------------------------------------



def test_the_writer_writes_the_golden_bytes_today(tmp_path):
    manifest, arrays, compress = mg.writer_content()
    write_pack(tmp_path / "w.lodpack", manifest, arrays, compress=compress, version=(1, 1))
    assert (tmp_path / "w.lodpack").read_bytes() == (GOLDEN / "v1.1-writer.lodpack").read_bytes()


def test_the_writer_writes_the_partial_golden_bytes_today(tmp_path):
    manifest, arrays, compress = mg.partial_content()
    write_pack(tmp_path / "p.lodpack", manifest, arrays, compress=compress)  # the lowest version with `partial`: 1.3
    assert (tmp_path / "p.lodpack").read_bytes() == (GOLDEN / "v1.3-partial.lodpack").read_bytes()


def test_the_partial_golden_reads_field_by_field():
    data = (GOLDEN / "v1.3-partial.lodpack").read_bytes()
    assert data[8:12] == b"\x01\x00\x03\x00"
    assert hashlib.sha256(data).hexdigest() == PARTIAL_SHA256
    pack = load_pack(GOLDEN / "v1.3-partial.lodpack")
    assert pack.version == (1, 3) and pack.manifest["version"] == "1.3"
    assert pack.partial == {"scene": "../scenes/far.json", "scene_sha256": "5c" * 32, "pack": "tetra",
                            "inputs_sha256": "e1" * 32, "levels_held": [1]}
    assert [lv.held for lv in pack.levels] == [False, True] and pack.held_levels == [1]
    assert [(lv.triangles, lv.vertices, lv.error_max) for lv in pack.levels] == [(4, 4, 0.0), (1, 3, 0.5773502691896258)]
    assert pack.levels[0].groups == [(0, 0, 3), (1, 3, 1)] and pack.levels[0].loaded is False
    with pytest.raises(LevelNotHeldError, match=r"v1.3-partial.lodpack: level 0 is not held by this partial pack "
                                                r"\(baked for ../scenes/far.json, holds LOD1 and the imposter\)"):
        pack.levels[0].positions
    np.testing.assert_array_equal(pack.levels[1].positions, mg.writer_content()[1]["levels/1/positions"])
    assert pack.imposter.tile == 8 and pack.info()["partial"]["levels_held"] == [1]
    assert "levels/0/positions" not in pack.manifest["blobs"]


PARTIAL_SHA256 = "1878259ad1ad1fc18974ed7ff88bc72327b984360f0cdc375ce8e207444fbf78"


def test_the_writer_golden_is_laid_out_as_documented():
    data = (GOLDEN / "v1.1-writer.lodpack").read_bytes()
    assert hashlib.sha256(data).hexdigest() == "45ffa6e94fdb4aae09078484f5c5daa1ed50e41e9e6453bf999df053cb193159"
    # Header: magic, major, minor, flags, manifest length, manifest SHA-256 (docs/pack-format.md).
    assert data[:8] == MAGIC == b"LODPACK\x00" and HEADER.size == 56
    assert int.from_bytes(data[8:10], "little") == 1 and int.from_bytes(data[10:12], "little") == 1
    assert int.from_bytes(data[12:16], "little") == 0
    mlen = int.from_bytes(data[16:24], "little")
    mbytes = data[56:56 + mlen]
    assert hashlib.sha256(mbytes).digest() == data[24:56]
    manifest = json.loads(mbytes)
    assert canonical_json(manifest) == mbytes  # sorted keys, no whitespace, ASCII
    assert mbytes.isascii() and b"t\\u00e9tra\\u00e8dre.obj" in mbytes
    assert manifest["format"] == "instlod-pack" and manifest["version"] == "1.1"
    start = 56 + mlen + (-(56 + mlen)) % ALIGN
    assert set(data[56 + mlen:start]) <= {0}
    # Blobs in name order, each on a 64-byte boundary, zero padding between them, nothing after.
    blobs = manifest["blobs"]
    offsets = [blobs[n]["offset"] for n in sorted(blobs)]
    assert offsets == sorted(offsets) and offsets[0] == 0
    end = 0
    _, arrays, compress = mg.writer_content()
    for name in sorted(blobs):
        b = blobs[name]
        assert b["offset"] % ALIGN == 0 and b["offset"] == end + (-end) % ALIGN
        assert set(data[start + end:start + b["offset"]]) <= {0}
        stored = data[start + b["offset"]:start + b["offset"] + b["nbytes"]]
        assert hashlib.sha256(stored).hexdigest() == b["sha256"]
        raw = arrays[name].astype(arrays[name].dtype.newbyteorder("<")).tobytes()
        assert b["encoding"] == ("zlib" if compress.get(name) else "raw")
        assert (b["dtype"], b["shape"], b["raw_nbytes"]) == (arrays[name].dtype.newbyteorder("<").str.replace("|", "<"),
                                                             list(arrays[name].shape), len(raw))
        if b["encoding"] == "raw":
            assert stored == raw
        else:
            import zlib  # noqa: PLC0415

            assert zlib.decompress(stored) == raw and stored == zlib.compress(raw, 6)
        end = b["offset"] + b["nbytes"]
    assert len(data) == start + end + (-end) % ALIGN


def test_the_writer_golden_reads_back_every_array_and_field():
    pack = load_pack(GOLDEN / "v1.1-writer.lodpack")
    manifest, arrays, _ = mg.writer_content()
    for name, a in arrays.items():
        got = pack.blob(name)
        assert got.dtype == a.dtype.newbyteorder("=") or got.dtype.str == a.dtype.str
        np.testing.assert_array_equal(got, a)
    assert [lv.groups for lv in pack.levels] == [[(0, 0, 3), (1, 3, 1)], [(1, 0, 1)]]
    assert pack.levels[1].error_max == 0.5773502691896258 and pack.levels[1].error_rms == 0.25
    assert pack.levels[1].normals is None and pack.levels[1].uvs is None
    assert [m.name for m in pack.materials] == ["opaque", "leaf"] and pack.materials[1].alpha_cutoff == 0.2
    assert pack.materials[1].base_color_texture.shape == (2, 3, 4)
    assert pack.source["name"] == "t\u00e9tra\u00e8dre.obj" and pack.imposter is None


def test_the_writer_writes_the_golden_v1_4_bytes_today(tmp_path):
    manifest, arrays, compress = mg.writer14_content()
    write_pack(tmp_path / "w.lodpack", manifest, arrays, compress=compress)
    data = (tmp_path / "w.lodpack").read_bytes()
    assert data == (GOLDEN / "v1.4-writer.lodpack").read_bytes()
    assert hashlib.sha256(data).hexdigest() == "d43da30dadb5dd9f4bd9fd5891cdc9772c3f071c39cc59b8eab82f83b0b5d7e4"


def test_the_v1_4_writer_golden_holds_meshopt_streams_as_documented():
    data = (GOLDEN / "v1.4-writer.lodpack").read_bytes()
    assert int.from_bytes(data[10:12], "little") == 4
    mlen = int.from_bytes(data[16:24], "little")
    manifest = json.loads(data[56:56 + mlen])
    assert manifest["version"] == "1.4"
    start = 56 + mlen + (-(56 + mlen)) % ALIGN
    _, arrays, compress = mg.writer14_content()
    for name, b in manifest["blobs"].items():
        want = {True: "zlib", None: "raw", "meshopt": "meshopt", "meshopt_triangles": "meshopt"}[compress.get(name)]
        assert b["encoding"] == want, name
        if want != "meshopt":
            continue
        m = b["meshopt"]
        stream = data[start + b["offset"]:start + b["offset"] + b["nbytes"]]  # the stream itself, no other layer
        assert b["raw_nbytes"] == arrays[name].nbytes and set(m) == {"stream", "count", "stride", "quantized"}
        if compress[name] == "meshopt_triangles":  # index codec, version 1
            assert stream[0] == 0xE1 and (m["stream"], m["stride"], m["count"]) == ("index", 4, arrays[name].size)
        else:  # vertex codec, version 1
            assert stream[0] == 0xA1 and m["stream"] == "vertex" and m["count"] == arrays[name].shape[0]
    q = manifest["blobs"]["levels/0/positions"]["meshopt"]["quantized"]
    assert q == {"dtype": "<u1", "components": 4, "step": [1.0, 1.0, 1.0], "offset": [0.0, 0.0, 0.0]}
    assert manifest["blobs"]["extra/f8"]["meshopt"]["quantized"] is None  # float64: stored as it is


def test_the_v1_4_writer_golden_reads_back_every_array():
    pack = load_pack(GOLDEN / "v1.4-writer.lodpack")
    _, arrays, _ = mg.writer14_content()
    for name, a in arrays.items():
        got = pack.blob(name)
        if name.endswith("/indices"):  # the index codec may rotate a triangle, never reorder or flip it
            assert got.shape == a.shape and all(
                any((row == np.roll(want, k)).all() for k in range(3)) for row, want in zip(got, a))
        else:
            assert got.dtype == a.dtype
            np.testing.assert_array_equal(got.view(np.uint8), np.ascontiguousarray(a).view(np.uint8))


# ----------------------------------------------------------------------------------------------
# The golden bake
# ----------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def bake(tmp_path_factory):
    return mgo.bake_outputs(tmp_path_factory.mktemp("golden_bake"))


def test_golden_bake_levels_and_measured_errors(bake):
    got, want = bake[0], STORED["bake"]
    assert len(got["levels"]) == len(want["levels"]) == 3
    for g, w in zip(got["levels"], want["levels"]):
        for key in ("index", "triangles", "vertices", "error_samples", "ratio", "uv_source", "groups"):
            assert g[key] == w[key], (g["index"], key)
        # pymeshlab measures in float32 (deterministic here: the tolerance is for other platforms).
        assert g["error_max"] == pytest.approx(w["error_max"], rel=1e-5, abs=1e-7), g["index"]
        assert g["error_rms"] == pytest.approx(w["error_rms"], rel=1e-5, abs=1e-7), g["index"]
        assert g["area_ratio"] == pytest.approx(w["area_ratio"], rel=1e-6), g["index"]
    tris = [lv["triangles"] for lv in got["levels"]]
    errs = [lv["error_max"] for lv in got["levels"]]
    assert tris == sorted(tris, reverse=True) and errs == sorted(errs)
    assert got["levels"][1]["error_samples"] == 190 + 97 + 2 * 4000  # every vertex + 4000 points, both ways


def test_golden_bake_source_bounds_materials_and_lod0(bake):
    got, want = bake[0], STORED["bake"]
    for key in ("materials", "hygiene", "settings", "lod0_sha256"):
        assert got[key] == want[key], key
    for key in ("center", "min", "max"):
        np.testing.assert_allclose(got["bounds"][key], want["bounds"][key], rtol=0, atol=1e-12)
    assert got["bounds"]["radius"] == pytest.approx(want["bounds"]["radius"], rel=1e-12)


def test_golden_bake_manifest_fields_and_blobs(bake):
    """Every field of the manifest with its type, every blob with dtype, shape and encoding: a field
    added, dropped, renamed or retyped is a format change and fails here."""
    got, want = bake[0], STORED["bake"]
    assert got["schema"] == want["schema"]
    assert got["blobs"] == want["blobs"]


def test_golden_bake_imposter_entry_and_atlas(bake):
    got, want = bake[0], STORED["bake"]
    gi, wi = got["imposter"], want["imposter"]
    assert set(gi) == set(wi)
    for key in wi:
        if key == "alpha_bounds":
            assert np.abs(np.array(gi[key]) - np.array(wi[key])).max() <= 1
        elif key in ("center", "half_extent", "sphere_radius"):
            np.testing.assert_allclose(gi[key], wi[key], rtol=1e-9)
        else:
            assert gi[key] == wi[key], key
    np.testing.assert_allclose(got["coverage_per_view"], want["coverage_per_view"], atol=0.01)
    arr = bake[1]
    alpha, ref_alpha = arr["bake_alpha"].astype(int), ARRAYS["bake_alpha"].astype(int)
    assert alpha.shape == ref_alpha.shape == (16, 32, 32)
    assert (np.abs(alpha - ref_alpha) > 16).mean() <= 0.01
    both = (alpha > 0) & (ref_alpha > 0)
    depth = arr["bake_depth"].astype(np.float32)
    ref_depth = ARRAYS["bake_depth"].astype(np.float32)
    radius = want["bounds"]["radius"]
    assert (np.abs(depth[both] - ref_depth[both]) <= 0.02 * radius).mean() >= 0.99
    rgb, ref_rgb = arr["bake_albedo"].astype(int), ARRAYS["bake_albedo"].astype(int)
    assert np.abs(rgb[both] - ref_rgb[both]).mean() <= 3.0


# ----------------------------------------------------------------------------------------------
# The golden frame (instlod render)
# ----------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def frame(tmp_path_factory):
    return mgo.render_outputs(tmp_path_factory.mktemp("golden_frame"))


def test_golden_frame_selection_figures(frame):
    assert frame[0] == STORED["frame"]
    assert frame[0]["instances_per_level"] == [2, 12, 5]  # leaf and glass at LOD0, boxes LOD1 near, imposters far


def test_golden_frame_pixels(frame):
    """Per pixel: the same instance and level (all but 1 % of the pixels), coverage (4 samples) within
    0.02 on average and in total, depth within 1e-4 relative where both see the same instance, colour
    within 2/255 on average."""
    got = frame[1]
    inst, ref_inst = got["frame_instance"], ARRAYS["frame_instance"]
    assert (inst == ref_inst).mean() >= 0.99
    assert (got["frame_level"] == ARRAYS["frame_level"]).mean() >= 0.99
    assert len(np.unique(ref_inst)) == 20  # every instance and the background
    cov = got["frame_coverage"].astype(float) / 4
    ref_cov = ARRAYS["frame_coverage"].astype(float) / 4
    assert np.abs(cov - ref_cov).mean() <= 0.02
    assert abs(cov.sum() - ref_cov.sum()) <= 0.02 * ref_cov.sum()
    same = (inst == ref_inst) & np.isfinite(ARRAYS["frame_depth"])
    np.testing.assert_allclose(got["frame_depth"][same], ARRAYS["frame_depth"][same], rtol=1e-4)
    assert np.isinf(got["frame_depth"][~np.isfinite(ARRAYS["frame_depth"]) & (inst == ref_inst)]).all()
    img, ref_img = got["frame_image"].astype(int), ARRAYS["frame_image"].astype(int)
    assert np.abs(img - ref_img).mean() <= 2.0


# ----------------------------------------------------------------------------------------------
# instlod bench and instlod info
# ----------------------------------------------------------------------------------------------

def test_golden_bench_rows(tmp_path):
    rows = mgo.bench_rows(tmp_path)
    want = STORED["bench"]
    assert len(rows) == len(want) == 6
    for r, w in zip(rows, want):
        for key in mgo.BENCH_EXACT:
            assert r[key] == w[key], (w["error_px"], w["imposter_px"], key)
        assert r["hit_rays"] == pytest.approx(w["hit_rays"], rel=0.01)
        for key, tol in (("coverage_error", 0.01), ("coverage_bias", 0.01), ("depth_error", 0.005),
                         ("depth_error_p95", 0.05), ("psnr_db", 1.0)):
            if w[key] is None:
                assert r[key] is None, key
            else:
                assert r[key] == pytest.approx(w[key], abs=tol), (w["error_px"], w["imposter_px"], key)
    ref = next(r for r in rows if r["reference"])
    assert (ref["coverage_error"], ref["coverage_bias"], ref["depth_error"]) == (0.0, 0.0, 0.0)
    floor = next(r for r in rows if r["floor"])
    assert 0 < floor["coverage_error"] < 0.1 and math.isfinite(floor["psnr_db"])


def test_golden_info_json():
    assert mgo.info_json() == STORED["info"]
    info = STORED["info"]
    assert [lv["triangles"] for lv in info["levels"]] == [12] and info["version"] == "1.1"
    assert info["imposter"]["tile"] == 16 and info["file_bytes"] == (GOLDEN / "v1.1-box.lodpack").stat().st_size


def test_the_stored_outputs_are_what_the_script_writes():
    """outputs.json is the script's own format (sorted, indented): regenerating changes only values."""
    assert (GOLDEN / "outputs.json").read_text() == json.dumps(STORED, indent=1, sort_keys=True) + "\n"
    assert set(ARRAYS) == {"bake_alpha", "bake_depth", "bake_albedo", "frame_image", "frame_coverage",
                           "frame_instance", "frame_level", "frame_depth"}
