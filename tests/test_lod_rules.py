"""Level selection against the documented rules, recomputed here from their formulas.

Nothing below takes a boundary from ``instlod.runtime.lod``: the focal length, the projected error, the
projected size and the hysteresis bands are written out in this file (docs/runtime.md, the docstring of
``runtime/lod.py``):

* perspective: ``k = H / (2 tan(fov_y / 2))`` pixels per unit at unit distance; an instance of scale
  ``s`` whose bounding-sphere centre is ``d`` away has ``q = d / s`` (object units) and its sphere's
  nearest point ``n = q - r`` away; level ``l`` (error ``e_l``) projects to ``e_l k / n`` pixels and is
  allowed when that is ``<= error_px`` (a level of error 0 always is); the level is the coarsest
  allowed one, whatever order the errors come in;
* orthographic: ``e_l H s / (2 half_height)`` pixels;
* imposter: when the sphere's projected diameter ``2 r k / q`` (orthographic ``2 r s H / (2
  half_height)``) is strictly below ``imposter_px``;
* distance mode: rtxpy's first ``i`` with ``d < thresholds[i]``, clamped to the pack's last level;
* hysteresis: one Schmitt trigger per boundary.  An instance keeps its level while the compared
  quantity stays inside the level's interval widened by ``h`` times each boundary, else it moves to
  the nearest level whose widened interval holds it.  With ``raw(quantity)`` the level without
  hysteresis (non-decreasing in the quantity) that is ``clip(current, raw(x / (1 + h)), raw(x / (1 -
  h)))``.  The imposter is the level beyond the last mesh level: from it, an instance returns to the
  coarsest mesh level whose widened interval holds it.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from instlod.runtime.camera import Camera
from instlod.runtime.lod import LodSettings, PackLevels, ViewParams, select_levels
from instlod.runtime.scene import Scene

H = 1000
FOV = 90.0
RADIUS = 1.0


def k_of(height_px: int, fov_y_deg: float) -> float:
    """Pixels per world unit at unit distance, written from the formula (not the module's focal_px)."""
    return height_px / (2.0 * math.tan(math.radians(fov_y_deg) / 2.0))


# ----------------------------------------------------------------------------------------------
# The reference: the documented rule, level by level, with one Schmitt trigger per boundary
# ----------------------------------------------------------------------------------------------

def raw_mesh_level(errors, error_px, n=None, m_err=None) -> int:
    """The coarsest level whose projected error is within budget (brute force over the levels).
    Perspective: ``n`` = distance to the sphere's nearest point, object units; orthographic: ``m_err``
    = object units per pixel."""
    best = 0
    for level, e in enumerate(errors):
        if e == 0:
            ok = True
        elif m_err is not None:
            ok = e / m_err <= error_px
        else:
            ok = n > 0 and e * K / n <= error_px
        if ok:
            best = level
    return best


K = k_of(H, FOV)


def expected_error_mode(q, errors, *, error_px=1.0, imposter_px=0.0, h=0.1, current=None, radius=RADIUS,
                        k=K):
    """Error mode, perspective: ``q = d / s`` object units; ``current`` None/-1 (none), 0..L-1, or L."""
    L = len(errors)
    n = q - radius

    def raw(nn):
        best = 0
        for level, e in enumerate(errors):
            if e == 0 or (nn > 0 and e * k / nn <= error_px):
                best = level
        return best

    if imposter_px > 0:
        size_px = 2.0 * radius * k / q
        qb = 2.0 * radius * k / imposter_px  # the q at which the diameter is exactly imposter_px
        if current is None or current < 0:
            imp = size_px < imposter_px
        elif current == L:
            imp = q > qb * (1 - h)
        else:
            imp = q > qb * (1 + h)
        if imp:
            return L
    if current is None or current < 0:
        return raw(n)
    lo, hi = raw(n / (1 + h)), raw(n / (1 - h))
    return min(max(current, lo), hi)


def expected_distance_mode(d, thresholds, n_levels, *, imposter_px=0.0, h=0.1, current=None, radius=RADIUS,
                           k=K, scale=1.0):
    def raw(dd):
        i = next((j for j, t in enumerate(thresholds) if dd < t), len(thresholds))
        return min(i, n_levels - 1)

    q = d / scale
    if imposter_px > 0:
        qb = 2.0 * radius * k / imposter_px
        if current is None or current < 0:
            imp = 2.0 * radius * k / q < imposter_px
        elif current == n_levels:
            imp = q > qb * (1 - h)
        else:
            imp = q > qb * (1 + h)
        if imp:
            return n_levels
    if current is None or current < 0:
        return raw(d)
    return min(max(current, raw(d / (1 + h))), raw(d / (1 - h)))


def select(q, errors, *, current=None, scale=1.0, view=None, has_imposter=True, **kw):
    view = view or ViewParams(np.zeros(3), height_px=H, fov_y_deg=FOV)
    pack = PackLevels(np.asarray(errors, dtype=np.float64), RADIUS, has_imposter=has_imposter)
    d = np.atleast_1d(np.asarray(q, dtype=np.float64)) * scale
    cur = None if current is None else np.broadcast_to(np.asarray(current), d.shape).astype(np.int16)
    return select_levels(d, scale, pack, view, LodSettings(**kw), cur).tolist()


def n_boundary(e, error_px=1.0, k=K):
    """Nearest-point distance at which an error ``e`` projects to exactly ``error_px``."""
    return e * k / error_px


# ----------------------------------------------------------------------------------------------
# The reference itself: a few values worked by hand
# ----------------------------------------------------------------------------------------------

def test_the_focal_length_of_a_90_degree_1000_px_view_is_500_px():
    # tan(45 deg) = 1: 1000 px span 2 units at unit distance.
    assert K == pytest.approx(500.0, rel=1e-15)
    assert k_of(360, 60.0) == pytest.approx(180.0 * math.sqrt(3.0), rel=1e-15)


def test_worked_examples_of_the_error_rule():
    errors = [0.0, 0.125, 0.5, 2.0]
    # LOD1's error 0.125 is 1 px from 62.5 units (nearest point); LOD2 from 250; LOD3 from 1000.
    assert select([1 + 62.4, 1 + 62.6, 1 + 249.0, 1 + 251.0, 1 + 999.0, 1 + 1001.0], errors, imposter_px=0) == \
        [0, 1, 1, 2, 2, 3]
    # Twice the budget halves the distances.
    assert select([1 + 31.2, 1 + 31.3, 1 + 500.5], errors, error_px=2.0, imposter_px=0) == [0, 1, 3]
    # A 10 px imposter switch: the 2-unit sphere is 10 px across at 100 units.
    assert select([99.9, 100.0, 100.1], errors, imposter_px=10.0) == [1, 1, 4]


# ----------------------------------------------------------------------------------------------
# Leaving the imposter where its threshold and a mesh threshold interact
# ----------------------------------------------------------------------------------------------

ERRORS = [0.0, 0.125, 0.5, 2.0]  # LOD3 from n = 1000 (q = 1001)


def imposter_px_for(q_switch, radius=RADIUS, k=K):
    """The imposter_px that puts the imposter switch at ``q_switch``."""
    return 2.0 * radius * k / q_switch


@pytest.mark.parametrize("h", [0.1, 0.2])
def test_an_instance_leaving_its_imposter_takes_the_coarsest_mesh_level_whose_band_holds_it(h):
    """The imposter switch just beyond LOD3's boundary (q = 1.05 x 1001): returning from the imposter
    inside LOD3's band gives LOD3 (as an instance that was at LOD3 keeps it there), not LOD2."""
    q3 = RADIUS + n_boundary(2.0)
    ipx = imposter_px_for(1.05 * q3)
    leave = 1.05 * q3 * (1 - h)  # below this an imposter returns to a mesh level
    n3_low = n_boundary(2.0) * (1 - h)  # LOD3's band reaches down to this nearest-point distance
    assert RADIUS + n3_low < leave
    for q in (leave * 0.999, (leave + RADIUS + n3_low) / 2, (RADIUS + n3_low) * 1.001):
        assert q < q3  # LOD2 without hysteresis
        assert select(q, ERRORS, imposter_px=ipx, hysteresis=h) == [2]
        assert select(q, ERRORS, imposter_px=ipx, hysteresis=h, current=3) == [3]
        assert select(q, ERRORS, imposter_px=ipx, hysteresis=h, current=4) == [3]
        assert expected_error_mode(q, ERRORS, imposter_px=ipx, h=h, current=4) == 3
    # Below LOD3's band: LOD2, from either.
    q = (RADIUS + n3_low) * 0.999
    assert select(q, ERRORS, imposter_px=ipx, hysteresis=h, current=4) == [2]
    assert select(q, ERRORS, imposter_px=ipx, hysteresis=h, current=3) == [2]
    # Inside the imposter's own band it stays an imposter, and a mesh instance stays a mesh level.
    q = 1.05 * q3 * (1 - h / 2)
    assert select(q, ERRORS, imposter_px=ipx, hysteresis=h, current=4) == [4]
    assert select(q, ERRORS, imposter_px=ipx, hysteresis=h, current=3) == [3]
    q = 1.05 * q3 * (1 + h / 2)
    assert select(q, ERRORS, imposter_px=ipx, hysteresis=h, current=3) == [3]
    assert select(q, ERRORS, imposter_px=ipx, hysteresis=h, current=-1) == [4]
    assert select(q, ERRORS, imposter_px=ipx, hysteresis=h) == [4]
    assert select(1.05 * q3 * (1 + h) * 1.001, ERRORS, imposter_px=ipx, hysteresis=h, current=3) == [4]


def test_leaving_the_imposter_in_distance_mode_respects_the_mesh_bands():
    thresholds = (100.0, 200.0, 400.0)
    ipx = imposter_px_for(420.0)  # the imposter from 420 on; LOD3 from 400
    h = 0.1
    # From the imposter: it stays one above 420 (1 - h) = 378, then takes LOD3 while d >= 360.
    for d, cur, want in ((390.0, 4, 4), (379.0, 4, 4), (377.0, 4, 3), (370.0, 4, 3), (361.0, 4, 3),
                         (359.0, 4, 2), (390.0, 3, 3), (390.0, None, 2), (375.0, 2, 2), (450.0, 3, 3),
                         (470.0, 3, 4)):
        got = select(d, ERRORS, current=cur, mode="distance", distances=thresholds, imposter_px=ipx, hysteresis=h)
        assert got == [want], (d, cur)
        assert expected_distance_mode(d, thresholds, 4, imposter_px=ipx, h=h, current=cur) == want


@pytest.mark.parametrize("scale", [0.25, 1.0, 3.0])
def test_distance_mode_compares_the_world_distance_whatever_the_scale(scale):
    """rtxpy's thresholds are world distances: a scaled instance switches at the same distances (its
    imposter, a projected size, still depends on the scale)."""
    thresholds = (100.0, 200.0, 400.0)
    d = np.array([99.0, 101.0, 199.0, 201.0, 399.0, 401.0])
    got = select(d / scale, ERRORS, scale=scale, mode="distance", distances=thresholds, imposter_px=0)
    assert got == [0, 1, 1, 2, 2, 3]
    assert got == [expected_distance_mode(x, thresholds, 4, scale=scale) for x in d]


def test_the_imposter_switch_below_a_mesh_threshold_skips_the_coarse_levels_both_ways():
    """The imposter from q = 500 (LOD3's boundary is at q = 1001): LOD3 never shows; coming back an
    instance gets the level its band allows (LOD2 down to n = 225, then LOD1)."""
    ipx = imposter_px_for(500.0)
    assert select([499.0, 501.0, 2000.0], ERRORS, imposter_px=ipx) == [2, 4, 4]
    assert select([449.0, 400.0, 227.0, 224.0], ERRORS, imposter_px=ipx, current=4) == [2, 2, 2, 1]
    assert select(549.0, ERRORS, imposter_px=ipx, current=2) == [2]
    assert select(551.0, ERRORS, imposter_px=ipx, current=2) == [4]


def test_a_dolly_out_and_back_through_interacting_thresholds_follows_the_triggers():
    """One instance, the camera moving out past the imposter switch and back in, in small steps: the
    level after every step is the reference's (a Schmitt trigger per boundary)."""
    q3 = RADIUS + n_boundary(2.0)
    for factor in (0.95, 1.0, 1.02, 1.08, 1.3):
        ipx = imposter_px_for(factor * q3)
        path = np.concatenate([np.geomspace(50.0, 3000.0, 400), np.geomspace(3000.0, 50.0, 400),
                               np.geomspace(50.0, 1500.0, 100), np.geomspace(1500.0, 600.0, 100)])
        cur, want_cur = None, None
        seen = set()
        for q in path:
            cur = select(q, ERRORS, imposter_px=ipx, current=cur if cur is not None else None)[0]
            want_cur = expected_error_mode(q, ERRORS, imposter_px=ipx, current=want_cur)
            assert cur == want_cur, (factor, q)
            seen.add(cur)
        assert 4 in seen and 0 in seen


@pytest.mark.parametrize("seed", range(3))
def test_random_states_and_distances_match_the_reference(seed):
    rng = np.random.default_rng(seed)
    for _ in range(40):
        errors = np.concatenate([[0.0], np.sort(rng.uniform(0.01, 3.0, rng.integers(1, 5)))])
        if rng.random() < 0.3:
            rng.shuffle(errors[1:])  # not monotone
        h = float(rng.choice([0.0, 0.05, 0.1, 0.3]))
        epx = float(rng.choice([0.5, 1.0, 3.0]))
        ipx = float(rng.choice([0.0, 4.0, 16.0, 64.0]))
        q = np.geomspace(0.5, 1e5, 300) * rng.uniform(0.9, 1.1)
        cur = rng.integers(-1, len(errors) + 1, q.size)
        if ipx == 0:
            cur = np.minimum(cur, len(errors) - 1)
        got = select(q, errors, current=cur, error_px=epx, imposter_px=ipx, hysteresis=h)
        for qi, ci, g in zip(q, cur, got):
            want = expected_error_mode(qi, errors, error_px=epx, imposter_px=ipx, h=h, current=int(ci))
            if g != want and near_an_edge(qi, errors, epx, ipx, h):
                continue  # within rounding of a band edge: either side is right
            assert g == want, (errors.tolist(), h, epx, ipx, qi, int(ci))


def near_an_edge(q, errors, epx, ipx, h, rel=1e-9):
    edges = []
    for e in errors:
        for f in (1 - h, 1.0, 1 + h):
            edges.append(RADIUS + n_boundary(e, epx) * f)
    if ipx:
        edges += [imposter_px_for(ipx) * f for f in (1 - h, 1.0, 1 + h)]
    return any(abs(q - x) <= rel * abs(x) for x in edges)


# ----------------------------------------------------------------------------------------------
# Stored errors that are not monotone in level
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("errors", [
    [0.0, 0.5, 0.125, 2.0],        # LOD2 is more accurate than LOD1: LOD1 never shows
    [0.0, 2.0, 0.125, 0.5],        # LOD1 the worst: LOD2 from 62.5, LOD3 from 250
    [0.0, 0.3, 0.3, 0.1],          # the last level the best: it takes over from 50
    [0.0, 0.0, 0.2, 0.05, 0.05],   # a free level and ties
])
def test_non_monotone_stored_errors_give_the_coarsest_allowed_level(errors):
    q = RADIUS + np.geomspace(1.0, 1e4, 500)
    got = select(q, errors, imposter_px=0)
    want = [raw_mesh_level(errors, 1.0, n=qi - RADIUS) for qi in q]
    assert got == want
    # Levels only grow with distance, and a level with a coarser, more accurate one never shows.
    assert got == sorted(got)
    for level in range(1, len(errors)):
        if min(errors[level + 1:], default=math.inf) <= errors[level]:
            assert level not in got


def test_a_level_measured_at_zero_error_is_allowed_everywhere_even_inside_the_sphere():
    """An error of 0 projects to 0 pixels from any distance, the camera inside the bounding sphere
    included (where every other level's error is unbounded)."""
    errors = [0.0, 0.0, 0.5]
    assert select([0.1, 0.5, RADIUS, RADIUS + 1.0], errors, imposter_px=0) == [1, 1, 1, 1]
    assert select(RADIUS + 0.5 * K * 1.001, errors, imposter_px=0) == [2]
    assert select([0.5, 3.0], errors, imposter_px=0, current=0) == [1, 1]
    assert select([0.5, 3.0], [0.0, 0.125, 0.0], imposter_px=0) == [2, 2]


def test_non_monotone_errors_at_their_exact_boundaries():
    errors = [0.0, 0.5, 0.125, 2.0]
    b2 = RADIUS + 0.125 * K  # LOD2 (and with it everything finer) from here
    b3 = RADIUS + 2.0 * K
    assert select([b2 * (1 - 1e-9), b2, b3 * (1 - 1e-9), b3], errors, imposter_px=0) == [0, 2, 2, 3]


def test_non_monotone_errors_with_hysteresis_keep_the_level_inside_its_band():
    errors = [0.0, 0.5, 0.125, 2.0]  # the boundary into LOD2 is n = 62.5 (LOD1 never shows)
    n2 = 0.125 * K
    assert select(RADIUS + n2 * 0.95, errors, imposter_px=0, current=2) == [2]
    assert select(RADIUS + n2 * 0.89, errors, imposter_px=0, current=2) == [0]
    assert select(RADIUS + n2 * 1.05, errors, imposter_px=0, current=0) == [0]
    assert select(RADIUS + n2 * 1.11, errors, imposter_px=0, current=0) == [2]
    # An instance at LOD1 (set by hand) is inside LOD1's widened (empty) interval only at the boundary
    # band: it moves to the nearest level whose band holds it.
    assert select(RADIUS + n2 * 0.5, errors, imposter_px=0, current=1) == [0]
    assert select(RADIUS + n2 * 3.0, errors, imposter_px=0, current=1) == [2]
    for q in RADIUS + n2 * np.array([0.5, 0.95, 1.05, 3.0, 20.0]):
        for cur in (0, 1, 2, 3):
            assert select(q, errors, imposter_px=0, current=cur) == \
                [expected_error_mode(q, errors, imposter_px=0, current=cur)]


# ----------------------------------------------------------------------------------------------
# Orthographic, scale and the view's numbers
# ----------------------------------------------------------------------------------------------

def test_orthographic_rule_from_its_formula_at_exact_boundaries():
    """H = 512 px over 2 half_height = 512 units: 1 unit a pixel, so an instance of scale s shows an
    error e as e s pixels and its sphere as 2 r s pixels; every product below is exact."""
    view = ViewParams(np.zeros(3), height_px=512, orthographic=True, half_height=256.0)
    errors = [0.0, 0.125, 0.5, 2.0]
    # LOD1 allowed when 0.125 s <= 1, i.e. s <= 8: exactly at 8, 1 px; LOD3 from s <= 0.5.
    for s, want in ((8.0 * (1 + 1e-12), 0), (8.0, 1), (2.0 * (1 + 1e-12), 1), (2.0, 2), (0.5, 3)):
        assert select(7.0, errors, scale=s, view=view, imposter_px=0) == [want], s
    # The imposter strictly below 16 px: the 2-unit sphere is 2 s pixels, 16 at s = 8.
    assert select(3.0, errors, scale=8.0, view=view, imposter_px=16.0) == [1]
    assert select(3.0, errors, scale=8.0 * (1 - 1e-12), view=view, imposter_px=16.0) == [4]
    # Distance changes nothing.
    assert select([1e-3, 1.0, 1e6], errors, scale=2.0, view=view, imposter_px=0) == [2, 2, 2]


@pytest.mark.parametrize("height, fov", [(360, 60.0), (1080, 30.0), (64, 120.0), (2160, 5.0)])
def test_perspective_boundaries_follow_the_focal_length_of_each_lens(height, fov):
    k = k_of(height, fov)
    view = ViewParams(np.zeros(3), height_px=height, fov_y_deg=fov)
    for level, e in enumerate(ERRORS[1:], start=1):
        q = RADIUS + e * k
        assert select([q * (1 - 1e-6), q * (1 + 1e-6)], ERRORS, view=view, imposter_px=0) == [level - 1, level]
    q_imp = 2.0 * RADIUS * k / 16.0
    got = select([q_imp * (1 - 1e-6), q_imp * (1 + 1e-6)], ERRORS, view=view, imposter_px=16.0)
    want = [expected_error_mode(q_imp * f, ERRORS, imposter_px=16.0, k=k) for f in (1 - 1e-6, 1 + 1e-6)]
    assert got == want and got[1] == 4


@pytest.mark.parametrize("scale", [1e-3, 0.37, 4.0, 250.0])
def test_a_scaled_instance_is_a_unit_instance_at_distance_over_scale(scale):
    q = RADIUS + np.geomspace(0.5, 5e4, 200)
    for kw in ({"imposter_px": 0.0}, {"imposter_px": 16.0}):
        got = select(q, ERRORS, scale=scale, **kw)  # select() places it at d = q * scale
        want = [expected_error_mode(qi, ERRORS, **kw) for qi in q]
        assert got == want


# ----------------------------------------------------------------------------------------------
# Through a camera and a scene (world distances, a non-square image)
# ----------------------------------------------------------------------------------------------

def test_scene_selection_uses_the_cameras_height_and_fov_and_world_distances(tmp_path):
    from packs import box_pack  # noqa: PLC0415

    pack = box_pack(tmp_path / "b.lodpack", n_levels=4, errors=[0.0, 0.01, 0.04, 0.2], imposter=True)
    r = pack.radius
    c_obj = pack.center  # object space; +Z up maps object (x, y, z) to world (x, -z, y)
    cam = Camera.look_at([3.0, -2.0, 1.5], [3.0, 100.0, 1.5], width=320, height=96, fov_y_deg=40.0)
    k = k_of(96, 40.0)
    errors = [lv.error_max for lv in pack.levels]
    # Instances straight ahead and off-axis, spread over every level and the imposter.
    q = np.geomspace(1.0, 400.0, 60)
    centres = cam.position + np.column_stack([0.2 * q * np.cos(np.arange(60)), q, 0.1 * q * np.sin(np.arange(60))])
    world_c = np.array([c_obj[0], -c_obj[2], c_obj[1]])
    sc = Scene()
    sc.add_group(pack, centres - world_c, scale=1.0)
    lod = LodSettings(error_px=1.0, imposter_px=4.0)
    got = sc.select(cam, lod)[0].tolist()
    dist = np.linalg.norm(centres - cam.position, axis=1)
    want = [expected_error_mode(d, errors, imposter_px=4.0, radius=r, k=k) for d in dist]
    assert got == want
    assert set(got) == {0, 1, 2, 3, 4}


def test_scene_selection_measures_from_each_instances_world_bounding_sphere_centre(tmp_path):
    """A pack whose geometry sits 3 units from its origin (object +X), instances turned and scaled:
    the distance that counts is to ``p + s R U c`` (the world sphere centre), not to ``p``."""
    from packs import box_mesh, make_pack  # noqa: PLC0415

    levels = [box_mesh((2.5 - 0.5 * f, 0.0, -0.5 * f), (3.5 + 0.5 * f, 1.0, 0.5 * f)) for f in (1.0, 0.99, 0.98)]
    pack = make_pack(tmp_path / "off.lodpack", levels, errors=[0.0, 0.1, 0.5])
    c_obj = pack.center
    assert c_obj[0] == pytest.approx(3.0)
    n = 40
    yaw = np.linspace(0.0, 330.0, n)
    scale = np.linspace(2.5, 0.5, n)
    positions = np.column_stack([np.zeros(n), np.geomspace(1.0, 60.0, n), np.zeros(n)])
    cam = Camera.look_at([0.0, -1.0, 0.5], [0.0, 50.0, 0.5], width=64, height=48, fov_y_deg=50.0)
    sc = Scene()
    sc.add_group(pack, positions, yaw_deg=yaw, scale=scale)
    got = sc.select(cam, LodSettings(error_px=1.0, imposter_px=0.0))[0].tolist()
    # +Z up: object (x, y, z) -> world (x, -z, y), then the yaw about +Z.
    world_c = np.array([c_obj[0], -c_obj[2], c_obj[1]])
    a = np.radians(yaw)
    rotated = np.column_stack([np.cos(a) * world_c[0] - np.sin(a) * world_c[1],
                               np.sin(a) * world_c[0] + np.cos(a) * world_c[1], np.full(n, world_c[2])])
    centres = positions + scale[:, None] * rotated
    k = k_of(48, 50.0)
    dist = np.linalg.norm(centres - cam.position, axis=1)
    errors = [0.0, 0.1, 0.5]
    want = [expected_error_mode(d / s, errors, radius=pack.radius, k=k) for d, s in zip(dist, scale)]
    assert got == want
    at_origin = [expected_error_mode(d / s, errors, radius=pack.radius, k=k)
                 for d, s in zip(np.linalg.norm(positions - cam.position, axis=1), scale)]
    assert got != at_origin and set(got) == {0, 1, 2}


@pytest.mark.parametrize("h", [0.0, 0.1, 0.25])
def test_hysteresis_levels_is_one_schmitt_trigger_per_boundary(h):
    """lod.hysteresis_levels against the reference: clip(current, raw(x / (1 + h)), raw(x / (1 - h)))
    with raw the count of boundaries at or below x; 'none' (outside 0..K) takes raw(x)."""
    from instlod.runtime.lod import hysteresis_levels  # noqa: PLC0415

    b = np.array([10.0, 20.0, 20.0, 40.0])
    rng = np.random.default_rng(4)
    x = rng.uniform(0.0, 60.0, 3000)
    cur = rng.integers(-2, 7, 3000)
    raw = lambda v: int((b <= v).sum())  # noqa: E731
    want = [min(max(c, raw(v / (1 + h))), raw(v / (1 - h))) if 0 <= c <= b.size else raw(v) for v, c in zip(x, cur)]
    got = hysteresis_levels(x, b, cur, h).tolist()
    edges = np.concatenate([b * (1 - h), b, b * (1 + h)])
    near = np.abs(x[:, None] - edges[None]).min(axis=1) < 1e-9
    assert [g for g, n in zip(got, near) if not n] == [w for w, n in zip(want, near) if not n]
    assert hysteresis_levels(x, b, None, h).tolist() == [raw(v) for v in x]


@pytest.mark.parametrize("up", ["+Z", "-Z", "+Y", "-Y", "+X", "-X"])
def test_yaw_and_up_rotations_built_directly_equal_the_product(up):
    """yaw_up_rotations builds yaw_matrices(yaw, up) @ U column by column (U is a signed permutation):
    the same numbers as the product, for any yaw (quarter turns, huge angles included)."""
    from instlod.runtime.lod import up_rotation, up_vector, yaw_matrices, yaw_up_rotations
    yaw = np.concatenate([np.random.default_rng(3).uniform(-20.0, 20.0, 500),
                          [0.0, np.pi / 2, np.pi, -np.pi / 2, 1e6, -1e-300]])
    got = yaw_up_rotations(yaw, up)
    want = np.einsum("nij,jk->nik", yaw_matrices(yaw, up_vector(up)), up_rotation(up))
    np.testing.assert_array_equal(got, want)
    # ... and they are rotations taking object +Y to the world's up.
    np.testing.assert_allclose(np.einsum("nij,nkj->nik", got, got), np.broadcast_to(np.eye(3), got.shape), atol=1e-12)
    np.testing.assert_array_equal(got[:, :, 1], np.broadcast_to(up_vector(up), (len(yaw), 3)))
