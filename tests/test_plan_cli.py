"""``instlod plan`` and ``instlod bake --for-scene``: the documents, partial packs read back, batches
into the scene's own pack paths with the plan in the cache key, the bundled tower's two scenes, and
bad input (one line naming the file and the key, exit 4, nothing written)."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from meshes import uv_sphere, write_obj
from packs import box_scene_file

from instlod.cli.main import main
from instlod.runtime import load_pack
from instlod.runtime.scenefile import read_scene_file

ROOT = Path(__file__).resolve().parents[1]
FAST = ["--error-samples", "2000"]


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def error_line(r) -> str:
    assert "Traceback" not in r.output, r.output
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    return lines[0]


def edit(scene: Path, fn) -> Path:
    doc = json.loads(scene.read_text())
    fn(doc)
    scene.write_text(json.dumps(doc))
    return scene


@pytest.fixture
def box_scene(tmp_path) -> Path:
    return box_scene_file(tmp_path)


# ----------------------------------------------------------------------------------------------
# instlod plan
# ----------------------------------------------------------------------------------------------

def test_plan_json_is_a_document_with_one_record_per_pack(box_scene):
    edit(box_scene, lambda d: d.update(camera_path={"positions": [[-6, -6, 4], [10, -6, 4]]},
                                       camera_region={"min": [-20, -20, 1], "max": [-10, -10, 5]}))
    r = run("plan", box_scene, "--json")
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    assert doc["schema_version"] == 1 and doc["scene"] == str(box_scene)
    assert doc["cameras"]["camera_path_points"] == 2 and doc["cameras"]["camera_region"]["min"] == [-20, -20, 1]
    (p,) = doc["packs"]
    assert p["name"] == "box" and p["instances"] == 27 and p["n_levels"] == 2
    for key in ("distance_min_world", "distance_max_world", "levels_selectable", "instances_per_level",
                "imposter_selectable", "imposter_px_max", "atlas_tile_px", "levels_held", "bytes_now",
                "bytes_scene_aware", "bytes_saved", "bake_seconds_saved_estimate", "partial", "levels"):
        assert key in p, key
    assert len(p["instances_per_level"]) == 3 and p["bytes_now"] == (box_scene.parent / "box.lodpack").stat().st_size
    assert all({"held", "selectable"} <= set(lv) for lv in p["levels"])


def test_plan_prints_a_table_by_default(box_scene):
    r = run("plan", box_scene)
    assert r.exit_code == 0, r.output
    head = r.stdout.splitlines()[1].split()
    assert head[:4] == ["pack", "instances", "nearest", "farthest"]
    assert r.stdout.splitlines()[2].split()[:2] == ["box", "27"]


BAD = {
    "region_zero": (lambda d: d.update(camera_region={"min": [0, 0, 0], "max": [5, 5, 0]}),
                    "camera_region: a region of zero or negative size (max 0 <= min 0 on axis z); "
                    "max must exceed min on every axis"),
    "region_negative": (lambda d: d.update(camera_region={"min": [0, 0, 0], "max": [-1, 5, 5]}),
                        "camera_region: a region of zero or negative size (max -1 <= min 0 on axis x)"),
    "region_no_max": (lambda d: d.update(camera_region={"min": [0, 0, 0]}), "camera_region.max is missing"),
    "path_nan": (lambda d: d.update(camera_path={"positions": [[0, 0, 1], [0, float("nan"), 1]]}),
                 "camera_path.positions[1] must be a finite number, not nan"),
    "path_one_point": (lambda d: d.update(camera_path={"positions": [[0, 0, 1]]}),
                       "camera_path.positions must be a list of at least 2 points [x, y, z]"),
    "path_unknown_key": (lambda d: d.update(camera_path={"points": []}), "camera_path: unknown key 'points'"),
    "pack_missing": (lambda d: d.update(packs={"box": "gone.lodpack"}), "packs.box: "),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_scene_input_is_one_line_naming_the_file_and_the_key_exit_4(box_scene, case):
    fn, words = BAD[case]
    edit(box_scene, fn)
    for args in (("plan", box_scene), ("plan", box_scene, "--json")):
        r = run(*args)
        assert r.exit_code == 4, r.output
        line = error_line(r)
        assert line.startswith(f"instlod: error: {box_scene}: ") and words in line, line


def test_a_path_file_with_nan_names_the_point(box_scene):
    np.save(box_scene.parent / "path.npy", np.array([[0.0, 0, 1], [1, 1, 1], [np.nan, 0, 1]]))
    edit(box_scene, lambda d: d.update(camera_path={"positions_file": "path.npy"}))
    r = run("plan", box_scene)
    assert r.exit_code == 4
    assert error_line(r) == (f"instlod: error: {box_scene}: camera_path.positions_file: point 2 is not finite "
                             f"([nan, 0.0, 1.0])")


def test_an_unreadable_pack_is_one_line_naming_the_key(box_scene):
    (box_scene.parent / "box.lodpack").write_bytes(b"LODPACK\x00 truncated")
    r = run("plan", box_scene)
    assert r.exit_code == 4
    line = error_line(r)
    assert line.startswith(f"instlod: error: {box_scene}: packs.box: {box_scene.parent / 'box.lodpack'}: "), line


# ----------------------------------------------------------------------------------------------
# instlod bake --for-scene
# ----------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def sphere_src(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("src")
    v, f = uv_sphere(24, 48, radius=1.0)
    return write_obj(d / "ball.obj", v, f)


def ball_scene(folder: Path, *, camera_y: float, region=None, pack="ball.lodpack") -> Path:
    """Nine balls on a line along +Y from y = 0, a camera at ``camera_y`` on the -Y axis looking at them."""
    folder.mkdir(parents=True, exist_ok=True)
    doc = {"up": "+Z", "packs": {"ball": pack},
           "instances": [{"pack": "ball", "positions": [[0.0, 3.0 * i, 0.0] for i in range(9)], "yaw_deg": 10.0}],
           "camera": {"position": [0.0, camera_y, 0.0], "look_at": [0.0, 10.0, 0.0], "width": 320, "height": 180},
           "lod": {"mode": "error", "error_px": 1.0, "imposter_px": 16, "hysteresis": 0.1}}
    if region is not None:
        doc["camera_region"] = {"min": region[0], "max": region[1]}
    (folder / "scene.json").write_text(json.dumps(doc))
    return folder / "scene.json"


def test_a_scene_aware_bake_holds_what_the_plan_selects_and_records_for_what(sphere_src, tmp_path):
    scene = ball_scene(tmp_path / "s", camera_y=-3000.0)
    out = tmp_path / "s" / "ball.lodpack"
    r = run("bake", sphere_src, "-o", out, "--for-scene", scene, *FAST, "--json")
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    assert doc["plan"]["levels_selectable"] == [] and doc["plan"]["imposter_selectable"]
    assert doc["partial"]["levels_held"] == [] and doc["partial"]["scene"] == "scene.json"
    assert doc["partial"]["scene_sha256"] == read_scene_file(scene, open_packs=False).sha256
    p = load_pack(out)
    # 1.3 (partial), 1.5 where the bake calibrated the imposter's slabs, 1.6 where its alpha too
    assert p.version == ((1, 6) if p.imposter.alpha_scales is not None else
                         (1, 5) if p.imposter.slab_table != ((0.0,), (1.0,)) else (1, 3))
    assert p.held_levels == [] and p.imposter.tile == 40
    # calibrated only at the knots the scene's rays take (the compiled tracer fits; without it, no fit)
    from instlod.bake.calibrate import ELEVATIONS_DEG, knots_used  # noqa: PLC0415

    used = [ELEVATIONS_DEG[q] for q in knots_used(doc["plan"]["imposter_elevation_deg"])]
    assert 1 <= len(used) < len(ELEVATIONS_DEG)
    if doc["calibration"] is not None:
        assert doc["calibration"]["knots_fitted_deg"] == used
    assert [lv["index"] for lv in doc["levels"]] == [0, 1, 2]  # every level listed, with its measured error
    assert all(lv.error_max > 0 for lv in p.levels[1:])
    assert not any(name.startswith("levels/") for name in p.manifest["blobs"])
    # Every ball is the imposter from every camera of the plan, whatever the levels cover: their
    # coverage is not measured (no coverage stage), and the pack says so rather than recording 0.
    assert "coverage" not in doc["seconds"]
    assert [lv["coverage_recorded"] for lv in doc["levels"]] == [True, False, False]
    assert all("coverage_loss" not in e for e in p.manifest["levels"][1:])
    info = run("info", out)
    assert info.exit_code == 0 and "(not held)" in info.stdout
    rows = [line.split() for line in info.stdout.splitlines() if line.split()[:1] in (["1"], ["2"])]
    assert len(rows) == 2 and all(row[6] == "-" for row in rows)  # the cover/radius column
    assert f"partial: baked for pack 'ball' of scene.json (sha256 {p.partial['scene_sha256'][:12]}...); " \
           f"holds the imposter only" in info.stdout
    assert json.loads(run("info", out, "--json").stdout)["partial"] == p.partial
    # The scene plans from the partial pack as from the full one (every error is recorded).
    plan = json.loads(run("plan", scene, "--json").stdout)["packs"][0]
    assert plan["levels_held"] == [] and plan["partial"] == p.partial


def test_a_near_scene_keeps_lod0_and_the_atlas_only_if_an_imposter_can_be_selected(sphere_src, tmp_path):
    scene = ball_scene(tmp_path / "n", camera_y=-1.3)  # 0.3 from the first ball's surface
    out = tmp_path / "n" / "ball.lodpack"
    r = run("bake", sphere_src, "-o", out, "--for-scene", scene, *FAST, "--json")
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    assert 0 in doc["partial"]["levels_held"]
    assert doc["seconds"]["coverage"] > 0 and all(lv["coverage_recorded"] for lv in doc["levels"])
    p = load_pack(out)
    assert p.levels[0].held and p.levels[0].positions.shape[0] == p.levels[0].vertices
    assert (p.imposter is not None) == doc["plan"]["imposter_selectable"] == doc["imposter"]
    region = [[0.0, -1.3, 0.0], [0.5, -1.0, 0.5]]
    scene2 = ball_scene(tmp_path / "n2", camera_y=-1.3, region=region)
    edit(scene2, lambda d: d["instances"][0].update(positions=[[0.0, 0.0, 0.0]]))  # one ball, near
    r = run("bake", sphere_src, "-o", tmp_path / "n2" / "ball.lodpack", "--for-scene", scene2, *FAST, "--json")
    doc = json.loads(r.stdout)
    assert doc["plan"]["imposter_selectable"] is False and doc["imposter"] is False
    assert load_pack(tmp_path / "n2" / "ball.lodpack").imposter is None


def test_a_bake_for_a_scene_that_names_no_such_pack_is_a_usage_error(sphere_src, tmp_path):
    scene = ball_scene(tmp_path / "u", camera_y=-10.0, pack="other.lodpack")
    edit(scene, lambda d: (d.update(packs={"rock": "other.lodpack"}), d["instances"][0].update(pack="rock")))
    r = run("bake", sphere_src, "-o", tmp_path / "u" / "x.lodpack", "--for-scene", scene, *FAST)
    assert r.exit_code == 2 and "not a pack of" in r.output and "other.lodpack" in r.output
    assert not (tmp_path / "u" / "x.lodpack").exists()


@pytest.mark.parametrize("case", ["region_zero", "path_nan"])
def test_a_bake_for_a_bad_scene_writes_nothing(sphere_src, tmp_path, case):
    scene = ball_scene(tmp_path / "b", camera_y=-10.0)
    edit(scene, BAD[case][0])
    before = sorted(p.name for p in (tmp_path / "b").iterdir())
    for args in (("-o", tmp_path / "b" / "ball.lodpack"), ("-o", str(tmp_path / "b" / "packs") + "/"), ()):
        r = run("bake", sphere_src, *args, "--for-scene", scene, *FAST)
        assert r.exit_code == 4, r.output
        assert error_line(r).startswith(f"instlod: error: {scene}: ")
        assert sorted(p.name for p in (tmp_path / "b").iterdir()) == before


def test_a_batch_without_o_bakes_into_the_scenes_paths_cached_by_the_plan(sphere_src, tmp_path):
    src = tmp_path / "assets"
    src.mkdir()
    shutil.copy(sphere_src, src / "ball.obj")
    shutil.copy(sphere_src, src / "unused.obj")
    scene = ball_scene(tmp_path / "scene", camera_y=-3000.0, pack="../packs/ball.lodpack")
    r = run("bake", src, "--for-scene", scene, *FAST, "--json", "-j", "1")
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    assert doc["skipped"] == [str(src / "unused.obj")] and doc["summary"]["skipped"] == 1
    (a,) = doc["assets"]
    assert a["status"] == "ok" and a["partial"]["levels_held"] == [] and a["partial"]["scene"] == "../scene/scene.json"
    pack = tmp_path / "packs" / "ball.lodpack"
    assert Path(a["output"]).resolve() == pack.resolve() and load_pack(pack).partial == a["partial"]
    again = json.loads(run("bake", src, "--for-scene", scene, *FAST, "--json").stdout)
    assert again["assets"][0]["status"] == "cached" and again["assets"][0]["partial"] == a["partial"]
    # The camera comes near: the plan's inputs change, the pack is baked again and now holds levels.
    edit(scene, lambda d: d["camera"].update(position=[0.0, -3.0, 0.0]))
    third = json.loads(run("bake", src, "--for-scene", scene, *FAST, "--json", "-v").stdout)
    rec = third["assets"][0]
    assert rec["status"] == "ok" and rec["reason"] == "../scene/scene.json changed" and rec["partial"]["levels_held"]


def test_a_scene_pack_no_input_makes_is_a_failed_record(sphere_src, tmp_path):
    src = tmp_path / "assets"
    src.mkdir()
    shutil.copy(sphere_src, src / "ball.obj")
    scene = ball_scene(tmp_path / "scene", camera_y=-3000.0, pack="../packs/ball.lodpack")
    edit(scene, lambda d: d["packs"].update(rock="../packs/rock.lodpack"))
    r = run("bake", src, "--for-scene", scene, *FAST, "--json")
    assert r.exit_code == 6, r.output
    doc = json.loads(r.stdout)
    by = {a["source"]: a for a in doc["assets"]}
    assert by["rock"]["status"] == "failed"
    assert by["rock"]["error"] == (f"{scene}: packs.rock: no input is a source named rock "
                                   f"(.glb, .gltf, .obj, .ply, .stl)")
    assert by[str(src / "ball.obj")]["status"] == "ok"


def test_the_plan_enters_the_cache_key_and_a_full_bake_keeps_its_key(sphere_src, tmp_path):
    from instlod.bake import cache
    from instlod.bake.pipeline import BakeSettings
    from instlod.runtime.plan import plan_requests

    s = BakeSettings()
    full = cache.compute_key(sphere_src, s)
    assert full.key == cache.compute_key(sphere_src, s, plan=None).key and full.plan is None
    scene = ball_scene(tmp_path / "k", camera_y=-30.0)
    req = plan_requests(read_scene_file(scene, open_packs=False))["ball"]
    k1 = cache.compute_key(sphere_src, s, plan=req.key_fields())
    assert k1.key != full.key and k1.record_fields()["plan"] == req.key_fields()
    req.positions = req.positions + [0.0, 0.0, 1.0]
    assert cache.compute_key(sphere_src, s, plan=req.key_fields()).key != k1.key


# ----------------------------------------------------------------------------------------------
# The bundled tower: 60 m away keeps LOD0; 2.5-4.5 km away holds the imposter alone, small
# ----------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def tower_pack(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("tower") / "tower.lodpack"
    r = run("bake", ROOT / "assets" / "tower.glb", "-o", out, "-q")
    assert r.exit_code == 0, r.output
    return out


def _bundled_scene(name: str, folder: Path, pack: Path) -> Path:
    doc = json.loads((ROOT / "assets" / name).read_text())
    doc["packs"]["tower"] = str(pack)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / name).write_text(json.dumps(doc))
    return folder / name


def test_one_tower_60_m_away_keeps_lod0(tower_pack, tmp_path):
    scene = _bundled_scene("near_tower.json", tmp_path, tower_pack)
    plan = json.loads(run("plan", scene, "--json").stdout)["packs"][0]
    assert 0 in plan["levels_selectable"] and 0 in plan["levels_held"] and plan["coverage_measured"]
    assert plan["distance_min_world"] == pytest.approx(np.hypot(60.0, 19.5 - 1.8), rel=1e-3)


def test_towers_2_5_to_4_5_km_away_need_the_imposter_alone_in_a_fraction_of_the_bytes(tower_pack, tmp_path):
    scene = _bundled_scene("far_towers.json", tmp_path, tower_pack)
    plan = json.loads(run("plan", scene, "--json").stdout)["packs"][0]
    assert plan["levels_selectable"] == [] and plan["imposter_selectable"] and plan["atlas_tile_px"] == 40
    # No coverage is measured (the estimate: 0.1 s + 1.1e-5 s a triangle of the three levels, 80,188)
    assert plan["coverage_measured"] is False
    assert plan["bake_seconds_saved_estimate"] == pytest.approx(0.1 + 1.1e-5 * 80188, abs=1e-3)
    assert 2500.0 <= plan["distance_min_world"] and plan["distance_max_world"] <= 4500.0
    out = tmp_path / "far.lodpack"
    r = run("bake", ROOT / "assets" / "tower.glb", "-o", out, "--for-scene", scene, "--json")
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    assert doc["partial"]["levels_held"] == [] and doc["plan"]["atlas_tile_px"] == 40
    assert out.stat().st_size <= 0.30 * tower_pack.stat().st_size
    full, part = load_pack(tower_pack), load_pack(out)
    # the small atlas is the full one area-resampled: each view covers the same area (to rounding)
    def areas(p):
        return p.imposter.albedo[..., 3].astype(float).sum(axis=(1, 2)) * (2 * p.imposter.half_extent / p.imposter.tile) ** 2
    assert part.imposter.tile == 40 and part.manifest["imposter"]["rendered_tile"] == 128
    np.testing.assert_allclose(areas(part), areas(full), rtol=0.005)
    for a, b in zip(full.levels, part.levels):  # every level still measured (same numbers, to float32)
        assert (a.triangles, a.vertices) == (b.triangles, b.vertices)
        assert b.error_max == pytest.approx(a.error_max, rel=1e-5, abs=1e-7)
    # Its coverage was not measured (the tower's LOD2 loses struts: the full pack records it), and the
    # plan of the scene is the same from either pack.
    assert full.levels[2].coverage_loss > 0 and part.levels[2].coverage_loss == 0.0
    assert not part.levels[2].coverage_recorded and "coverage" not in doc["seconds"]
    from instlod.runtime.plan import pack_levels_of, plan_pack, plan_requests  # noqa: PLC0415

    req = plan_requests(read_scene_file(scene, open_packs=False))["tower"]
    pf = plan_pack(req, pack_levels_of(full), full.center, full.radius)
    pp = plan_pack(req, pack_levels_of(part), part.center, part.radius)
    assert pf.to_json() == pp.to_json()


def test_a_dense_scene_aware_bake_clamps_the_plans_tile_to_the_layouts_largest(sphere_src, tmp_path, monkeypatch):
    """The dense layout holds tiles of at most DENSE_MAX_TILE_PX (1024; 32 here, so that the plan's
    40 px tile is over it): the bake clamps the tile and says so in one warning, instead of failing."""
    from instlod.bake import pipeline

    monkeypatch.setattr(pipeline, "DENSE_MAX_TILE_PX", 32)
    scene = ball_scene(tmp_path / "d", camera_y=-3000.0)
    out = tmp_path / "d" / "ball.lodpack"
    r = run("bake", sphere_src, "-o", out, "--for-scene", scene, "--imposter-layout", "dense",
            "--imposter-tile-px", "32", *FAST, "--json")
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    assert f"{sphere_src}: the plan asks for 40 px imposter tiles; the dense layout holds at most 32: 32 px tiles" \
        in doc["warnings"]
    p = load_pack(out)
    assert p.imposter.tile == 32 and p.imposter.n_views == 64
