"""Partial packs at run time: a level the pack does not hold is drawn as the nearest finer level it holds
(else the nearest coarser), counted in ``plan_misses``, warned about once per pack; selection (and its
hysteresis) is exactly a full pack's; no array of a level no instance draws is ever read.  Every
tracer: the compiled one and the embreex arrangements."""
from __future__ import annotations

import warnings

import numpy as np
import pytest

from packs import box_pack

from instlod.runtime import native
from instlod.runtime.camera import Camera
from instlod.runtime.errors import LevelNotHeldError, PlanMissWarning
from instlod.runtime.lod import LodSettings
from instlod.runtime.scene import Scene

ARRANGEMENTS = (["native"] if native.available()[0] else []) + ["combined", "flat", "instanced"]
ERRORS = [0.0, 0.01, 0.1]
BOUNDS = {"center": [0.0, 0.5, 0.0], "radius": 1.0, "min": [-0.5, 0.0, -0.5], "max": [0.5, 1.0, 0.5]}
LOD = LodSettings(error_px=1.0, imposter_px=16.0, hysteresis=0.1)
H = 1000  # with fov 90: k = 500; LOD1 from d = 6, LOD2 from 51, the imposter beyond 62.5 (test_plan.py)


def pack(tmp_path, held, name="p.lodpack"):
    return box_pack(tmp_path / name, n_levels=3, errors=ERRORS, imposter=True, held=held, bounds=BOUNDS)


def camera_at(d: float) -> Camera:
    """A camera d from the sphere centre (0, 0, 0.5) of an instance at the origin (+Z up), looking at it."""
    return Camera.look_at([0.0, -d, 0.5], [0.0, 0.0, 0.5], [0, 0, 1], width=H, height=H, fov_y_deg=90)


def scene_of(p, arrangement, n=1):
    sc = Scene(up="+Z", arrangement=arrangement)
    sc.add_group(p, np.column_stack([np.arange(n) * 0.001, np.zeros(n), np.zeros(n)]))
    return sc


def level_blobs_read(p) -> set:
    return {name for name in p._reader._cache if name.startswith("levels/")}


@pytest.mark.parametrize("arrangement", ARRANGEMENTS)
def test_a_far_only_frame_of_an_imposter_only_pack_reads_no_level(tmp_path, arrangement):
    p = pack(tmp_path, held=[])
    sc = scene_of(p, arrangement)
    frame = sc.render(camera_at(3000.0), lod=LOD)
    st = sc.stats()
    assert st["instances_per_level"] == [0, 0, 0, 1] and st["plan_misses"] == 0
    assert level_blobs_read(p) == set() and not any(lv.loaded for lv in p.levels)
    assert frame.coverage.shape == (H, H)


@pytest.mark.parametrize("arrangement", ARRANGEMENTS)
def test_a_level_not_held_is_drawn_as_the_nearest_finer_held_one_and_counted(tmp_path, arrangement):
    p = pack(tmp_path, held=[0, 2])
    sc = scene_of(p, arrangement, n=3)
    with pytest.warns(PlanMissWarning, match=r"p.lodpack: a partial pack \(baked for scene.json, holding LOD0, "
                                             r"LOD2 and the imposter\) was asked for LOD1 by 3 instances"):
        sc.update(camera_at(30.0), LOD)  # selects LOD1, which the pack does not hold: LOD0 is drawn
    g = sc.groups[0]
    assert g.selected.tolist() == [1, 1, 1] and g.level.tolist() == [0, 0, 0]
    st = sc.stats()
    assert st["plan_misses"] == 3 and st["instances_per_level"] == [3, 0, 0, 0]
    assert level_blobs_read(p) <= {"levels/0/positions", "levels/0/indices"}
    hits = sc.trace(np.array([[0.0, -30.0, 0.5]]), np.array([[0.0, 1.0, 0.0]]))
    assert hits.level.tolist() == [0] and hits.instance[0] >= 0
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # once per pack: no second warning
        sc.update(camera_at(40.0), LOD)
    assert sc.stats()["plan_misses"] == 3
    sc.update(camera_at(3000.0), LOD)  # the imposter: held, no miss any more
    assert sc.stats()["plan_misses"] == 0 and g.level.tolist() == [3, 3, 3]


@pytest.mark.parametrize("arrangement", ARRANGEMENTS)
def test_with_nothing_finer_held_the_nearest_coarser_level_is_drawn(tmp_path, arrangement):
    p = pack(tmp_path, held=[2])
    sc = scene_of(p, arrangement)
    with pytest.warns(PlanMissWarning, match="was asked for LOD0 by 1 instances"):
        sc.update(camera_at(3.0), LOD)
    assert sc.groups[0].selected.tolist() == [0] and sc.groups[0].level.tolist() == [2]
    assert level_blobs_read(p) <= {"levels/2/positions", "levels/2/indices"}


def test_without_a_mesh_level_the_imposter_is_drawn(tmp_path):
    p = pack(tmp_path, held=[])
    sc = scene_of(p, "combined")
    with pytest.warns(PlanMissWarning, match="holding the imposter only"):
        sc.update(camera_at(3.0), LOD)
    assert sc.groups[0].level.tolist() == [3] and sc.stats()["plan_misses"] == 1


def test_a_trace_before_any_update_draws_what_the_pack_holds(tmp_path):
    p = pack(tmp_path, held=[1])
    sc = scene_of(p, "combined")
    with pytest.warns(PlanMissWarning, match="asked for LOD0"):
        hits = sc.trace(np.array([[0.0, -5.0, 0.5]]), np.array([[0.0, 1.0, 0.0]]))
    assert hits.level.tolist() == [1]


@pytest.mark.parametrize("arrangement", ARRANGEMENTS[:1])
def test_selection_and_its_hysteresis_are_the_full_packs(tmp_path, arrangement):
    """Along the same camera moves, a partial pack selects exactly what the full pack selects (its
    hysteresis runs on the selected level, not on the one drawn), and draws the mapped level."""
    full = scene_of(pack(tmp_path, held=None, name="full.lodpack"), arrangement)
    part = scene_of(pack(tmp_path, held=[1], name="part.lodpack"), arrangement)
    # 5.9: LOD0; 6.3: inside LOD0's band (kept); 6.7: LOD1; 5.7: inside LOD1's band (kept); 5.4: LOD0
    for d in (5.9, 6.3, 6.7, 5.7, 5.4, 50.0, 52.0, 47.0, 63.0, 60.0, 55.0):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", PlanMissWarning)
            full.update(camera_at(d), LOD, force=True)
            part.update(camera_at(d), LOD, force=True)
        fs, ps = full.groups[0].selected, part.groups[0].selected
        assert fs.tolist() == ps.tolist(), d
        assert part.groups[0].level.tolist() == [1 if int(ps[0]) < 3 else 3], d
    assert [int(x) for x in full.groups[0].level] == [int(x) for x in full.groups[0].selected]


def test_the_arrays_of_a_level_not_held_are_refused_in_one_line(tmp_path):
    p = pack(tmp_path, held=[1])
    assert [lv.held for lv in p.levels] == [False, True, False] and p.held_levels == [1]
    with pytest.raises(LevelNotHeldError, match=r"p.lodpack: level 2 is not held by this partial pack \(baked for "
                                                r"scene.json, holds LOD1 and the imposter\)$"):
        p.levels[2].indices
    assert p.levels[2].triangles == 12 and p.levels[2].error_max == 0.1  # counts and error are there
    assert p.info()["partial"]["levels_held"] == [1] and p.levels[0].loaded is False


def test_a_full_pack_has_no_misses_and_no_partial(tmp_path):
    p = pack(tmp_path, held=None)
    assert p.partial is None and p.held_levels == [0, 1, 2] and p.info()["partial"] is None
    sc = scene_of(p, "combined")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sc.update(camera_at(3.0), LOD)
    assert sc.stats()["plan_misses"] == 0


def test_an_imposter_entry_with_a_bad_rendered_tile_is_refused_in_one_line(tmp_path):
    import json  # noqa: PLC0415

    from packs import imposter_entry, make_pack, box_mesh  # noqa: PLC0415

    from instlod.runtime.errors import PackFormatError  # noqa: PLC0415

    for bad in (4, 8.0, "128", 10_000):
        entry, arrays = imposter_entry((0.0, 0.5, 0.0), 0.9, np.full((8, 8), 255, np.uint8))
        entry["rendered_tile"] = bad
        with pytest.raises(PackFormatError, match=r"r.lodpack: imposter: rendered_tile must be an integer in "
                                                  rf"\[8, 8192\], not {json.dumps(bad)}$".replace('"', "'")):
            make_pack(tmp_path / "r.lodpack", [box_mesh()], imposter=(entry, arrays)).imposter  # checked at open
    entry["rendered_tile"] = 128
    assert make_pack(tmp_path / "ok.lodpack", [box_mesh()], imposter=(entry, arrays)).imposter.tile == 8
