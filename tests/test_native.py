"""The compiled tracer (runtime/native/): the same answers as the embreex tracer, rays generated exactly
as Camera.rays, level changes that rebuild nothing, occlusion, and its faults: bad rays and transforms,
0 and 1e6 instances, threads, memory over many updates, a pack file replaced under a scene, several
Python threads tracing at once, Embree's errors, and the fallback where it is not built."""
from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from conftest import NATIVE_OK
from packs import box_mesh, box_pack, imposter_entry, make_pack

from instlod.runtime import native
from instlod.runtime.camera import Camera
from instlod.runtime.lod import LodSettings
from instlod.runtime.sampling import Stratified
from instlod.runtime.scene import Scene
from instlod.runtime.trace import ray_seeds, tile_order

pytestmark = pytest.mark.skipif(not NATIVE_OK, reason="the compiled tracer is not built here")

ROOT = Path(__file__).resolve().parents[1]


def grid_scene(tmp_path, tracer, n_side=6, spacing=3.0, imposter=True, levels=2, yaw_step_deg=90.0):
    """Boxes (box_pack: a unit box on y = 0, level i shrunk by i %) on a grid, +Z up, turned by
    multiples of ``yaw_step_deg`` (90: every box still axis-aligned, so distances are exact)."""
    pack = box_pack(tmp_path / f"box-{tracer}.lodpack", n_levels=levels, errors=[0.0, 0.05, 0.2][:levels],
                    imposter=imposter)
    x, y = np.meshgrid(np.arange(n_side) * spacing, np.arange(n_side) * spacing)
    pos = np.column_stack([x.ravel(), y.ravel(), np.zeros(n_side * n_side)])
    sc = Scene(arrangement=tracer)
    sc.add_group(pack, pos, yaw_deg=np.arange(n_side * n_side) * yaw_step_deg)
    return sc, pack, pos


CAM = Camera.look_at([-4.0, -5.0, 3.0], [8.0, 8.0, 0.0], width=80, height=60, fov_y_deg=60.0)


# ----------------------------------------------------------------------------------------------
# The same answers
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("projection", ["perspective", "orthographic"])
@pytest.mark.parametrize("samples,seed", [(1, 0), (1, 5), (16, 0), (9, 7)])
def test_camera_rays_made_in_compiled_code_are_camera_rays(tmp_path, projection, samples, seed):
    sc, _, _ = grid_scene(tmp_path, "native")
    cam = dataclasses.replace(CAM, projection=projection, half_height=6.0)
    sc.update(cam, LodSettings(mode="full"))
    arr = sc.arrangement_snapshot()
    px = tile_order(cam.width, cam.height)[::7]
    sample_seeds = None if seed == 0 else np.arange(samples, dtype=np.uint64) * 3 + 11
    raw, o, d = arr.trace_camera_raw(cam, px, samples, None if samples == 1 else seed, sample_seeds, np.inf, 2)
    o_ref, d_ref = cam.rays(Stratified(samples, seed)(px), px)
    np.testing.assert_array_equal(o, o_ref)
    np.testing.assert_array_equal(d, d_ref)
    # ... and traced as those rays with those seeds would be.
    again = arr.trace_raw(o_ref, d_ref, np.full(len(o_ref), np.inf), ray_seeds(px, samples, sample_seeds), 1)
    np.testing.assert_array_equal(raw.group, again.group)
    np.testing.assert_array_equal(raw.inst, again.inst)
    np.testing.assert_array_equal(raw.t, again.t)


def test_the_tile_order_visits_every_pixel_once_4_by_4():
    order = tile_order(10, 6)
    assert sorted(order.tolist()) == list(range(60))
    assert order[:16].tolist() == [0, 1, 2, 3, 10, 11, 12, 13, 20, 21, 22, 23, 30, 31, 32, 33]


@pytest.mark.parametrize("mode", ["full", "lod0-and-1"])
def test_compiled_and_embreex_tracers_agree_on_opaque_meshes(tmp_path, mode):
    """Same instances, levels, triangles and distances on every ray (opaque levels; cards face the ray
    in the compiled tracer and the camera in the embreex one, so they are compared elsewhere)."""
    hits = []
    for tracer in ("native", "combined"):
        sc, pack, pos = grid_scene(tmp_path, tracer, imposter=False, yaw_step_deg=17.0)
        levels = np.zeros(len(pos), np.int16) if mode == "full" else (np.arange(len(pos)) % 2).astype(np.int16)
        sc.set_levels([levels])
        o, d = CAM.rays(Stratified(4)(np.arange(CAM.width * CAM.height)), None)
        hits.append(sc.trace(o, d))
    a, b = hits
    same = (a.instance == b.instance) & (a.level == b.level) & (a.triangle == b.triangle)
    assert same.mean() >= 0.999, f"{(~same).sum()} of {same.size} rays differ"
    assert (a.instance >= 0).sum() > 1000
    both = same & a.hit
    np.testing.assert_allclose(a.distance[both], b.distance[both], rtol=1e-5)
    np.testing.assert_allclose(a.normal_geometric[both], b.normal_geometric[both], atol=1e-4)


def test_a_level_change_writes_levels_and_rebuilds_nothing(tmp_path):
    """Mixed levels go through the pack's proxy: changing them rebuilds nothing.  A group whose
    instances all have one mesh level instances that level directly (Embree's own instancing):
    entering or leaving that state re-commits the top level, once."""
    sc, pack, pos = grid_scene(tmp_path, "native", levels=3)
    n = len(pos)
    first = sc.set_levels([np.zeros(n, np.int16)])
    assert first["top_rebuilt"] and first["rebuilt_chunks"] == 1  # the top level, and LOD0 built once
    mixed = sc.set_levels([(np.arange(n) % 2).astype(np.int16)])
    assert mixed["changed_instances"] == n // 2 and mixed["top_rebuilt"] and mixed["rebuilt_chunks"] == 1
    again = sc.set_levels([(1 - np.arange(n) % 2).astype(np.int16)])
    assert again["changed_instances"] == n and again["rebuilt_chunks"] == 0 and not again["top_rebuilt"]
    assert sc.stats()["mesh_blocks"] == 2
    imp = np.full(n, 3, np.int16)
    imp[0] = 1
    cards = sc.set_levels([imp])  # still mixed (an imposter is no mesh level): nothing rebuilt
    assert not cards["top_rebuilt"] and cards["rebuilt_chunks"] == 0 and sc.stats()["mesh_blocks"] == 1
    uniform = sc.set_levels([np.full(n, 2, np.int16)])  # all LOD2: instanced directly, LOD1 released
    assert uniform["top_rebuilt"] and uniform["rebuilt_chunks"] == 1 and sc.stats()["mesh_blocks"] == 1
    h = sc.trace(np.array([[0.0, -5.0, 0.5]]), np.array([[0.0, 1.0, 0.0]]))
    assert (h.instance[0], h.level[0]) == (0, 2)
    assert h.distance[0] == pytest.approx(5.0 - 0.5 * 0.98, abs=1e-5)  # level 2: the box shrunk by 2 %


def test_a_camera_path_never_rebuilds_the_top_level(tmp_path):
    """Camera-driven selections stay on the proxies even when every instance of a group happens to
    share one level (near: all LOD0; far: all LOD2; between: mixed), so no update after the
    first re-commits the top level.  A static selection (mode "full") instances LOD0 directly."""
    sc, _, _ = grid_scene(tmp_path, "native", levels=3)
    settings = LodSettings(mode="distance", distances=(30.0, 60.0), imposter_px=0.0)
    rebuilt, used = [], []
    for dist in (5.0, 22.0, 45.0, 500.0, 22.0, 5.0):  # all LOD0, mixed, all LOD1, all LOD2, mixed, LOD0
        cam = Camera.look_at([7.5, -dist, 3.0], [7.5, 7.5, 0.0], width=32, height=24)
        rebuilt.append(sc.update(cam, settings)["top_rebuilt"])
        used.append(sorted(set(sc.groups[0].level.tolist())))
    assert used == [[0], [0, 1], [1], [2], [0, 1], [0]]
    assert rebuilt == [True, False, False, False, False, False]
    assert sc.set_levels([np.zeros(36, np.int16)])["top_rebuilt"]  # imposed levels: LOD0 instanced directly
    back = sc.update(Camera.look_at([7.5, -45.0, 3.0], [7.5, 7.5, 0.0], width=32, height=24), settings)
    assert back["top_rebuilt"] and back["changed_instances"] > 0  # back on the proxy, once
    full = sc.update(Camera.look_at([7.5, -5.0, 3.0], [7.5, 7.5, 0.0], width=32, height=24),
                     LodSettings(mode="full"))
    assert full["top_rebuilt"]  # a static selection: LOD0 instanced directly


@pytest.mark.parametrize("levels", ["uniform", "mixed"])
def test_direct_and_proxy_instancing_give_the_same_hits(tmp_path, levels, monkeypatch):
    """The two regimes of a group (every instance at one level: Embree instances that level; mixed:
    the proxy) are the same scene: same ids, distances and triangles on every ray."""
    out = []
    for proxy_only in ("", "1"):
        monkeypatch.setenv("INSTLOD_NATIVE_PROXY_ONLY", proxy_only)
        sc, _, pos = grid_scene(tmp_path, "native", levels=3, yaw_step_deg=17.0)
        lv = np.ones(len(pos), np.int16) if levels == "uniform" else (np.arange(len(pos)) % 3).astype(np.int16)
        sc.set_levels([lv])
        o, d = CAM.rays(Stratified(4)(np.arange(CAM.width * CAM.height)), None)
        out.append(sc.trace(o, d))
    a, b = out
    np.testing.assert_array_equal(a.instance, b.instance)
    np.testing.assert_array_equal(a.triangle, b.triangle)
    np.testing.assert_array_equal(a.level, b.level)
    np.testing.assert_allclose(a.distance[a.hit], b.distance[a.hit], rtol=1e-6)


def test_culled_instances_are_not_hit(tmp_path):
    sc, _, pos = grid_scene(tmp_path, "native")
    lv = np.zeros(len(pos), np.int16)
    lv[0] = -1
    sc.set_levels([lv])
    h = sc.trace(np.array([[0.0, -5.0, 0.5]]), np.array([[0.0, 1.0, 0.0]]))
    assert h.instance[0] == 6  # through the culled box 0 to the next one on the line, y = 3
    assert h.distance[0] == pytest.approx(5.0 + 3.0 - 0.5, abs=1e-5)


@pytest.mark.parametrize("tracer", ["native", "combined"])
def test_occluded_is_true_exactly_where_a_hit_lies_within_t_max(tmp_path, tracer):
    """Line of sight agrees with the nearest hit, alpha included (same seeds, same decisions)."""
    alpha = np.full((16, 16), 128, np.uint8)
    pack = make_pack(tmp_path / f"card-{tracer}.lodpack", [box_mesh((-0.9, -0.4, -0.9), (0.9, 1.4, 0.9))],
                     errors=[0.0], imposter=imposter_entry((0.0, 0.5, 0.0), 0.9, alpha))
    sc = Scene(arrangement=tracer)
    sc.add_group(pack, np.array([[0.0, 0.0, 0.0], [0.0, 5.0, 0.0]]))
    sc.update(Camera.look_at([0.0, -20.0, 0.5], [0.0, 0.0, 0.5], width=16, height=16))
    sc.set_levels([np.array([1, 0], np.int16)])
    rng = np.random.default_rng(3)
    n = 3000
    o = np.column_stack([rng.uniform(-1, 1, n), np.full(n, -20.0), rng.uniform(0, 1, n)])
    d = np.tile([0.0, 1.0, 0.0], (n, 1))
    tmax = rng.uniform(15.0, 30.0, n)
    hits = sc.trace(o, d, seeds=np.arange(n))
    occ = sc.occluded(o, d, tmax, seeds=np.arange(n))
    np.testing.assert_array_equal(occ, hits.distance < tmax)
    assert 0.2 < occ.mean() < 0.9


# ----------------------------------------------------------------------------------------------
# Faults and bad input
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("tracer", ["native", "combined"])
def test_nan_or_infinite_rays_are_a_value_error_and_trace_nothing(tmp_path, tracer):
    sc, _, _ = grid_scene(tmp_path, tracer)
    o = np.array([[0.0, -5.0, 0.5], [np.nan, 0.0, 0.0]])
    d = np.array([[0.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
    msg = r"ray origins, directions and t_max must be finite \(ray {} is not\): nothing traced"
    with pytest.raises(ValueError, match=msg.format(1)):
        sc.trace(o, d)
    with pytest.raises(ValueError, match=msg.format(0)):
        sc.occluded(o[:1], np.array([[0.0, np.inf, 0.0]]), 10.0)
    with pytest.raises(ValueError, match=msg.format(1)):
        sc.trace(o[[0, 0]], d[[0, 0]], t_max=[5.0, np.nan])
    # a zero direction is no error: that ray is not traced
    h = sc.trace(o[:1], np.zeros((1, 3)))
    assert not h.hit[0] and h.instance[0] == -1


@pytest.mark.parametrize("tracer", ["native", "combined"])
def test_instances_that_overflow_float32_are_a_value_error(tmp_path, tracer):
    pack = box_pack(tmp_path / "b.lodpack", n_levels=1)
    sc = Scene(arrangement=tracer)
    with pytest.raises(ValueError, match=r"b\.lodpack: positions and scale x pack size must stay below 1e\+30"):
        sc.add_group(pack, [[0.0, 0.0, 0.0]], scale=1e300)
    with pytest.raises(ValueError, match="must stay below"):
        sc.add_group(pack, [[1e31, 0.0, 0.0]])
    with pytest.raises(ValueError, match="positions must all be finite"):
        sc.add_group(pack, [[np.nan, 0.0, 0.0]])


@pytest.mark.parametrize("tracer", ["native", "combined"])
def test_a_scene_of_no_instances_traces_misses(tracer):
    sc = Scene(arrangement=tracer)
    h = sc.trace(np.zeros((3, 3)), np.tile([0.0, 1.0, 0.0], (3, 1)))
    assert not h.hit.any() and (h.instance == -1).all()
    r = sc.render(CAM)
    assert r.coverage.sum() == 0 and (r.instance == -1).all()


def test_more_threads_than_cores_give_the_same_hits(tmp_path):
    sc, _, _ = grid_scene(tmp_path, "native")
    o, d = CAM.rays()
    one = sc.trace(o, d, threads=1)
    many = sc.trace(o, d, threads=64)
    np.testing.assert_array_equal(one.instance, many.instance)
    np.testing.assert_array_equal(one.distance, many.distance)


def _rss() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def test_a_thousand_updates_do_not_grow_resident_memory(tmp_path):
    sc, _, pos = grid_scene(tmp_path, "native", n_side=20, levels=3)
    n = len(pos)
    rng = np.random.default_rng(0)
    patterns = [rng.integers(0, 4, n).astype(np.int16) for _ in range(8)]  # 3 = the imposter
    o, d = CAM.rays()
    for k in range(100):  # warm up: every level built and released at least once
        sc.set_levels([patterns[k % 8]])
        sc.trace(o[:500], d[:500])
    before = _rss()
    for k in range(1000):
        sc.set_levels([patterns[k % 8]])
        if k % 10 == 0:
            sc.trace(o[:500], d[:500])
    grown = _rss() - before
    assert grown < 8 << 20, f"resident memory grew by {grown / 2**20:.1f} MiB over 1,000 updates"


def test_a_pack_file_replaced_under_a_scene_keeps_the_frame_or_fails_cleanly(tmp_path):
    sc, pack, pos = grid_scene(tmp_path, "native", levels=3)
    sc.set_levels([np.zeros(len(pos), np.int16)])
    before = sc.render(CAM, update=False)
    pack.path.write_bytes(b"not a pack any more")
    after = sc.render(CAM, update=False)  # every array this frame needs was read when it was built
    np.testing.assert_array_equal(before.instance, after.instance)
    np.testing.assert_array_equal(before.image, after.image)
    from instlod.runtime.errors import PackFormatError  # noqa: PLC0415

    with pytest.raises(PackFormatError, match=str(pack.path.name)):
        sc.set_levels([np.full(len(pos), 2, np.int16)])  # a level not yet read: a clean pack error
    again = sc.render(CAM, update=False)  # ... and the scene is unchanged by the failed update
    np.testing.assert_array_equal(before.instance, again.instance)


def test_several_python_threads_may_trace_one_scene_at_once(tmp_path):
    sc, _, _ = grid_scene(tmp_path, "native")
    o, d = CAM.rays(Stratified(4)(np.arange(CAM.width * CAM.height)), None)
    want = sc.trace(o, d, threads=1)
    results, errors = [None] * 6, []

    def work(k):
        try:
            for _ in range(3):
                results[k] = sc.trace(o, d, threads=2)
        except Exception as err:  # noqa: BLE001
            errors.append(err)

    ts = [threading.Thread(target=work, args=(k,)) for k in range(6)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    assert not errors
    for r in results:
        np.testing.assert_array_equal(r.instance, want.instance)
        np.testing.assert_array_equal(r.distance, want.distance)


def test_updates_wait_for_traces_in_other_threads(tmp_path):
    """Levels never change under a running trace: each trace sees one selection or the other."""
    sc, _, pos = grid_scene(tmp_path, "native")
    n = len(pos)
    a, b = np.zeros(n, np.int16), np.ones(n, np.int16)
    sc.set_levels([a])
    o, d = CAM.rays()
    levels_seen, stop = [], threading.Event()

    def tracer():
        while not stop.is_set():
            h = sc.trace(o, d, threads=1, attributes=False)
            levels_seen.append(set(np.unique(h.level[h.instance >= 0]).tolist()))

    t = threading.Thread(target=tracer)
    t.start()
    for k in range(30):
        sc.set_levels([a if k % 2 else b])
    stop.set()
    t.join()
    assert levels_seen and all(s in ({0}, {1}) for s in levels_seen)


def test_embree_errors_become_native_errors_carrying_embrees_message():
    with pytest.raises(native.NativeError, match=r"Embree \(self-test\): .*invalid geometry type"):
        native.selftest_embree_error()


def test_a_million_instances_trace(tmp_path):
    pack = box_pack(tmp_path / "b.lodpack", n_levels=2, errors=[0.0, 0.05], imposter=True)
    n = 1_000_000
    side = 1000
    x, y = np.divmod(np.arange(n), side)
    sc = Scene(arrangement="native")
    sc.add_group(pack, np.column_stack([x * 3.0, y * 3.0, np.zeros(n)]))
    sc.update(Camera.look_at([1500.0, -20.0, 10.0], [1500.0, 100.0, 0.0], width=64, height=36), LodSettings())
    per = sc.stats()["instances_per_level"]
    assert sum(per) == n and per[2] > 0.99 * n  # nearly all imposters
    h = sc.trace(np.array([[1500.0 + 0.1, -5.0, 0.5], [2999.0 * 3.0, -5.0, 0.5]]), np.tile([0.0, 1.0, 0.0], (2, 1)))
    assert h.instance[0] == 500 * side  # column 500, row 0
    assert h.instance[1] == -1
    # The imposter's relief: the box's front face (y = -0.5) as its nearest view's depth has it.
    assert h.level[0] == 2 and h.distance[0] == pytest.approx(4.5, abs=0.05)


def test_without_the_compiled_tracer_the_runtime_says_so_once_and_uses_embreex(tmp_path):
    box_pack(tmp_path / "b.lodpack", n_levels=2, errors=[0.0, 0.05], imposter=True)
    code = f"""
import numpy as np
from instlod.runtime import Scene, load_pack, Camera
pack = load_pack({str(tmp_path / 'b.lodpack')!r})
for _ in range(2):
    sc = Scene()
    sc.add_group(pack, [[0.0, 0.0, 0.0]])
    h = sc.trace(np.array([[0.0, -5.0, 0.5]]), np.array([[0.0, 1.0, 0.0]]))
    assert sc.arrangement == "combined" and h.instance[0] == 0, (sc.arrangement, h.instance)
print("ok")
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env={**os.environ, "INSTLOD_NATIVE": "0"})
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr
    notes = [line for line in out.stderr.splitlines() if line.strip()]
    assert notes == ["instlod: note: using the embreex tracer (slower): INSTLOD_NATIVE=0"]
    forced = subprocess.run([sys.executable, "-c", "from instlod.runtime import Scene; Scene(arrangement='native')"],
                            capture_output=True, text=True, env={**os.environ, "INSTLOD_NATIVE": "0"})
    assert forced.returncode == 1
    assert "NativeError: arrangement 'native' is not available here: INSTLOD_NATIVE=0" in forced.stderr


_PACKET_CODE = """
import sys
import numpy as np
sys.path.insert(0, {tests!r})
from packs import box_pack
from instlod.runtime import native, Scene, Camera
from instlod.runtime.sampling import Stratified
pack = box_pack({pack!r}, n_levels=3, errors=[0.0, 0.05, 0.2], imposter=True)
x, y = np.meshgrid(np.arange(6) * 3.0, np.arange(6) * 3.0)
pos = np.column_stack([x.ravel(), y.ravel(), np.zeros(36)])
sc = Scene(arrangement="native", threads=2)
sc.add_group(pack, pos, yaw_deg=np.arange(36) * 17.0)
sc.set_levels([(np.arange(36) % 4).astype(np.int16)])  # levels 0-2 and the imposter, mixed
cam = Camera.look_at([-4.0, -5.0, 3.0], [8.0, 8.0, 0.0], width=80, height=60, fov_y_deg=60.0)
o, d = cam.rays(Stratified(4)(np.arange(cam.width * cam.height)), None)
h = sc.trace(o, d, attributes=True)
occ = sc.occluded(o, d, np.full(len(o), 12.0))
np.savez({out!r}, width=native.packet_width(), distance=h.distance, instance=h.instance, level=h.level,
         triangle=h.triangle, ng=h.normal_geometric, ns=h.normal_shading, uv=h.uv, occ=occ)
"""


def test_hits_do_not_depend_on_the_packet_width(tmp_path):
    """Packets of 4, 8 and 16 rays (INSTLOD_PACKET; by default the widest Embree traces natively on the
    CPU) give the same hits bit for bit: distances, ids, levels, normals, UVs and occlusion, over
    meshes at three levels and relief imposters, 4 samples a pixel."""
    got = {}
    for width in (4, 8, 16):
        out = tmp_path / f"w{width}.npz"
        code = _PACKET_CODE.format(tests=str(ROOT / "tests"), pack=str(tmp_path / "b.lodpack"), out=str(out))
        run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                             env={**os.environ, "INSTLOD_PACKET": str(width)})
        assert run.returncode == 0, run.stderr
        got[width] = dict(np.load(out))
        assert int(got[width]["width"]) == width
    a = got[16]
    assert np.isfinite(a["distance"]).mean() > 0.1 and (a["level"] == 3).any() and a["occ"].any()
    for width in (4, 8):
        for key in a:
            if key != "width":
                np.testing.assert_array_equal(got[width][key], a[key], err_msg=f"{key} at {width} rays a packet")


def test_the_default_packet_is_the_widest_embree_traces_natively():
    """Embree emulates a packet width the CPU lacks (16 rays on a CPU without AVX-512), 2-4x slower:
    the default is the widest its device reports native (read here from Embree directly)."""
    import ctypes
    lib = ctypes.CDLL(str(native.embree_library_path()))
    lib.rtcNewDevice.restype = ctypes.c_void_p
    lib.rtcNewDevice.argtypes = [ctypes.c_char_p]
    lib.rtcGetDeviceProperty.restype = ctypes.c_ssize_t
    lib.rtcGetDeviceProperty.argtypes = [ctypes.c_void_p, ctypes.c_int]
    lib.rtcReleaseDevice.argtypes = [ctypes.c_void_p]
    dev = lib.rtcNewDevice(b"")
    native16, native8, native4 = (lib.rtcGetDeviceProperty(dev, p) for p in (34, 33, 32))
    lib.rtcReleaseDevice(dev)
    expected = 16 if native16 else 8 if native8 else 4 if native4 else 16
    run = subprocess.run([sys.executable, "-c", "from instlod.runtime import native; print(native.packet_width())"],
                         capture_output=True, text=True, env={k: v for k, v in os.environ.items() if k != "INSTLOD_PACKET"})
    assert run.returncode == 0, run.stderr
    assert int(run.stdout) == expected


def test_a_resampled_atlas_joins_over_the_lengths_of_the_render_it_came_from():
    """The relief's joins (RELIEF_JOIN_TEXELS, RELIEF_JOIN_OPAQUE_TEXELS) are lengths of the views as
    rendered: a scene-aware atlas of 40 texels area-resampled from a 128-texel render joins over
    40/128 of its own texels (as much of the object as the full atlas), a plain atlas over the
    constants themselves."""
    from types import SimpleNamespace

    from instlod.runtime import native

    calls = []

    class Lib:
        def inl_pack_imposter(self, *args):
            calls.append(args)
            return 0

    v = np.zeros((16, 3), np.float32)
    tables = (((0.0,), (1.0,)), ((0.0,), (1.0,)), ((-3.0, 0.0, 30.0), (0.125, 1.0, 4.0)))
    for (tile, rendered), table in zip(((40, 128), (40, 40), (40, 128)), tables):
        imp = SimpleNamespace(views=v, _right=v, _up=v, albedo=np.zeros((16, tile, tile, 4), np.uint8),
                              depth=np.zeros((16, tile, tile), np.float32), tile=tile, rendered_tile=rendered,
                              n_views=16, center=np.zeros(3), half_extent=1.0, slab_table=table)
        native.NativeScene.attach_imposter(SimpleNamespace(lib=Lib(), handle=None), 0, imp)
        join, join_opaque, n_knots, knot_sin, knot_scale, knot_alpha = calls[-1][-6:]
        assert knot_alpha is None  # no alpha scales: the tracer takes 1 at every knot
        assert join == pytest.approx(native.RELIEF_JOIN_TEXELS * tile / rendered, rel=1e-12)
        assert join_opaque == pytest.approx(native.RELIEF_JOIN_OPAQUE_TEXELS * tile / rendered, rel=1e-12)
        # The slab table goes as it is: sines of the knots' elevations, and their scales.
        K = len(table[0])
        assert n_knots == K
        np.testing.assert_allclose([knot_sin[i] for i in range(K)], np.sin(np.radians(table[0])), rtol=1e-6)
        assert [knot_scale[i] for i in range(K)] == list(table[1])


# ----------------------------------------------------------------------------------------------
# Selection in compiled code
# ----------------------------------------------------------------------------------------------

def _numpy_select(sc, camera, settings):
    """Scene.select's levels by the numpy reference (runtime/lod.py select_levels), same distances."""
    from instlod.runtime.lod import select_levels  # noqa: PLC0415
    from instlod.runtime.scene import centre_distances  # noqa: PLC0415

    cam = (camera.position - sc._origin).astype(np.float32)
    out = []
    for g in sc.groups:
        cur = g.selected if (g.selected >= 0).any() else None
        out.append(select_levels(centre_distances(g.centres, cam), g.scale, g.levels, camera.view_params(),
                                 settings, cur))
    return out


@pytest.mark.parametrize("seed", range(6))
def test_compiled_selection_gives_numpys_levels_bit_for_bit(tmp_path, seed):
    """Scene.select on the compiled tracer (inl_select_levels) against lod.select_levels on the same
    float32 distances: every instance's level equal, along a random camera path (hysteresis on its own
    history), for both rules, both projections, one scale and a scale per instance, imposters on and
    off, and instances placed where the metric lands on a boundary (float32 against float64
    comparisons there)."""
    from instlod.runtime.lod import focal_px  # noqa: PLC0415

    rng = np.random.default_rng(seed)
    pack = box_pack(tmp_path / "box.lodpack", n_levels=3, errors=[0.0, 0.01, 0.04], imposter=True)
    sc = Scene(arrangement="native")
    n = 400
    pos = np.column_stack([rng.uniform(-300, 300, n), rng.uniform(-300, 300, n), np.zeros(n)])
    sc.add_group(pack, pos, yaw_deg=rng.uniform(0, 360, n))
    sc.add_group(pack, pos[:150] + 7.0, scale=rng.uniform(0.2, 5.0, 150))
    sc.add_group(pack, pos[:60] - 3.0, scale=2.5)
    ortho = seed % 2 == 1
    distance_rule = seed in (2, 3)
    settings = LodSettings(mode="distance", distances=(40.0, 120.0), imposter_px=0.0 if seed == 3 else 16.0,
                           hysteresis=0.2) if distance_rule else \
        LodSettings(error_px=float(rng.uniform(0.5, 3.0)), imposter_px=0.0 if seed == 4 else 16.0,
                    hysteresis=float(rng.choice([0.0, 0.1, 0.3])))
    kw = dict(width=320, height=180, projection="orthographic", half_height=40.0) if ortho else dict(width=320, height=180)
    cam = Camera.look_at([0.0, 0.0, 30.0], [50.0, 50.0, 0.0], fov_y_deg=60.0, **kw)
    sc.update(cam, settings)  # finalised, with a first selection
    # Camera positions that put the first group's instances exactly on boundaries: distances whose
    # float32 metric equals a boundary (rounded either way) and the imposter's threshold.
    g = sc.groups[0]
    rule_d = [40.0, 120.0, 40.0 * 1.2, 120.0 * 0.8]
    k = focal_px(180, 60.0)
    rule_x = [pack.radius + k * e / settings.error_px for e in (0.01, 0.04)] if not distance_rule else []
    targets = rule_d + rule_x + [k * 2.0 * pack.radius / 16.0]
    seen = set()
    for step in range(40):
        if step % 4 == 3:  # place the camera at one target distance from instance 0, along x
            t = targets[(step // 4) % len(targets)]
            c0 = g.centres[:, 0].astype(np.float64) + sc._origin
            p = c0 + np.array([t, 0.0, 0.0])
        else:
            p = rng.uniform(-350, 350, 3) * np.array([1, 1, 0]) + np.array([0, 0, rng.uniform(2, 80)])
        cam = Camera.look_at(p, p + rng.normal(size=3) + np.array([0, 0, -0.3]), fov_y_deg=60.0, **kw)
        want = _numpy_select(sc, cam, settings)
        got = sc.select(cam, settings)
        for a, b in zip(got, want):
            assert a.dtype == np.int16
            np.testing.assert_array_equal(a, b)
        seen |= set(np.concatenate(got).tolist())
        sc.update(cam, settings, force=True)
    # The path saw several levels (the comparison is not vacuous), the imposter where it is on.
    assert len(seen) >= (2 if ortho else 3), seen
    if settings.imposter_px > 0 and not ortho:
        assert 3 in seen


@pytest.mark.parametrize("kind", ["scale", "scales", "ortho scale", "ortho scales"])
@pytest.mark.parametrize("on_distance", [False, True])
def test_compiled_selection_decides_ties_as_numpy(kind, on_distance):
    """native_select.GroupSelector against lod.apply_level_rule on instances whose float32 distance (or
    metric) equals a mesh boundary exactly (counted: ``>=``, in float64) and lies just above an
    imposter threshold in float64 but on it in float32 (not the imposter: numpy compares a float32
    metric with a Python float in float32), with every current level, -1 and past the imposter."""
    from instlod.runtime.lod import LevelRule, ViewParams, apply_level_rule, level_metric  # noqa: PLC0415

    lib = native._lib()[0]
    n = 64
    centres = np.zeros((3, n), np.float32)
    centres[0] = (10.0 + 0.37 * np.arange(n)).astype(np.float32)
    d = np.sqrt(centres[0] * centres[0] + np.float32(0) + np.float32(0))  # as Scene.select: x^2 + y^2 + z^2
    ortho = kind.startswith("ortho")
    scale = 1.0 if kind in ("scale", "ortho scale") else np.linspace(0.5, 2.0, n)
    view = ViewParams(np.zeros(3), 180, 60.0, ortho, 10.0)
    x = level_metric(d, scale, view)
    m = d if on_distance else x
    raw = np.array([float(m[11]), float(m[30])])
    h = 0.1
    lo, hi = raw * (1 + h), raw * (1 - h)
    # Thresholds a quarter of a float32 ulp below x at instances 20, 40 and 50: above in float64,
    # equal in float32.
    def below(v):
        return float(v) - float(np.spacing(np.float32(v))) / 4.0
    imp = (below(x[50]), below(x[40]), below(x[20]))
    rule = LevelRule(3, on_distance, raw, lo, hi, imp)
    from instlod.runtime.native_select import GroupSelector  # noqa: PLC0415

    sel = GroupSelector(lib, centres, scale)
    rng = np.random.default_rng(0)
    for cur in (np.full(n, -1, np.int16), rng.integers(-1, 5, n).astype(np.int16), np.full(n, 3, np.int16),
                np.full(n, 1, np.int16)):
        want = apply_level_rule(rule, d, x, cur if (cur >= 0).any() else None)
        got = sel(np.zeros(3, np.float32), ortho, rule, cur)
        np.testing.assert_array_equal(got, want)
    if kind == "scale":  # x = d rising: the ties are where they are meant to be (fresh: no hysteresis)
        fresh = apply_level_rule(rule, d, x, None).tolist()
        assert fresh[10:12] == [0, 1] and fresh[29:31] == [1, 2] and fresh[50:52] == [2, 3]


def test_a_failed_abi_self_test_is_one_line_naming_the_checks_that_failed():
    """The compiled library's self-test report (a heading, one line a check) becomes the one line of the
    fallback note: its heading and the checks that failed."""
    report = ("the Embree library does not have the layout this build expects:\nversion=40400\n"
              "rtcIntersect1: tfar=5 geomID=3 primID=0\n"
              "  -> MAX_INSTANCE_LEVEL_COUNT==1 && INSTANCE_ARRAY layout: CONFIRMED; bytes past sizeof(RTCRayHit) untouched: yes\n"
              "rtcIntersect16 lane3: tfar=4.99999952 geomID=3 instID=5 instPrimID=1 (SOA words 6/7/8 *16+3) -> MISMATCH; guard ok\n"
              "ABI VERIFICATION FAILED\n")
    assert native._one_line(report) == (
        "the Embree library does not have the layout this build expects: rtcIntersect16 lane3: tfar=4.99999952 "
        "geomID=3 instID=5 instPrimID=1 (SOA words 6/7/8 *16+3) -> MISMATCH; guard ok; ABI VERIFICATION FAILED")
    assert native._one_line("no libembree4 found") == "no libembree4 found"
    assert native._one_line("heading:\nfirst\nsecond") == "heading: first; second"


def test_an_imposter_gives_a_ray_the_same_hit_alone_or_in_a_packet(tmp_path):
    """The lanes of a packet inside one instance take their nearest views from each other where their
    directions are close enough to prove them the same (ViewHint): every ray's hit is the one it gets
    traced alone, bit for bit, over a range of directions near and across the views' boundaries."""
    sc, pack, pos = grid_scene(tmp_path, "native", levels=1, yaw_step_deg=22.5)
    sc.set_levels([np.ones(len(pos), np.int16)])  # every instance the imposter
    cam = Camera.look_at([-4.0, -5.0, 3.0], [8.0, 8.0, 0.0], width=40, height=30, fov_y_deg=60.0)
    o, d = cam.rays()
    seeds = np.arange(len(o))
    together = sc.trace(o, d, seeds=seeds)
    assert (together.level == 1).sum() > 100
    for i in np.flatnonzero(together.level == 1)[::3]:
        alone = sc.trace(o[i:i + 1], d[i:i + 1], seeds=seeds[i:i + 1])
        assert alone.instance[0] == together.instance[i] and alone.distance[0] == together.distance[i], i
        np.testing.assert_array_equal(alone.normal_geometric[0], together.normal_geometric[i])
