"""Imposters at the extremes of where a camera can be (issue 11): exactly above an instance, exactly level
with the horizon, inside its bounding sphere, and an imposter 1 pixel and 1,000 pixels across.  No NaN,
no holes (from baked directions; off them, a bounded few), and a coverage error close to the one at
the nearest regular (baked) view: the bounds are the measured figures, named below.

The packs are baked by the real pipeline (one level, a 64-texel atlas): a box (flat faces, sharp
edges: what the relief's second view has to fill) and a sphere (what every view sees the same).
Coverage is compared with LOD0's at 64 samples a pixel, the same rays, the same seed.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from meshes import box, icosphere, write_obj

from instlod.bake.pipeline import BakeSettings, bake_file
from instlod.harness.tradeoff import accuracy_frame
from instlod.runtime.camera import Camera
from instlod.runtime.lod import LodSettings
from instlod.runtime.pack import load_pack
from instlod.runtime.scene import Scene

SPP = 64


@pytest.fixture(scope="module")
def packs(tmp_path_factory):
    d = tmp_path_factory.mktemp("imposter_extremes")
    v, f = box((-1.0, 0.0, -0.6), (1.0, 1.2, 0.6))  # a flat box on the ground, object +Y up
    sv, sf, _ = icosphere(1.0, (0.0, 1.0, 0.0), subdivisions=4)
    out = {}
    for name, (vv, ff) in {"box": (v, f), "sphere": (sv, sf)}.items():
        src = write_obj(d / f"{name}.obj", vv, ff)
        bake_file(src, d / f"{name}.lodpack", BakeSettings(ratios=(), imposter=True, imposter_tile_px=64))
        out[name] = load_pack(d / f"{name}.lodpack")
    return out


def camera_at(pack, elevation_deg, distance, *, azimuth_deg=30.0, size_px=96, fov_y_deg=40.0):
    """A camera ``distance`` from the pack's centre (world, +Z up: the instance at the origin), at
    ``elevation_deg`` above the horizon, looking at the centre."""
    c = np.array([0.0, 0.0, pack.center[1]])
    e, a = math.radians(elevation_deg), math.radians(azimuth_deg)
    eye = c + distance * np.array([math.cos(e) * math.sin(a), -math.cos(e) * math.cos(a), math.sin(e)])
    up = (0.0, 1.0, 0.0) if abs(elevation_deg) == 90.0 else (0.0, 0.0, 1.0)
    return Camera.look_at(eye, c, up=up, width=size_px, height=size_px, fov_y_deg=fov_y_deg)


def frames(pack, cam, samples=SPP):
    """(LOD0 frame, imposter frame) of one instance at the origin seen by ``cam``."""
    out = []
    for level in (0, len(pack.levels)):
        sc = Scene()
        sc.add_group(pack, np.zeros((1, 3)), yaw_deg=0.0)
        sc.update(cam, LodSettings(mode="full"))
        sc.set_levels([np.array([level], np.int16)])
        out.append(accuracy_frame(sc, cam, samples=samples, seed=5))
    return out


def finite(fr):
    assert np.isfinite(fr.coverage).all() and np.isfinite(fr.image.astype(float)).all()
    hit = fr.coverage > 0
    assert np.isfinite(fr.depth[hit]).all() and (fr.depth[hit] > 0).all()
    assert np.isinf(fr.depth[~hit]).all()


def error(ref, imp) -> float:
    """Sum |coverage - reference| over the frame / the reference's total (per-pixel, no blocks)."""
    return float(np.abs(imp.coverage - ref.coverage).sum() / ref.coverage.sum())


def eroded(mask: np.ndarray, n: int = 2) -> np.ndarray:
    """``mask`` minus every pixel within ``n`` pixels (4-neighbourhood) of its outside."""
    m = mask.copy()
    for _ in range(n):
        p = np.pad(m, 1, constant_values=False)
        m = m & p[:-2, 1:-1] & p[2:, 1:-1] & p[1:-1, :-2] & p[1:-1, 2:]
    return m


#: Field of view of the cameras that look at one imposter: 10 degrees, the object ~70 px across at
#: ~35 radii (a far object: what imposters are for; close up, perspective grows every imposter's
#: silhouette, docs/imposters.md "Limits").
FOV_Y_DEG = 10.0
#: How much larger the per-pixel coverage error may be from exactly above or level than from the
#: nearest baked elevation: measured 0.025 (box from above), 0.019 (box level), <= 0.01 (sphere).
EXTREME_EXTRA_ERROR = 0.03


@pytest.mark.parametrize("name", ["box", "sphere"])
@pytest.mark.parametrize("extreme, regular", [(90.0, 45.0), (0.0, 10.0)])
def test_straight_above_and_level_with_the_horizon_are_close_to_the_nearest_baked_view(packs, name, extreme,
                                                                                      regular):
    """From exactly above (the highest views are at 45 degrees) and from exactly level (the lowest at
    10): finite, no holes inside the silhouette, and a coverage error within EXTREME_EXTRA_ERROR of
    the error from the nearest baked elevation."""
    pack = packs[name]
    d = 6.0 * pack.radius * math.tan(math.radians(20.0)) / math.tan(math.radians(FOV_Y_DEG / 2))
    errs = {}
    for elev in (extreme, regular):
        cam = camera_at(pack, elev, d, azimuth_deg=22.5 if elev == regular else 30.0, fov_y_deg=FOV_Y_DEG)
        ref, imp = frames(pack, cam)
        finite(ref)
        finite(imp)
        inside = eroded(ref.coverage == 1.0)
        assert inside.sum() > 100
        assert imp.coverage[inside].min() >= 0.9, f"{name} at {elev} deg: a hole inside the silhouette"
        errs[elev] = error(ref, imp)
    assert errs[extreme] <= errs[regular] + EXTREME_EXTRA_ERROR, errs


def test_a_camera_inside_the_bounding_sphere_of_an_imposter_traces_finite_hits(packs):
    """Selection never puts an imposter around the camera (docs/runtime.md), but a renderer may impose
    one: rays starting inside the box the imposter stands for still give finite hits, or none."""
    pack = packs["box"]
    cam = Camera.look_at([0.2, 0.1, 0.6], [5.0, 3.0, 0.4], width=48, height=32, fov_y_deg=90.0)
    sc = Scene()
    sc.add_group(pack, np.zeros((1, 3)))
    sc.update(cam, LodSettings())
    assert sc.groups[0].level.tolist() == [0]  # inside: LOD0
    sc.set_levels([np.array([1], np.int16)])
    fr = accuracy_frame(sc, cam, samples=4, seed=1)
    assert np.isfinite(fr.coverage).all() and np.isfinite(fr.image.astype(float)).all()
    hit = fr.coverage > 0
    assert np.isfinite(fr.depth[hit]).all() and (fr.depth[hit] >= 0).all()


@pytest.mark.parametrize("name", ["box", "sphere"])
def test_an_imposter_one_pixel_across_covers_what_lod0_covers(packs, name):
    """A 1-pixel imposter (its bounding sphere's diameter projects to 1 px): the frame's total
    coverage matches LOD0's within 0.15 pixel, from the ground and from above."""
    pack = packs[name]
    k = 16 / (2 * math.tan(math.radians(20.0)))  # 16 px high, 40 deg
    d = 2.0 * pack.radius * k / 1.0
    for elev in (0.0, 10.0, 60.0):
        ref, imp = frames(pack, camera_at(pack, elev, d, size_px=16))
        finite(imp)
        assert 0.2 < ref.coverage.sum() < 1.0  # the object covers a fraction of one pixel
        assert abs(imp.coverage.sum() - ref.coverage.sum()) <= 0.15, (elev, imp.coverage.sum(), ref.coverage.sum())


#: The fraction of a 1,000 px imposter's inside that may show holes when the camera is 7.5 degrees
#: from the nearest baked view: measured 0.0014 on the sphere (1-texel streaks where the nearest view
#: saw the surface at a grazing angle), 0 on the box; from a baked direction, none.
OFF_VIEW_HOLES = 0.002


@pytest.mark.parametrize("name", ["box", "sphere"])
@pytest.mark.parametrize("azimuth_deg", [22.5, 30.0])
def test_an_imposter_a_thousand_pixels_across_has_no_holes_and_the_coverage_of_a_small_one(packs, name,
                                                                                          azimuth_deg):
    """1,000 px across, 64 texels a tile: each texel ~16 pixels.  Seen from where a 100 px frame of
    40 degrees sees it (a 4 degree camera: the same rays' directions): no NaN, no holes inside the
    silhouette (its texel-sized outline aside) from a baked direction and at most OFF_VIEW_HOLES of
    it 7.5 degrees off, and a total coverage error (relative to LOD0's) no larger than the 100 px
    frame's + 1 %."""
    pack = packs[name]
    ratios = {}
    for size, fov in ((100, 40.0), (1100, 40.0 * 100 / 1100)):
        k = size / (2 * math.tan(math.radians(fov / 2)))
        d = 2.0 * pack.radius * k / (0.9 * size)
        cam = camera_at(pack, 10.0, d, azimuth_deg=azimuth_deg, size_px=size, fov_y_deg=fov)
        ref, imp = frames(pack, cam, samples=64 if size < 200 else 1)  # 1.2 M pixels: one (jittered) sample each
        finite(imp)
        if size > 1000:
            inside = eroded(ref.coverage == 1.0, n=24)
            assert inside.sum() > 100_000
            holes = float((imp.coverage[inside] < 1.0).mean())
            assert holes <= (0.0 if azimuth_deg == 22.5 else OFF_VIEW_HOLES), holes
        ratios[size] = float(imp.coverage.sum() / ref.coverage.sum())
    assert abs(ratios[1100] - 1.0) <= abs(ratios[100] - 1.0) + 0.01, ratios


@pytest.mark.skipif(not __import__("conftest").NATIVE_OK, reason="the relief imposter is the compiled tracer's")
@pytest.mark.parametrize("elevation_deg, hit", [(50.0, False), (60.0, False), (67.0, False), (68.0, True),
                                                (80.0, True), (89.0, True)])
def test_the_opposite_view_is_tried_only_steeper_than_halfway_from_the_highest_views_to_straight_down(
        tmp_path, elevation_deg, hit):
    """An atlas empty but for the opaque block of one 45-degree view: a ray from the other side (its
    nearest view the empty one opposite, at the same azimuth) meets the block through the opposite-view
    pass, which only rays steeper than (45 + 90) / 2 = 67.5 degrees take (docs/imposters.md)."""
    from packs import AZIMUTHS_DEG, ELEVATIONS_DEG, box_mesh, imposter_entry, make_pack  # noqa: PLC0415

    from instlod.runtime.imposter import view_directions  # noqa: PLC0415

    t, n = 16, len(ELEVATIONS_DEG) * len(AZIMUTHS_DEG)
    m = len(AZIMUTHS_DEG) + 4  # the 45-degree view at azimuth 202.5: opposite of the one at 22.5
    alpha = np.zeros((n, t, t), np.uint8)
    alpha[m, 4:12, 4:12] = 255
    c = (0.0, 0.5, 0.0)
    pack = make_pack(tmp_path / "one_view.lodpack", [box_mesh()], imposter=imposter_entry(c, 0.9, alpha))
    w = view_directions([elevation_deg], [22.5])[0]  # toward the camera, object space (+Y up)
    sc = Scene(up="+Y", arrangement="native")
    sc.add_group(pack, np.zeros((1, 3)))
    sc.set_levels([np.array([1], np.int16)])
    origin = np.asarray(c) + 10.0 * w
    hits = sc.trace(origin[None], -w[None], attributes=False)
    assert bool(hits.instance[0] >= 0) == hit
