"""Level selection: pure functions, exact expectations at, just below and just above every threshold."""
import math

import numpy as np
import pytest

from instlod.runtime.lod import (LodSettings, PackLevels, ViewParams, distance_levels, focal_px,
                                 hysteresis_levels, screen_error_px, screen_error_px_ortho, select_levels,
                                 up_rotation, up_vector)

BELOW, ABOVE = 1 - 1e-9, 1 + 1e-9
ERRORS = np.array([0.0, 0.125, 0.5, 2.0])  # object units, levels 0..3
RADIUS = 1.0
PERSP = ViewParams(np.zeros(3), height_px=1000, fov_y_deg=90.0)
NO_IMPOSTER = PackLevels(ERRORS, RADIUS, has_imposter=False)
#: Pixels per unit at unit distance of PERSP, from the formula H / (2 tan(fov_y / 2)) (not the module's).
K = 1000 / (2.0 * math.tan(math.radians(90.0) / 2.0))
WITH_IMPOSTER = PackLevels(ERRORS, RADIUS, has_imposter=True)


def levels(d, pack=NO_IMPOSTER, view=PERSP, current=None, scale=1.0, **kw):
    d = np.atleast_1d(np.asarray(d, dtype=np.float64))
    cur = None if current is None else np.broadcast_to(np.asarray(current), d.shape)
    return select_levels(d, scale, pack, view, LodSettings(**kw), cur).tolist()


def test_focal_length_is_the_formulas():
    assert focal_px(1000, 90.0) == pytest.approx(500.0, rel=1e-15)
    assert focal_px(360, 60.0) == pytest.approx(180.0 * math.sqrt(3.0), rel=1e-15)
    assert focal_px(1080, 30.0) == pytest.approx(1080 / (2 * (2 - math.sqrt(3.0))), rel=1e-14)  # tan 15 deg


def test_distance_levels_are_rtxpys_compute_lod_level():
    # rtxpy's docstring examples, and the boundary itself (d < threshold is the test).
    assert distance_levels([100, 750, 3000], [500, 1000, 2000]).tolist() == [0, 1, 3]
    assert distance_levels([499.999, 500, 1000, 2000], [500, 1000, 2000]).tolist() == [0, 1, 2, 3]


@pytest.mark.parametrize("i, t", list(enumerate([100.0, 200.0, 400.0])))
def test_distance_mode_at_just_below_and_just_above_each_threshold(i, t):
    got = levels([t * BELOW, t, t * ABOVE], mode="distance", distances=(100.0, 200.0, 400.0), imposter_px=0)
    assert got == [i, i + 1, i + 1]


def test_distance_mode_clamps_to_the_packs_last_level():
    two = PackLevels(np.array([0.0, 0.1]), RADIUS, has_imposter=False)
    got = levels([50, 150, 300, 1e9], pack=two, mode="distance", distances=(100.0, 200.0, 400.0))
    assert got == [0, 1, 1, 1]


def boundary(level, error_px=1.0, scale=1.0):
    """Distance (to the bounding-sphere centre) at which ``level``'s error projects to ``error_px``."""
    return scale * (RADIUS + (ERRORS[level] / error_px) * K)


@pytest.mark.parametrize("level", [1, 2, 3])
def test_error_mode_at_just_below_and_just_above_each_threshold(level):
    d = boundary(level)
    assert levels([d * BELOW, d, d * ABOVE]) == [level - 1, level, level]
    # At the boundary the level's error, seen from the sphere's nearest point, is exactly 1 px.
    assert screen_error_px(ERRORS[level], d - RADIUS, 1000, 90.0) == pytest.approx(1.0, rel=1e-12)


def test_error_budget_moves_the_thresholds():
    d = boundary(2, error_px=4.0)
    assert levels([d * BELOW, d, d * ABOVE], error_px=4.0) == [1, 2, 2]


def test_camera_inside_the_bounding_sphere_gets_lod0():
    assert levels([0.0, RADIUS * 0.5, RADIUS]) == [0, 0, 0]


@pytest.mark.parametrize("level", [1, 2, 3])
def test_orthographic_selection_depends_on_half_height_not_distance(level):
    hh = ERRORS[level] * 1000 / 2.0  # error * H / (2 hh) == 1 px
    assert screen_error_px_ortho(ERRORS[level], 1000, hh) == 1.0
    for distance in (1.0, 1e6):
        got = [levels(distance, view=ViewParams(np.zeros(3), 1000, orthographic=True, half_height=h))[0]
               for h in (hh * BELOW, hh, hh * ABOVE)]
        assert got == [level - 1, level, level]


def test_instance_scale_multiplies_the_error():
    # Perspective: a scale-2 instance at twice the distance is at the same relative position.
    d = boundary(2, scale=2.0)
    assert levels([d * BELOW, d, d * ABOVE], scale=2.0) == [1, 2, 2]
    assert levels([d * BELOW, d, d * ABOVE], scale=np.array([2.0, 2.0, 2.0])) == [1, 2, 2]
    # ... while a half-size instance there is already coarser (its LOD3 boundary is at 0.5 * 1001).
    assert boundary(3, scale=0.5) < d
    assert levels(d, scale=0.5) == [3] and levels(d, scale=1.0) == [2]
    # Orthographic: scale 2 needs twice the half-height.
    hh = 2.0 * ERRORS[1] * 1000 / 2.0
    ortho = [ViewParams(np.zeros(3), 1000, orthographic=True, half_height=h) for h in (hh * BELOW, hh)]
    assert [levels(5.0, view=v, scale=2.0)[0] for v in ortho] == [0, 1]


def test_imposter_when_the_projected_diameter_falls_below_imposter_px():
    k = K
    d = 2 * RADIUS * k / 0.5  # the sphere's diameter projects to exactly 0.5 px here (past LOD3's 1001)
    assert 2 * RADIUS * k / d == pytest.approx(0.5)
    assert levels([d * BELOW, d, d * ABOVE], pack=WITH_IMPOSTER, imposter_px=0.5) == [3, 3, 4]  # 4 = imposter
    assert levels([d * ABOVE], pack=WITH_IMPOSTER, imposter_px=0) == [3]
    assert levels([d * ABOVE], pack=NO_IMPOSTER, imposter_px=0.5) == [3]
    # The default 16 px switches at 62.5 (an imposter replaces LOD0 there, finer levels are skipped).
    d16 = 2 * RADIUS * k / 16.0
    assert levels([d16 * BELOW, d16 * ABOVE], pack=WITH_IMPOSTER) == [0, 4]
    # Distance mode uses the same rule.
    assert levels([d16 * BELOW, d16 * ABOVE], pack=WITH_IMPOSTER, mode="distance",
                  distances=(10.0, 20.0, 30.0)) == [3, 4]


def test_full_mode_is_lod0_everywhere():
    assert levels([0.0, 1e3, 1e9], pack=WITH_IMPOSTER, mode="full") == [0, 0, 0]


@pytest.mark.parametrize("mode", ["error", "distance"])
def test_a_camera_jittering_inside_the_hysteresis_band_changes_nothing(mode):
    kw = {"mode": mode, "hysteresis": 0.1, "imposter_px": 0}
    if mode == "distance":
        kw["distances"] = (100.0, 200.0, 400.0)
        b = 200.0  # boundary between levels 1 and 2
    else:
        b = boundary(2)
    # The metric of error mode is the distance to the sphere's nearest point; of distance mode, the distance.
    to_d = (lambda f: RADIUS + (b - RADIUS) * f) if mode == "error" else (lambda f: b * f)
    rng = np.random.default_rng(1)
    jitter = rng.uniform(0.905, 1.095, 200)
    lv = levels(to_d(0.95), **kw)
    assert lv == [1]
    for f in jitter:
        assert levels(to_d(f), current=lv, **kw) == [1]
    lv = levels(to_d(1.105), current=lv, **kw)
    assert lv == [2]
    for f in jitter:
        assert levels(to_d(f), current=lv, **kw) == [2]
    assert levels(to_d(0.895), current=lv, **kw) == [1]


def test_hysteresis_band_around_the_imposter_switch():
    k = K
    d = 2 * RADIUS * k / 16.0
    assert levels(d * 1.05, pack=WITH_IMPOSTER, current=0) == [0]   # not yet past the band
    assert levels(d * 1.11, pack=WITH_IMPOSTER, current=0) == [4]
    assert levels(d * 0.95, pack=WITH_IMPOSTER, current=4) == [4]   # stays an imposter inside the band
    assert levels(d * 0.89, pack=WITH_IMPOSTER, current=4) == [0]


def test_hysteresis_levels_moves_to_the_nearest_level_whose_band_holds_it():
    b = np.array([10.0, 20.0, 40.0])
    m = np.array([5.0, 10.5, 10.5, 25.0, 100.0, 100.0])
    cur = np.array([0, 0, 1, 0, 3, -1])
    assert hysteresis_levels(m, b, cur, 0.1).tolist() == [0, 0, 1, 2, 3, 3]
    assert hysteresis_levels(m, b, None, 0.1).tolist() == [0, 1, 1, 2, 3, 3]


def test_up_rotation_maps_object_plus_y_onto_the_world_up_axis():
    for up in ("+X", "+Y", "+Z", "-X", "-Y", "-Z", "z", "y"):
        u = up_rotation(up)
        assert np.allclose(u @ [0, 1, 0], up_vector(up))
        assert np.allclose(u.T @ u, np.eye(3)) and math.isclose(np.linalg.det(u), 1.0)
    assert np.allclose(up_rotation("+Z"), [[1, 0, 0], [0, 0, -1], [0, 1, 0]])
    with pytest.raises(ValueError, match="up must be one of"):
        up_rotation("sideways")


def test_bad_settings_are_refused_with_the_value():
    with pytest.raises(ValueError, match="error_px must be a finite number > 0, not -1"):
        LodSettings(error_px=-1)
    with pytest.raises(ValueError, match="strictly increasing"):
        LodSettings(mode="distance", distances=(5, 3))
    with pytest.raises(ValueError, match="needs a non-empty list"):
        LodSettings(mode="distance")
