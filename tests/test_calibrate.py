"""The imposter's slab scale (format 1.5): read and checked, traced, and fitted at bake
(``instlod.bake.calibrate``, docs/imposters.md "Slabs")."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from conftest import NATIVE_OK
from packs import box_imposter, box_mesh, imposter_entry, make_pack

from instlod.runtime.errors import PackFormatError
from instlod.runtime.pack import load_pack
from instlod.runtime.pack_write import lowest_version

REAL = Path(__file__).resolve().parents[2] / "shared" / "realassets"
needs_native = pytest.mark.skipif(not NATIVE_OK, reason="the compiled tracer is not built here")


_ABSENT = object()


def _soft_box_pack(path: Path, slab=_ABSENT, alpha_value: int = 90, tile: int = 16):
    """A unit box (LOD0) whose imposter shows the box with every texel partly covered (``alpha_value``),
    depth the box's own: a relief whose coverage between views depends on its slabs."""
    lo, hi, c = (-0.5, 0.0, -0.5), (0.5, 1.0, 0.5), (0.0, 0.5, 0.0)
    alpha, depth = box_imposter(lo, hi, c, 0.9, tile=tile)
    alpha = np.where(alpha > 0, np.uint8(alpha_value), np.uint8(0))
    entry, arrays = imposter_entry(c, 0.9, alpha, depth=depth)
    if slab is not _ABSENT:
        entry["slab_scale"] = slab
    return make_pack(path, [box_mesh(lo, hi)], imposter=(entry, arrays))


def test_slab_scale_is_read_and_makes_the_pack_1_5(tmp_path):
    pack = _soft_box_pack(tmp_path / "s.lodpack", slab=2.5)
    assert pack.imposter.slab_scale == 2.5 and pack.imposter.slab_table == ((0.0,), (2.5,)) and pack.version == (1, 5)
    assert lowest_version(pack.manifest, pack.manifest["blobs"]) == ((1, 5), "imposter key 'slab_scale'")
    table = _soft_box_pack(tmp_path / "t.lodpack", slab={"elevations_deg": [-3, 0, 25.5], "scale": [0.5, 2, 1]})
    assert table.imposter.slab_table == ((-3.0, 0.0, 25.5), (0.5, 2.0, 1.0)) and table.imposter.slab_scale is None
    plain = _soft_box_pack(tmp_path / "p.lodpack")
    assert plain.imposter.slab_scale == 1.0 and plain.version < (1, 5)


@pytest.mark.parametrize("bad", [0.0, -1.0, 65.0, 1.0 / 65.0, "2", None, 10 ** 400, True, [1.0]])
def test_a_slab_scale_out_of_range_is_one_line_naming_the_file(tmp_path, bad):
    path = tmp_path / "bad.lodpack"
    with pytest.raises(PackFormatError) as err:
        _soft_box_pack(path, slab=bad)
    msg = str(err.value)
    assert "\n" not in msg and str(path) in msg and "slab_scale must be a number in [0.015625, 64] or a table" in msg


@pytest.mark.parametrize("bad, what", [
    ({"elevations_deg": [0, 0], "scale": [1, 2]}, "increasing elevations_deg"),
    ({"elevations_deg": [10, 0], "scale": [1, 2]}, "increasing elevations_deg"),
    ({"elevations_deg": [0, 91], "scale": [1, 2]}, "increasing elevations_deg"),
    ({"elevations_deg": [0, 10], "scale": [1]}, "increasing elevations_deg"),
    ({"elevations_deg": [], "scale": []}, "increasing elevations_deg"),
    ({"elevations_deg": list(range(17)), "scale": [1] * 17}, "1 to 16"),
    ({"scale": [1]}, "increasing elevations_deg"),
    ({"elevations_deg": [0, 10], "scale": [1, 100]}, "scales must be numbers in [0.015625, 64]"),
    ({"elevations_deg": [0, 10], "scale": [1, "2"]}, "scales must be numbers"),
])
def test_a_bad_slab_table_is_one_line_naming_the_file(tmp_path, bad, what):
    path = tmp_path / "bad.lodpack"
    with pytest.raises(PackFormatError) as err:
        _soft_box_pack(path, slab=bad)
    msg = str(err.value)
    assert "\n" not in msg and str(path) in msg and what in msg, msg


def test_a_slab_scale_in_a_pack_labelled_1_4_is_refused(tmp_path, monkeypatch):
    """A file whose header and manifest both say 1.4 but whose imposter holds the 1.5 key (a writer
    that does not know the key's version; ours refuses to write it)."""
    from instlod.runtime import pack_write  # noqa: PLC0415

    path = tmp_path / "s.lodpack"
    monkeypatch.setattr(pack_write, "lowest_version", lambda m, b: ((1, 1), "a pack"))
    with pytest.raises(PackFormatError, match="key 'slab_scale' needs format 1.5") as err:
        lo, hi, c = (-0.5, 0.0, -0.5), (0.5, 1.0, 0.5), (0.0, 0.5, 0.0)
        alpha, depth = box_imposter(lo, hi, c, 0.9, tile=8)
        entry, arrays = imposter_entry(c, 0.9, alpha, depth=depth)
        entry["slab_scale"] = 2.0
        make_pack(path, [box_mesh(lo, hi)], imposter=(entry, arrays), version=(1, 4))
    assert str(path) in str(err.value) and "\n" not in str(err.value)


def _imposter_coverage(pack, dirs, rays=40, seed=3) -> int:
    from instlod.bake.calibrate import _cameras, covered  # noqa: PLC0415

    return covered(pack, len(pack.levels), _cameras(pack.imposter, dirs, rays), slab_scale=pack.imposter.slab_scale,
                   seed=seed)


@needs_native
def test_slab_scale_one_traces_as_a_pack_without_one(tmp_path):
    from instlod.bake.calibrate import directions  # noqa: PLC0415

    dirs = directions((0.0, 25.0), 6)
    a = _imposter_coverage(_soft_box_pack(tmp_path / "a.lodpack"), dirs)
    pack = _soft_box_pack(tmp_path / "b.lodpack")
    pack.imposter.slab_scale = 1.0
    assert _imposter_coverage(pack, dirs) == a > 0


@needs_native
def test_coverage_between_views_grows_with_the_slab_scale_and_not_on_a_view(tmp_path):
    """What the bisection relies on: deeper slabs meet more partly covered texels between views
    (non-decreasing in the scale, and more over the range); from a view's own direction a ray crosses
    one texel column, and the scale changes nothing."""
    from instlod.bake.calibrate import directions  # noqa: PLC0415
    from instlod.runtime.imposter import view_directions  # noqa: PLC0415

    pack = _soft_box_pack(tmp_path / "s.lodpack")
    between = directions((0.0, 25.0, 60.0), 4)
    covs = []
    for s in (1 / 16, 0.25, 1.0, 4.0, 16.0):
        pack.imposter.slab_scale = s
        covs.append(_imposter_coverage(pack, between))
    assert all(b >= a for a, b in zip(covs, covs[1:])) and covs[-1] > 1.05 * covs[0], covs
    on_view = view_directions([10.0], [22.5])
    at = []
    for s in (1 / 16, 16.0):
        pack.imposter.slab_scale = s
        at.append(_imposter_coverage(pack, on_view))
    assert at[0] == at[1] > 0


@needs_native
def test_the_fit_keeps_scale_one_where_the_imposter_already_agrees(tmp_path):
    """An opaque box's imposter covers what the box covers (its only partly covered texels are its
    edges, which no scale moves by half of what is off): the fit keeps 1 everywhere."""
    from instlod.bake.calibrate import TOLERANCE, fit_slab_scale  # noqa: PLC0415

    lo, hi, c = (-0.5, 0.0, -0.5), (0.5, 1.0, 0.5), (0.0, 0.5, 0.0)
    alpha, depth = box_imposter(lo, hi, c, 0.9, tile=64)
    make_pack(tmp_path / "box.lodpack", [box_mesh(lo, hi)], imposter=imposter_entry(c, 0.9, alpha, depth=depth))
    fit = fit_slab_scale(tmp_path / "box.lodpack")
    assert fit.slab_scale == 1.0 and set(fit.scales) == {1.0} and fit.after == fit.before
    assert abs(fit.bias_before) <= TOLERANCE


@needs_native
@pytest.mark.skipif(not (REAL / "pine_tree.glb").exists(), reason="../shared/realassets/pine_tree.glb is missing")
def test_baking_the_conifer_fits_its_slabs_and_it_holds_on_directions_the_fit_never_saw(tmp_path):
    """The alpha-card conifer's imposter covers less than LOD0 between its views; the bake fits a scale
    above 1 and records it; on other directions and alpha draws than the fit's, the calibrated
    imposter is closer to LOD0 than the uncalibrated one, and within 3 %."""
    from instlod.bake.calibrate import _cameras, covered, covered_groups  # noqa: PLC0415
    from instlod.bake.pipeline import BakeSettings, bake_file  # noqa: PLC0415

    out = tmp_path / "pine.lodpack"
    summary = bake_file(REAL / "pine_tree.glb", out, BakeSettings())
    fit = summary["calibration"]
    pack = load_pack(out)
    table = pack.imposter.slab_table  # (covered() below sets the loaded copy's table as it measures)
    assert min(fit["scales"]) >= 1.0 and max(fit["scales"]) > 1.0
    assert pack.imposter.slab_table == (tuple(fit["elevations_deg"]), tuple(fit["scales"]))
    assert abs(fit["bias_after"]) < abs(fit["bias_before"])
    assert all(abs(a) <= abs(b) for a, b in zip(fit["after"], fit["before"]))
    assert "calibrate" in summary["seconds"]
    # Held-out directions: other elevations and azimuths, another seed.
    rng = np.random.default_rng(5)
    el = np.radians(rng.uniform(-2.0, 55.0, 24))
    az = rng.uniform(0.0, 2.0 * np.pi, 24)
    dirs = np.column_stack([np.cos(el) * np.sin(az), np.sin(el), np.cos(el) * np.cos(az)])
    cams = _cameras(pack.imposter, dirs, 40)
    mesh = covered(pack, 0, cams, seed=11)
    calibrated = covered_groups(pack, len(pack.levels), [cams], table=table, seed=11)[0] / mesh - 1
    plain = covered(pack, len(pack.levels), cams, slab_scale=1.0, seed=11) / mesh - 1
    assert abs(calibrated) < abs(plain) and abs(calibrated) <= 0.03, (plain, calibrated)


def test_no_imposter_calibration_bakes_no_slab_scale(tmp_path):
    from instlod.bake.pipeline import BakeSettings, bake_file  # noqa: PLC0415

    root = Path(__file__).resolve().parents[1]
    summary = bake_file(root / "assets" / "tree.glb", tmp_path / "t.lodpack",
                        BakeSettings(imposter_tile_px=32, imposter_calibrate=False))
    assert summary["calibration"] is None and "calibrate" not in summary["seconds"]
    assert "slab_scale" not in load_pack(tmp_path / "t.lodpack").manifest["imposter"]
    assert json.loads(json.dumps(summary))["calibration"] is None


@needs_native
@pytest.mark.parametrize("alpha_value, side, above_one", [(160, 0.76, True), (200, 0.87, False)])
def test_the_fit_finds_the_scale_at_which_the_imposter_covers_what_lod0_covers(tmp_path, alpha_value, side,
                                                                              above_one):
    """A box's imposter whose texels are all partly covered, over a smaller opaque box as LOD0: between
    views it covers 8 % less (alpha 160 over a box of side 0.76) or 2 % more (alpha 200, side 0.87)
    than LOD0.  The fit moves the scale the right way (above / below 1) and brings the difference
    within STOP over its directions; where it was 8 %, it shrinks on other directions and draws too
    (a 2 % difference is within the noise of such a check: not asserted there)."""
    from instlod.bake.calibrate import ELEVATIONS_DEG, STOP, TOLERANCE, _cameras, covered, fit_slab_scale  # noqa: PLC0415

    lo, hi, c = (-0.5, 0.0, -0.5), (0.5, 1.0, 0.5), (0.0, 0.5, 0.0)
    alpha, depth = box_imposter(lo, hi, c, 0.9, tile=32)
    alpha = np.where(alpha > 0, np.uint8(alpha_value), np.uint8(0))
    s = side / 2
    path = tmp_path / "soft.lodpack"
    make_pack(path, [box_mesh((-s, 0.5 - s, -s), (s, 0.5 + s, s))], imposter=imposter_entry(c, 0.9, alpha, depth=depth))
    fit = fit_slab_scale(path)
    assert abs(fit.bias_before) > TOLERANCE and abs(fit.bias_after) <= 2 * STOP
    assert all(abs(a) <= abs(b) for a, b in zip(fit.after, fit.before))
    moved = [s for s in fit.scales if s != 1.0]
    assert moved and (all(s > 1.0 for s in moved) if above_one else any(s < 1.0 for s in moved)), fit.scales
    if not above_one:
        return
    from instlod.bake.calibrate import covered_groups  # noqa: PLC0415

    pack = load_pack(path)
    table = (tuple(ELEVATIONS_DEG), tuple(fit.scales))
    rng = np.random.default_rng(2)
    el = np.radians(rng.uniform(-5.0, 65.0, 20))
    az = rng.uniform(0.0, 2.0 * np.pi, 20)
    cams = _cameras(pack.imposter, np.column_stack([np.cos(el) * np.sin(az), np.sin(el), np.cos(el) * np.cos(az)]), 40)
    mesh = covered(pack, 0, cams, seed=23)
    fitted = abs(covered_groups(pack, 1, [cams], table=table, seed=23)[0] / mesh - 1)
    plain = abs(covered(pack, 1, cams, slab_scale=1.0, seed=23) / mesh - 1)
    assert fitted < plain, (plain, fitted)


@needs_native
def test_a_bake_records_the_scale_it_fitted_and_no_key_for_one(tmp_path):
    """The bundled tree at 32-texel tiles: the pack holds the fit's slab scale (and is 1.5) exactly when
    it is not 1, its alpha scale (and is 1.6) exactly when the fit made one; the summary's calibration
    is the fit, its stage timed."""
    from instlod.bake.pipeline import BakeSettings, bake_file  # noqa: PLC0415

    root = Path(__file__).resolve().parents[1]
    summary = bake_file(root / "assets" / "tree.glb", tmp_path / "t.lodpack", BakeSettings(imposter_tile_px=32))
    fit = summary["calibration"]
    pack = load_pack(tmp_path / "t.lodpack")
    assert fit is not None and fit["evaluations"] >= 1 and summary["seconds"]["calibrate"] > 0
    assert pack.manifest["imposter"].get("slab_scale", 1.0) == fit["slab_scale"]
    assert ("slab_scale" in pack.manifest["imposter"]) == (fit["slab_scale"] != 1.0)
    assert pack.manifest["imposter"].get("alpha_scale") == fit["alpha_scale"]
    assert pack.version == ((1, 6) if fit["alpha_scale"] is not None else (1, 5) if fit["slab_scale"] != 1.0
                            else (1, 4))


@needs_native
def test_a_ray_takes_the_slabs_of_its_elevations_knot_and_between_two_a_mixture(tmp_path):
    """A table of two knots, 0 degrees at scale 1/16 and 30 at 16: from 0 (and below) the imposter is
    the uniform 1/16 one ray for ray, from 30 (and above) the uniform 16 one, and from 15 its coverage
    lies strictly between theirs (each ray takes one knot's slabs, with the probability that
    interpolates them in the sine of its elevation)."""
    from instlod.bake.calibrate import _cameras, covered_groups, directions  # noqa: PLC0415

    pack = _soft_box_pack(tmp_path / "s.lodpack", alpha_value=160)
    table = ((0.0, 30.0), (1 / 16, 16.0))
    at = {e: [_cameras(pack.imposter, directions((e,), 8), 40)] for e in (-5.0, 0.0, 15.0, 30.0, 50.0)}

    def cov(e, t):
        return covered_groups(pack, 1, at[e], table=t, seed=4)[0]

    thin, thick = ((0.0,), (1 / 16,)), ((0.0,), (16.0,))
    for e in (-5.0, 0.0):
        assert cov(e, table) == cov(e, thin)
    for e in (30.0, 50.0):
        assert cov(e, table) == cov(e, thick)
    lo, hi = cov(15.0, thin), cov(15.0, thick)
    assert lo < cov(15.0, table) < hi, (lo, cov(15.0, table), hi)


def test_a_knot_the_range_cannot_fix_takes_its_end_only_where_that_is_much_or_measurably_closer():
    from instlod.bake.calibrate import TOLERANCE, take_range_end  # noqa: PLC0415

    assert TOLERANCE == 0.01
    # the tower's 40-texel scene-aware atlas at exactly 0 degrees: +18.9 % at scale 1, +13.0 % at 1/16
    assert take_range_end(0.189, 0.130) and take_range_end(-0.05, -0.035)
    assert take_range_end(0.098, 0.022) and take_range_end(0.0116, 0.0058)  # halved
    assert not take_range_end(0.052, 0.045) and not take_range_end(-0.03, -0.02)  # within a knot's noise
    assert not take_range_end(0.03, 0.0201) and not take_range_end(0.0116, 0.0059)


# ----------------------------------------------------------------------------------------------
# The alpha scale (format 1.6): partly covered texels' alpha by the ray's elevation
# ----------------------------------------------------------------------------------------------

def _alpha_pack(path: Path, alpha, slab=_ABSENT, alpha_value: int = 90, version=None):
    lo, hi, c = (-0.5, 0.0, -0.5), (0.5, 1.0, 0.5), (0.0, 0.5, 0.0)
    a, depth = box_imposter(lo, hi, c, 0.9, tile=16)
    a = np.where(a > 0, np.uint8(alpha_value), np.uint8(0))
    entry, arrays = imposter_entry(c, 0.9, a, depth=depth)
    if slab is not _ABSENT:
        entry["slab_scale"] = slab
    entry["alpha_scale"] = alpha
    return make_pack(path, [box_mesh(lo, hi)], imposter=(entry, arrays), **({} if version is None else
                                                                            {"version": version}))


def test_alpha_scale_is_read_by_the_slab_tables_knots_and_makes_the_pack_1_6(tmp_path):
    one = _alpha_pack(tmp_path / "a.lodpack", 0.5)
    assert one.imposter.alpha_scales == (0.5,) and one.imposter.slab_table == ((0.0,), (1.0,)) and one.version == (1, 6)
    assert lowest_version(one.manifest, one.manifest["blobs"]) == ((1, 6), "imposter key 'alpha_scale'")
    slabs = {"elevations_deg": [-3, 0, 25.5], "scale": [0.5, 2, 1]}
    both = _alpha_pack(tmp_path / "b.lodpack", {"elevations_deg": [-3, 0, 25.5], "scale": [1, 0.8, 1]}, slab=slabs)
    assert both.imposter.slab_table == ((-3.0, 0.0, 25.5), (0.5, 2.0, 1.0))
    assert both.imposter.alpha_scales == (1.0, 0.8, 1.0)
    number = _alpha_pack(tmp_path / "c.lodpack", 2.0, slab=slabs)  # a number: every knot of the slab table
    assert number.imposter.alpha_scales == (2.0, 2.0, 2.0)
    # beside a single slab scale, the alpha table's knots carry it
    table = _alpha_pack(tmp_path / "d.lodpack", {"elevations_deg": [0, 30], "scale": [0.9, 1.1]}, slab=0.25)
    assert table.imposter.slab_table == ((0.0, 30.0), (0.25, 0.25)) and table.imposter.alpha_scales == (0.9, 1.1)
    assert _soft_box_pack(tmp_path / "p.lodpack").imposter.alpha_scales is None


@pytest.mark.parametrize("bad, slab, what", [
    (0.0, _ABSENT, "alpha_scale must be a number in [0.0625, 16] or a table"),
    (17.0, _ABSENT, "alpha_scale must be a number in [0.0625, 16] or a table"),
    ("1", _ABSENT, "alpha_scale must be a number"),
    (True, _ABSENT, "alpha_scale must be a number"),
    ({"elevations_deg": [0, 10], "scale": [1, 1]}, {"elevations_deg": [0, 20], "scale": [1, 1]},
     "must list the slab_scale table's elevations_deg"),
    ({"elevations_deg": [0, 10], "scale": [1]}, _ABSENT, "must list the slab_scale table's elevations_deg"),
    ({"elevations_deg": [10, 0], "scale": [1, 1]}, _ABSENT, "must list the slab_scale table's elevations_deg"),
    ({"elevations_deg": [0, 10], "scale": [1, 0.01]}, _ABSENT, "alpha_scale table scales must be numbers in [0.0625, 16]"),
    ({"elevations_deg": [0, 10], "scale": [1, 17]}, _ABSENT, "alpha_scale table scales must be numbers in [0.0625, 16]"),
])
def test_a_bad_alpha_scale_is_one_line_naming_the_file(tmp_path, bad, slab, what):
    path = tmp_path / "bad.lodpack"
    with pytest.raises(PackFormatError) as err:
        _alpha_pack(path, bad, slab=slab)
    msg = str(err.value)
    assert "\n" not in msg and str(path) in msg and what in msg, msg


def test_an_alpha_scale_in_a_pack_labelled_1_5_is_refused(tmp_path, monkeypatch):
    from instlod.runtime import pack_write  # noqa: PLC0415

    path = tmp_path / "a.lodpack"
    monkeypatch.setattr(pack_write, "lowest_version", lambda m, b: ((1, 1), "a pack"))
    with pytest.raises(PackFormatError, match=r"key 'alpha_scale' needs format 1\.6") as err:
        _alpha_pack(path, 0.5, slab=2.0, version=(1, 5))
    assert str(path) in str(err.value) and "\n" not in str(err.value)


def _on_view_coverage(pack, seed=3) -> int:
    from instlod.bake.calibrate import _cameras, covered_groups  # noqa: PLC0415
    from instlod.runtime.imposter import view_directions  # noqa: PLC0415

    cams = _cameras(pack.imposter, view_directions([10.0], [22.5, 67.5]), 40)
    return covered_groups(pack, len(pack.levels), [cams], table=pack.imposter.slab_table, seed=seed,
                          alphas=pack.imposter.alpha_scales)[0]


@needs_native
def test_an_alpha_scale_multiplies_partly_covered_texels_alpha_ray_for_ray(tmp_path):
    """From a view's own direction a ray crosses one texel column and is covered with that texel's
    alpha: texels of alpha 90 scaled by 2 cover exactly what texels of alpha 180 cover, with the same
    draws; a scale of 1 traces as no scale; opaque texels stay opaque at any scale."""
    half = _alpha_pack(tmp_path / "h.lodpack", 2.0, alpha_value=90)
    full = _alpha_pack(tmp_path / "f.lodpack", 1.0, alpha_value=180)
    plain = _soft_box_pack(tmp_path / "p.lodpack", alpha_value=180)
    assert _on_view_coverage(half) == _on_view_coverage(full) == _on_view_coverage(plain) > 0
    opaque = _alpha_pack(tmp_path / "o.lodpack", 1.0 / 16.0, alpha_value=255)
    solid = _soft_box_pack(tmp_path / "s.lodpack", alpha_value=255)
    assert _on_view_coverage(opaque) == _on_view_coverage(solid) > 0
    quarter = _alpha_pack(tmp_path / "q.lodpack", 0.25, alpha_value=180)
    assert _on_view_coverage(quarter) < 0.4 * _on_view_coverage(plain)


@needs_native
def test_a_ray_takes_the_alpha_scale_of_its_elevations_knot(tmp_path):
    """Knots 0 degrees at alpha x0.5 and 30 at x1: from 0 and below the imposter covers what a uniform
    x0.5 one does ray for ray, from 30 and above what an unscaled one does."""
    from instlod.bake.calibrate import _cameras, covered_groups, directions  # noqa: PLC0415

    pack = _soft_box_pack(tmp_path / "s.lodpack", alpha_value=160)
    knots = ((0.0, 30.0), (1.0, 1.0))
    at = {e: [_cameras(pack.imposter, directions((e,), 8), 40)] for e in (-5.0, 0.0, 30.0, 50.0)}

    def cov(e, alphas):
        return covered_groups(pack, 1, at[e], table=knots, alphas=alphas, seed=4)[0]

    for e in (-5.0, 0.0):
        assert cov(e, (0.5, 1.0)) == cov(e, (0.5, 0.5)) < cov(e, None)
    for e in (30.0, 50.0):
        assert cov(e, (0.5, 1.0)) == cov(e, None) > cov(e, (0.5, 0.5))


@needs_native
def test_groups_measured_alone_see_the_rays_they_see_among_all(tmp_path):
    """The fit measures only the knots still open; each group's draws are those of its place in the
    whole list (``ordinals``), so a knot measured alone counts what it counts among all."""
    from instlod.bake.calibrate import _cameras, covered_groups, directions  # noqa: PLC0415

    pack = _soft_box_pack(tmp_path / "s.lodpack", alpha_value=160)
    groups = [_cameras(pack.imposter, directions((e,), 4), 24) for e in (0.0, 15.0, 40.0)]
    whole = covered_groups(pack, 1, groups, seed=9)
    assert [covered_groups(pack, 1, [groups[q]], seed=9, ordinals=[q])[0] for q in range(3)] == whole
    assert covered_groups(pack, 1, [groups[2]], seed=9)[0] != whole[2]  # (its draws differ at place 0)


@needs_native
@pytest.mark.parametrize("alpha_value, fixed", [(128, True), (64, False)])
def test_where_the_slabs_cannot_fix_a_knot_the_fit_scales_its_alpha_within_its_range(tmp_path, alpha_value, fixed):
    """An imposter of a unit box every texel of which is partly covered over LOD0 a box of side 0.9:
    at alpha 128 it covers ~37 % less than LOD0 from every direction and the deepest slabs take back
    only ~7 points of it; an alpha scale of ~1.5 (in ALPHA_RANGE) brings every knot within STOP, and
    the fit finds it.  At alpha 64 (~69 % less) no scale in the range does (it would take ~3), and the
    fit keeps 1 everywhere (never the range's end: what is off is more than the partly covered
    texels' share)."""
    from instlod.bake.calibrate import ALPHA_RANGE, STOP, fit_slab_scale  # noqa: PLC0415

    lo, hi, c = (-0.5, 0.0, -0.5), (0.5, 1.0, 0.5), (0.0, 0.5, 0.0)
    alpha, depth = box_imposter(lo, hi, c, 0.9, tile=32)
    alpha = np.where(alpha > 0, np.uint8(alpha_value), np.uint8(0))
    path = tmp_path / "soft.lodpack"
    make_pack(path, [box_mesh((-0.45, 0.05, -0.45), (0.45, 0.95, 0.45))],
              imposter=imposter_entry(c, 0.9, alpha, depth=depth))
    fit = fit_slab_scale(path)
    assert all(b < -0.3 for b in fit.before) and all(b < -0.25 for b in fit.after_slabs), fit
    assert set(fit.scales) == {16.0}  # the slabs' range's end, taken: measurably closer
    if fixed:
        assert fit.alpha_scale is not None and all(1.2 < a < ALPHA_RANGE[1] for a in fit.alphas), fit.alphas
        assert all(abs(a) <= 2 * STOP for a in fit.after) and abs(fit.bias_after) <= 2 * STOP, fit.after
        pack = make_pack(tmp_path / "rec.lodpack", [box_mesh((-0.45, 0.05, -0.45), (0.45, 0.95, 0.45))],
                         imposter=_with(imposter_entry(c, 0.9, alpha, depth=depth), fit))
        assert pack.imposter.alpha_scales == tuple(fit.alphas) and pack.version == (1, 6)
    else:
        assert fit.alpha_scale is None and set(fit.alphas) == {1.0} and fit.after == fit.after_slabs
    assert fit.to_json()["alphas"] == list(fit.alphas)


def _with(imposter, fit):
    entry, arrays = imposter
    return {**entry, "slab_scale": fit.slab_scale, "alpha_scale": fit.alpha_scale}, arrays


def test_info_shows_the_slab_and_alpha_scales_by_knot(tmp_path):
    from click.testing import CliRunner  # noqa: PLC0415

    from instlod.cli.main import main  # noqa: PLC0415

    slabs = {"elevations_deg": [-3, 0, 25.5], "scale": [0.5, 2, 1]}
    _alpha_pack(tmp_path / "a.lodpack", {"elevations_deg": [-3, 0, 25.5], "scale": [1, 0.875, 1]}, slab=slabs)
    r = CliRunner().invoke(main, ["info", str(tmp_path / "a.lodpack")])
    assert r.exit_code == 0, r.output
    line = next(x for x in r.output.splitlines() if x.startswith("imposter:"))
    assert "slab_scale 0.5@-3deg 2@0deg 1@25.5deg" in line and "alpha_scale 1@-3deg 0.875@0deg 1@25.5deg" in line


def test_the_fits_rules_on_a_model_of_coverage(monkeypatch):
    """fit_slab_scale against a model of coverage (no tracing: ``covered_groups`` replaced), 1,000 rays
    a knot on LOD0 and (1 + d) (1 + 0.02 log2 s) a imposter rays at slab scale s and alpha scale a, d
    per knot: within 1 % keeps 1 and 1; 5 % / -4 % bisected by the slabs alone; 10 % takes the slabs'
    end (1/16: +1.2 % left, more than the alpha stage's 1 %: an alpha scale of 1/1.012); 15 % takes
    the end and an alpha scale of 1/1.058; -60 % takes the end (16) and no alpha scale (it would take
    2.3, beyond 0.5 .. 2)."""
    from types import SimpleNamespace  # noqa: PLC0415

    from instlod.bake import calibrate  # noqa: PLC0415
    from instlod.runtime import native, pack  # noqa: PLC0415

    d = [0.005, 0.05, 0.10, 0.15, -0.60, -0.04, 0.0]

    def model(_pack, level, groups, *, table=None, threads=2, seed=0, alphas=None, ordinals=None):
        knots = list(groups)  # each group is its knot's number (the _cameras below)
        if level == 0:
            return [1000.0 for _ in knots]
        scales, al = table[1], alphas or (1.0,) * len(table[1])
        return [1000.0 * (1 + d[q]) * (1 + 0.02 * math.log2(scales[q])) * al[q] for q in knots]

    imp = SimpleNamespace(center=(0.0, 0.0, 0.0), half_extent=1.0)
    monkeypatch.setattr(native, "available", lambda: (True, ""))
    monkeypatch.setattr(pack, "load_pack", lambda p: SimpleNamespace(imposter=imp, levels=[SimpleNamespace(held=True)]))
    groups = iter(range(7))  # each knot's "cameras": its number
    monkeypatch.setattr(calibrate, "_cameras", lambda imp, dirs, rays: next(groups))
    monkeypatch.setattr(calibrate, "covered_groups", model)
    fit = calibrate.fit_slab_scale("model.lodpack")
    s, a = fit.scales, fit.alphas
    assert s[0] == s[6] == 1.0 and a[0] == a[6] == 1.0 and fit.before[0] == pytest.approx(0.005)
    assert s[1] < 1.0 < s[5] and abs(fit.after_slabs[1]) <= calibrate.STOP and abs(fit.after_slabs[5]) <= calibrate.STOP
    assert a[1] == a[5] == 1.0
    assert s[2] == s[3] == calibrate.SLAB_RANGE[0] and s[4] == calibrate.SLAB_RANGE[1]
    assert fit.after_slabs[2] == pytest.approx(1.10 * 0.92 - 1) and a[2] == pytest.approx(1 / (1.10 * 0.92), abs=0.01)
    assert abs(fit.after[2]) <= calibrate.STOP
    assert fit.after_slabs[3] == pytest.approx(1.15 * 0.92 - 1) and a[3] == pytest.approx(1 / (1.15 * 0.92), abs=0.01)
    assert abs(fit.after[3]) <= calibrate.STOP
    assert a[4] == 1.0 and fit.after[4] == fit.after_slabs[4] == pytest.approx(0.4 * 1.08 - 1)
    assert fit.alpha_scale == {"elevations_deg": list(calibrate.ELEVATIONS_DEG), "scale": list(a)}


def test_a_scene_aware_fit_measures_only_the_knots_its_scenes_rays_take(monkeypatch):
    """With the plan's elevations (-0.9 .. 2.3 degrees: knots -3, 0 and 3), the fit traces those knots'
    rays alone (LOD0's and the imposter's, with the draws they have among all seven), fits them as the
    full fit does, and keeps 1 at the others."""
    from types import SimpleNamespace  # noqa: PLC0415

    from instlod.bake import calibrate  # noqa: PLC0415
    from instlod.runtime import native, pack  # noqa: PLC0415

    d = [0.04, 0.15, 0.05, 0.3, -0.3, 0.2, 0.2]
    asked = []

    def model(_pack, level, groups, *, table=None, threads=2, seed=0, alphas=None, ordinals=None):
        asked.append(list(ordinals))
        assert list(groups) == list(ordinals)  # each group is its knot (the _cameras below)
        if level == 0:
            return [1000.0 for _ in groups]
        al = alphas or (1.0,) * len(table[1])
        return [1000.0 * (1 + d[q]) * (1 + 0.02 * math.log2(table[1][q])) * al[q] for q in groups]

    monkeypatch.setattr(native, "available", lambda: (True, ""))
    monkeypatch.setattr(pack, "load_pack", lambda p: SimpleNamespace(imposter=SimpleNamespace(center=(0, 0, 0),
                                                                                              half_extent=1.0),
                                                                     levels=[SimpleNamespace(held=True)]))
    knot_of = {round(e): q for q, e in enumerate(calibrate.ELEVATIONS_DEG)}  # a knot's "cameras": its number
    monkeypatch.setattr(calibrate, "_cameras", lambda imp, dirs, rays: knot_of[round(math.degrees(math.asin(dirs[0][1])))])
    monkeypatch.setattr(calibrate, "covered_groups", model)
    fit = calibrate.fit_slab_scale("model.lodpack", elevation_range_deg=(-0.9, 2.3))
    assert all(set(a) <= {0, 1, 2} for a in asked) and asked[0] == [0, 1, 2]
    assert fit.knots_fitted == (-3.0, 0.0, 3.0) and fit.to_json()["knots_fitted_deg"] == [-3.0, 0.0, 3.0]
    assert fit.scales[3:] == (1.0,) * 4 and fit.alphas[3:] == (1.0,) * 4 and fit.before[3:] == (0.0,) * 4
    assert all(s < 1.0 for s in fit.scales[:3]) and all(abs(a) <= calibrate.STOP for a in fit.after[:3])
    whole = calibrate.fit_slab_scale("model.lodpack")
    assert whole.scales[:3] == fit.scales[:3] and whole.alphas[:3] == fit.alphas[:3]
    assert whole.knots_fitted == calibrate.ELEVATIONS_DEG and whole.scales[3] != 1.0
