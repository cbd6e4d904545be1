"""Appearance on reduced levels: UV checks, UV-space rasterisation, colour baked from LOD0, convex hull."""
import numpy as np
import pytest

from meshes import box, uv_sphere, write_obj

from instlod.bake import appearance
from instlod.bake.load import Group, groups_to_level
from instlod.bake.mesh import LevelData, MaterialData
from instlod.bake.pipeline import BakeSettings, bake_file
from instlod.runtime import load_pack


def test_rasterize_uv_covers_exactly_the_texels_inside_the_triangle():
    # lower-left half of the texture: texel centres with u + v < 1
    uvs = np.array([[0, 0], [1, 0], [0, 1]], np.float32)
    flat, tri, bary = appearance.rasterize_uv(uvs, np.array([[0, 1, 2]], np.uint32), 8)
    rows, cols = np.divmod(flat, 8)
    u, v = (cols + 0.5) / 8, 1 - (rows + 0.5) / 8
    assert np.all(u + v <= 1 + 1e-9) and (tri == 0).all()
    # texel (r, c) has u + v = 1 + (c - r) / 8: inside iff c <= r (centres on the edge count): 1+2+...+8
    assert len(flat) == 36
    np.testing.assert_allclose(bary.sum(axis=1), 1)
    # the barycentrics reproduce the texel centre's uv
    np.testing.assert_allclose(bary[:, 1], u, atol=1e-12)
    np.testing.assert_allclose(bary[:, 2], v, atol=1e-12)


def test_uv_problem_is_zero_for_lod0_and_one_for_flipped_uvs():
    v, f = uv_sphere(8, 16)
    uv = np.stack([np.arctan2(v[:, 2], v[:, 0]) / (2 * np.pi) + 0.5, v[:, 1] * 0.5 + 0.5], axis=1)
    lv = LevelData(v.astype(np.float32), f.astype(np.uint32), uvs=uv.astype(np.float32), groups=[(0, 0, len(f))])
    # the seam column wraps around, so some triangles are flipped even on the source: only changes count
    assert appearance.uv_problem(lv, lv) == 0.0
    flipped = LevelData(lv.positions, lv.indices, uvs=lv.uvs * np.array([-1, 1], np.float32), groups=lv.groups)
    assert appearance.uv_problem(flipped, lv) > 0.8  # all but the seam column (already flipped) change
    assert appearance.uv_problem(LevelData(lv.positions, lv.indices, groups=lv.groups), lv) == 1.0


def test_baked_colour_of_each_face_is_its_lod0_material():
    v, f = box()
    colors = [(1, 0, 0, 1), (0, 1, 0, 1), (0, 0, 1, 1), (1, 1, 0, 1), (0, 1, 1, 1), (1, 0, 1, 1)]
    mats = [MaterialData(name=f"m{i}", base_color_factor=c) for i, c in enumerate(colors)]
    groups = [Group(i, v, f[2 * i:2 * i + 2], None, None) for i in range(6)]
    lod0 = groups_to_level(groups, "none")
    level = LevelData(lod0.positions, lod0.indices, lod0.normals, None, [(0, 0, 12)])
    new, mat = appearance.bake_level_appearance(level, lod0, mats, size=64, offset=0.01)
    assert new.uv_source == "xatlas" and new.triangles == 12 and mat.texture.shape == (64, 64, 4)
    src_mat = lod0.face_materials()
    for t in range(12):
        centroid_uv = new.uvs[new.indices[t]].mean(axis=0)
        r = int((1 - centroid_uv[1]) * 64)
        c = int(centroid_uv[0] * 64)
        # the same face of the cube in LOD0: the triangle with the same normal
        p = new.positions[new.indices[t]].astype(float)
        n = np.cross(p[1] - p[0], p[2] - p[0])
        n /= np.linalg.norm(n)
        q = lod0.positions[lod0.indices].astype(float)
        n0 = np.cross(q[:, 1] - q[:, 0], q[:, 2] - q[:, 0])
        n0 /= np.linalg.norm(n0, axis=1, keepdims=True)
        face = int(np.argmax(n0 @ n))
        expect = np.array(colors[src_mat[face]]) * 255
        np.testing.assert_array_equal(mat.texture[r, c], expect.astype(np.uint8))


def test_baked_texture_is_dilated_and_keeps_alpha_zero_where_nothing_was_baked():
    """The re-unwrapped level's texture: uncovered texels take covered colours (no black seams under
    filtering), and their alpha stays 0."""
    v, f = box()
    lod0 = groups_to_level([Group(0, v, f, None, None)], "none")
    mats = [MaterialData(name="red", base_color_factor=(0.8, 0.2, 0.4, 1.0))]
    level = LevelData(lod0.positions, lod0.indices, lod0.normals, None, [(0, 0, 12)])
    _, mat = appearance.bake_level_appearance(level, lod0, mats, size=64, offset=0.01)
    tex = mat.texture
    covered = tex[..., 3] > 0
    assert covered.any() and (~covered).any()
    assert (tex[~covered, 3] == 0).all()
    np.testing.assert_array_equal(np.unique(tex[..., :3].reshape(-1, 3), axis=0), [[204, 51, 102]])


def test_convex_hull_is_closed_and_outward():
    v, f = box()
    concave = np.concatenate([v, [[0, 0, 0]]])  # an interior point is not on the hull
    pos, faces = appearance.convex_hull(concave)
    assert len(pos) == 8 and len(faces) == 12
    a, b, c = pos[faces[:, 0]], pos[faces[:, 1]], pos[faces[:, 2]]
    volume = np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6
    assert volume == pytest.approx(8.0)


def test_hull_level_is_added_measured_and_coloured(tmp_path):
    # a sphere with many triangles: its hull has as many, so instead a "spiky" star: a sphere with 6
    # long spikes; the hull is tiny next to it and its error is measured against LOD0
    sv, sf = uv_sphere(16, 32)
    parts_v, parts_f = [sv], [sf]
    n = len(sv)
    for axis in range(3):
        for sgn in (1, -1):
            lo = np.full(3, -0.05)
            hi = np.full(3, 0.05)
            (hi if sgn > 0 else lo)[axis] = 3.0 * sgn
            bv, bf = box(lo, hi)
            parts_v.append(bv)
            parts_f.append(bf + n)
            n += len(bv)
    src = write_obj(tmp_path / "star.obj", np.concatenate(parts_v), np.concatenate(parts_f))
    bake_file(src, tmp_path / "star.lodpack", BakeSettings(imposter=False, hull=True, hausdorff_samples=10_000))
    pack = load_pack(tmp_path / "star.lodpack")
    last = pack.levels[-1]
    assert last.uv_source == "xatlas" and last.uvs is not None
    assert last.triangles < pack.levels[-2].triangles
    assert last.error_max > 0.5  # the hull spans the spikes: far from the sphere between them
    tex = pack.materials[last.groups[0][0]].base_color_texture
    assert tex is not None and tex.shape == (512, 512, 4)
