"""Golden packs: files written by a released format version must stay readable, field by field."""
import hashlib
from pathlib import Path

import numpy as np

from instlod.runtime import load_pack

GOLDEN = Path(__file__).resolve().parent / "golden"


def test_v1_1_box_reads_as_written():
    pack = load_pack(GOLDEN / "v1.1-box.lodpack")
    assert pack.version == (1, 1) and pack.manifest["format"] == "instlod-pack"
    np.testing.assert_allclose(pack.center, [0.5, 1.0, 0.5])
    assert pack.radius == np.sqrt(0.25 + 1 + 0.25)
    assert len(pack.levels) == 1  # 12 triangles: nothing to reduce
    lv = pack.levels[0]
    assert (lv.triangles, lv.vertices, lv.error_max, lv.error_rms) == (12, 8, 0.0, 0.0)
    corners = {tuple(p) for p in lv.positions.tolist()}
    assert corners == {(x, y, z) for x in (0.0, 1.0) for y in (0.0, 2.0) for z in (0.0, 1.0)}
    assert lv.indices.dtype == np.uint32 and sorted(set(lv.indices.reshape(-1).tolist())) == list(range(8))
    np.testing.assert_allclose(np.linalg.norm(lv.normals, axis=1), 1, atol=1e-6)
    assert lv.groups == [(0, 0, 12)] and pack.materials[0].base_color_texture is None
    imp = pack.imposter
    assert imp.tile == 16 and imp.views.shape == (16, 3) and imp.albedo.shape == (16, 16, 16, 4)
    assert imp.albedo.dtype == np.uint8 and imp.depth.shape == (16, 16, 16)
    np.testing.assert_allclose(np.linalg.norm(imp.views, axis=1), 1, atol=1e-6)
    assert (imp.albedo[..., 3] > 0).any(axis=(1, 2)).all()  # every view sees the box


def test_golden_file_is_unchanged():
    # regenerate with tests/golden/make_golden.py only when a new format version is released
    data = (GOLDEN / "v1.1-box.lodpack").read_bytes()
    assert data[:8] == b"LODPACK\x00" and data[8:12] == b"\x01\x00\x01\x00"
    assert hashlib.sha256(data).hexdigest() == "d27cfe0eaf198d7e5036049245220a3f3058f5d0f3470b43dee1bbebc0879c17"


def test_v1_4_box_reads_as_written():
    """The box baked by format 1.4's default (quantized geometry, every level array meshopt-encoded)."""
    pack = load_pack(GOLDEN / "v1.4-box.lodpack")
    assert pack.version == (1, 4) and pack.manifest["version"] == "1.4"
    assert pack.manifest["settings"]["geometry"] == "quantized"
    q = pack.manifest["quantization"]
    assert q["position_step"] == 2.0 ** -14 and q["max_displacement"] == 0.0  # the corners lie on the grid
    np.testing.assert_array_equal(pack.center, [0.5, 1.0, 0.5])
    assert pack.radius == np.sqrt(0.25 + 1 + 0.25) and len(pack.levels) == 1
    lv = pack.levels[0]
    assert (lv.triangles, lv.vertices, lv.error_max, lv.error_rms) == (12, 8, 0.0, 0.0)
    blobs = pack.manifest["blobs"]
    assert {blobs[n]["encoding"] for n in pack.manifest["levels"][0]["arrays"].values()} == {"meshopt"}
    # the writer finds the coarsest exact grid: the corners are whole numbers (step 1, bytes)
    assert blobs["levels/0/positions"]["meshopt"]["quantized"]["dtype"] == "<u1"
    corners = {tuple(p) for p in lv.positions.tolist()}
    assert corners == {(x, y, z) for x in (0.0, 1.0) for y in (0.0, 2.0) for z in (0.0, 1.0)}
    assert lv.indices.dtype == np.uint32 and sorted(set(lv.indices.reshape(-1).tolist())) == list(range(8))
    p = lv.positions.astype(np.float64)
    i = lv.indices
    n = np.cross(p[i[:, 1]] - p[i[:, 0]], p[i[:, 2]] - p[i[:, 0]])
    assert (np.einsum("ij,ij->i", n, p[i].mean(axis=1) - pack.center) > 0).all()  # every face still outward
    np.testing.assert_allclose(np.linalg.norm(lv.normals, axis=1), 1, atol=3 ** 0.5 * 2.0 ** -10)  # 2^-9 grid
    imp = pack.imposter
    assert imp.tile == 16 and imp.albedo.shape == (16, 16, 16, 4) and (imp.albedo[..., 3] > 0).any(axis=(1, 2)).all()


def test_v1_4_golden_file_is_unchanged():
    # regenerate with tests/golden/make_golden.py only when a new format version is released
    data = (GOLDEN / "v1.4-box.lodpack").read_bytes()
    assert data[:8] == b"LODPACK\x00" and data[8:12] == b"\x01\x00\x04\x00"
    assert hashlib.sha256(data).hexdigest() == "ba093a8afbe32bea6b5b80dcebff118c98ef7d81a00cb275f33e61b44caff77d"
