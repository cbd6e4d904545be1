"""The plan (runtime/plan.py): distances with known answers, reachable levels worked out by hand from
the documented rules, and flights through scenes asserting that the runtime never selects a level the
plan left out.

The hand-worked pack (errors 0, 0.01, 0.1, radius 1, an imposter below 16 px; H = 1000, fov 90: k = 500
pixels per unit at unit distance, hysteresis 0.1; the instance's sphere centre at the origin, the camera
on the -Y axis, so the distance d is the camera's y with the sign flipped):

* LOD0 -> LOD1 where the nearest point's distance n = d - 1 reaches k e1 / error_px = 5: d = 6; its band
  is n in [4.5, 5.5]: an instance at LOD0 leaves it for d >= 6.5, one at LOD1 returns below d = 5.5;
* LOD1 -> LOD2 at n = 50 (d = 51), band d in [46, 56];
* the imposter when the sphere's diameter 2 r k / d = 1000 / d is below 16 px: d > 62.5; an instance
  becomes one for d > 68.75 (16 / 1.1 px) and stays one for d > 56.25 (16 / 0.9 px).
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from packs import box_pack, box_scene_file

from instlod.runtime.camera import Camera
from instlod.runtime.lod import LodSettings, PackLevels, ViewParams, held_level_map
from instlod.runtime.plan import (MARGIN_REL, PlanRequest, atlas_tile_px, box_distances,
                                  imposter_whatever_the_coverage, plan_pack, plan_scene, segment_distances)
from instlod.runtime.scenefile import load_scene_file, read_scene_file

H, FOV = 1000, 90.0
K = H / (2.0 * math.tan(math.radians(FOV) / 2.0))  # 500
ERRORS = [0.0, 0.01, 0.1]
PACK = PackLevels(np.array(ERRORS), 1.0, True, np.array([12, 12, 12]))
LOD = LodSettings(error_px=1.0, imposter_px=16.0, hysteresis=0.1)
IMP = 3  # the imposter's level index for a 3-level pack


def request(*, camera_d=30.0, path_d=None, region_d=None, lod=LOD, scale=1.0) -> PlanRequest:
    """One instance at the origin; the camera at distance ``camera_d`` on -Y, a path from ``path_d[0]``
    to ``path_d[1]`` along -Y, a region reaching from ``region_d[0]`` to ``region_d[1]`` along -Y (a thin
    box on the axis, so its nearest and farthest distances are those)."""
    path = None if path_d is None else np.array([[0.0, -path_d[0], 0.0], [0.0, -path_d[1], 0.0]])
    region = None
    if region_d is not None:
        t = 1e-6  # a box thin across the axis: its corners are (almost) on it
        region = (np.array([-t, -region_d[1], -t]), np.array([t, -region_d[0], t]))
    return PlanRequest(scene="s.json", scene_sha256="0" * 64, pack="p", up="+Z",
                       positions=np.zeros((1, 3)), yaw_rad=None, scales=np.array([scale]),
                       view=ViewParams(np.array([0.0, -camera_d, 0.0]), H, FOV), camera_path=path,
                       camera_region=region, lod=lod, extent_world=0.0)


def plan_of(**kw):
    return plan_pack(request(**kw), PACK, np.zeros(3), 1.0)


# ----------------------------------------------------------------------------------------------
# Distances
# ----------------------------------------------------------------------------------------------

def test_segment_distances_are_the_clamped_projection_and_the_farther_end():
    pts = np.array([[0.0, 3.0, 0.0], [-4.0, 0.0, 0.0], [13.0, 4.0, 0.0], [5.0, 0.0, 0.0]])
    near, far = segment_distances(pts, np.array([0.0, 0.0, 0.0]), np.array([10.0, 0.0, 0.0]))
    np.testing.assert_allclose(near, [3.0, 4.0, 5.0, 0.0])
    np.testing.assert_allclose(far, [math.hypot(10, 3), 14.0, math.hypot(13, 4), 5.0])


def test_a_segment_of_length_zero_is_a_point():
    near, far = segment_distances(np.array([[3.0, 4.0, 0.0]]), np.zeros(3), np.zeros(3))
    assert near.tolist() == [5.0] and far.tolist() == [5.0]


def test_box_distances_are_the_clamped_point_and_the_farthest_corner():
    lo, hi = np.array([0.0, 0.0, 0.0]), np.array([2.0, 2.0, 2.0])
    pts = np.array([[1.0, 1.0, 1.0], [5.0, 1.0, 1.0], [-3.0, -4.0, 1.0]])
    near, far = box_distances(pts, lo, hi)
    np.testing.assert_allclose(near, [0.0, 3.0, 5.0])
    np.testing.assert_allclose(far, [math.sqrt(3.0), math.sqrt(25 + 1 + 1), math.sqrt(25 + 36 + 1)])


# ----------------------------------------------------------------------------------------------
# Reachable levels, worked out by hand (module docstring)
# ----------------------------------------------------------------------------------------------

def test_a_camera_that_never_moves_selects_one_level():
    p = plan_of(camera_d=30.0)
    assert p.levels_selectable == [1] and not p.imposter_selectable and p.atlas_tile_px is None
    assert p.instances_per_level == [0, 1, 0, 0] and p.levels_held == [1]
    assert p.distance_min_world == pytest.approx(30.0, rel=1e-4)


def test_a_path_that_crosses_a_boundary_selects_both_sides():
    assert plan_of(camera_d=30.0, path_d=(5.8, 30.0)).levels_selectable == [0, 1]


def test_inside_a_band_a_level_the_camera_never_reached_is_left_out():
    # d from 6.2: inside LOD0's band (an instance at LOD0 would keep it below 6.5), but LOD0 itself is
    # only selected below d = 6, which the camera never comes to: no instance can be at LOD0 there.
    assert plan_of(camera_d=30.0, path_d=(6.2, 30.0)).levels_selectable == [1]
    assert plan_of(camera_d=30.0, path_d=(5.999, 30.0)).levels_selectable == [0, 1]


def test_the_hysteresis_band_keeps_a_level_the_camera_reached():
    # From d = 5.9 (LOD0) the camera backs off to 6.4: an instance at LOD0 keeps LOD0 there; whatever
    # the path, the plan holds LOD0 and LOD1, and nothing coarser (LOD2 needs d >= 51).
    p = plan_of(camera_d=6.4, path_d=(5.9, 6.4))
    assert p.levels_selectable == [0, 1] and not p.imposter_selectable


def test_the_imposter_band_from_the_imposter_side():
    # d in [60, 66]: LOD2 (d >= 51, not yet an imposter below 62.5) and the imposter (raw above 62.5);
    # an imposter stays one down to 56.25, so at d = 60 it is 1000 / 60 = 16.7 px: the largest it gets.
    p = plan_of(camera_d=63.0, region_d=(60.0, 66.0))
    assert p.levels_selectable == [2] and p.imposter_selectable
    assert p.imposter_px_max == pytest.approx(1000.0 / 60.0, rel=1e-4)
    assert p.atlas_tile_px == 40  # 2 texels a pixel: 33.3 + 2 x 2 margin texels, up to a multiple of 8


def test_inside_the_imposter_band_but_never_above_its_threshold_there_is_no_imposter():
    p = plan_of(camera_d=58.0, region_d=(57.0, 60.0))
    assert p.levels_selectable == [2] and not p.imposter_selectable and p.atlas_tile_px is None


def test_far_away_only_the_imposter_is_selectable_and_the_pack_holds_no_mesh_level():
    p = plan_of(camera_d=3000.0, region_d=(2500.0, 4500.0))
    assert p.levels_selectable == [] and p.imposter_selectable and p.levels_held == []
    assert p.imposter_px_max == pytest.approx(1000.0 / 2500.0, rel=1e-3)
    assert p.atlas_tile_px == 40  # never below what imposter_px (16) itself needs: 2 x 16 + 4, to 8s


@pytest.mark.parametrize("region_d, lod, has_imposter, expected", [
    ((2500.0, 4500.0), LOD, True, True),
    ((69.0, 100.0), LOD, True, True),     # nearest 69 > 68.75: an imposter from every current level
    ((68.0, 100.0), LOD, True, False),    # at 68 an instance at a mesh level keeps it (14.7 px > 16 / 1.1)
    ((60.0, 66.0), LOD, True, False),
    ((2500.0, 4500.0), LodSettings(error_px=1.0, imposter_px=0.0), True, False),  # no imposters
    ((2500.0, 4500.0), LOD, False, False),  # a bake without an imposter
    ((2500.0, 4500.0), LodSettings(mode="full"), True, False),
])
def test_imposter_whatever_the_coverage_is_the_imposter_band_from_a_mesh_level(region_d, lod, has_imposter, expected):
    req = request(camera_d=region_d[1], region_d=region_d, lod=lod)
    assert imposter_whatever_the_coverage(req, ERRORS, np.zeros(3), 1.0, has_imposter) is expected
    if expected:  # then no coverage loss changes the plan: no mesh level, the same imposter tile
        plans = [plan_pack(req, PackLevels.measured(ERRORS, [0.0, c, c], 1.0, True), np.zeros(3), 1.0)
                 for c in (0.0, 0.05, 3.0, 1e4)]
        assert all(p.levels_held == [] and p.imposter_selectable for p in plans)
        assert len({(p.atlas_tile_px, p.imposter_px_max) for p in plans}) == 1


def test_the_scale_moves_every_boundary():
    # Scale 2: the error, the radius and the sphere's size double: LOD1 from n = d / 2 - 1 >= 5, d >= 12.
    assert request(camera_d=11.9, scale=2.0) and plan_pack(request(camera_d=11.9, scale=2.0), PACK, np.zeros(3),
                                                            1.0).levels_selectable == [0]
    assert plan_pack(request(camera_d=12.1, scale=2.0), PACK, np.zeros(3), 1.0).levels_selectable == [1]


def test_distance_mode_uses_the_distance_itself():
    lod = LodSettings(mode="distance", distances=(10.0, 40.0), imposter_px=0.0, hysteresis=0.1)
    assert plan_of(camera_d=30.0, lod=lod).levels_selectable == [1]
    # LOD1 lies strictly between the path's two ends: only the search between them finds it
    assert plan_of(camera_d=5.0, path_d=(5.0, 50.0), lod=lod).levels_selectable == [0, 1, 2]
    # from 10.5: inside the 10 m boundary's band [9, 11] but LOD0 (d < 10) is never reached
    assert plan_of(camera_d=30.0, path_d=(10.5, 30.0), lod=lod).levels_selectable == [1]


def test_full_mode_is_lod0_and_no_imposter():
    p = plan_of(camera_d=3000.0, lod=LodSettings(mode="full"))
    assert p.levels_selectable == [0] and not p.imposter_selectable


def test_a_pack_no_instance_uses_holds_its_coarsest_level():
    req = request()
    req.positions, req.scales = np.zeros((0, 3)), np.zeros(0)
    p = plan_pack(req, PACK, np.zeros(3), 1.0)
    assert p.instances == 0 and p.levels_selectable == [] and p.levels_held == [2]


def test_the_margin_covers_float32_distances_and_no_more():
    assert MARGIN_REL == 2.0 ** -16
    # A camera exactly at LOD1's boundary (d = 6) counts both sides; 6 (1 + 1e-3) only LOD1.
    assert plan_of(camera_d=6.0).levels_selectable == [0, 1]
    assert plan_of(camera_d=6.006).levels_selectable == [1]


def test_the_margin_grows_with_the_scenes_extent_from_its_origin():
    # The runtime rounds centres and camera to float32 relative to the scene origin: 1 km out, a camera
    # 6 mm past LOD1's boundary (d = 6) may still be read as before it: both sides count.
    req = request(camera_d=6.006)
    req.extent_world = 1000.0
    assert plan_pack(req, PACK, np.zeros(3), 1.0).levels_selectable == [0, 1]
    req.extent_world = 10.0
    assert plan_pack(req, PACK, np.zeros(3), 1.0).levels_selectable == [1]


@pytest.mark.parametrize("size,imposter_px,tile", [(5.0, 16.0, 40), (17.8, 16.0, 40), (18.0, 16.0, 40),
                                                   (18.1, 16.0, 48), (0.5, 2.0, 8), (0.5, 4.0, 16),
                                                   (200.0, 16.0, 408), (62.0, 16.0, 128), (30.0, 62.0, 128),
                                                   (30.0, 63.0, 136)])
def test_the_atlas_tile_shows_the_largest_imposter_at_two_texels_per_pixel(size, imposter_px, tile):
    assert atlas_tile_px(size, imposter_px) == tile


def test_held_level_map_takes_the_nearest_finer_level_else_the_coarser():
    # table[l + 1]: -1, LOD0, LOD1, LOD2, imposter
    assert held_level_map(3, [1], True).tolist() == [-1, 1, 1, 1, 3]
    assert held_level_map(3, [0, 2], False).tolist() == [-1, 0, 0, 2, 3]
    assert held_level_map(3, [], True).tolist() == [-1, 3, 3, 3, 3]
    assert held_level_map(3, [2], True).tolist() == [-1, 2, 2, 2, 3]
    with pytest.raises(ValueError, match="at least one mesh level or an imposter"):
        held_level_map(3, [], False)


# ----------------------------------------------------------------------------------------------
# Flights: the runtime never selects a level the plan left out
# ----------------------------------------------------------------------------------------------

def _scene_with_cameras(folder, *, lod, height=720, path=None, region=None):
    f = box_scene_file(folder)
    box_pack(folder / "box.lodpack", n_levels=4, errors=[0.0, 0.002, 0.01, 0.04], imposter=True)
    doc = json.loads(f.read_text())
    doc["camera"].update(width=height * 16 // 9, height=height)
    doc["lod"] = lod
    if path is not None:
        doc["camera_path"] = {"positions": path}
    if region is not None:
        doc["camera_region"] = {"min": region[0], "max": region[1]}
    f.write_text(json.dumps(doc))
    return f


def _fly(scene_file, n=300, seed=0):
    """Update the scene along its path (forward, back, at random points) and inside its region, in an
    interleaved order, from the scene's camera; returns the set of selected levels per instance."""
    sf = load_scene_file(scene_file)
    spec = read_scene_file(scene_file)
    rng = np.random.default_rng(seed)
    c0 = sf.camera
    path = spec.camera_path
    cams = [c0.position]
    if path is not None:
        dense = np.concatenate([path[i] + np.linspace(0, 1, 40)[:, None] * (path[i + 1] - path[i])
                                for i in range(len(path) - 1)])
        cams += list(dense) + list(dense[::-1])
    for _ in range(n):
        r = rng.random()
        if path is not None and r < 0.5:
            s = rng.integers(0, len(path) - 1)
            cams.append(path[s] + rng.random() * (path[s + 1] - path[s]))
        elif spec.camera_region is not None:
            lo, hi = spec.camera_region
            corner = rng.random() < 0.2
            cams.append(np.where(rng.random(3) < 0.5, lo, hi) if corner else rng.uniform(lo, hi))
    seen = [np.zeros((g.n, 8), bool) for g in sf.scene.groups]
    for pos in cams:
        look = pos + rng.normal(size=3) * 5.0 + np.array([0.3, 0.2, 0.1])
        cam = Camera.look_at(pos, look, [0, 0, 1], width=c0.width, height=c0.height, fov_y_deg=60)
        sf.scene.update(cam, sf.lod)
        for g, s in zip(sf.scene.groups, seen):
            lv = g.selected
            s[np.arange(g.n)[lv >= 0], lv[lv >= 0]] = True
    return np.concatenate(seen)


LODS = {
    "error": {"mode": "error", "error_px": 1.0, "imposter_px": 16, "hysteresis": 0.1},
    "error_culled": {"mode": "error", "error_px": 0.5, "imposter_px": 24, "hysteresis": 0.2, "frustum_cull": True,
                     "move_threshold_world": 0.0},
    "distance": {"mode": "distance", "distances": [8.0, 20.0, 35.0], "imposter_px": 12, "hysteresis": 0.1},
}


@pytest.mark.parametrize("lod", sorted(LODS))
def test_flying_the_path_and_the_region_never_selects_a_level_the_plan_left_out(tmp_path, lod):
    f = _scene_with_cameras(tmp_path, lod=LODS[lod], path=[[-6, -6, 4], [20, -6, 4], [20, 30, 10], [3, 3, 2]],
                            region=[[-40, -40, 1], [-15, -20, 6]])
    plan = plan_scene(read_scene_file(f)).packs[0]
    seen = _fly(f)
    L = plan["n_levels"]
    allowed = set(plan["levels_selectable"]) | ({L} if plan["imposter_selectable"] else set())
    selected = set(np.flatnonzero(seen.any(axis=0)).tolist())
    assert selected <= allowed, (selected, allowed)
    assert len(selected) >= 2  # the flight did cross boundaries
    # per level, no more instances than the plan says can be drawn there
    assert (seen[:, :L + 1].sum(axis=0) <= np.array(plan["instances_per_level"])).all()


def test_a_plan_of_a_camera_that_stays_put_is_exactly_what_it_selects(tmp_path):
    f = _scene_with_cameras(tmp_path, lod=LODS["error"])
    plan = plan_scene(read_scene_file(f)).packs[0]
    sf = load_scene_file(f)
    sf.scene.update(sf.camera, sf.lod)
    got = sorted(set(np.concatenate([g.selected for g in sf.scene.groups]).tolist()))
    L = plan["n_levels"]
    assert got == plan["levels_selectable"] + ([L] if plan["imposter_selectable"] else [])


# ----------------------------------------------------------------------------------------------
# The elevations from which the imposter can be seen (what a scene-aware bake calibrates)
# ----------------------------------------------------------------------------------------------

def test_box_elevations_are_the_extremes_of_height_and_horizontal_distance():
    from instlod.runtime.plan import box_elevations_deg  # noqa: PLC0415

    pts = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 20.0], [15.0, 5.0, 5.0]])
    lo, hi = np.array([10.0, -10.0, 0.0]), np.array([30.0, 10.0, 10.0])
    e_lo, e_hi = box_elevations_deg(pts, lo, hi, "+Z")
    # below the box: lowest toward its far bottom corner (0 up, atan2(0, ...) = 0), highest toward its
    # nearest top edge (10 up, 10 away)
    assert e_lo[0] == pytest.approx(0.0) and e_hi[0] == pytest.approx(45.0)
    # above it: lowest toward its nearest bottom edge (20 down, 10 away), highest toward its far top
    assert e_lo[1] == pytest.approx(-math.degrees(math.atan2(20, 10)))
    assert e_hi[1] == pytest.approx(-math.degrees(math.atan2(10, math.hypot(30, 10))))
    # inside its footprint: straight down and straight up reach it
    assert e_lo[2] == pytest.approx(-90.0) and e_hi[2] == pytest.approx(90.0)
    # the up axis is the scene's: the same box and points with +Y up and y, z swapped
    sw = [0, 2, 1]
    e2 = box_elevations_deg(pts[:, sw], lo[sw], hi[sw], "+Y")
    np.testing.assert_allclose(e2, (e_lo, e_hi))
    e3 = box_elevations_deg(-pts, -hi, -lo, "-Z")  # down is -Z: mirrored, the same elevations
    np.testing.assert_allclose(e3, (e_lo, e_hi), atol=1e-12)


def test_no_ray_from_the_camera_set_meets_an_instance_from_outside_the_plans_elevations(tmp_path):
    """Rays from random cameras on the path, in the region and at the scene camera, through random
    points of every instance's bounding sphere: each one's elevation toward the camera lies within the
    pack's imposter_elevation_deg."""
    from instlod.runtime.plan import elevation_range_deg  # noqa: PLC0415

    rng = np.random.default_rng(3)
    centres = np.column_stack([rng.uniform(-500, 500, 60), rng.uniform(200, 900, 60), rng.uniform(0, 30, 60)])
    radii = rng.uniform(1.0, 12.0, 60)
    cam = np.array([0.0, 0.0, 2.0])
    path = np.array([[0.0, 0.0, 2.0], [50.0, 30.0, 40.0], [-20.0, 80.0, 5.0]])
    region = (np.array([-100.0, -50.0, 1.0]), np.array([100.0, 20.0, 60.0]))
    lo, hi = elevation_range_deg(centres, radii, "+Z", cam, path, region)
    cams = [cam] + [path[i] + rng.random() * (path[i + 1] - path[i]) for i in rng.integers(0, 2, 400)]
    cams += list(rng.uniform(region[0], region[1], (400, 3)))
    cams += [np.where(rng.random(3) < 0.5, region[0], region[1]) for _ in range(50)]
    seen = []
    for c in cams:
        u = rng.normal(size=(60, 3))
        q = centres + radii[:, None] * u / np.linalg.norm(u, axis=1, keepdims=True) * rng.random((60, 1)) ** (1 / 3)
        d = c - q
        seen.append(np.degrees(np.arctan2(d[:, 2], np.hypot(d[:, 0], d[:, 1]))))
    seen = np.concatenate(seen)
    assert lo <= seen.min() and seen.max() <= hi, (lo, seen.min(), seen.max(), hi)
    assert hi - lo < 40.0  # and not everything


def test_a_far_scenes_plan_sees_its_imposters_from_near_the_horizon():
    p = plan_of(camera_d=3000.0, region_d=(2500.0, 4500.0))
    lo, hi = p.imposter_elevation_deg
    # the instance's unit sphere 2500-4500 away, level with the thin region: +-asin(1 / 2500) + 0.5
    assert lo == pytest.approx(-math.degrees(math.asin(1 / 2500)) - 0.5, abs=1e-3) and hi == pytest.approx(-lo, abs=1e-3)
    assert plan_of(camera_d=10.0).imposter_elevation_deg is None  # no imposter from 10 away


def test_the_knots_a_range_of_elevations_uses():
    from instlod.bake.calibrate import ELEVATIONS_DEG, knots_used  # noqa: PLC0415

    assert ELEVATIONS_DEG == (-3.0, 0.0, 3.0, 15.0, 25.0, 40.0, 60.0)
    assert knots_used(None) == list(range(7))
    assert knots_used((-0.9, 2.3)) == [0, 1, 2]      # between -3 and 0, and 0 and 3
    assert knots_used((0.0, 3.0)) == [1, 2]           # exactly on knots: those alone
    assert knots_used((-10.0, -5.0)) == [0]           # below the first knot: it alone
    assert knots_used((70.0, 90.0)) == [6]
    assert knots_used((16.0, 16.5)) == [3, 4]
    assert knots_used((-90.0, 90.0)) == list(range(7))
