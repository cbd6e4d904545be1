"""instlod bake: input hygiene, the LOD chain and its invariants, measured error, determinism, CLI."""
import json

import numpy as np
import pytest
from click.testing import CliRunner

from meshes import REALASSETS, box, uv_sphere, write_gltf, write_obj, write_ply, write_stl

from instlod.cli.main import main
from instlod.bake.load import load_mesh
from instlod.bake.pipeline import NORMAL_STEP, BakeSettings, bake_file, position_step, snap
from instlod.runtime import InputError, load_pack

NO_IMP = BakeSettings(imposter=False, hausdorff_samples=20_000)


@pytest.fixture(scope="module")
def sphere_obj(tmp_path_factory):
    d = tmp_path_factory.mktemp("sphere")
    v, f = uv_sphere(24, 48)
    return write_obj(d / "sphere.obj", v, f)


@pytest.fixture(scope="module")
def sphere_pack(sphere_obj, tmp_path_factory):
    out = tmp_path_factory.mktemp("spack") / "sphere.lodpack"
    summary = bake_file(sphere_obj, out, NO_IMP)
    return out, summary


# --- the pack's contents --------------------------------------------------------------------

def _same_triangles_up_to_rotation(a, b):
    """The meshopt index codec keeps every triangle, in order, with its winding, but may rotate it."""
    return a.shape == b.shape and np.logical_or.reduce([(a == np.roll(b, k, axis=1)).all(axis=1)
                                                        for k in range(3)]).all()


def _triangles_per_group(positions, normals, indices, groups):
    """Per group, the sorted list of its triangles as corner tuples (position and normal of each corner),
    each rotated to start at its smallest corner: equal for the same triangles with the same winding,
    whatever the order of the vertices, of the triangles within a group, or of a triangle's corners."""
    corners = np.concatenate([positions, normals], axis=1)
    out = []
    for _, first, count in groups:
        tris = []
        for t in indices[first:first + count]:
            c = [tuple(corners[i].tolist()) for i in t]
            k = c.index(min(c))
            tris.append(tuple(c[k:] + c[:k]))
        out.append(sorted(tris))
    return out


@pytest.mark.parametrize("geometry", ["raw", "lossless"])
def test_lod0_in_the_pack_equals_the_cleaned_source(sphere_obj, tmp_path, geometry):
    src = load_mesh(sphere_obj).lod0
    bake_file(sphere_obj, tmp_path / "s.lodpack", BakeSettings(imposter=False, hausdorff_samples=2000,
                                                                ratios=(), geometry=geometry))
    pack = load_pack(tmp_path / "s.lodpack")
    lv0 = pack.levels[0]
    if geometry == "raw":  # as it is, in its order
        np.testing.assert_array_equal(lv0.positions, src.positions)
        np.testing.assert_array_equal(lv0.indices, src.indices)
        np.testing.assert_array_equal(lv0.normals, src.normals)
    else:  # the same triangles of the same vertices, in the order the codecs compress best
        assert lv0.groups == src.groups and lv0.indices.shape == src.indices.shape
        assert sorted(map(tuple, lv0.positions.tolist())) == sorted(map(tuple, src.positions.tolist()))
        assert _triangles_per_group(lv0.positions, lv0.normals, lv0.indices, lv0.groups) == \
            _triangles_per_group(src.positions, src.normals, src.indices, src.groups)
    assert lv0.error_max == 0.0 and lv0.error_rms == 0.0
    # raw: 1.2 (the levels' coverage_loss and projected_area), quantized: 1.4 (meshopt)
    assert pack.version == ((1, 2) if geometry == "raw" else (1, 4)) and "quantization" not in pack.manifest


def test_lod0_in_a_quantized_pack_is_the_cleaned_source_snapped_to_its_grids(sphere_obj, sphere_pack):
    src = load_mesh(sphere_obj).lod0
    pack = load_pack(sphere_pack[0])
    lv0, q = pack.levels[0], pack.manifest["quantization"]
    extent = float((src.positions.max(axis=0) - src.positions.min(axis=0)).max())  # 2: a unit sphere
    assert q["position_step"] == position_step({"min": src.positions.min(axis=0), "max": src.positions.max(axis=0)})
    assert q["position_step"] == 2.0 ** -14 and extent / q["position_step"] == 32768  # 2 ** -15: 65536 steps
    snapped = snap(src.positions, q["position_step"]).astype(np.float32)
    normals = snap(src.normals, NORMAL_STEP).astype(np.float32)
    assert _triangles_per_group(lv0.positions, lv0.normals, lv0.indices, lv0.groups) == \
        _triangles_per_group(snapped, normals, src.indices, src.groups)
    moved = np.linalg.norm(snapped.astype(np.float64) - src.positions, axis=1).max()
    assert 0 < moved <= q["max_displacement"] <= 3 ** 0.5 / 2 * q["position_step"]
    assert not (lv0.positions % np.float32(q["position_step"])).any()  # every coordinate on the grid
    assert NORMAL_STEP == 2.0 ** -9 and not (lv0.normals % np.float32(NORMAL_STEP)).any()
    assert {pack.manifest["blobs"][n]["encoding"] for n in pack.manifest["levels"][0]["arrays"].values()} == {"meshopt"}


def test_default_levels_are_about_50_and_10_percent(sphere_pack):
    pack = load_pack(sphere_pack[0])
    n0 = pack.levels[0].triangles
    assert n0 == 2 * 48 * 23
    assert [lv.index for lv in pack.levels] == [0, 1, 2]
    assert abs(pack.levels[1].triangles - 0.5 * n0) <= 0.02 * n0
    assert abs(pack.levels[2].triangles - 0.1 * n0) <= 0.02 * n0


def test_levels_never_grow_and_errors_grow_with_level(sphere_pack):
    pack = load_pack(sphere_pack[0])
    tris = [lv.triangles for lv in pack.levels]
    errs = [lv.error_max for lv in pack.levels]
    assert tris == sorted(tris, reverse=True) and len(set(tris)) == len(tris)
    assert errs == sorted(errs) and errs[0] == 0 < errs[1]
    assert all(lv.error_rms <= lv.error_max for lv in pack.levels)


def test_measured_error_is_within_the_geometry_of_a_sphere(sphere_pack):
    # every vertex of a decimated unit sphere stays near the sphere; the chord error of a level with
    # ~110 triangles is a few percent of the radius, never more than the radius
    pack = load_pack(sphere_pack[0])
    lv2 = pack.levels[2]
    r = np.linalg.norm(lv2.positions.astype(np.float64), axis=1)
    assert lv2.error_max >= np.abs(r - 1).max() - 1e-6  # the error bounds how far its vertices moved
    assert 0.005 < lv2.error_max < 0.2


def test_bounds_are_the_box_centre_and_farthest_vertex(sphere_pack):
    pack = load_pack(sphere_pack[0])
    p = pack.levels[0].positions.astype(np.float64)  # as stored (snapped to the grid)
    np.testing.assert_array_equal(pack.bbox_min, p.min(axis=0))
    np.testing.assert_array_equal(pack.center, (p.min(axis=0) + p.max(axis=0)) / 2)
    assert pack.radius == np.sqrt(((p - pack.center) ** 2).sum(axis=1)).max()
    assert pack.radius == pytest.approx(1.0, abs=pack.manifest["quantization"]["max_displacement"])


def test_same_input_and_settings_give_byte_identical_packs(sphere_obj, sphere_pack, tmp_path):
    out = tmp_path / "again.lodpack"
    bake_file(sphere_obj, out, NO_IMP)
    assert out.read_bytes() == sphere_pack[0].read_bytes()


def test_mesh_too_small_to_reduce_gets_one_level(tmp_path):
    v, f = box()
    src = write_stl(tmp_path / "box.stl", v, f)
    s = bake_file(src, tmp_path / "box.lodpack", NO_IMP)
    assert [lv["triangles"] for lv in s["levels"]] == [12]


def test_max_error_mode_keeps_levels_within_the_target(sphere_obj, tmp_path):
    s = bake_file(sphere_obj, tmp_path / "e.lodpack", BakeSettings(imposter=False, error_max_rel=0.02,
                                                                   hausdorff_samples=20_000))
    pack = load_pack(tmp_path / "e.lodpack")
    assert len(pack.levels) >= 3
    assert all(lv.error_max <= 0.02 * pack.radius for lv in pack.levels)
    tris = [lv.triangles for lv in pack.levels]
    assert all(b <= 0.55 * a for a, b in zip(tris, tris[1:]))  # each level about halves the last
    assert s["levels"][-1]["error_max"] == pack.levels[-1].error_max


def test_erased_thin_strut_shows_in_the_measured_error(tmp_path):
    # a plate (a sphere) with a thin 3-unit strut: at 10 % the strut goes or stays; if it goes, the
    # error must say so (>= the strut's distance from what is left)
    v, f = uv_sphere(12, 24)
    sv, sf = box((-0.01, 1.0, -0.01), (0.01, 4.0, 0.01))
    pos = np.concatenate([v, sv])
    faces = np.concatenate([f, sf + len(v)])
    src = write_obj(tmp_path / "strut.obj", pos, faces)
    bake_file(src, tmp_path / "strut.lodpack", BakeSettings(imposter=False, ratios=(0.5, 0.05)))
    pack = load_pack(tmp_path / "strut.lodpack")
    for lv in pack.levels[1:]:
        tip_kept = (lv.positions[:, 1] > 3.9).any()
        if tip_kept:
            assert lv.error_max < 1.0
        else:
            assert lv.error_max >= 2.9


# --- input -----------------------------------------------------------------------------------

def test_hygiene_merges_vertices_and_drops_degenerate_duplicate_and_unused(tmp_path):
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [1, 0, 0], [5, 5, 5]], float)
    # vertex 4 duplicates vertex 1; face 3 is degenerate (repeats a corner after merging);
    # face 2 duplicates face 0; vertex 5 is used by no face
    f = [[0, 1, 2], [1, 3, 2], [0, 4, 2], [1, 4, 3]]
    m = load_mesh(write_ply(tmp_path / "dirty.ply", v, f))
    assert m.hygiene == {"input_triangles": 4, "merged_vertices": 1, "degenerate_faces": 1,
                         "duplicate_faces": 1, "unreferenced_vertices": 1}
    assert m.lod0.triangles == 2 and m.lod0.vertices == 4


def test_opposite_winding_is_a_back_face_not_a_duplicate(tmp_path):
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    m = load_mesh(write_obj(tmp_path / "card.obj", v, [[0, 1, 2], [0, 2, 1]]))
    assert m.lod0.triangles == 2 and m.hygiene["duplicate_faces"] == 0


def test_quads_are_triangulated(tmp_path):
    p = tmp_path / "quad.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\n")
    assert load_mesh(p).lod0.triangles == 2


@pytest.mark.parametrize("writer", [write_obj, write_ply, write_stl])
def test_each_format_loads_the_same_box(tmp_path, writer):
    v, f = box()
    m = load_mesh(writer(tmp_path / f"b.{writer.__name__[6:]}", v, f))
    assert m.lod0.triangles == 12
    np.testing.assert_allclose(m.lod0.positions.min(axis=0), -1)
    np.testing.assert_allclose(m.lod0.positions.max(axis=0), 1)


@pytest.mark.parametrize("ext", [".glb", ".gltf"])
def test_gltf_node_transforms_are_applied_and_materials_kept(tmp_path, ext):
    v, f = box((0, 0, 0), (1, 1, 1))
    sv, sf = uv_sphere(6, 8, 0.5)
    nodes = [{"children": [1, 2, 3], "translation": [10, 0, 0]},  # parent moves everything by +10 x
             {"mesh": 0},                                          # instanced box, at the parent
             {"mesh": 0, "translation": [0, 5, 0], "scale": [2, 2, 2]},  # and again, moved and scaled
             {"mesh": 1, "translation": [0, 0, -3]}]
    src = write_gltf(tmp_path / f"scene{ext}", [(v, f, 0), (sv, sf, 1)], nodes,
                     [(1, 0, 0, 1), (0, 0, 1, 1)])
    m = load_mesh(src)
    assert m.lod0.triangles == 12 + 12 + len(sf)
    assert len(m.materials) == 2
    by_color = {m.materials[mat].base_color_factor: (first, count) for mat, first, count in m.lod0.groups}
    assert set(by_color) == {(1, 0, 0, 1), (0, 0, 1, 1)}
    bf, bc = by_color[(1, 0, 0, 1)]
    sf0, sc = by_color[(0, 0, 1, 1)]
    assert (bc, sc) == (24, len(sf))
    box_pos = m.lod0.positions[np.unique(m.lod0.indices[bf:bf + bc])]
    np.testing.assert_allclose(box_pos.min(axis=0), [10, 0, 0])
    np.testing.assert_allclose(box_pos.max(axis=0), [12, 7, 2])
    sph = m.lod0.positions[np.unique(m.lod0.indices[sf0:sf0 + sc])]
    np.testing.assert_allclose((sph.min(axis=0) + sph.max(axis=0)) / 2, [10, 0, -3], atol=1e-6)


BAD_INPUTS = {
    "nan.obj": ("v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n", "1 vertex positions are NaN or infinite"),
    "inf.ply": ("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
                "element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\ninf 0 0\n0 1 0\n3 0 1 2\n",
                "1 vertex positions are NaN or infinite"),
    "empty.obj": ("v 0 0 0\nv 1 0 0\n", "contains no triangles (empty mesh)"),
    "zero.stl": ("", "is empty (0 bytes)"),
    "oor.obj": ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n", "face index out of range"),
    "oor.ply": ("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
                "element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n",
                "face index out of range (mesh 'oor.ply' has 3 vertices, a face refers to 7)"),
    "trunc.stl": (b"\0" * 80 + (100).to_bytes(4, "little") + b"\0" * 500,
                  "truncated or malformed binary STL: header says 100 triangles (5084 bytes), file has 584 bytes"),
    "trunc.glb": (b"glTF\x02\x00\x00\x00" + (5000).to_bytes(4, "little") + b"\0" * 40,
                  "truncated glTF: header says 5000 bytes, file has 52"),
    "mesh.fbx": ("Kaydara FBX Binary", "unsupported file type '.fbx' (expected one of .glb, .gltf, .obj, .ply, .stl)"),
    "degenerate.obj": ("v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n", "contains no usable triangles (all degenerate)"),
    "escape.gltf": ('{"asset": {"version": "2.0"}, "buffers": [{"uri": "../secret.bin", "byteLength": 4}]}',
                    "refuses reference '../secret.bin' that points outside its folder"),
}


@pytest.mark.parametrize("name", sorted(BAD_INPUTS))
def test_bad_input_is_one_line_naming_the_file_exit_4_and_no_output(tmp_path, name):
    content, message = BAD_INPUTS[name]
    src = tmp_path / name
    src.write_bytes(content if isinstance(content, bytes) else content.encode())
    out = tmp_path / "out.lodpack"
    r = CliRunner().invoke(main, ["bake", str(src), "-o", str(out), "--no-imposter", "-q"])
    assert r.exit_code == 4, r.output
    lines = r.stderr.strip().splitlines()
    assert lines == [f"instlod: error: {src}: {message}"] or (
        len(lines) == 1 and lines[0].startswith(f"instlod: error: {src}: {message}")), r.stderr
    assert "Traceback" not in r.output
    assert sorted(p.name for p in tmp_path.iterdir()) == [name]


def test_missing_file(tmp_path):
    r = CliRunner().invoke(main, ["bake", str(tmp_path / "nope.glb"), "-o", str(tmp_path / "o.lodpack")])
    assert r.exit_code == 4
    assert r.stderr.strip() == f"instlod: error: {tmp_path / 'nope.glb'}: no such file"


def test_bad_ratios_are_a_one_line_error(sphere_obj, tmp_path):
    r = CliRunner().invoke(main, ["bake", str(sphere_obj), "-o", str(tmp_path / "o.lodpack"), "--ratios", "0.1,0.5"])
    assert r.exit_code == 2  # a usage error, in click's words
    assert r.stderr.strip().splitlines()[-1] == "Error: Invalid value for '--ratios': ratios must be strictly decreasing, not '0.1,0.5'"


# --- the CLI ---------------------------------------------------------------------------------

def test_cli_bake_then_info_json(sphere_obj, tmp_path):
    out = tmp_path / "s.lodpack"
    r = CliRunner().invoke(main, ["bake", str(sphere_obj), "-o", str(out), "--no-imposter", "--json",
                                  "--ratios", "0.5,0.25,0.1"])
    assert r.exit_code == 0, r.output
    summary = json.loads(r.stdout)
    assert [lv["index"] for lv in summary["levels"]] == [0, 1, 2, 3]
    r = CliRunner().invoke(main, ["info", str(out), "--json"])
    assert r.exit_code == 0, r.output
    info = json.loads(r.stdout)
    assert info["format"] == "instlod-pack" and info["version"] == "1.4"
    assert set(info["bounds"]) >= {"center", "radius"} and info["imposter"] is None
    assert [lv["triangles"] for lv in info["levels"]] == [lv["triangles"] for lv in summary["levels"]]
    assert [lv["error_max"] for lv in info["levels"]] == [lv["error_max"] for lv in summary["levels"]]
    assert all({"triangles", "vertices", "error_max", "error_rms"} <= set(lv) for lv in info["levels"])


def test_cli_info_table_and_progress(sphere_obj, tmp_path):
    out = tmp_path / "s.lodpack"
    r = CliRunner().invoke(main, ["bake", str(sphere_obj), "-o", str(out), "--no-imposter"])
    assert r.exit_code == 0
    assert [l.split()[0] for l in r.stderr.splitlines()] == ["load", "LOD1", "LOD2", "coverage", "write"]
    r = CliRunner().invoke(main, ["info", str(out)])
    assert r.exit_code == 0 and "error_max" in r.stdout and "imposter: none" in r.stdout


def test_cli_info_on_a_bad_pack_is_one_line_exit_5(tmp_path):
    p = tmp_path / "bad.lodpack"
    p.write_bytes(b"not a pack at all, just text")
    r = CliRunner().invoke(main, ["info", str(p)])
    assert r.exit_code == 5
    assert r.stderr.strip() == f"instlod: error: {p}: not a .lodpack file (bad magic bytes)"


# --- real assets (skipped on a clone without ../shared) -----------------------------------------

@pytest.mark.skipif(not REALASSETS.is_dir(), reason="../shared/realassets not present")
def test_textured_real_mesh_keeps_uvs_and_texture_through_levels(tmp_path):
    bake_file(REALASSETS / "Duck.glb", tmp_path / "duck.lodpack", NO_IMP)
    pack = load_pack(tmp_path / "duck.lodpack")
    assert len(pack.levels) == 3
    assert [lv.uv_source for lv in pack.levels][:2] == ["source", "decimated"]
    assert pack.levels[2].uv_source in ("decimated", "xatlas")  # re-unwrapped where decimation broke UVs
    assert pack.materials[0].base_color_texture.shape == (512, 512, 4)
    for lv in pack.levels:  # every level renders with a texture
        assert lv.uvs is not None
        assert all(pack.materials[m].base_color_texture is not None for m, _, _ in lv.groups)
    for lv in pack.levels:
        assert lv.uvs.min() >= -1e-3 and lv.uvs.max() <= 1 + 1e-3


@pytest.mark.skipif(not REALASSETS.is_dir(), reason="../shared/realassets not present")
def test_instanced_multi_material_real_mesh(tmp_path):
    m = load_mesh(REALASSETS / "CesiumMilkTruck.glb")
    assert m.hygiene["input_triangles"] == 3624 and len(m.materials) == 4


def test_gltf_with_external_bin_loads_and_a_missing_bin_is_one_line(tmp_path):
    import base64
    import json as _json

    v, f = box()
    src = write_gltf(tmp_path / "ext.gltf", [(v, f, 0)], [{"mesh": 0}], [(1, 1, 1, 1)])
    doc = _json.loads(src.read_text())
    data = base64.b64decode(doc["buffers"][0]["uri"].split(",", 1)[1])
    (tmp_path / "ext.bin").write_bytes(data)
    doc["buffers"][0]["uri"] = "ext.bin"
    src.write_text(_json.dumps(doc))
    assert load_mesh(src).lod0.triangles == 12
    (tmp_path / "ext.bin").unlink()
    with pytest.raises(InputError, match=r"ext.gltf: references missing file 'ext.bin'"):
        load_mesh(src)


def test_bake_without_the_bake_extra_is_one_line(monkeypatch, sphere_obj, tmp_path):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "pymeshlab" else real(name, *a))
    r = CliRunner().invoke(main, ["bake", str(sphere_obj), "-o", str(tmp_path / "o.lodpack")])
    assert r.exit_code == 1
    assert r.stderr.strip() == ('instlod: error: instlod bake needs the bake extra (pip install "instlod[bake]"); '
                                "missing: pymeshlab")
    assert not (tmp_path / "o.lodpack").exists()


def test_stream_order_keeps_groups_and_triangles_and_numbers_vertices_by_first_use():
    """meshopt-encoded levels are stored in meshoptimizer's order: each group's triangles in vertex-cache
    order, vertices renumbered in the order the triangles first use them, unused ones last."""
    from instlod.bake.mesh import LevelData  # noqa: PLC0415
    from instlod.bake.pipeline import stream_order  # noqa: PLC0415

    rng = np.random.default_rng(7)
    pos = rng.normal(size=(40, 3))
    idx = np.concatenate([rng.permutation(36).reshape(12, 3), rng.integers(0, 36, (9, 3))]).astype(np.uint32)
    lv = LevelData(positions=pos, indices=idx, groups=[(0, 0, 12), (1, 12, 9)])  # vertices 36..39 unused
    new, tris = stream_order(lv)
    assert sorted(new.tolist()) == list(range(40)) and set(new[36:].tolist()) == {36, 37, 38, 39}
    first_use = []
    for i in tris.reshape(-1).tolist():
        if i not in first_use:
            first_use.append(i)
    assert first_use == list(range(36))
    old_of = np.argsort(new)
    for first, count in ((0, 12), (12, 9)):  # the same triangles, winding kept, in each group
        def canon(t):
            return min(tuple(np.roll(t, -k).tolist()) for k in range(3))
        assert sorted(canon(old_of[t]) for t in tris[first:first + count]) == \
            sorted(canon(t) for t in idx[first:first + count])
