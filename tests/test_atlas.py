"""The imposter atlas bake (``instlod.bake.atlas``): baked views match analytic silhouettes, depths and
marker positions under the documented convention; alpha modes, straight alpha, dilation, determinism,
the atlas images.  Meshes are built from numpy here (no files); packs are written with the real writer.
"""
from __future__ import annotations

import concurrent.futures
import multiprocessing
from pathlib import Path

import numpy as np
import pytest

from meshes import icosphere

from instlod.bake.atlas import AZIMUTHS_DEG, ELEVATIONS_DEG, bake_imposter, supersampling, write_atlas_images
from instlod.bake.mesh import LevelData, MaterialData
from instlod.bake.texels import dilate
from instlod.runtime.pack import load_pack, write_pack

T = 64  # tile for most tests (fast); one test uses the default 128

# ----------------------------------------------------------------------------------------------
# Meshes and packs
# ----------------------------------------------------------------------------------------------

def box(half=(0.5, 0.5, 0.5), center=(0.0, 0.0, 0.0)):
    """(positions, indices, normals) of a box with split vertices and flat normals (24 vertices)."""
    h, c = np.asarray(half, float), np.asarray(center, float)
    pos, idx, nrm = [], [], []
    for axis in range(3):
        for sign in (1.0, -1.0):
            n = np.zeros(3)
            n[axis] = sign
            a, b = [(axis + 1) % 3, (axis + 2) % 3]
            if sign < 0:
                a, b = b, a
            corners = []
            for sa, sb in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                p = n.copy()
                p[a], p[b] = sa, sb
                corners.append(c + p * h)
            base = len(pos)
            pos += corners
            nrm += [n] * 4
            idx += [[base, base + 1, base + 2], [base, base + 2, base + 3]]
    return np.array(pos, np.float32), np.array(idx, np.uint32), np.array(nrm, np.float32)


def card(half=0.5, z=0.0):
    """(positions, indices, normals, uvs) of a square in the plane z, facing +Z, uv = (x, y) / 2h + 0.5."""
    p = np.array([[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]], np.float32)
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)
    return p, np.array([[0, 1, 2], [0, 2, 3]], np.uint32), np.tile([0, 0, 1], (4, 1)).astype(np.float32), uv


def level(*parts):
    """LevelData from parts (positions, indices, normals[, uvs]), one group (material i) per part."""
    pos, idx, nrm, uvs, groups = [], [], [], [], []
    nv = nt = 0
    any_uv = any(len(p) > 3 for p in parts)
    for m, part in enumerate(parts):
        p, i, n = part[:3]
        pos.append(p)
        idx.append(i + np.uint32(nv))
        nrm.append(n)
        uvs.append(part[3] if len(part) > 3 else np.zeros((len(p), 2), np.float32))
        groups.append((m, nt, len(i)))
        nv += len(p)
        nt += len(i)
    return LevelData(np.concatenate(pos), np.concatenate(idx), np.concatenate(nrm),
                     np.concatenate(uvs) if any_uv else None, groups)


def make_pack(path: Path, lod0: LevelData, materials, *, center, radius, tile=T, levels=None, imposter=True):
    """Write a minimal valid pack of ``lod0`` (and extra ``levels``), with its imposter; open it."""
    levels = [lod0] + list(levels or [])
    arrays, entries, mats = {}, [], []
    for i, lv in enumerate(levels):
        names = {"positions": f"levels/{i}/positions", "indices": f"levels/{i}/indices"}
        arrays[names["positions"]], arrays[names["indices"]] = lv.positions, lv.indices
        if lv.normals is not None:
            names["normals"] = f"levels/{i}/normals"
            arrays[names["normals"]] = lv.normals
        if lv.uvs is not None:
            names["uvs"] = f"levels/{i}/uvs"
            arrays[names["uvs"]] = lv.uvs
        entries.append({"index": i, "triangles": lv.triangles, "vertices": lv.vertices,
                        "error_max": 0.01 * i, "error_rms": 0.005 * i, "arrays": names,
                        "groups": [{"material": m, "first": f, "count": c} for m, f, c in lv.groups]})
    for k, m in enumerate(materials):
        tex = None
        if m.texture is not None:
            tex = f"textures/{k}"
            arrays[tex] = m.texture
        mats.append({"name": m.name, "base_color_factor": list(m.base_color_factor), "alpha_mode": m.alpha_mode,
                     "alpha_cutoff": m.alpha_cutoff, "double_sided": m.double_sided, "base_color_texture": tex})
    p = lod0.positions.astype(np.float64)
    manifest = {"bounds": {"center": [float(x) for x in center], "radius": float(radius),
                           "min": p.min(axis=0).tolist(), "max": p.max(axis=0).tolist()},
                "materials": mats, "levels": entries, "imposter": None}
    compress = {}
    if imposter:
        entry, imp_arrays, imp_compress = bake_imposter(lod0, materials, center=np.asarray(center, float),
                                                        radius=radius, tile=tile)
        manifest["imposter"] = entry
        arrays.update(imp_arrays)
        compress.update(imp_compress)
    write_pack(path, manifest, arrays, compress=compress)
    return load_pack(path)


# ----------------------------------------------------------------------------------------------
# The convention, computed independently of instlod.runtime.imposter
# ----------------------------------------------------------------------------------------------

def expected_views():
    out = []
    for e in ELEVATIONS_DEG:
        for a in AZIMUTHS_DEG:
            e_, a_ = np.radians(e), np.radians(a)
            out.append([np.cos(e_) * np.sin(a_), np.sin(e_), np.cos(e_) * np.cos(a_)])
    return np.array(out)


def basis(v):
    f = -v
    r = np.cross(f, [0.0, 1.0, 0.0])
    r /= np.linalg.norm(r)
    return f, r, np.cross(r, f)


def to_texel(p, center, half_extent, v, tile):
    """Continuous (row, col) of object point p in the tile of view v; texel (j, i) centre = (j, i)."""
    _, r, u = basis(v)
    x, y = np.dot(p - center, r) / half_extent, np.dot(p - center, u) / half_extent
    return (1 - y) * tile / 2 - 0.5, (x + 1) * tile / 2 - 0.5


def texel_grid(tile):
    j, i = np.mgrid[:tile, :tile]
    return j.astype(float), i.astype(float)


def convex_hull(pts):
    """Counter-clockwise hull (in (col, -row) orientation-agnostic sense) of 2D points, monotone chain."""
    pts = sorted(map(tuple, np.round(pts, 12)))

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    def half(points):
        h = []
        for p in points:
            while len(h) >= 2 and cross(h[-2], h[-1], p) <= 0:
                h.pop()
            h.append(p)
        return h[:-1]

    return np.array(half(pts) + half(pts[::-1]))


def signed_distance_to_hull(hull, q):
    """(N,) distance of points q (N, 2) to the hull's edge lines: > 0 inside (min over edges), < 0 outside
    (max outward line distance, a lower bound of the true distance)."""
    a, b = hull, np.roll(hull, -1, axis=0)
    e = b - a
    n = np.stack([-e[:, 1], e[:, 0]], axis=1) / np.linalg.norm(e, axis=1)[:, None]  # left normals: inside
    d = (q[:, None, :] - a[None]) @ np.eye(2)
    dist = (d * n[None]).sum(axis=2)
    return dist.min(axis=1)


# ----------------------------------------------------------------------------------------------
# Fixtures: each bake once per module
# ----------------------------------------------------------------------------------------------

SPHERE_C = np.array([10.0, -3.0, 5.0])
SPHERE_R = 0.8


@pytest.fixture(scope="module")
def sphere_pack(tmp_path_factory):
    lod0 = level(icosphere(SPHERE_R, SPHERE_C))
    mat = MaterialData(name="blue", base_color_factor=(0.2, 0.5, 1.0, 1.0))
    return make_pack(tmp_path_factory.mktemp("sphere") / "s.lodpack", lod0, [mat], center=SPHERE_C,
                     radius=SPHERE_R, tile=128)


BOX_HALF = (0.5, 0.3, 0.2)
BOX_C = np.array([0.0, 0.3, 0.0])


@pytest.fixture(scope="module")
def box_pack(tmp_path_factory):
    lod0 = level(box(BOX_HALF, BOX_C))
    radius = float(np.linalg.norm(BOX_HALF))
    return make_pack(tmp_path_factory.mktemp("box") / "b.lodpack", lod0, [MaterialData()], center=BOX_C,
                     radius=radius)


MARKER = np.array([0.5, 0.35, -0.3])
MARKER_R = 0.08


@pytest.fixture(scope="module")
def marker_pack(tmp_path_factory):
    """Only a small sphere off-centre; the imposter is centred on the origin with radius 1."""
    lod0 = level(icosphere(MARKER_R, MARKER, subdivisions=3))
    return make_pack(tmp_path_factory.mktemp("marker") / "m.lodpack", lod0,
                     [MaterialData(base_color_factor=(1.0, 0.0, 0.0, 1.0))], center=np.zeros(3), radius=1.0)


# ----------------------------------------------------------------------------------------------
# Geometry of the views
# ----------------------------------------------------------------------------------------------

def test_views_elevations_and_azimuths_are_as_recorded(marker_pack):
    imp = marker_pack.imposter
    assert imp.elevations_deg.tolist() == [10.0, 45.0]
    assert imp.azimuths_deg.tolist() == [22.5 + 45.0 * k for k in range(8)]
    assert imp.views.shape == (16, 3)
    np.testing.assert_allclose(imp.views, expected_views(), atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(imp.views, axis=1), 1.0, atol=1e-12)
    assert imp.tile == T and imp.n_views == 16


def test_sphere_silhouette_is_the_analytic_disc(sphere_pack):
    imp = sphere_pack.imposter
    t = imp.tile
    assert t == 128
    rho = SPHERE_R / imp.half_extent * t / 2  # disc radius, texels
    j, i = texel_grid(t)
    d = np.hypot(i - (t / 2 - 0.5), j - (t / 2 - 0.5))
    inside, outside = d < rho - 0.75, d > rho + 0.75
    assert inside.sum() > 0.6 * np.pi * rho ** 2
    for k in range(16):
        a = imp.albedo[k, ..., 3]
        assert (a[inside] == 255).all(), f"view {k}: holes inside the disc"
        assert (a[outside] == 0).all(), f"view {k}: coverage outside the disc"
        assert ((a > 0) & (a < 255))[~(inside | outside)].sum() > 0  # antialiased edge, only there
        assert not ((a > 0) & (a < 255))[inside | outside].any()


def test_sphere_depth_is_the_analytic_front_surface(sphere_pack):
    imp = sphere_pack.imposter
    t = imp.tile
    j, i = texel_grid(t)
    # A texel's depth is the nearest surface at its ss x ss sub-texel centres (atlas.SUPERSAMPLE).
    ss = supersampling(t)
    sub = (np.arange(ss) + 0.5) / ss - 0.5  # sub-texel centres, texels from the texel centre
    expected = np.full((t, t), np.inf)
    for oy in sub:
        for ox in sub:
            s = np.hypot(i + ox - (t / 2 - 0.5), j + oy - (t / 2 - 0.5)) * 2 * imp.half_extent / t
            expected = np.minimum(expected, -np.sqrt(np.maximum(SPHERE_R ** 2 - s ** 2, 0)))
    front = np.hypot(i - (t / 2 - 0.5), j - (t / 2 - 0.5)) * 2 * imp.half_extent / t < 0.9 * SPHERE_R
    for k in range(16):
        dk = imp.depth[k]
        np.testing.assert_allclose(dk[front], expected[front], atol=0.004 * SPHERE_R)
        assert np.isposinf(dk[imp.albedo[k, ..., 3] == 0]).all()
        assert np.isfinite(dk[imp.albedo[k, ..., 3] > 0]).all()


def test_sphere_normals_point_away_from_the_centre(sphere_pack):
    imp = sphere_pack.imposter
    for k in (0, 5, 11):
        a = imp.albedo[k, ..., 3]
        core = imp.depth[k] < -0.45 * SPHERE_R  # well inside the disc
        pts = imp.surface_points(k)[core]
        expected = (pts - SPHERE_C) / np.linalg.norm(pts - SPHERE_C, axis=-1, keepdims=True)
        n = imp.normal[k]
        assert core.sum() > 1000 and (a[core] == 255).all()
        cosines = (n[core] * expected).sum(axis=1)
        assert cosines.min() > np.cos(np.radians(2.0))
        np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, atol=1e-5)


def test_box_silhouette_is_the_projected_polygon(box_pack):
    imp = box_pack.imposter
    t = imp.tile
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * BOX_HALF + BOX_C
    j, i = texel_grid(t)
    q = np.stack([i.ravel(), -j.ravel()], axis=1)  # (col, -row): x right, y up
    for k, v in enumerate(expected_views()):
        rc = np.array([to_texel(p, BOX_C, imp.half_extent, v, t) for p in corners])
        hull = convex_hull(np.stack([rc[:, 1], -rc[:, 0]], axis=1))
        sd = signed_distance_to_hull(hull, q).reshape(t, t)
        a = imp.albedo[k, ..., 3]
        assert (a[sd > 0.75] == 255).all(), f"view {k}: holes inside the box's outline"
        assert (a[sd < -0.75] == 0).all(), f"view {k}: coverage outside the box's outline"
        assert (sd > 0.75).sum() > 200


def ray_box_face(origins, direction, lo, hi):
    """Index (0..5 = +X, -X, +Y, -Y, +Z, -Z) of the box face each ray (origins (N, 3), one direction)
    enters first, or -1 for a miss (slab method)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t0, t1 = (lo - origins) / direction, (hi - origins) / direction
    tmin, tmax = np.minimum(t0, t1), np.maximum(t0, t1)
    enter, leave = tmin.max(axis=1), tmax.min(axis=1)
    axis = tmin.argmax(axis=1)
    sign = -np.sign(direction[axis])  # the face's outward normal points against the ray
    face = 2 * axis + (sign < 0)
    return np.where(enter < leave, face, -1)


def test_box_normals_are_the_face_normals(box_pack):
    imp = box_pack.imposter
    faces = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
    lo, hi = BOX_C - BOX_HALF, BOX_C + BOX_HALF
    t = imp.tile
    for k in range(16):
        f, _, _ = imp.basis(k)
        origins = (imp.texel_points(k) - 10 * f).reshape(-1, 3)
        face = ray_box_face(origins, f, lo, hi).reshape(t, t)
        # texels whose 3x3 neighbourhood all see the same face
        same = np.ones_like(face, bool)
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                same &= np.roll(np.roll(face, dy, 0), dx, 1) == face
        core = same & (face >= 0)
        assert core.sum() > 100
        cos = (imp.normal[k][core] * faces[face[core]]).sum(axis=1)
        assert cos.min() > 0.9995, f"view {k}"
        assert (imp.albedo[k, ..., 3][core] == 255).all()


def test_marker_appears_where_the_convention_predicts(marker_pack):
    imp = marker_pack.imposter
    t = imp.tile
    j, i = texel_grid(t)
    for k, v in enumerate(expected_views()):
        a = imp.albedo[k, ..., 3].astype(float)
        assert a.sum() > 0
        row, col = (a * j).sum() / a.sum(), (a * i).sum() / a.sum()
        er, ec = to_texel(MARKER, np.zeros(3), imp.half_extent, v, t)
        assert abs(row - er) < 0.2 and abs(col - ec) < 0.2, f"view {k}: marker at {row, col}, expected {er, ec}"
        f, _, _ = basis(v)
        near = imp.depth[k][int(round(er)), int(round(ec))]
        assert abs(near - (np.dot(MARKER, f) - MARKER_R)) < 0.01
        r0, c0, r1, c1 = imp.alpha_bounds[k]
        ys, xs = np.nonzero(a)
        assert (r0, c0, r1, c1) == (ys.min(), xs.min(), ys.max() + 1, xs.max() + 1)


def test_runtime_texel_points_and_project_follow_the_convention(marker_pack):
    imp = marker_pack.imposter
    for k, v in enumerate(expected_views()):
        f, r, u = basis(v)
        pts = imp.texel_points(k)
        x = 2 * (np.arange(T) + 0.5) / T - 1
        y = 1 - 2 * (np.arange(T) + 0.5) / T
        np.testing.assert_allclose(pts[3, 7], imp.half_extent * (x[7] * r + y[3] * u), atol=1e-12)
        row, col, depth = imp.project(k, pts[3, 7] + 0.25 * f)
        assert abs(row - 3) < 1e-9 and abs(col - 7) < 1e-9 and abs(depth - 0.25) < 1e-12
        np.testing.assert_allclose(imp.project(k, MARKER)[:2], to_texel(MARKER, np.zeros(3), imp.half_extent, v, T),
                                   atol=1e-9)


def test_tiles_sit_in_the_atlas_as_documented(marker_pack):
    imp = marker_pack.imposter
    assert imp.albedo_atlas.shape == (2 * T, 8 * T, 4)
    for k in range(16):
        row0, col0 = (k // 8) * T, (k % 8) * T
        assert imp.tile_origin(k) == (row0, col0)
        assert np.array_equal(imp.albedo[k], imp.albedo_atlas[row0:row0 + T, col0:col0 + T])
        assert np.array_equal(imp.depth[k], imp.depth_atlas[row0:row0 + T, col0:col0 + T])


def test_nearest_view_picks_the_closest_direction(marker_pack):
    imp = marker_pack.imposter
    assert imp.nearest_view(imp.views * 3.0).tolist() == list(range(16))
    # ground level, 30 deg azimuth: the 10 deg ring, azimuth 22.5 (view 0); overhead-ish: the 45 deg ring
    a, e = np.radians(30.0), np.radians(2.0)
    assert imp.nearest_view(np.array([np.cos(e) * np.sin(a), np.sin(e), np.cos(e) * np.cos(a)])) == 0
    e = np.radians(70.0)
    a = np.radians(200.0)  # nearest azimuth 202.5 = index 4
    assert imp.nearest_view(np.array([[np.cos(e) * np.sin(a), np.sin(e), np.cos(e) * np.cos(a)]])).tolist() == [12]


# ----------------------------------------------------------------------------------------------
# Alpha modes and straight alpha
# ----------------------------------------------------------------------------------------------

def card_hits(imp, k, z=0.0):
    """(T, T, 2) card-plane (x, y) where each texel's ray meets the plane z."""
    f, _, _ = imp.basis(k)
    p = imp.texel_points(k)
    s = (z - p[..., 2]) / f[2]
    q = p + s[..., None] * f
    return q[..., :2]


def test_blend_card_keeps_straight_alpha_through_the_pack(tmp_path):
    tex = np.zeros((8, 8, 4), np.uint8)
    tex[...] = (200, 100, 50, 128)
    mat = MaterialData(name="glass", alpha_mode="BLEND", double_sided=True, texture=tex)
    pack = make_pack(tmp_path / "c.lodpack", level(card(0.5)), [mat], center=np.zeros(3), radius=0.75)
    imp = load_pack(pack.path).imposter
    for k in range(16):
        q = card_hits(imp, k)
        inner = (np.abs(q) < 0.4).all(axis=-1)
        px = imp.albedo[k][inner]
        assert inner.sum() > 20
        assert (np.abs(px[:, 3].astype(int) - 128) <= 1).all(), f"view {k}: alpha {np.unique(px[:, 3])}"
        assert (np.abs(px[:, :3].astype(int) - [200, 100, 50]) <= 2).all(), f"view {k}: colour darkened?"


def test_blend_card_composites_over_what_is_behind_it(tmp_path):
    tex = np.zeros((4, 4, 4), np.uint8)
    tex[...] = (255, 0, 0, 128)
    glass = MaterialData(name="glass", alpha_mode="BLEND", double_sided=True, texture=tex)
    blue = MaterialData(name="blue", base_color_factor=(0.0, 0.0, 1.0, 1.0))
    lod0 = level(box((0.2, 0.2, 0.2)) + (np.zeros((24, 2), np.float32),), card(0.6, z=0.5))
    imp = make_pack(tmp_path / "g.lodpack", lod0, [blue, glass], center=np.zeros(3), radius=0.9).imposter
    c = T // 2 - 1
    seen = set()
    for k, v in enumerate(imp.views):
        px = imp.albedo[k][c:c + 2, c:c + 2].reshape(-1, 4).astype(int)
        q = np.abs(card_hits(imp, k, z=0.5)[c:c + 2, c:c + 2]).max(axis=-1)  # card half-width 0.6
        if v[2] > 0 and (q < 0.55).all():  # red glass in front of the blue box: premultiplied "over"
            assert (np.abs(px - [128, 0, 127, 255]) <= 2).all(), f"view {k}: {px}"
            seen.add("over")
        elif v[2] < 0 or (q > 0.65).all():  # the box in front of the card, or the rays pass beside it
            assert (px == [0, 0, 255, 255]).all(), f"view {k}: {px}"
            seen.add("box")
    assert seen == {"over", "box"}


def test_mask_cuts_out_by_the_texture_and_opaque_ignores_its_alpha(tmp_path):
    tex = np.zeros((64, 64, 4), np.uint8)
    tex[:32] = (0, 255, 0, 255)  # top of the image = v in (0.5, 1] = the card's upper half (y > 0)
    tex[32:] = (255, 0, 255, 0)  # cut out; magenta must never show
    mask = MaterialData(name="leaf", alpha_mode="MASK", alpha_cutoff=0.5, double_sided=True, texture=tex)
    imp = make_pack(tmp_path / "m.lodpack", level(card(0.5)), [mask], center=np.zeros(3), radius=0.75).imposter
    opaque = MaterialData(name="solid", alpha_mode="OPAQUE", double_sided=True, texture=tex)
    imp_o = make_pack(tmp_path / "o.lodpack", level(card(0.5)), [opaque], center=np.zeros(3), radius=0.75).imposter
    for k in range(16):
        q = card_hits(imp, k)
        on_card = (np.abs(q) < 0.45).all(axis=-1)
        upper, lower = on_card & (q[..., 1] > 0.08), on_card & (q[..., 1] < -0.08)
        a = imp.albedo[k]
        assert upper.sum() > 10 and lower.sum() > 10
        assert (a[upper] == [0, 255, 0, 255]).all(), f"view {k}"
        assert (a[lower][:, 3] == 0).all() and np.isposinf(imp.depth[k][lower]).all()
        assert (a[..., 0] < 8).all(), f"view {k}: cut-out colour leaked"  # no magenta anywhere
        assert (imp_o.albedo[k][on_card][:, 3] == 255).all()


def test_fully_cut_out_card_leaves_the_views_unchanged(tmp_path):
    tex = np.zeros((4, 4, 4), np.uint8)  # alpha 0 everywhere
    leaf = MaterialData(name="leaf", alpha_mode="MASK", alpha_cutoff=0.5, double_sided=True, texture=tex)
    white = MaterialData(name="white")
    b = box((0.3, 0.3, 0.3)) + (np.zeros((24, 2), np.float32),)
    with_card, arr1, _ = bake_imposter(level(b, card(0.6, z=0.4)), [white, leaf], center=np.zeros(3),
                                       radius=1.0, tile=T)
    alone, arr2, _ = bake_imposter(level(b), [white, leaf], center=np.zeros(3), radius=1.0, tile=T)
    assert with_card == alone
    for name in arr1:
        assert np.array_equal(arr1[name], arr2[name]), name


# ----------------------------------------------------------------------------------------------
# Dilation
# ----------------------------------------------------------------------------------------------

def test_dilate_fills_a_tile_from_its_only_texel():
    vals = np.zeros((2, 8, 8, 3))
    filled = np.zeros((2, 8, 8), bool)
    vals[0, 5, 2] = (0.25, 0.5, 0.75)
    filled[0, 5, 2] = True
    out, done = dilate(vals, filled)
    assert done[0].all() and not done[1].any()  # tiles are independent; an empty tile stays empty
    np.testing.assert_allclose(out[0].reshape(-1, 3), np.tile([0.25, 0.5, 0.75], (64, 1)), atol=1e-6)
    assert (out[1] == 0).all()


def test_dilate_first_ring_is_the_mean_of_the_filled_neighbours():
    vals = np.zeros((1, 5, 5, 1))
    filled = np.zeros((1, 5, 5), bool)
    vals[0, 1, 1], vals[0, 1, 3] = 1.0, 3.0
    filled[0, 1, 1] = filled[0, 1, 3] = True
    out, _ = dilate(vals, filled, rings=1)
    assert out[0, 1, 2, 0] == 2.0 and out[0, 0, 0, 0] == 1.0 and out[0, 2, 4, 0] == 3.0


def test_dilation_never_brings_background_colour(tmp_path):
    p, i, n = icosphere(1.0)
    top = i[p[i].mean(axis=1)[:, 1] >= 0]
    bottom = i[p[i].mean(axis=1)[:, 1] < 0]
    red = MaterialData(name="red", base_color_factor=(1.0, 0.0, 0.0, 1.0))
    green = MaterialData(name="green", base_color_factor=(0.0, 1.0, 0.0, 1.0))
    imp = make_pack(tmp_path / "d.lodpack", level((p, top, n), (p, bottom, n)), [red, green],
                    center=np.zeros(3), radius=1.0).imposter
    alb = imp.albedo.astype(int)
    empty = alb[..., 3] == 0
    assert empty.sum() > 16 * 500
    # every texel, covered or not, is a mix of red and green: never black (the background)
    assert (alb[..., 2] <= 2).all()
    assert (np.abs(alb[..., 0] + alb[..., 1] - 255) <= 8).all()
    # transparent texels touching covered ones carry their neighbours' normals
    a = alb[..., 3] > 0
    ring = empty & (np.roll(a, 1, 1) | np.roll(a, -1, 1) | np.roll(a, 1, 2) | np.roll(a, -1, 2))
    n = imp.normal
    for shift, axis in ((1, 1), (-1, 1), (1, 2), (-1, 2)):
        src = np.roll(a, shift, axis) & ring
        cos = (n[src] * np.roll(n, shift, axis)[src]).sum(axis=-1)
        assert cos.min() > 0.8
    np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, atol=1e-5)


# ----------------------------------------------------------------------------------------------
# Determinism, processes, the runtime reader
# ----------------------------------------------------------------------------------------------

def _bake_in_worker(tile):
    """Opaque box, a half-transparent sphere and a textured BLEND card through both (their draw order
    decides the colour where they overlap)."""
    tex = np.zeros((4, 4, 4), np.uint8)
    tex[...] = (250, 250, 20, 100)
    lod0 = level(box((0.4, 0.2, 0.3)) + (np.zeros((24, 2), np.float32),),
                 icosphere(0.3, (0.2, 0.3, 0.0), 3) + (np.zeros((642, 2), np.float32),), card(0.5, z=0.1))
    mats = [MaterialData(name="a", base_color_factor=(0.8, 0.3, 0.1, 1.0)),
            MaterialData(name="b", base_color_factor=(0.1, 0.6, 0.9, 0.5), alpha_mode="BLEND"),
            MaterialData(name="c", alpha_mode="BLEND", double_sided=True, texture=tex)]
    return bake_imposter(lod0, mats, center=np.zeros(3), radius=0.7, tile=tile)


def test_bake_is_deterministic_in_and_across_processes(tmp_path):
    e1, a1, c1 = _bake_in_worker(T)
    e2, a2, _ = _bake_in_worker(T)
    with concurrent.futures.ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as ex:
        e3, a3, _ = ex.submit(_bake_in_worker, T).result()
    assert e1 == e2 == e3
    for name in a1:
        assert a1[name].tobytes() == a2[name].tobytes() == a3[name].tobytes(), name
    base = {"bounds": {"center": [0, 0, 0], "radius": 0.7, "min": [0, 0, 0], "max": [0, 0, 0]},
            "materials": [], "levels": [{"index": 0, "triangles": 0, "vertices": 0, "error_max": 0,
                                         "error_rms": 0, "arrays": {"positions": "p", "indices": "i"},
                                         "groups": []}]}
    arrays = {"p": np.zeros((0, 3), np.float32), "i": np.zeros((0, 3), np.uint32)}
    write_pack(tmp_path / "1.lodpack", {**base, "imposter": e1}, {**arrays, **a1}, compress=c1)
    write_pack(tmp_path / "2.lodpack", {**base, "imposter": e3}, {**arrays, **a3}, compress=c1)
    assert (tmp_path / "1.lodpack").read_bytes() == (tmp_path / "2.lodpack").read_bytes()


def test_entry_is_json_and_names_valid_blobs():
    import json
    import re

    entry, arrays, compress = _bake_in_worker(16)
    assert json.loads(json.dumps(entry, allow_nan=False)) == entry
    assert set(entry["blobs"].values()) == set(arrays) == set(compress)
    assert all(re.match(r"^[a-z0-9_]{1,64}(/[a-z0-9_]{1,64}){0,7}$", n) for n in arrays)
    assert arrays["imposter/albedo"].shape == (32, 128, 4) and arrays["imposter/albedo"].dtype == np.uint8
    assert arrays["imposter/normal"].shape == (32, 128, 3) and arrays["imposter/normal"].dtype == np.uint8
    assert arrays["imposter/depth"].shape == (32, 128) and arrays["imposter/depth"].dtype == np.float32



def test_atlas_images_hold_the_pack_pixels(marker_pack, tmp_path):
    import OpenImageIO as oiio

    paths = write_atlas_images(marker_pack, tmp_path / "atlas")
    cfg = oiio.ImageSpec()
    cfg.attribute("oiio:UnassociatedAlpha", 1)
    inp = oiio.ImageInput.open(str(paths["albedo"]), cfg)
    px = inp.read_image(format=oiio.UINT8)
    inp.close()
    assert np.array_equal(px, marker_pack.imposter.albedo_atlas)
    buf = oiio.ImageBuf(str(paths["depth"]))
    depth = buf.get_pixels(oiio.FLOAT)[..., 0]
    assert np.array_equal(depth, marker_pack.imposter.depth_atlas)


def test_bad_arguments_are_refused():
    lod0 = level(box())
    with pytest.raises(ValueError, match="tile must be an integer in \\[8, 4096\\], not 4"):
        bake_imposter(lod0, [MaterialData()], center=np.zeros(3), radius=1.0, tile=4)
    with pytest.raises(ValueError, match="radius"):
        bake_imposter(lod0, [MaterialData()], center=np.zeros(3), radius=float("nan"))


# ----------------------------------------------------------------------------------------------
# Area resampling (a scene-aware bake's small tile from a full-size render)
# ----------------------------------------------------------------------------------------------

def test_area_weights_split_each_destination_texel_among_the_source_texels_it_covers():
    from instlod.bake.atlas import area_weights

    w = area_weights(4, 1.0, 8, 1.0)  # same window: each destination texel is two source texels
    np.testing.assert_allclose(w[0], [0.5, 0.5, 0, 0, 0, 0, 0, 0])
    np.testing.assert_allclose(w.sum(axis=1), 1.0)
    w = area_weights(2, 2.0, 2, 1.0)  # destination texels [-2, 0], [0, 2]; source [-1, 0], [0, 1]
    np.testing.assert_allclose(w, [[0.5, 0.0], [0.0, 0.5]])


def test_resampling_keeps_the_total_alpha_and_takes_the_nearest_depth():
    from instlod.bake.atlas import resample

    rng = np.random.default_rng(3)
    src = np.zeros((2, 12, 12, 4), np.uint8)
    src[:, 2:10, 3:9, 3] = rng.integers(0, 256, (2, 8, 6))
    src[..., 0] = src[..., 3] // 2  # premultiplied colour
    depth = np.where(src[..., 3] > 0, rng.uniform(-1, 1, (2, 12, 12)), np.inf)
    he_src, he_dst = 1.0, 1.2
    a, n, d = resample(src, src, depth, he_src, 5, he_dst)
    area_src = src[..., 3].astype(float).sum(axis=(1, 2)) * (2 * he_src / 12) ** 2
    area_dst = a[..., 3].astype(float).sum(axis=(1, 2)) * (2 * he_dst / 5) ** 2
    np.testing.assert_allclose(area_dst, area_src, rtol=0.01)
    assert a.shape == (2, 5, 5, 4) and n.shape == (2, 5, 5, 4) and d.shape == (2, 5, 5)
    assert np.isinf(d[a[..., 3] == 0]).all() or (a[..., 3] > 0).all()
    assert np.nanmin(np.where(np.isfinite(d), d, np.nan)) == pytest.approx(depth[np.isfinite(depth)].min())


def test_a_single_sided_card_shows_in_the_views_behind_it_as_the_runtime_traces_it(tmp_path):
    """The compiled tracer (and embreex) meet both sides of every triangle, whatever a material's
    ``double_sided`` says, so the views must show a card from behind as from the front: a
    single-sided OPAQUE card facing +Z covers the same texels in view (e, a) as in its mirror image
    through the card's plane (e, 180 - a), mirrored left-right.  (Before, back faces
    were culled: a triangle soup's imposter covered 17 % too little.)"""
    mat = MaterialData(name="one-sided", alpha_mode="OPAQUE", double_sided=False)
    pack = make_pack(tmp_path / "c.lodpack", level(card(0.5)), [mat], center=np.zeros(3), radius=0.75)
    imp = load_pack(pack.path).imposter
    az = list(AZIMUTHS_DEG)
    for k in range(16):
        e, a = divmod(k, len(az))
        f, _, _ = imp.basis(k)
        if abs(f[2]) < 0.05:
            continue
        m = e * len(az) + az.index((180.0 - az[a]) % 360.0)  # the view mirrored through z = 0
        alpha, mirrored = imp.albedo[k][..., 3].astype(int), imp.albedo[m][..., 3].astype(int)[:, ::-1]
        assert (alpha > 127).sum() > 100, f"view {k} ({'front' if f[2] < 0 else 'back'}): the card is missing"
        # Texel for texel up to the rasteriser's fill rule at the card's edges (at most one of an
        # edge texel's 16 sub-samples, 16/255), and in total within 0.5 %.
        assert np.abs(alpha - mirrored).max() <= 16, (k, m)
        assert abs(alpha.sum() - mirrored.sum()) <= 0.005 * alpha.sum(), (k, m)
