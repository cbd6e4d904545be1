"""The trade-off harness: metric functions with exact expectations, sampling, the camera path, and
``instlod bench`` end to end on a tiny scene (reopening what it wrote)."""
import json
import math

import numpy as np
import pytest
from click.testing import CliRunner

from packs import box_pack

from instlod.cli.main import main
from instlod.harness import tradeoff as tr
from instlod.runtime.camera import Camera
from instlod.runtime.lod import LodSettings
from instlod.runtime.render import sample_offsets
from instlod.runtime.scene import Scene


# ----------------------------------------------------------------------------------------------
# Metrics
# ----------------------------------------------------------------------------------------------

def test_block_sums_add_4x4_tiles_and_pad_partial_ones_with_zeros():
    b = tr.block_sums(np.ones((5, 6)))
    np.testing.assert_array_equal(b, [[16, 8], [4, 2]])
    stacked = tr.block_sums(np.ones((3, 4, 4)), block=2)
    assert stacked.shape == (3, 2, 2) and (stacked == 4).all()


def one_pixel(h, w, *where):
    a = np.zeros((h, w))
    for r, c, v in where:
        a[r, c] = v
    return a


def test_coverage_error_is_zero_for_a_shift_inside_a_block():
    ref = one_pixel(8, 8, (0, 0, 1.0))
    assert tr.coverage_error(one_pixel(8, 8, (3, 3, 1.0)), ref) == 0.0
    assert tr.coverage_error(ref, ref) == 0.0


def test_coverage_error_counts_coverage_moved_across_blocks_twice():
    ref = one_pixel(8, 8, (0, 3, 1.0))
    assert tr.coverage_error(one_pixel(8, 8, (0, 4, 1.0)), ref) == 2.0  # disjoint: the maximum
    ref = one_pixel(8, 8, (0, 0, 1.0), (0, 4, 1.0))
    assert tr.coverage_error(one_pixel(8, 8, (0, 0, 1.0), (0, 3, 1.0)), ref) == 1.0  # half moved
    assert tr.coverage_error(one_pixel(8, 8, (0, 0, 0.5), (0, 4, 1.0)), ref) == 0.25  # a quarter lost


def test_coverage_error_and_bias_sum_over_frames():
    ref = np.stack([one_pixel(4, 4, (0, 0, 1.0)), one_pixel(4, 4, (1, 1, 1.0))])
    cov = np.stack([one_pixel(4, 4, (0, 0, 1.0)), np.zeros((4, 4))])
    assert tr.coverage_error(cov, ref) == 0.5
    assert tr.coverage_bias(cov, ref) == -0.5


def test_coverage_bias_is_relative_total_coverage():
    ref = one_pixel(4, 4, (0, 0, 1.0), (3, 3, 1.0))
    assert tr.coverage_bias(one_pixel(4, 4, (1, 1, 1.0)), ref) == -0.5
    assert tr.coverage_bias(one_pixel(4, 4, (1, 1, 1.0), (2, 2, 1.0), (0, 0, 1.0)), ref) == 0.5
    assert tr.coverage_bias(ref, ref) == 0.0


def test_empty_references():
    z = np.zeros((4, 4))
    assert tr.coverage_error(z, z) == 0.0 and tr.coverage_bias(z, z) == 0.0
    assert tr.coverage_error(one_pixel(4, 4, (0, 0, 1.0)), z) == math.inf
    assert tr.coverage_bias(one_pixel(4, 4, (0, 0, 1.0)), z) == math.inf


def test_psnr_of_a_uniform_error_of_a_tenth_is_20_db():
    ref = np.full((4, 4, 3), 0.5)
    assert tr.psnr_db(ref + 0.1, ref) == pytest.approx(20.0, abs=1e-12)
    assert tr.psnr_db(ref * 255 + 25.5, ref * 255, peak=255.0) == pytest.approx(20.0, abs=1e-12)
    assert tr.psnr_db(ref, ref) == math.inf


def test_depth_error_is_relative_and_ignores_misses():
    med, p95 = tr.depth_error(np.array([10.0, 22.0, np.inf, 3.0]), np.array([10.0, 20.0, 5.0, np.inf]))
    assert med == pytest.approx(0.05) and p95 == pytest.approx(0.095)
    assert all(math.isnan(x) for x in tr.depth_error(np.array([np.inf]), np.array([1.0])))


def test_metrics_refuse_arrays_of_different_shapes():
    with pytest.raises(ValueError, match=r"coverage_error: shapes differ: \(4, 4\) and \(4, 5\)"):
        tr.coverage_error(np.zeros((4, 4)), np.zeros((4, 5)))
    with pytest.raises(ValueError, match="block must be an integer >= 1, not 0"):
        tr.block_sums(np.zeros((4, 4)), block=0)


# ----------------------------------------------------------------------------------------------
# Sampling, the accuracy frame, the path, the settings
# ----------------------------------------------------------------------------------------------

def test_seed_0_is_render_s_sampling_and_other_seeds_stay_in_their_strata():
    px = np.arange(50)
    np.testing.assert_array_equal(tr.stratified_offsets(px, 16, 0), sample_offsets(px, 16))
    other = tr.stratified_offsets(px, 16, 7)
    assert not np.allclose(other, sample_offsets(px, 16))
    k = np.arange(16)
    np.testing.assert_array_equal(np.floor(other[..., 0] * 4), np.broadcast_to(k % 4, (50, 16)))
    np.testing.assert_array_equal(np.floor(other[..., 1] * 4), np.broadcast_to(k // 4, (50, 16)))


@pytest.fixture(scope="module")
def boxes(tmp_path_factory):
    return box_pack(tmp_path_factory.mktemp("tradeoff") / "box.lodpack", n_levels=2, errors=[0.0, 0.05],
                    imposter=True)


def small_scene(pack):
    sc = Scene()
    x, y = np.meshgrid(np.arange(4) * 2.5, np.arange(4) * 2.5)
    sc.add_group(pack, np.column_stack([x.ravel(), y.ravel(), np.zeros(16)]), yaw_deg=20.0)
    return sc


def test_the_accuracy_frame_of_seed_0_is_render_s_coverage(boxes):
    cam = Camera.look_at([-4.0, -4.0, 3.0], [4.0, 4.0, 0.0], width=40, height=30)
    sc = small_scene(boxes)
    r = sc.render(cam, lod=LodSettings(imposter_px=0.0), samples=16)
    a = tr.accuracy_frame(sc, cam, samples=16, seed=0, record_hits=True)
    np.testing.assert_array_equal(a.coverage, r.coverage)
    assert a.image.dtype == np.uint8 and a.image.shape == (30, 40, 3)
    hit = a.coverage > 0
    assert np.isfinite(a.depth[hit]).all() and np.isinf(a.depth[~hit]).all()
    # The recorded samples are exactly the rays that hit: re-created, every one hits an instance.
    o, d = tr.sample_rays(cam, a.hit_samples, 16, 0)
    assert len(o) == int(round(a.coverage.sum() * 16))
    assert (sc.trace(o, d).instance >= 0).all()
    b = tr.accuracy_frame(sc, cam, samples=16, seed=1)
    assert not np.array_equal(a.coverage, b.coverage)
    assert abs(tr.coverage_bias(b.coverage, a.coverage)) < 0.05


def test_group_coverage_splits_the_frame_s_coverage_by_group(boxes):
    """Two groups of the same pack: each pixel's coverage is the sum of the groups', and each group's
    is the fraction of the samples that hit one of its own instances."""
    cam = Camera.look_at([-4.0, -4.0, 3.0], [4.0, 4.0, 0.0], width=40, height=30)
    sc = Scene()
    x, y = np.meshgrid(np.arange(4) * 2.5, np.arange(4) * 2.5)
    pos = np.column_stack([x.ravel(), y.ravel(), np.zeros(16)])
    sc.add_group(boxes, pos[:6], yaw_deg=20.0)
    sc.add_group(boxes, pos[6:], yaw_deg=20.0)
    sc.update(cam, LodSettings(imposter_px=0.0))
    a = tr.accuracy_frame(sc, cam, samples=16, seed=0, record_hits=True)
    assert a.group_coverage.shape == (2, 30, 40) and a.group_coverage.dtype == np.float32
    np.testing.assert_allclose(a.group_coverage.sum(axis=0), a.coverage, atol=1e-6)
    o, d = tr.sample_rays(cam, a.hit_samples, 16, 0)
    first = (sc.trace(o, d).instance < 6).sum()  # instances 0..5 are the first group's
    assert int(round(a.group_coverage[0].sum() * 16)) == first and first > 0
    assert int(round(a.group_coverage[1].sum() * 16)) == len(o) - first > 0


def test_per_group_metrics_and_the_bias_warning():
    ref = np.zeros((1, 2, 8, 8), np.float32)
    ref[0, 0, :4] = 1.0  # group 0: 32 pixels
    ref[0, 1, 4:, :2] = 0.5  # group 1: 4 pixels' worth
    got = ref.copy()
    got[0, 1, 4:, 2] = 0.125  # group 1 gains 0.5 pixel (in one 4 x 4 block): bias and error 0.5 / 4
    frames = {"coverage": got.sum(axis=1), "depth": np.zeros((1, 8, 8)), "group_coverage": got}
    reference = {"coverage": ref.sum(axis=1), "depth": np.zeros((1, 8, 8)), "group_coverage": ref}
    m = tr.accuracy_metrics(frames, reference)
    assert m["coverage_bias"] == pytest.approx(0.5 / 36)
    g0, g1 = m["groups"]
    assert (g0["coverage_error"], g0["coverage_bias"], g0["reference_coverage_px"]) == (0.0, 0.0, 32.0)
    assert g1["coverage_bias"] == pytest.approx(0.125) and g1["coverage_error"] == pytest.approx(0.125)
    from instlod.harness.report import bias_warnings  # noqa: PLC0415

    row = {"error_px": 1.0, "imposter_px": 16.0, "hysteresis": 0.1, **m}
    assert bias_warnings([row], ["tower", "tree"]) == [
        "1 px / 16 px, hysteresis 0.1: group tree: coverage bias +12.5% exceeds 3%"]
    assert bias_warnings([dict(row, groups=[g0, dict(g1, coverage_bias=0.03)])], ["tower", "tree"]) == []


def test_the_camera_path_dollies_forward_and_yaws():
    cam = Camera.look_at([0.0, 0.0, 5.0], [0.0, 100.0, 0.0], width=32, height=16)
    path = tr.camera_path(cam, frames=4, step=2.0, yaw_step_deg=1.0)
    assert path[0] is cam and len(path) == 4
    steps = np.diff([c.position for c in path], axis=0)
    np.testing.assert_allclose(np.linalg.norm(steps, axis=1), 2.0)
    np.testing.assert_allclose(steps[:, 2], 0.0)  # horizontal moves, the height kept
    for k, c in enumerate(path):
        assert math.degrees(math.atan2(-c.forward[0], c.forward[1])) == pytest.approx(k * 1.0)
        assert c.width == 32 and c.fov_y_deg == cam.fov_y_deg
    # Over a slope, the height above the ground is kept.
    slope = tr.camera_path(cam, frames=3, step=2.0, yaw_step_deg=0.0, ground=lambda p: 0.5 * p[:, 1])
    np.testing.assert_allclose([c.position[2] - 0.5 * c.position[1] for c in slope], 5.0)


def test_a_setting_of_budget_0_is_full_detail():
    base = LodSettings(error_px=1.0, imposter_px=16.0, move_threshold_world=3.0)
    ref = tr.Setting(0.0, 32.0, 0.1).lod(base)
    assert ref.mode == "full" and ref.move_threshold_world == 3.0
    lod = tr.Setting(2.0, 8.0, 0.2).lod(LodSettings(mode="distance", distances=(5.0,)))
    assert (lod.mode, lod.error_px, lod.imposter_px, lod.hysteresis) == ("error", 2.0, 8.0, 0.2)
    with pytest.raises(ValueError, match="error_px must be a finite number >= 0, not -1"):
        tr.Setting(-1, 0, 0.1)


# ----------------------------------------------------------------------------------------------
# instlod bench, end to end
# ----------------------------------------------------------------------------------------------

@pytest.fixture()
def scene_file(tmp_path):
    box_pack(tmp_path / "box.lodpack", n_levels=2, errors=[0.0, 0.05], imposter=True)
    x, y = np.meshgrid(np.arange(5) * 3.0, np.arange(5) * 3.0)
    doc = {"up": "+Z", "packs": {"box": "box.lodpack"},
           "instances": [{"pack": "box", "positions": np.column_stack([x.ravel(), y.ravel(), np.zeros(25)]).tolist(),
                          "yaw_deg": 30.0, "on_terrain": True}],
           "terrain": {"heights": np.zeros((6, 6)).tolist(), "origin": [-10.0, -10.0], "spacing": 5.0},
           "camera": {"position": [-6.0, -6.0, 3.0], "look_at": [6.0, 6.0, 0.0], "fov_y_deg": 60},
           "lod": {"error_px": 1.0, "imposter_px": 16, "hysteresis": 0.1}}
    path = tmp_path / "scene.json"
    path.write_text(json.dumps(doc))
    return path


def bench(*args):
    return CliRunner().invoke(main, ["bench", *map(str, args)])


REQUIRED = ("error_px", "imposter_px", "triangles", "scene_bytes", "first_frame_s", "frame_s", "trace_s",
            "coverage_error", "coverage_bias", "psnr_db", "floor")


def test_bench_writes_the_table_the_rows_and_the_plot(scene_file, tmp_path):
    out = tmp_path / "out"
    r = bench(scene_file, "--budgets", "0,1,4", "--imposter-px", "0,16", "--width", "48", "--height", "32",
              "--frames", "3", "--accuracy-frames", "2", "--no-isolate", "-o", out, "--json")
    assert r.exit_code == 0, r.output
    rows = json.loads(r.stdout)["rows"]
    assert rows == json.loads((out / "tradeoff.json").read_text())
    assert len(rows) == 2 + 2 * 2  # reference, floor, 2 budgets x 2 imposter sizes
    for row in rows:
        assert all(k in row for k in REQUIRED)
    ref = [x for x in rows if x["reference"]]
    floor = [x for x in rows if x["floor"]]
    assert len(ref) == 1 and len(floor) == 1 and ref[0]["error_px"] == 0 and floor[0]["error_px"] == 0
    assert ref[0]["coverage_error"] == 0.0 and 0.0 < floor[0]["coverage_error"] < 0.5
    lods = [x for x in rows if not x["reference"] and not x["floor"]]
    assert {(x["error_px"], x["imposter_px"]) for x in lods} == {(1.0, 0.0), (1.0, 16.0), (4.0, 0.0), (4.0, 16.0)}
    for x in lods:
        assert x["triangles"] <= ref[0]["triangles"]
        assert x["first_frame_s"] > 0 and x["trace_s"] > 0 and x["frame_s"] >= x["trace_s"]
        assert x["coverage_error"] >= 0 and math.isfinite(x["coverage_bias"]) and x["psnr_db"] > 10
        assert x["memory_bytes"] is None  # not isolated: not measured
    assert (out / "tradeoff.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = (out / "tradeoff.md").read_text()
    assert "| error_px | imposter_px |" in md and "| floor |" in md
    assert "Per group" in md and "| 1 | 16 | 0.1 | box | 25 |" in md  # one group: the boxes
    for x in lods:
        assert len(x["groups"]) == 1 and x["groups"][0]["coverage_bias"] == pytest.approx(x["coverage_bias"])
    assert "Targets" not in md  # the project's targets are for benchmarks/bench_tradeoff.py, not users
    meta = json.loads((out / "run.json").read_text())
    assert meta["samples"] == 16 and meta["accuracy_frames"] == [0, 2] and meta["width"] == 48
    from instlod.runtime import native
    if meta["arrangement"] == "native":  # the packet width speed depends on, in the table's heading
        assert meta["packet_rays"] == native.packet_width() and meta["packet_rays"] in (4, 8, 16)
        assert f"arrangement native ({meta['packet_rays']}-ray packets)" in md
    else:
        assert meta["packet_rays"] is None and "-ray packets" not in md


def test_a_setting_that_draws_lod0_has_no_bias_and_the_floor_s_error(scene_file):
    """The bias is measured on a render with the reference's own seed (the same rays and alpha draws),
    the error on one with the floor's: a budget so tight that every instance stays LOD0 (no imposter)
    has bias exactly 0 for the frame and its group, and exactly the floor's error; a setting that does
    change levels has a bias that is not 0."""
    r = bench(scene_file, "--budgets", "0,0.0001,8", "--imposter-px", "0,16", "--width", "48", "--height", "32",
              "--frames", "3", "--accuracy-frames", "2", "--no-isolate", "--json")
    assert r.exit_code == 0, r.output
    rows = json.loads(r.stdout)["rows"]
    floor = next(x for x in rows if x["floor"])
    same = next(x for x in rows if x["error_px"] == 0.0001 and x["imposter_px"] == 0 and not x["reference"])
    assert same["instances_per_level"][0] == 25
    assert same["coverage_bias"] == 0.0 and same["groups"][0]["coverage_bias"] == 0.0
    assert same["coverage_error"] == floor["coverage_error"] > 0.0
    assert floor["coverage_bias"] != 0.0  # the floor's two references: independent seeds
    changed = next(x for x in rows if x["error_px"] == 8 and x["imposter_px"] == 16)
    assert changed["instances_per_level"][0] < 25 and changed["coverage_bias"] != 0.0


def test_bench_in_fresh_processes_measures_memory(scene_file):
    r = bench(scene_file, "--budgets", "0,2", "--imposter-px", "16", "--width", "32", "--height", "24",
              "--frames", "2", "--accuracy-frames", "1", "--json")
    assert r.exit_code == 0, r.output
    rows = json.loads(r.stdout)["rows"]
    assert all(x["memory_bytes"] > 0 for x in rows)


def test_bench_peers_agree_with_the_reference(scene_file):
    from instlod.harness.peers import available

    r = bench(scene_file, "--budgets", "0", "--width", "32", "--height", "24", "--frames", "2",
              "--accuracy-frames", "1", "--no-isolate", "--peers", "--json")
    assert r.exit_code == 0, r.output
    rows = json.loads(r.stdout)["rows"]
    peers = {x["peer"]: x for x in rows if x.get("peer")}
    floor = next(x for x in rows if x["floor"])
    for name, note in available().items():
        if note is not None:
            assert name not in peers and f"{name}: skipped" in r.output
            continue
        p = peers[name]
        # The same samples as the floor's second reference, no LOD: the same coverage.
        assert p["coverage_error"] == pytest.approx(floor["coverage_error"], abs=1e-9)
        assert p["coverage_bias"] == pytest.approx(floor["coverage_bias"], abs=1e-9)
        assert p["first_frame_s"] > 0 and p["trace_s"] > 0


def test_bench_errors_are_one_line(tmp_path, scene_file):
    r = bench(tmp_path / "nope.json")
    assert r.exit_code == 4 and "no such scene file" in r.output
    r = bench(scene_file, "--budgets", "1,x")
    assert r.exit_code == 2 and "must be comma-separated numbers" in r.output
    r = bench(scene_file, "--samples", "4")
    assert r.exit_code == 2


def test_the_harness_and_the_command_import_no_plotting_or_peer_library():
    import subprocess
    import sys

    code = ("import sys, instlod.harness.tradeoff, instlod.cli.cmd_bench, instlod.harness.peers\n"
            "bad = [m for m in ('matplotlib', 'trimesh', 'mitsuba', 'drjit', 'pymeshlab') if m in sys.modules]\n"
            "assert not bad, bad\n")
    subprocess.run([sys.executable, "-c", code], check=True)
