"""The pack reader's checks at their boundaries: the last valid value is read and used, the first
invalid one is a PackFormatError naming the file, at open or on first use, never an IndexError (or any
other error) later while tracing.

Each limit is tested on both sides (a material index of ``len(materials) - 1`` and ``len(materials)``,
a vertex index of ``vertices - 1`` and ``vertices``, 64 and 65 levels, ...), so a check that is off by
one either way fails here."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from packs import box_mesh, imposter_entry, make_pack

from instlod.runtime.errors import PackFormatError
from instlod.runtime.pack import ALIGN, HEADER, MAX_LEVELS, load_pack, write_pack
from instlod.runtime.scene import Scene

QUAD = np.array([[-1, 0, 0], [1, 0, 0], [1, 2, 0], [-1, 2, 0]], np.float32)
QUAD_UV = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)
QUAD_TRIS = np.array([[0, 1, 2], [0, 2, 3]], np.uint32)


def material(name="m", mode="OPAQUE", texture=None, alpha=1.0, cutoff=0.5):
    return {"name": name, "base_color_factor": [1.0, 1.0, 1.0, alpha], "alpha_mode": mode,
            "alpha_cutoff": cutoff, "double_sided": True, "base_color_texture": texture}


def quad_manifest(n_materials=3, group_material=0, n_levels=1, max_index=None, extra=None):
    """A manifest and arrays of a textured quad: ``n_levels`` copies of it, one group each."""
    arrays, levels = {}, []
    for i in range(n_levels):
        idx = QUAD_TRIS.copy()
        if max_index is not None:
            idx[1, 2] = max_index
        arrays[f"levels/{i}/positions"] = QUAD
        arrays[f"levels/{i}/indices"] = idx
        arrays[f"levels/{i}/uvs"] = QUAD_UV
        levels.append({"index": i, "triangles": 2, "vertices": 4, "error_max": 0.01 * i, "error_rms": 0.0,
                       "arrays": {"positions": f"levels/{i}/positions", "indices": f"levels/{i}/indices",
                                  "uvs": f"levels/{i}/uvs"},
                       "groups": [{"material": group_material, "first": 0, "count": 2}]})
    m = {"bounds": {"center": [0, 1, 0], "radius": 1.5, "min": [-1, 0, 0], "max": [1, 2, 0]},
         "materials": [material(f"m{k}") for k in range(n_materials)], "levels": levels, "imposter": None}
    if extra:
        extra(m, arrays)
    return m, arrays


def write(tmp_path: Path, name: str, m, arrays) -> Path:
    path = tmp_path / name
    write_pack(path, m, arrays)
    return path


def use(pack) -> None:
    """Everything a renderer reads: arrays, textures, the face materials, a trace through it."""
    for lv in pack.levels:
        lv.positions, lv.indices, lv.normals, lv.uvs
        lv.face_materials()
    for mat in pack.materials:
        mat.base_color_texture
    sc = Scene()
    sc.add_group(pack, [[0.0, 0.0, 0.0]])
    o = np.array([[0.5, -5.0, 1.0], [-0.5, -5.0, 0.5]])
    d = np.tile([0.0, 1.0, 0.0], (2, 1))
    for level in range(len(pack.levels)):
        sc.set_levels([np.array([level], np.int16)])
        sc.trace(o, d)


def refused(path: Path, problem: str, when: str) -> None:
    """``load_pack(path)`` (when="open") or using it (when="use") raises one PackFormatError whose one
    line names the file and matches ``problem``."""
    with pytest.raises(PackFormatError) as info:
        pack = load_pack(path)
        assert when == "use", "opened"
        use(pack)
    msg = str(info.value)
    assert msg.startswith(f"{path}: ") and "\n" not in msg, msg
    assert re.search(problem, msg), msg
    if when == "use":
        load_pack(path)  # the manifest itself was fine


# ----------------------------------------------------------------------------------------------
# Indices into other tables
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("n_materials", [1, 3])
def test_a_group_may_name_the_last_material_but_not_one_past_it(tmp_path, n_materials):
    ok = write(tmp_path, "ok.lodpack", *quad_manifest(n_materials, group_material=n_materials - 1))
    pack = load_pack(ok)
    use(pack)
    assert pack.levels[0].face_materials().tolist() == [n_materials - 1] * 2
    for bad in (n_materials, n_materials + 1, -1):
        path = write(tmp_path, f"bad{bad}.lodpack", *quad_manifest(n_materials, group_material=bad))
        refused(path, "level 0: group names a material out of range", "open")


def test_a_pack_without_materials_has_no_group_to_name_one(tmp_path):
    path = write(tmp_path, "none.lodpack", *quad_manifest(0, group_material=0))
    refused(path, "group names a material out of range", "open")


def test_a_vertex_index_may_be_the_last_vertex_but_not_one_past_it(tmp_path):
    ok = write(tmp_path, "ok.lodpack", *quad_manifest(max_index=3))
    use(load_pack(ok))
    for bad in (4, 5, 2 ** 32 - 1):
        path = write(tmp_path, f"bad{bad}.lodpack", *quad_manifest(max_index=bad))
        refused(path, rf"level 0: index {bad} out of range for 4 vertices", "use")


def test_groups_must_cover_exactly_the_triangles(tmp_path):
    def counts(c0, c1, first1=None):
        def edit(m, arrays):
            m["levels"][0]["groups"] = [{"material": 0, "first": 0, "count": c0},
                                        {"material": 1, "first": c0 if first1 is None else first1, "count": c1}]
        return edit

    use(load_pack(write(tmp_path, "ok.lodpack", *quad_manifest(extra=counts(1, 1)))))
    use(load_pack(write(tmp_path, "empty_group.lodpack", *quad_manifest(extra=counts(0, 2)))))
    refused(write(tmp_path, "few.lodpack", *quad_manifest(extra=counts(1, 0))), "groups cover 1 of 2 triangles", "open")
    refused(write(tmp_path, "many.lodpack", *quad_manifest(extra=counts(1, 2))), "groups cover 3 of 2 triangles", "open")
    refused(write(tmp_path, "gap.lodpack", *quad_manifest(extra=counts(1, 1, first1=2))),
            "groups must tile the triangles in order", "open")
    refused(write(tmp_path, "overlap.lodpack", *quad_manifest(extra=counts(1, 1, first1=0))),
            "groups must tile the triangles in order", "open")
    refused(write(tmp_path, "neg.lodpack", *quad_manifest(extra=counts(3, -1))),
            "groups must tile the triangles in order", "open")


def test_a_level_may_keep_the_previous_levels_triangle_count_but_not_exceed_it(tmp_path):
    use(load_pack(write(tmp_path, "same.lodpack", *quad_manifest(n_levels=2))))

    def fewer_first(m, arrays):
        m["levels"][0]["triangles"] = 1
        m["levels"][0]["groups"][0]["count"] = 1
        arrays["levels/0/indices"] = QUAD_TRIS[:1].copy()

    refused(write(tmp_path, "grow.lodpack", *quad_manifest(n_levels=2, extra=fewer_first)),
            "level 1 has more triangles than level 0", "open")


def test_up_to_64_levels_are_read_and_65_are_refused(tmp_path):
    assert MAX_LEVELS == 64
    pack = load_pack(write(tmp_path, "64.lodpack", *quad_manifest(n_levels=64)))
    assert len(pack.levels) == 64 and pack.levels[63].indices.shape == (2, 3)
    refused(write(tmp_path, "65.lodpack", *quad_manifest(n_levels=65)), "manifest must list 1 to 64 levels", "open")
    refused(write(tmp_path, "0.lodpack", *quad_manifest(n_levels=0)), "manifest must list 1 to 64 levels", "open")


def test_a_level_must_carry_its_own_index(tmp_path):
    def index(k):
        def edit(m, arrays):
            m["levels"][1]["index"] = k
        return edit

    refused(write(tmp_path, "i2.lodpack", *quad_manifest(n_levels=2, extra=index(2))), "level 1 has index 2", "open")
    refused(write(tmp_path, "i0.lodpack", *quad_manifest(n_levels=2, extra=index(0))), "level 1 has index 0", "open")


def test_counts_must_match_the_arrays(tmp_path):
    def counts(tris=2, verts=4):
        def edit(m, arrays):
            m["levels"][0]["triangles"], m["levels"][0]["vertices"] = tris, verts
            m["levels"][0]["groups"][0]["count"] = tris
        return edit

    refused(write(tmp_path, "v5.lodpack", *quad_manifest(extra=counts(verts=5))),
            r"level 0: positions must be \(5, 3\) float32, found \(4, 3\) float32", "use")
    refused(write(tmp_path, "v3.lodpack", *quad_manifest(extra=counts(verts=3))),
            r"level 0: positions must be \(3, 3\) float32", "use")
    refused(write(tmp_path, "t1.lodpack", *quad_manifest(extra=counts(tris=1))),
            r"level 0: indices must be \(1, 3\) uint32, found \(2, 3\) uint32", "use")


# ----------------------------------------------------------------------------------------------
# Textures, UVs and normals: what a lookup later indexes with
# ----------------------------------------------------------------------------------------------

def textured(tex, uvs=QUAD_UV, normals=None, mode="MASK"):
    def edit(m, arrays):
        m["materials"][0] = material("leaf", mode, texture="textures/0")
        arrays["textures/0"] = tex
        arrays["levels/0/uvs"] = uvs
        if normals is not None:
            arrays["levels/0/normals"] = normals
            m["levels"][0]["arrays"]["normals"] = "levels/0/normals"
    return edit


@pytest.mark.parametrize("shape", [(1, 1, 4), (1, 7, 4), (5, 1, 4)])
def test_a_one_texel_texture_is_read_and_looked_up(tmp_path, shape):
    path = write(tmp_path, "t.lodpack", *quad_manifest(extra=textured(np.full(shape, 255, np.uint8))))
    use(load_pack(path))


@pytest.mark.parametrize("shape", [(0, 4, 4), (4, 0, 4), (0, 0, 4)])
def test_an_empty_texture_is_refused_when_opened(tmp_path, shape):
    path = write(tmp_path, "t.lodpack", *quad_manifest(extra=textured(np.zeros(shape, np.uint8))))
    refused(path, rf"material 0: texture must be \(H, W, 4\) uint8 with H, W >= 1, found \[{shape[0]}, "
                  rf"{shape[1]}, 4\] <u1", "open")


@pytest.mark.parametrize("shape, dtype", [((4, 4, 3), np.uint8), ((4, 4, 5), np.uint8), ((4, 4), np.uint8),
                                          ((4, 4, 4), np.float32)])
def test_a_texture_of_the_wrong_layout_is_refused_when_opened(tmp_path, shape, dtype):
    path = write(tmp_path, "t.lodpack", *quad_manifest(extra=textured(np.zeros(shape, dtype))))
    refused(path, r"material 0: texture must be \(H, W, 4\) uint8 with H, W >= 1, found ", "open")


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_non_finite_uvs_are_refused_when_first_used(tmp_path, value):
    uvs = QUAD_UV.copy()
    uvs[2, 1] = value
    path = write(tmp_path, "t.lodpack", *quad_manifest(extra=textured(np.full((4, 4, 4), 255, np.uint8), uvs)))
    refused(path, "level 0: uvs are not all finite", "use")


def test_huge_but_finite_uvs_wrap_and_are_read(tmp_path):
    uvs = QUAD_UV * np.float32(3e38) - np.float32(1e38)
    path = write(tmp_path, "t.lodpack", *quad_manifest(extra=textured(np.full((4, 4, 4), 255, np.uint8), uvs)))
    use(load_pack(path))


def test_non_finite_normals_are_refused_when_first_used(tmp_path):
    n = np.tile(np.float32([0, 0, 1]), (4, 1))
    use(load_pack(write(tmp_path, "ok.lodpack", *quad_manifest(extra=textured(np.full((2, 2, 4), 255, np.uint8),
                                                                              normals=n)))))
    n[1, 0] = np.nan
    path = write(tmp_path, "t.lodpack", *quad_manifest(extra=textured(np.full((2, 2, 4), 255, np.uint8), normals=n)))
    refused(path, "level 0: normals are not all finite", "use")


# ----------------------------------------------------------------------------------------------
# The blob table: extents, dimensions
# ----------------------------------------------------------------------------------------------

def test_a_blob_ending_exactly_at_the_end_of_the_file_is_read_one_byte_short_is_not(tmp_path):
    path = write(tmp_path, "p.lodpack", *quad_manifest())
    data = path.read_bytes()
    mlen = HEADER.unpack_from(data)[4]
    start = HEADER.size + mlen + (-(HEADER.size + mlen)) % ALIGN
    blobs = load_pack(path).manifest["blobs"]
    end = max(start + b["offset"] + b["nbytes"] for b in blobs.values())
    exact = tmp_path / "exact.lodpack"
    exact.write_bytes(data[:end])
    use(load_pack(exact))
    short = tmp_path / "short.lodpack"
    short.write_bytes(data[:end - 1])
    refused(short, "lies beyond the end of the file", "open")


def test_a_pack_truncated_after_it_was_opened_is_refused_when_its_blob_is_read(tmp_path):
    """Opening checks the blob table against the file's size then; a file cut short afterwards (a
    renderer holding a pack that a bake replaces in place) is refused on first use, even by one byte."""
    path = write(tmp_path, "p.lodpack", *quad_manifest())
    data = path.read_bytes()
    for cut in (1, 40):
        path.write_bytes(data)
        pack = load_pack(path)
        meta = pack.manifest["blobs"]["levels/0/uvs"]  # the last blob of the file
        end = len(data) - (-meta["nbytes"]) % ALIGN
        path.write_bytes(data[:end - cut])
        with pytest.raises(PackFormatError, match=rf"{re.escape(str(path))}: blob 'levels/0/uvs' is truncated"):
            pack.levels[0].uvs


def test_a_bounding_sphere_of_radius_zero_is_read_and_a_negative_one_refused(tmp_path):
    def radius(r):
        def edit(m, arrays):
            m["bounds"]["radius"] = r
        return edit

    assert load_pack(write(tmp_path, "r0.lodpack", *quad_manifest(extra=radius(0.0)))).radius == 0.0
    refused(write(tmp_path, "rneg.lodpack", *quad_manifest(extra=radius(-1e-300))),
            "bounds.radius must be a finite number >= 0", "open")


def _with_blob_table_edit(path: Path, name: str, **fields) -> Path:
    """The pack at ``path`` with blob ``name``'s table entry changed (manifest re-checksummed)."""
    import hashlib  # noqa: PLC0415
    import json  # noqa: PLC0415

    data = path.read_bytes()
    mlen = HEADER.unpack_from(data)[4]
    m = json.loads(data[HEADER.size:HEADER.size + mlen])
    region = data[HEADER.size + mlen + (-(HEADER.size + mlen)) % ALIGN:]
    m["blobs"][name].update(fields)
    mbytes = json.dumps(m, sort_keys=True, separators=(",", ":")).encode()
    major, minor = HEADER.unpack_from(data)[1:3]
    head = HEADER.pack(b"LODPACK\x00", major, minor, 0, len(mbytes), hashlib.sha256(mbytes).digest()) + mbytes
    out = path.with_name(f"{path.stem}-{name.replace('/', '_')}-edit.lodpack")
    out.write_bytes(head + b"\x00" * ((-len(head)) % ALIGN) + region)
    return out


def test_blob_offsets_and_sizes_may_be_zero_but_not_negative(tmp_path):
    def empty(m, arrays):
        arrays["extra/empty"] = np.zeros((0, 3), np.float32)  # 0 bytes, at offset 0 (first by name)

    path = write(tmp_path, "p.lodpack", *quad_manifest(extra=empty))
    pack = load_pack(path)
    assert pack.manifest["blobs"]["extra/empty"]["offset"] == 0
    assert pack.manifest["blobs"]["extra/empty"]["nbytes"] == 0 and pack.blob("extra/empty").shape == (0, 3)
    use(pack)
    for key in ("offset", "nbytes", "raw_nbytes"):
        bad = _with_blob_table_edit(path, "extra/empty", **{key: -1})
        refused(bad, rf"blob 'extra/empty': {key} must be a non-negative integer, not -1", "open")


def test_a_manifest_of_16_mib_is_read_and_one_byte_more_refused(tmp_path):
    from instlod.runtime.pack import MAX_MANIFEST_BYTES  # noqa: PLC0415

    assert MAX_MANIFEST_BYTES == 16 << 20

    def padded(n):
        def edit(m, arrays):
            m["comment"] = "x" * n
        return edit

    path = write(tmp_path, "p.lodpack", *quad_manifest(extra=padded(0)))
    base = HEADER.unpack_from(path.read_bytes())[4]
    exact = write(tmp_path, "exact.lodpack", *quad_manifest(extra=padded(MAX_MANIFEST_BYTES - base)))
    assert HEADER.unpack_from(exact.read_bytes()[:HEADER.size])[4] == MAX_MANIFEST_BYTES
    assert len(load_pack(exact).manifest["comment"]) == MAX_MANIFEST_BYTES - base
    over = write(tmp_path, "over.lodpack", *quad_manifest(extra=padded(MAX_MANIFEST_BYTES - base + 1)))
    refused(over, rf"manifest length {MAX_MANIFEST_BYTES + 1} does not fit", "open")


def test_blob_shapes_of_up_to_4_dimensions_are_accepted(tmp_path):
    def extra_blob(ndim):
        def edit(m, arrays):
            arrays["extra/blob"] = np.zeros((1,) * (ndim - 1) + (3,), np.uint8)
        return edit

    pack = load_pack(write(tmp_path, "4d.lodpack", *quad_manifest(extra=extra_blob(4))))
    assert pack.blob("extra/blob").shape == (1, 1, 1, 3)
    refused(write(tmp_path, "5d.lodpack", *quad_manifest(extra=extra_blob(5))), r"bad shape \[1, 1, 1, 1, 3\]",
            "open")


# ----------------------------------------------------------------------------------------------
# The imposter entry: boxes within the tile, view indices, angles
# ----------------------------------------------------------------------------------------------

def imposter_pack(tmp_path, name, *, edit=None, tile=8):
    alpha = np.full((tile, tile), 255, np.uint8)
    entry, arrays = imposter_entry((0.0, 1.0, 0.0), 1.5, alpha)
    if edit:
        edit(entry)
    return make_pack(tmp_path / name, [(QUAD, QUAD_TRIS)], errors=[0.0], imposter=(entry, arrays))


def use_imposter(pack) -> None:
    imp = pack.imposter
    imp.albedo, imp.normal, imp.depth
    sc = Scene()
    sc.add_group(pack, [[0.0, 0.0, 0.0]])
    sc.set_levels([np.array([1], np.int16)])
    sc.trace(np.array([[0.3, -5.0, 1.0]]), np.array([[0.0, 1.0, 0.0]]))


def imposter_refused(tmp_path, name, edit, problem):
    """The pack with the imposter entry ``edit``-ed is refused when opened (the reader checks the
    entry with the manifest), in one line naming the file."""
    with pytest.raises(PackFormatError) as info:
        imposter_pack(tmp_path, name, edit=edit).imposter
    msg = str(info.value)
    assert msg.startswith(f"{tmp_path / name}: imposter: ") and re.search(problem, msg), msg
    assert "\n" not in msg


def test_alpha_bounds_may_reach_the_tiles_edge_but_not_beyond(tmp_path):
    full = imposter_pack(tmp_path, "full.lodpack")  # every texel opaque: [0, 0, T, T]
    assert full.imposter.alpha_bounds.tolist() == [[0, 0, 8, 8]] * 16
    use_imposter(full)

    def set_box(box):
        def edit(entry):
            entry["alpha_bounds"][5] = box
        return edit

    for box in ([0, 0, 9, 8], [0, 0, 8, 9], [-1, 0, 8, 8], [0, -1, 8, 8]):
        imposter_refused(tmp_path, "bad.lodpack", set_box(box), "alpha_bounds must be 16 boxes within the 8-texel tile")
    use_imposter(imposter_pack(tmp_path, "empty.lodpack", edit=set_box([0, 0, 0, 0])))


def test_view_indices_run_from_0_to_the_last_view(tmp_path):
    imp = imposter_pack(tmp_path, "v.lodpack").imposter
    assert imp.tile_origin(15) == (8, 56) and imp.tile_origin(0) == (0, 0)
    assert imp.basis(15)[0].shape == (3,)
    for bad in (16, 17, -1):
        with pytest.raises(IndexError, match=rf"view index {bad} out of range \[0, 16\)"):
            imp.tile_origin(bad)
        with pytest.raises(IndexError, match=rf"view index {bad} out of range \[0, 16\)"):
            imp.basis(bad)


def grid_imposter_pack(tmp_path, name, n_elev, n_azim, tile=2):
    """An imposter of ``n_elev`` x ``n_azim`` views (tiles of ``tile`` texels, all opaque)."""
    entry, _ = imposter_entry((0.0, 1.0, 0.0), 1.5, np.full((tile, tile), 255, np.uint8))
    elev = np.linspace(-80.0, 80.0, n_elev).tolist()
    azim = (np.arange(n_azim) * 360.0 / n_azim).tolist()
    entry.update(elevations_deg=elev, azimuths_deg=azim, alpha_bounds=[[0, 0, tile, tile]] * (n_elev * n_azim))
    rows, cols = n_elev * tile, n_azim * tile
    arrays = {"imposter/albedo": np.full((rows, cols, 4), 255, np.uint8),
              "imposter/normal": np.full((rows, cols, 3), 128, np.uint8),
              "imposter/depth": np.zeros((rows, cols), np.float32)}
    return make_pack(tmp_path / name, [(QUAD, QUAD_TRIS)], errors=[0.0], imposter=(entry, arrays))


def test_up_to_16_elevations_and_64_azimuths_are_read(tmp_path):
    imp = grid_imposter_pack(tmp_path, "max.lodpack", 16, 64).imposter
    assert imp.n_views == 1024 and imp.albedo.shape == (1024, 2, 2, 4)
    assert imp.tile_origin(1023) == (30, 126)
    for n_elev, n_azim in ((17, 8), (2, 65), (0, 8), (2, 0)):
        with pytest.raises(PackFormatError, match=r"imposter: needs 1-16 elevations and 1-64 azimuths "
                                                  r"\(finite numbers\), found \["):
            grid_imposter_pack(tmp_path, f"bad{n_elev}x{n_azim}.lodpack", n_elev, n_azim).imposter


def test_elevations_below_89_degrees_are_read_and_89_is_refused(tmp_path):
    def elev(e):
        def edit(entry):
            entry["elevations_deg"] = [10.0, e]
        return edit

    assert imposter_pack(tmp_path, "ok.lodpack", edit=elev(88.9)).imposter.elevations_deg[1] == 88.9
    assert imposter_pack(tmp_path, "neg.lodpack", edit=elev(-88.9)).imposter.elevations_deg[1] == -88.9
    for bad in (89.0, -89.0, 90.0):
        imposter_refused(tmp_path, "bad.lodpack", elev(bad), r"\|elevation\| must be < 89")


def test_a_newer_imposter_entry_version_is_refused_and_the_current_read(tmp_path):
    def version(v):
        def edit(entry):
            entry["version"] = v
        return edit

    assert imposter_pack(tmp_path, "v1.lodpack", edit=version(1)).imposter.version == 1
    for bad in (2, 0):
        imposter_refused(tmp_path, "bad.lodpack", version(bad), rf"entry version {bad} is not one this reader knows")
