"""The extremes: geospatial offsets, tiny and huge scales and distances, odd lenses and resolutions,
degenerate packs, coinciding thresholds, a path that crosses a threshold back and forth.

Each case checks three things (docs/limits.md states the limits these tests establish):

1. **finite**: images, depths and stats hold no NaN; a hit's distance is finite;
2. **the expected level**: every instance gets the level of the documented rule (docs/runtime.md),
   recomputed here in float64 by :func:`expected_level`, independently of ``instlod.runtime.lod``;
3. **the same image as at the origin**: the case rendered with the world origin at the scene and
   again with everything (instances and camera) moved ``FAR`` = 1e7 units along two axes gives the
   same instance and level in every pixel, depth within ``DEPTH_RTOL`` (relative) and colour within
   ``COLOUR_ATOL``; where a case has an invariance of its own (scale, orthographic distance, a 4K
   crop) that is checked too, with the tolerance stated there.

The packs are tiny meshes written as OBJ with numpy and baked by the real pipeline, once per module.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from meshes import uv_sphere, write_obj

from instlod.bake.pipeline import BakeSettings, bake_file
from instlod.harness import tradeoff as tr
from instlod.runtime.camera import Camera
from instlod.runtime.lod import LodSettings, up_rotation, yaw_matrices
from instlod.runtime.pack import load_pack
from instlod.runtime.scene import Scene

#: Everything moved this far for the "same image as at the origin" check (world units).
FAR = np.array([1e7 + 0.37, -1e7 - 0.61, 0.29])  # float32 cannot hold these (spacing 1 at 1e7)
#: Depth tolerance of that check, relative.
DEPTH_RTOL = 1e-5
#: ... and on silhouette pixels (grazing hits).
EDGE_RTOL = 5e-5
#: Colour tolerance (linear RGB) of that check.
COLOUR_ATOL = 2e-3
#: Fraction of the imposter pixels whose colour may differ more than COLOUR_ATOL (texel-boundary ties:
#: the mast's imposters are a dozen pixels, nearly all of them at a silhouette), and by how much at most
#: (a neighbouring texel's shade).
IMPOSTER_COLOUR_FLIPS = 0.2
IMPOSTER_COLOUR_ATOL = 0.15
#: Every update re-selects (move and turn thresholds are world units and degrees: zero here).
EAGER = dict(move_threshold_world=0.0, turn_threshold_deg=0.0)


# ----------------------------------------------------------------------------------------------
# Tiny packs, baked once
# ----------------------------------------------------------------------------------------------


def strut(radius, y0, y1, sides=8, segments=40):
    """A thin vertical cylinder (no caps) of ``radius`` from ``y0`` to ``y1``."""
    ys = np.linspace(y0, y1, segments + 1)
    a = np.linspace(0.0, 2 * np.pi, sides, endpoint=False)
    yy, aa = np.meshgrid(ys, a, indexing="ij")
    v = np.stack([radius * np.cos(aa), yy, radius * np.sin(aa)], -1).reshape(-1, 3)
    f = []
    for i in range(segments):
        for j in range(sides):
            p, q = i * sides + j, i * sides + (j + 1) % sides
            f += [[p, p + sides, q], [q, p + sides, q + sides]]
    return v, np.array(f)


def mast_mesh():
    """A unit-radius ball on the ground (centre y = 1) with a 2 cm strut from y = 1.8 to 5: the
    decimator's 10 % level erases the strut (its measured error is then the strut's length)."""
    vs, fs = uv_sphere(center=(0.0, 1.0, 0.0))
    vc, fc = strut(0.01, 1.8, 5.0)
    return np.concatenate([vs, vc]), np.concatenate([fs, fc + len(vs)])


@pytest.fixture(scope="module")
def packs(tmp_path_factory):
    d = tmp_path_factory.mktemp("extreme_packs")
    v, f = mast_mesh()
    src = write_obj(d / "mast.obj", v, f)
    tri = write_obj(d / "tri.obj", [[-0.5, 0.0, 0.0], [0.5, 0.0, 0.0], [0.0, 1.0, 0.0]], [[0, 1, 2]])
    # raw geometry: these cameras sit exactly on a vertex of the ball and look through the opposite one;
    # snapped to the quantized grid those vertices become exact grid points, and Embree (not in its
    # robust mode) may let a ray through a vertex pass between the triangles that share it
    raw = {"geometry": "raw"}
    bake_file(src, d / "mast.lodpack", BakeSettings(imposter=True, imposter_tile_px=64, **raw))
    bake_file(src, d / "lod0.lodpack", BakeSettings(imposter=False, ratios=(), **raw))
    bake_file(tri, d / "tri.lodpack", BakeSettings(imposter=True, imposter_tile_px=32, **raw))
    return {"mast": load_pack(d / "mast.lodpack"), "lod0": load_pack(d / "lod0.lodpack"),
            "tri": load_pack(d / "tri.lodpack")}


# ----------------------------------------------------------------------------------------------
# The rule, recomputed, and the checks
# ----------------------------------------------------------------------------------------------

def sphere_centres(pack, positions, yaw_deg, scale, up="+Z"):
    """(N, 3) float64 world bounding-sphere centres: ``p + s R(yaw) U c``."""
    yaw = np.radians(np.broadcast_to(np.asarray(yaw_deg, dtype=np.float64), (len(positions),)))
    rot = yaw_matrices(yaw, np.array([0.0, 0.0, 1.0])) @ up_rotation(up)
    s = np.broadcast_to(np.asarray(scale, dtype=np.float64), (len(positions),))
    return np.asarray(positions, dtype=np.float64) + s[:, None] * (rot @ pack.center)


def expected_level(pack, centres, scale, camera: Camera, lod: LodSettings) -> np.ndarray:
    """docs/runtime.md's rule in float64, without hysteresis (the coarsest level whose measured error
    and coverage loss both project to <= error_px, seen from the sphere's nearest point; the imposter when the projected
    diameter is strictly below imposter_px; LOD0 everywhere in full mode)."""
    n = len(centres)
    if lod.mode == "full":
        return np.zeros(n, np.int64)
    s = np.broadcast_to(np.asarray(scale, dtype=np.float64), (n,))
    d = np.linalg.norm(np.asarray(centres) - camera.position, axis=1)
    r = pack.radius
    errors = np.array([max(lv.error_max, lv.coverage_loss) for lv in pack.levels])
    if camera.orthographic:
        px_per_unit = camera.height / (2.0 * camera.half_height) * np.ones(n)
        err_px = errors[None, :] * (s * px_per_unit)[:, None]
        size_px = 2.0 * r * s * px_per_unit
    else:
        k = camera.height / (2.0 * math.tan(math.radians(camera.fov_y_deg) / 2.0))
        near = d - s * r
        with np.errstate(divide="ignore", invalid="ignore"):
            err_px = np.where(near[:, None] > 0, errors[None, :] * s[:, None] * k / near[:, None],
                              np.where(errors[None, :] > 0, np.inf, 0.0))
            size_px = 2.0 * r * s * k / d
    allowed = err_px <= lod.error_px
    allowed[:, 0] = True
    level = np.array([np.flatnonzero(a).max() for a in allowed])
    if pack.imposter is not None and lod.imposter_px > 0:
        level = np.where(size_px < lod.imposter_px, len(pack.levels), level)
    return level


def build(pack, positions, *, yaw_deg=10.0, scale=1.0, offset=np.zeros(3), **scene_kw):
    sc = Scene(**scene_kw)
    sc.add_group(pack, np.asarray(positions, dtype=np.float64) + offset, yaw_deg=yaw_deg, scale=scale)
    return sc


def moved(camera: Camera, offset) -> Camera:
    return dataclasses.replace(camera, position=camera.position + offset)


def assert_finite(r):
    assert np.isfinite(r.image).all()
    assert not np.isnan(r.depth).any()
    assert np.isfinite(r.coverage).all()
    st = r.stats
    assert sum(st["instances_per_level"]) + st["culled"] == st["instances"]
    assert all(math.isfinite(st[k]) for k in ("scene_bytes", "update_s", "build_s", "trace_s"))


def assert_same_image(a, b, depth_scale=1.0, depth_shift=0.0, max_mismatch=0.0, imposter_level=None):
    """``b`` shows what ``a`` shows: same instance and level per pixel (all but a ``max_mismatch``
    fraction of them), depth (``b / depth_scale`` against ``a + depth_shift``) within DEPTH_RTOL and
    colour within COLOUR_ATOL where they agree (``imposter_level``: the level number of imposter
    pixels, which may flip colour at texel boundaries, see below)."""
    same = (a.instance == b.instance) & (a.level == b.level)
    if max_mismatch == 0.0:
        np.testing.assert_array_equal(a.instance, b.instance)
        np.testing.assert_array_equal(a.level, b.level)
    assert (~same).mean() <= max_mismatch, f"{(~same).sum()} of {same.size} pixels differ"
    hit = np.isfinite(a.depth) & same
    np.testing.assert_array_equal(hit, np.isfinite(b.depth) & same)
    # Silhouette pixels (a 4-neighbour shows another instance or nothing) are hit at grazing incidence,
    # where float32 rounding of the object-space ray moves the depth most: EDGE_RTOL there.
    inst = np.pad(a.instance, 1, constant_values=-2)
    edge = ((inst[1:-1, 1:-1] != inst[:-2, 1:-1]) | (inst[1:-1, 1:-1] != inst[2:, 1:-1])
            | (inst[1:-1, 1:-1] != inst[1:-1, :-2]) | (inst[1:-1, 1:-1] != inst[1:-1, 2:]))
    inner = hit & ~edge
    np.testing.assert_allclose(b.depth[inner] / depth_scale, a.depth[inner] + depth_shift, rtol=DEPTH_RTOL, atol=1e-6)
    np.testing.assert_allclose(b.depth[hit] / depth_scale, a.depth[hit] + depth_shift, rtol=EDGE_RTOL, atol=1e-6)
    # Colour: within COLOUR_ATOL, but on a relief imposter a ray that crosses a texel boundary within
    # float32 rounding may take the neighbouring texel's baked normal: IMPOSTER_COLOUR_FLIPS of the
    # imposter pixels may differ more (the geometry, above, may not).
    off = (np.abs(a.image - b.image) > COLOUR_ATOL).any(axis=-1) & same
    imposter = same & (a.level == imposter_level) if imposter_level is not None else np.zeros_like(same)
    assert not (off & ~imposter).any(), f"{(off & ~imposter).sum()} mesh pixels differ in colour"
    assert off.sum() <= max(1, IMPOSTER_COLOUR_FLIPS * imposter.sum()), f"{off.sum()} imposter pixels differ in colour"
    np.testing.assert_allclose(a.image[off], b.image[off], atol=IMPOSTER_COLOUR_ATOL)


def check_case(pack, positions, camera, lod, *, yaw_deg=10.0, scale=1.0, samples=1, max_mismatch=0.0,
               **scene_kw):
    """Render at the origin and at FAR; check finite, expected levels, same image.  Returns the
    origin's RenderResult."""
    out = []
    for off in (np.zeros(3), FAR):
        sc = build(pack, positions, yaw_deg=yaw_deg, scale=scale, offset=off, **scene_kw)
        r = sc.render(moved(camera, off), lod=lod, samples=samples)
        assert_finite(r)
        want = expected_level(pack, sphere_centres(pack, np.asarray(positions) + off, yaw_deg, scale),
                              scale, moved(camera, off), lod)
        np.testing.assert_array_equal(sc.groups[0].level, want)
        out.append(r)
    assert_same_image(out[0], out[1], max_mismatch=max_mismatch, imposter_level=len(pack.levels))
    return out[0]


def row_of_masts(distances, lateral=3.0):
    """Positions along +Y, alternating left and right of the x = 0 line of sight."""
    d = np.asarray(distances, dtype=np.float64)
    x = lateral * np.where(np.arange(d.size) % 2 == 0, 1.0, -1.0)
    return np.column_stack([x, d, np.zeros(d.size)])


def eye(width=96, height=64, fov=50.0, **kw):
    return Camera.look_at([0.0, 0.0, 2.0], [0.0, 100.0, 2.0], width=width, height=height, fov_y_deg=fov, **kw)


LOD = LodSettings(error_px=1.0, imposter_px=16.0, **EAGER)


# ----------------------------------------------------------------------------------------------
# Geospatial offsets and scales
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("offset", [0.0, 1e3, 1e5, 1e6, 1e7])
def test_scene_offsets_up_to_1e7_give_the_same_image(packs, offset):
    pos = np.concatenate([[[2.0, 2.0, 0.0]], row_of_masts([9.0, 20.0, 45.0, 120.0, 400.0])])
    cam = eye()
    base = build(packs["mast"], pos).render(cam, lod=LOD)
    off = np.array([offset, -offset, offset / 10.0]) + [0.37, -0.61, 0.29]
    sc = build(packs["mast"], pos, offset=off)
    r = sc.render(moved(cam, off), lod=LOD)
    assert_finite(r)
    assert set(np.unique(r.level)) >= {0, 1, 3}  # LOD0, LOD1 and imposters are all on screen
    assert_same_image(base, r)


@pytest.mark.parametrize("scale", [1e-3, 1e-1, 1e2, 1e4])
def test_a_scene_scaled_by_a_thousandth_to_1e4_gives_the_same_image_and_levels(packs, scale):
    """Scale invariance: instances, distances and camera all scaled by ``scale`` (errors scale with
    the instance): the same levels and the same image, depth scaled.  At the origin and at FAR."""
    pos = row_of_masts([4.0, 9.0, 20.0, 45.0, 120.0])
    cam = eye()
    base = build(packs["mast"], pos).render(cam, lod=LOD)
    big = dataclasses.replace(cam, position=cam.position * scale)
    r = check_case(packs["mast"], pos * scale, big, LOD, scale=scale)
    assert_same_image(base, r, depth_scale=scale, imposter_level=len(packs["mast"].levels))


def test_instances_of_scales_from_a_hundredth_to_100_in_one_scene_each_get_their_level(packs):
    """Scales 1e-2 .. 1e2 side by side, each 8 of its own radii from the camera on rays fanning out:
    they all look alike, so they all get the same level and about the number of pixels LOD0 covers
    (their imposters show different baked views: within 15 % or 3 pixels).
    The scene spans 8e4 radii of its smallest instance: at FAR a few silhouette pixels of the small
    ones may flip (float32 in the shared chunk frame; <= 0.2 % of the pixels)."""
    scales = np.geomspace(1e-2, 1e2, 5)
    angles = np.radians([-20.0, -10.0, 0.0, 10.0, 20.0])
    dist = 8.0 * packs["mast"].radius * scales
    pos = np.column_stack([dist * np.sin(angles), dist * np.cos(angles), -scales * 1.0])
    cam = Camera.look_at([0.0, 0.0, 0.0], [0.0, 1.0, 0.0], width=96, height=64, fov_y_deg=60.0)
    # yaw 13: no instance sees the camera exactly between two baked views (a tie that rounding
    # decides differently at the origin and at FAR).
    r = check_case(packs["mast"], pos, cam, LOD, scale=scales, yaw_deg=13.0, max_mismatch=0.002)
    levels = build(packs["mast"], pos, scale=scales, yaw_deg=13.0).select(cam, LOD)[0]
    assert len(set(levels.tolist())) == 1  # the same apparent size: the same level
    counts = np.array([(r.instance == i).sum() for i in range(5)])
    full = build(packs["mast"], pos, scale=scales, yaw_deg=13.0).render(cam, lod=LodSettings(mode="full"))
    lod0 = np.array([(full.instance == i).sum() for i in range(5)])  # 24..28: seen from other azimuths
    assert counts.min() > 0 and (np.abs(counts - lod0) <= np.maximum(3, 0.15 * lod0)).all()


@pytest.mark.parametrize("extent", [1e2, 1e4, 1e6])
def test_a_small_instance_in_a_scene_1e5_of_its_radii_wide_is_unchanged(packs, extent):
    """The dynamic range of one scene (docs/limits.md): an instance of radius ``s r`` with another
    instance ``extent`` away renders as it does alone while ``extent / (s r) <= 1e5``: the same
    instance and level in every pixel, its depth within ``3e-8 * extent / (s r)`` relative (float32
    in the scene-wide chunk frame its level is flattened into)."""
    p = packs["mast"]
    ratio = 1e5
    s = extent / (ratio * p.radius)
    tiny = np.array([[0.0, 8.0 * p.radius * s, -s]])
    cam = Camera.look_at([0.0, 0.0, 0.0], [0.0, 1.0, 0.0], width=64, height=64, fov_y_deg=40.0)
    lod = LodSettings(imposter_px=0.0, **EAGER)
    alone = build(p, tiny, scale=s).render(cam, lod=lod)
    sc = Scene()
    sc.add_group(p, tiny, yaw_deg=10.0, scale=s)
    sc.add_group(p, [[extent, -extent, 0.0]], yaw_deg=10.0, scale=10.0)
    both = sc.render(cam, lod=lod)
    assert_finite(both)
    np.testing.assert_array_equal(alone.instance, both.instance)
    np.testing.assert_array_equal(alone.level, both.level)
    hit = np.isfinite(alone.depth)
    assert hit.sum() > 50
    np.testing.assert_allclose(both.depth[hit], alone.depth[hit], rtol=3e-8 * ratio)


# ----------------------------------------------------------------------------------------------
# Distances
# ----------------------------------------------------------------------------------------------

def far_trace(scene, origins, directions, margin):
    """Workaround for the general-ray bug (see test_general_rays_from_far_away_hit_flattened_levels):
    start far rays ``margin`` before the scene's box and add that distance back."""
    if scene.groups[0].box_lo is None:  # the compiled tracer keeps only the union of the boxes
        lo, hi = scene._box_lo + scene.origin, scene._box_hi + scene.origin
    else:
        lo = np.min([g.box_lo.min(axis=0) for g in scene.groups], axis=0) + scene.origin
        hi = np.max([g.box_hi.max(axis=0) for g in scene.groups], axis=0) + scene.origin
    c = (lo + hi) / 2.0
    t0 = np.maximum(np.einsum("ki,ki->k", c - origins, directions) - margin, 0.0)
    h = scene.trace(origins + t0[:, None] * directions, directions)
    h.distance = h.distance + t0
    return h


@pytest.mark.parametrize("distance", [0.0, 1.0, 10.0, 1e3, 1e5, 1e7])
@pytest.mark.parametrize("imposter_px", [0.0, 16.0])
def test_distances_from_0_to_1e7_give_the_expected_level_and_hit(packs, distance, imposter_px):
    """One mast, the camera ``distance`` from the ball's centre (0 = inside it), looking at it."""
    lod = LodSettings(error_px=1.0, imposter_px=imposter_px, **EAGER)
    ball = np.array([0.0, 0.0, 1.0])  # object (0, 1, 0): the ball's centre, world z = 1
    cam = Camera.look_at(ball - [0.0, distance, 0.0] if distance else ball, ball + [0.0, 1.0, 0.0],
                         width=9, height=9, fov_y_deg=50.0)
    check_case(packs["mast"], [[0.0, 0.0, 0.0]], cam, lod)
    sc = build(packs["mast"], [[0.0, 0.0, 0.0]])
    sc.update(cam, lod)
    o, d = cam.rays(pixels=np.array([4 * 9 + 4]))  # the centre pixel: straight at the ball's centre
    h = far_trace(sc, o, d, margin=50.0)
    level = sc.groups[0].level[0]
    if distance == 0.0:
        assert level == 0 and h.distance[0] == pytest.approx(1.0, abs=5e-3)  # the ball from inside
    elif level == 3:  # the relief imposter: the ball's front as the nearest view's depth has it
        assert h.distance[0] == pytest.approx(distance - 1.0, rel=1e-6, abs=0.02)
    else:  # the ball's front, radius 1 (LOD2 is a coarser ball: within its measured error)
        err = packs["mast"].levels[level].error_max
        assert h.distance[0] == pytest.approx(distance - 1.0, abs=err + 5e-3)
    assert h.instance[0] == 0 and np.isfinite(h.distance[0])


def test_general_rays_from_far_away_hit_flattened_levels(packs):
    sc = build(packs["mast"], [[0.0, 0.0, 0.0]])
    cam = Camera.look_at([0.0, -1e6, 1.0], [0.0, 0.0, 1.0], width=9, height=9)
    sc.update(cam, LodSettings(imposter_px=0.0))
    assert sc.groups[0].level[0] == 2  # LOD2: fewer than 1,024 triangles, flattened into a chunk
    o, d = cam.rays(pixels=np.array([40]))
    assert sc.trace(o, d).distance[0] == pytest.approx(1e6 - 1.0, abs=0.1)


def test_a_camera_inside_an_instance_sees_it_from_inside_at_lod0(packs):
    """Inside the bounding sphere: LOD0 (the error bound has no nearest point), never the imposter;
    every ray meets the ball from inside at distance ~1 (its radius)."""
    cam = Camera.look_at([0.0, 0.0, 1.0], [0.3, 1.0, 1.2], width=32, height=24, fov_y_deg=90.0)
    r = check_case(packs["mast"], [[0.0, 0.0, 0.0], [0.0, 30.0, 0.0]], cam, LOD)
    assert (r.instance == 0).all()
    np.testing.assert_allclose(r.depth, 1.0, atol=0.02)  # the tessellated ball: within 2 % of its radius


# ----------------------------------------------------------------------------------------------
# Lenses and resolutions
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("fov", [0.5, 5.0, 50.0, 120.0, 170.0])
def test_vertical_fov_from_0_5_to_170_deg(packs, fov):
    """The mast kept at the same projected size (distance proportional to 1 / tan(fov / 2)): the
    expected level, the same level as at 50 degrees, the centre pixel on the ball."""
    t = math.tan(math.radians(fov) / 2.0)
    dist = 60.0 * math.tan(math.radians(25.0)) / t
    cam = Camera.look_at([0.0, -dist, 1.0], [0.0, 0.0, 1.0], width=33, height=33, fov_y_deg=fov)
    r = check_case(packs["mast"], [[0.0, 0.0, 0.0], [4.0, 40.0, 0.0]], cam, LOD)
    assert r.instance[16, 16] == 0
    ref_cam = Camera.look_at([0.0, -60.0, 1.0], [0.0, 0.0, 1.0], width=33, height=33, fov_y_deg=50.0)
    want = expected_level(packs["mast"], sphere_centres(packs["mast"], [[0.0, 0.0, 0.0]], 10.0, 1.0), 1.0,
                          ref_cam, LOD)
    assert r.level[16, 16] == want[0]


def test_orthographic_levels_do_not_depend_on_distance(packs):
    """Orthographic: projected error and size depend on half_height only.  Moving the camera back
    changes depth by exactly the move and nothing else."""
    pos = row_of_masts([5.0, 50.0, 500.0, 5000.0])
    lod = LodSettings(error_px=1.0, imposter_px=16.0, **EAGER)
    images = []
    for back in (0.0, 1e4):
        cam = Camera.look_at([0.0, -back, 1.0], [0.0, 1.0, 1.0], width=64, height=32,
                             projection="orthographic", half_height=4.0)
        r = check_case(packs["mast"], pos, cam, lod)
        assert len(set(build(packs["mast"], pos).select(cam, lod)[0].tolist())) == 1
        images.append(r)
    assert_same_image(images[0], images[1], depth_shift=1e4)
    # 64 px for 8 units: 8 px a unit, the 2.5-unit sphere is 40 px across: LOD1 (0.0129 * 8 <= 1).
    assert set(np.unique(images[0].level[images[0].level >= 0]).tolist()) == {1}


def test_a_1x1_image_selects_and_traces(packs):
    cam = Camera.look_at([0.0, -8.0, 1.0], [0.0, 0.0, 1.0], width=1, height=1, fov_y_deg=50.0)
    r = check_case(packs["mast"], [[0.0, 0.0, 0.0]], cam, LOD)
    assert r.instance.shape == (1, 1) and r.instance[0, 0] == 0
    assert r.level[0, 0] == 3  # under a pixel tall: the imposter
    r64 = build(packs["mast"], [[0.0, 0.0, 0.0]]).render(cam, lod=LOD, samples=64)
    assert 0.0 < r64.coverage[0, 0] < 0.3  # the ball is ~6 % of the pixel's footprint


def test_4k_selects_finer_levels_and_a_centre_crop_matches_a_narrow_camera(packs):
    """3840 x 2160: camera rays and selection at full size; tracing only a 64 x 64 centre crop (not
    8 M rays).  The crop equals a 64 x 64 camera whose fov spans exactly those pixels (same focal
    length in pixels, so the same selection): same instance, level and depth per pixel."""
    pos = row_of_masts([30.0, 90.0, 250.0, 700.0], lateral=0.3)
    cam = eye(width=3840, height=2160, fov=50.0)
    sc = build(packs["mast"], pos)
    sc.update(cam, LOD)
    want = expected_level(packs["mast"], sphere_centres(packs["mast"], pos, 10.0, 1.0), 1.0, cam, LOD)
    np.testing.assert_array_equal(sc.groups[0].level, want)
    low = expected_level(packs["mast"], sphere_centres(packs["mast"], pos, 10.0, 1.0), 1.0,
                         eye(width=640, height=360, fov=50.0), LOD)
    assert (want <= low).all() and (want < low).any()  # more pixels: finer levels
    # Ray generation at 4K: every 997th pixel, against the formula of the camera module.
    px = np.arange(0, 3840 * 2160, 997)
    o, d = cam.rays(pixels=px)
    t = math.tan(math.radians(25.0))
    x = (2.0 * (px % 3840 + 0.5) / 3840 - 1.0) * (3840 / 2160) * t
    y = (1.0 - 2.0 * (px // 3840 + 0.5) / 2160) * t
    v = cam.forward + x[:, None] * cam.right + y[:, None] * cam.up
    np.testing.assert_allclose(d, v / np.linalg.norm(v, axis=1, keepdims=True), atol=1e-12)
    # The centre crop, traced as arbitrary rays.
    rows, cols = np.mgrid[1048:1112, 1888:1952]
    crop_px = (rows * 3840 + cols).ravel()
    o, d = cam.rays(pixels=crop_px)
    h = sc.trace(o, d)
    narrow = Camera.look_at(cam.position, cam.position + cam.forward, width=64, height=64,
                            fov_y_deg=2.0 * math.degrees(math.atan(t * 64 / 2160)))
    r = sc.render(narrow, lod=LOD, update=False)
    np.testing.assert_array_equal(h.instance.reshape(64, 64), r.instance)
    np.testing.assert_array_equal(h.level.reshape(64, 64), r.level)
    hit = np.isfinite(r.depth)
    assert hit.mean() > 0.05
    np.testing.assert_allclose(h.distance.reshape(64, 64)[hit], r.depth[hit], rtol=1e-6)
    # Moved to FAR: the crop's rays hit the same.
    sc_far = build(packs["mast"], pos, offset=FAR)
    sc_far.update(moved(cam, FAR), LOD)
    h_far = sc_far.trace(o + FAR, d)
    np.testing.assert_array_equal(h_far.instance, h.instance)
    np.testing.assert_allclose(h_far.distance[hit.ravel()], h.distance[hit.ravel()], rtol=DEPTH_RTOL)


# ----------------------------------------------------------------------------------------------
# Thresholds
# ----------------------------------------------------------------------------------------------

def test_an_imposter_threshold_that_coincides_with_a_mesh_threshold(packs):
    """imposter_px chosen so that the imposter boundary is exactly LOD1's error boundary: just inside
    it LOD0, just beyond it the imposter (LOD1 is skipped); both sides finite and the same at FAR."""
    p = packs["mast"]
    cam = eye(width=33, height=33, fov=50.0)
    k = 33 / (2.0 * math.tan(math.radians(25.0)))
    e1, r = p.levels[1].error_max, p.radius
    d_star = r + k * e1 / 1.0              # LOD1 allowed from here on (error 1 px)
    imposter_px = 2.0 * r * k / d_star     # the imposter from the very same distance
    lod = LodSettings(error_px=1.0, imposter_px=imposter_px, **EAGER)
    c_obj = sphere_centres(p, [[0.0, 0.0, 0.0]], 10.0, 1.0)[0]  # sphere centre of an instance at 0
    for factor, level in ((0.999, 0), (1.001, 3)):
        # The sphere centre straight ahead of the camera, d_star * factor away.
        pos = (cam.position + [0.0, d_star * factor, 0.0] - c_obj)[None]
        rr = check_case(p, pos, cam, lod)
        assert rr.stats["instances_per_level"][level] == 1


def test_mesh_levels_with_the_same_error_pick_the_coarser(tmp_path):
    """Two levels measured at the same error: the coarser is taken from the first distance where
    either is allowed (the finer never shows)."""
    from packs import box_pack  # noqa: PLC0415 (the helpers write packs directly)

    p = box_pack(tmp_path / "tie.lodpack", n_levels=3, errors=[0.0, 0.05, 0.05])
    lod = LodSettings(error_px=1.0, imposter_px=0.0, **EAGER)
    cam = Camera.look_at([0.0, -1.0, 0.5], [0.0, 0.0, 0.5], width=33, height=33)
    pos = row_of_masts(np.geomspace(1.0, 200.0, 24), lateral=0.0)
    sc = build(p, pos)
    sc.update(cam, lod)
    lv = sc.groups[0].level
    assert set(lv.tolist()) == {0, 2}
    np.testing.assert_array_equal(lv, expected_level(p, sphere_centres(p, pos, 10.0, 1.0), 1.0, cam, lod))
    check_case(p, pos, cam, lod)


def test_distance_thresholds_that_coincide_are_refused():
    with pytest.raises(ValueError, match=r"strictly increasing.*\[10\.0, 10\.0\]"):
        LodSettings(mode="distance", distances=(10.0, 10.0))


def test_a_camera_path_that_crosses_a_threshold_back_and_forth(packs):
    """Dolly in and out across the imposter boundary b (projected size 16 px): moves beyond the
    hysteresis band flip the level every time, jitter inside the band never does; every frame is
    finite and the same as a fresh scene's render of that frame with the same level."""
    p = packs["mast"]
    h = 0.1
    lod = LodSettings(error_px=1.0, imposter_px=16.0, hysteresis=h, **EAGER)
    cam0 = eye(width=48, height=32, fov=50.0)
    k = 32 / (2.0 * math.tan(math.radians(25.0)))
    b = 2.0 * p.radius * k / 16.0  # sphere-centre distance of the imposter boundary
    c = sphere_centres(p, [[0.0, 0.0, 0.0]], 10.0, 1.0)[0]
    pos = np.array([[0.0, 0.0, 0.0]])

    def cam_at(dist):  # camera at ``dist`` from the sphere centre, looking along +y
        return dataclasses.replace(cam0, position=c - np.array([0.0, dist, 0.0]))

    for off in (np.zeros(3), FAR):
        sc = build(p, pos, offset=off)
        # Beyond the band, in and out: flips each time.
        for dist, level in ((b * 0.8, 1), (b * 1.2, 3), (b * 0.8, 1), (b * 1.2, 3), (b * 0.8, 1)):
            r = sc.render(moved(cam_at(dist), off), lod=lod)
            assert_finite(r)
            assert sc.groups[0].level[0] == level
            fresh = build(p, pos, offset=off).render(moved(cam_at(dist), off), lod=lod)
            assert_same_image(fresh, r)
        # Inside the band (b (1 +- h / 2)): keeps LOD1 whichever side of b it is.
        for dist in (b * 1.05, b * 0.95, b * 1.05, b * 0.97):
            sc.render(moved(cam_at(dist), off), lod=lod)
            assert sc.groups[0].level[0] == 1
        sc.render(moved(cam_at(b * 1.2), off), lod=lod)
        for dist in (b * 0.95, b * 1.05, b * 0.95):
            sc.render(moved(cam_at(dist), off), lod=lod)
            assert sc.groups[0].level[0] == 3


# ----------------------------------------------------------------------------------------------
# Odd packs and scenes
# ----------------------------------------------------------------------------------------------

def test_a_one_triangle_mesh(packs):
    p = packs["tri"]
    assert [lv.triangles for lv in p.levels] == [1]  # nothing to decimate: LOD0 only
    face_on = Camera.look_at([0.0, -2.0, 0.4], [0.0, 0.0, 0.4], width=33, height=33)
    r = check_case(p, [[0.0, 0.0, 0.0]], face_on, LOD, yaw_deg=0.0)
    assert (r.instance == 0).sum() > 20 and set(np.unique(r.level).tolist()) == {-1, 0}
    edge_on = Camera.look_at([-3.0, 0.0, 0.4], [0.0, 0.0, 0.4], width=33, height=33)
    r = check_case(p, [[0.0, 0.0, 0.0]], edge_on, LOD, yaw_deg=0.0)
    assert (r.instance == 0).sum() <= 33  # a line at most
    far = Camera.look_at([0.0, -400.0, 0.4], [0.0, 0.0, 0.4], width=33, height=33)
    r = check_case(p, [[0.0, 0.0, 0.0]], far, LOD, yaw_deg=0.0)
    assert r.stats["instances_per_level"] == [0, 1]  # the imposter of a triangle


def screen_hausdorff(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric Hausdorff distance, pixels (Chebyshev), between the covered pixels (> 0) of two
    (H, W) coverage images (0 if both empty, inf if only one is)."""
    pa, pb = np.argwhere(a > 0), np.argwhere(b > 0)
    if len(pa) == 0 or len(pb) == 0:
        return 0.0 if len(pa) == len(pb) else math.inf
    dist = np.abs(pa[:, None, :] - pb[None, :, :]).max(axis=2)
    return float(max(dist.min(axis=1).max(), dist.min(axis=0).max()))


def test_a_thin_strut_that_decimation_erases_is_kept_while_it_shows(packs):
    """LOD2 dropped the 2 cm strut, so its measured error is about the strut's length and selection
    takes it only once that length projects under the 1 px budget.  Along a dolly from 6 to 300
    units: the covered pixels of the LOD frame stay within budget + 1 px of LOD0's (screen-space
    Hausdorff, same samples), and over the whole dolly coverage is within 0.05 of LOD0's (bias) and
    within the noise floor + 0.05 (block error).  At 6 units the strut is on screen."""
    p = packs["mast"]
    assert p.levels[2].error_max > 1.0 > p.levels[1].error_max  # the strut is 3.2 long
    lod = LodSettings(error_px=1.0, imposter_px=0.0, **EAGER)
    got, ref, again, levels = [], [], [], []
    for dist in (6.0, 20.0, 60.0, 100.0, 150.0, 300.0):
        cam = Camera.look_at([0.0, -dist, 3.0], [0.0, 0.0, 3.0], width=48, height=48, fov_y_deg=50.0)
        sc = build(p, [[0.0, 0.0, 0.0]])
        sc.update(cam, lod)
        levels.append(int(sc.groups[0].level[0]))
        ref_sc = build(p, [[0.0, 0.0, 0.0]])
        ref_sc.update(cam, LodSettings(mode="full"))
        got.append(tr.accuracy_frame(sc, cam, samples=16, seed=1).coverage)
        ref.append(tr.accuracy_frame(ref_sc, cam, samples=16, seed=0).coverage)
        again.append(tr.accuracy_frame(ref_sc, cam, samples=16, seed=1).coverage)
        assert screen_hausdorff(got[-1], again[-1]) <= lod.error_px + 1.0
        if dist == 6.0:
            assert levels[-1] < 2 and got[-1][: 48 // 3].sum() > 0.5  # the strut, above the ball
    assert levels[0] < 2 and levels[-1] == 2  # LOD2 (no strut) only far away
    got, ref, again = np.stack(got), np.stack(ref), np.stack(again)
    assert abs(tr.coverage_bias(got, ref)) <= 0.05
    assert tr.coverage_error(got, ref) <= tr.coverage_error(again, ref) + 0.05
    check_case(p, [[0.0, 0.0, 0.0]], Camera.look_at([0.0, -150.0, 3.0], [0.0, 0.0, 3.0], width=48, height=48),
               lod)


def test_a_pack_with_lod0_only(packs):
    p = packs["lod0"]
    assert len(p.levels) == 1 and p.imposter is None
    pos = row_of_masts([3.0, 30.0, 3e3, 3e5])
    cam = eye(width=48, height=32)
    r = check_case(p, pos, cam, LodSettings(error_px=8.0, imposter_px=32.0, **EAGER))
    assert r.stats["instances_per_level"] == [4, 0]


def test_a_scene_that_is_all_imposters(packs):
    """A field far from the camera: every instance an imposter, no mesh level read; its coverage
    against LOD0's (16 spp) within the stated tolerance (|bias| <= 0.1, error <= floor + 0.1)."""
    p = packs["mast"]
    x, y = np.meshgrid(np.arange(8) * 6.0 - 21.0, np.arange(8) * 6.0 + 150.0)
    pos = np.column_stack([x.ravel(), y.ravel(), np.zeros(64)])
    yaw = (np.arange(64) * 37.0) % 360.0
    cam = Camera.look_at([0.0, 0.0, 6.0], [0.0, 170.0, 1.0], width=96, height=48, fov_y_deg=30.0)
    r = check_case(p, pos, cam, LOD, yaw_deg=yaw)
    assert r.stats["instances_per_level"] == [0, 0, 0, 64]
    fresh = load_pack(p.path)
    sc = build(fresh, pos, yaw_deg=yaw)
    sc.update(cam, LOD)
    got = tr.accuracy_frame(sc, cam, samples=16, seed=1)
    assert not any(lv.loaded for lv in fresh.levels)
    ref_sc = build(p, pos, yaw_deg=yaw)
    ref_sc.update(cam, LodSettings(mode="full"))
    ref = tr.accuracy_frame(ref_sc, cam, samples=16, seed=0)
    floor = tr.coverage_error(tr.accuracy_frame(ref_sc, cam, samples=16, seed=1).coverage, ref.coverage)
    assert abs(tr.coverage_bias(got.coverage, ref.coverage)) <= 0.1
    assert tr.coverage_error(got.coverage, ref.coverage) <= floor + 0.1
