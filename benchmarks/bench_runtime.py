"""Runtime benchmarks: arrangements, first frame, tracing, memory, LOD selection and rebuilds.

    .venv/bin/python benchmarks/bench_runtime.py [--quick] [--no-mitsuba] [--lod0-cap 200] [--threads 2]

Prints markdown tables and writes ``out/bench_runtime.json``.  Every configuration runs in a fresh
process (spawned), so "first frame" includes reading the pack arrays it needs and "memory" is the
process's peak resident size above its size after imports (embree's own memory is invisible to
Python, so the resident size is the honest figure; ``scene_bytes`` is the runtime's own estimate).

Scenes
  masts : 2,000 copies of assets/tower.glb (49,728 triangles at LOD0: 99 M triangles at full detail)
          on a jittered 60 m grid (2.7 km square), random yaw; camera 2 m above the ground at the
          field's edge, 640 x 360, 60 degrees.  Selection: error mode, 1 px, imposters below 16 px.
  demo  : assets/demo_ground.json (towers, trees, houses on a 4 km terrain, seen from 1.8 m above the ground), its camera at 640 x 360.
Peer: Mitsuba 3 ``llvm_ad_rgb`` with true instancing (one ``shapegroup`` per pack at LOD0, one
``instance`` per placement), ``ray_intersect_preliminary`` on the same rays.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from instlod.harness.tradeoff import _median_time, _peak_rss_bytes as _peak, _rss_bytes as _rss  # the harness's own

ROOT = Path(__file__).resolve().parents[1]
BUILD = ROOT / "out"  # the packs make demo bakes (the demo scene files point at ../out/)
PACKS = {name: BUILD / f"{name}.lodpack" for name in ("tower", "tree", "house")}
W, H = 640, 360


# ----------------------------------------------------------------------------------------------
# Scenes
# ----------------------------------------------------------------------------------------------

def mast_layout(n=2000, spacing=60.0, seed=7):
    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(n)))
    x, y = np.meshgrid(np.arange(side) * spacing, np.arange(side) * spacing)
    p = np.column_stack([x.ravel(), y.ravel(), np.zeros(side * side)])[:n]
    p[:, :2] += rng.uniform(-spacing / 4, spacing / 4, (n, 2))
    return p, rng.uniform(0, 360, n)


def mast_camera():
    from instlod.runtime.camera import Camera
    return Camera.look_at([1350.0, -40.0, 2.0], [1350.0, 1000.0, 12.0], width=W, height=H, fov_y_deg=60.0)


def build_scene(kind: str, arrangement: str, n_masts: int = 2000, threads: int = 2):
    """(scene, camera, lod settings) of a benchmark scene, packs freshly opened."""
    from instlod.runtime.lod import LodSettings
    from instlod.runtime.pack import load_pack
    from instlod.runtime.scene import Scene
    if kind == "masts":
        sc = Scene(arrangement=arrangement, threads=threads)
        pos, yaw = mast_layout()
        sc.add_group(load_pack(PACKS["tower"]), pos[:n_masts], yaw_deg=yaw[:n_masts])
        return sc, mast_camera(), LodSettings()
    if kind == "demo":
        import dataclasses
        from instlod.runtime.scenefile import load_scene_file
        sf = load_scene_file(ROOT / "assets" / "demo_ground.json", arrangement=arrangement, threads=threads)
        return sf.scene, dataclasses.replace(sf.camera, width=W, height=H), sf.lod
    raise ValueError(kind)


# ----------------------------------------------------------------------------------------------
# Measurements (each in a fresh process)
# ----------------------------------------------------------------------------------------------

def measure_ours(kind, arrangement, mode, n_masts, threads, repeat):
    import instlod.runtime.embree  # noqa: F401  (imports before the baseline)
    import instlod.runtime.scene  # noqa: F401
    from instlod.runtime.lod import LodSettings
    from instlod.runtime.trace import trace_camera
    base = _rss()
    sc, cam, lod = build_scene(kind, arrangement, n_masts, threads)
    if mode == "full":
        lod = LodSettings(mode="full")
    t0 = time.perf_counter()
    upd = sc.update(cam, lod)
    t1 = time.perf_counter()
    arr = sc.arrangement_snapshot()
    first = trace_camera(arr, cam, threads=threads, attributes=False)
    t2 = time.perf_counter()
    trace = _median_time(lambda: trace_camera(arr, cam, threads=threads, attributes=False), repeat)
    cpu0 = time.process_time()
    trace_camera(arr, cam, threads=threads, attributes=False)
    trace_cpu = time.process_time() - cpu0
    render = _median_time(lambda: sc.render(cam, lod=lod, threads=threads), max(1, repeat // 2))
    st = sc.stats()
    return {"kind": kind, "arrangement": arrangement, "mode": mode, "instances": st["instances"],
            "select_s": upd["update_s"], "build_s": upd["build_s"], "first_trace_s": t2 - t1,
            "first_frame_s": t2 - t0, "trace_s": trace, "trace_cpu_s": trace_cpu, "render_s": render,
            "rays": W * H, "rays_shot": int(first.pixels.size), "hits": int((first.hits.instance >= 0).sum()),
            "triangles": st["triangles"], "instanced_triangles": st["instanced_triangles"],
            "instances_per_level": st["instances_per_level"], "deep": st["deep_instances"],
            "scene_bytes": st["scene_bytes"], "embree_bytes": st["embree_bytes"],
            "memory_bytes": _peak() - base}


def measure_raw_embree(kind, threads, repeat):
    """The selected levels of every instance (cards included) flattened into ONE embree scene, traced
    with embreex directly on all W x H rays (no masks, no peeling): the throughput ceiling."""
    from instlod.runtime.embree import TriangleScene
    from instlod.runtime.arrangement import card_meshes, flatten_level
    base = _rss()
    sc, cam, lod = build_scene(kind, "flat", 2000, threads)
    sc.update(cam, lod)
    meshes = []
    origin = sc.origin
    for g in sc.groups:
        for level in np.unique(g.level):
            ids = np.flatnonzero(g.level == level)
            if level == g.imposter_level:
                meshes.append(card_meshes(g, ids, sc.up, origin))
            elif level >= 0:
                meshes.append(flatten_level(g, int(level), ids, sc.up, origin))
    if sc.terrain is not None:
        meshes.append(sc.terrain.mesh(origin))
    t = time.perf_counter()
    one = TriangleScene(meshes)
    build = time.perf_counter() - t
    o, d = cam.rays()
    o32 = (o - origin).astype(np.float32)
    d32 = d.astype(np.float32)
    trace = _median_time(lambda: one.intersect(o32, d32, threads=threads), repeat)
    r = one.intersect(o32, d32, threads=threads)
    return {"kind": kind, "triangles": one.triangles, "build_s": build, "trace_s": trace,
            "hits": int((r["geom"] >= 0).sum()), "memory_bytes": _peak() - base,
            "note": "alpha not applied: card hits count as hits"}


def measure_mitsuba(kind, threads, repeat):
    import drjit as dr
    import mitsuba as mi
    mi.set_variant("llvm_ad_rgb")
    dr.set_thread_count(threads)
    from instlod.runtime.lod import up_rotation
    base = _rss()
    sc, cam, lod = build_scene(kind, "flat", 2000, threads)
    t0 = time.perf_counter()
    d = {"type": "scene"}
    u = up_rotation(sc.up)
    origin = sc.origin
    for gi, g in enumerate(sc.groups):
        lv = g.pack.levels[0]
        mesh = mi.Mesh(f"m{gi}", lv.vertices, lv.triangles)
        prm = mi.traverse(mesh)
        prm["vertex_positions"] = mi.Float(np.ascontiguousarray(lv.positions).ravel())
        prm["faces"] = mi.UInt(np.ascontiguousarray(lv.indices).ravel())
        prm.update()
        sg = mi.load_dict({"type": "shapegroup", "m": mesh})
        d[f"sg{gi}"] = sg
        idx = np.arange(g.n)
        rot = g.rotations(idx, sc.up) * g.scales(idx)[:, None, None]
        for i in range(g.n):
            m = np.eye(4)
            m[:3, :3] = rot[i]
            m[:3, 3] = g.positions[i] - origin
            d[f"i{gi}_{i}"] = {"type": "instance", "shapegroup": sg, "to_world": mi.ScalarTransform4f(m)}
    if sc.terrain is not None:
        verts, idx = sc.terrain.mesh(origin)
        mesh = mi.Mesh("terrain", len(verts), len(idx))
        prm = mi.traverse(mesh)
        prm["vertex_positions"] = mi.Float(verts.ravel())
        prm["faces"] = mi.UInt(idx.ravel())
        prm.update()
        d["terrain"] = mesh
    scene = mi.load_dict(d)
    o, dd = cam.rays()
    o = (o - origin).astype(np.float32)
    dd = dd.astype(np.float32)
    ray = mi.Ray3f(mi.Point3f(*[mi.Float(np.ascontiguousarray(o[:, k])) for k in range(3)]),
                   mi.Vector3f(*[mi.Float(np.ascontiguousarray(dd[:, k])) for k in range(3)]))
    dr.eval(ray)
    build = time.perf_counter() - t0
    si = scene.ray_intersect_preliminary(ray)  # the first call compiles the kernel
    dr.eval(si.t, si.prim_index)
    np.array(si.t)
    first = time.perf_counter() - t0

    def go():
        s = scene.ray_intersect_preliminary(ray)
        dr.eval(s.t, s.prim_index, s.shape_index if hasattr(s, "shape_index") else s.prim_index)
        return np.array(s.t), np.array(s.prim_index)

    trace = _median_time(go, repeat)
    t = go()[0]
    return {"kind": kind, "build_s": build, "first_frame_s": first, "trace_s": trace,
            "hits": int(np.isfinite(t).sum()),
            "triangles_lod0": int(sum(g.n * g.pack.levels[0].triangles for g in sc.groups)),
            "memory_bytes": _peak() - base, "note": "first frame = build + first (kernel-compiling) trace"}


def measure_coverage(kind, threads, samples, arrangement="combined"):
    """Coverage AOVs at ``samples`` spp: the LOD frame against the LOD0 frame (instanced)."""
    from instlod.runtime.lod import LodSettings
    out = {}
    for mode in ("lod", "full"):
        sc, cam, lod = build_scene(kind, "instanced" if mode == "full" else arrangement, 2000, threads)
        if mode == "full":
            lod = LodSettings(mode="full")
        t = time.perf_counter()
        r = sc.render(cam, lod=lod, samples=samples, threads=threads)
        out[mode] = (r.coverage, r.instance, time.perf_counter() - t)
    cl, il, tl = out["lod"]
    c0, i0, t0 = out["full"]
    diff = np.abs(cl - c0)
    return {"kind": kind, "samples": samples, "coverage_lod": float(cl.sum()), "coverage_lod0": float(c0.sum()),
            "coverage_ratio": float(cl.sum() / max(c0.sum(), 1e-9)), "mean_abs_diff_per_pixel": float(diff.mean()),
            "mean_abs_diff_where_covered": float(diff[(cl > 0) | (c0 > 0)].mean()),
            "pixels_diff_over_0.25": int((diff > 0.25).sum()), "pixels_covered_lod0": int((c0 > 0).sum()),
            "centre_instance_agreement": float((il == i0)[(il >= 0) | (i0 >= 0)].mean()),
            "render_lod_s": tl, "render_lod0_s": t0}


def measure_selection(n, repeat):
    from instlod.runtime.camera import Camera
    from instlod.runtime.lod import LodSettings
    from instlod.runtime.pack import load_pack
    from instlod.runtime.scene import Scene
    rng = np.random.default_rng(3)
    side = 30_000.0
    pos = np.column_stack([rng.uniform(0, side, n), rng.uniform(0, side, n), np.zeros(n)])
    sc = Scene()
    sc.add_group(load_pack(PACKS["tree"]), pos, yaw_deg=rng.uniform(0, 360, n))
    t = time.perf_counter()
    sc.origin
    finalize = time.perf_counter() - t
    cam = Camera.look_at([side / 2, side / 2, 2.0], [side / 2, side, 2.0])
    lod = LodSettings()
    lv = sc.select(cam, lod)
    for g, x in zip(sc.groups, lv):
        g.level = x
    times, cpus = [], []
    for k in range(repeat):
        c = time.process_time()
        t = time.perf_counter()
        sc.select(Camera.look_at([side / 2 + k, side / 2, 2.0], [side / 2, side, 2.0]), lod)
        times.append(time.perf_counter() - t)
        cpus.append(time.process_time() - c)
    return {"instances": n, "select_s": statistics.median(times), "select_cpu_s": statistics.median(cpus),
            "finalize_s": finalize, "per_level": np.bincount(lv[0], minlength=4).tolist()}


def measure_lod_change(arrangement, n, threads, pattern):
    """1e5 instances (trees: 3,080 / 2,260 / 1,604 triangles and a card) over 6 km, levels chosen for
    a ground camera in the middle; then 10 % of them change level (``pattern``: "near" = the 10 %
    nearest to a point 500 m away, "random" = spread everywhere; each moves one level finer or
    coarser, the imposter included; "mesh" = 20 % start at LOD1, half of them go to LOD2) and the
    scene is rebuilt; against building that from scratch."""
    from instlod.runtime.camera import Camera
    from instlod.runtime.lod import LodSettings
    from instlod.runtime.pack import load_pack
    from instlod.runtime.scene import Scene
    rng = np.random.default_rng(5)
    side = 6000.0
    pos = np.column_stack([rng.uniform(0, side, n), rng.uniform(0, side, n), np.zeros(n)])
    yaw = rng.uniform(0, 360, n)

    def fresh():
        sc = Scene(arrangement=arrangement, threads=threads, deep_min_triangles=1024)
        sc.add_group(load_pack(PACKS["tree"]), pos, yaw_deg=yaw)
        return sc

    sc = fresh()
    cam = Camera.look_at([side / 2, side / 2, 2.0], [side / 2, side, 2.0], width=W, height=H)
    t = time.perf_counter()
    sc.update(cam, LodSettings())
    first = time.perf_counter() - t
    g = sc.groups[0]
    k = n // 10
    if pattern == "mesh":
        # Start with the 20 % nearest the camera at LOD1 (instanced in "combined"), the rest imposters;
        # then half of those (10 % of all) go to LOD2: a level change between instanced levels.
        near = np.argsort(np.linalg.norm(pos[:, :2] - [side / 2, side / 2], axis=1))[:2 * k]
        start = np.full(n, g.imposter_level, np.int16)
        start[near] = 1
        sc.set_levels([start])
    lv = g.level.copy()
    if pattern == "mesh":
        pick = rng.choice(near, k, replace=False)
        new = lv.copy()
        new[pick] = 2
    elif pattern == "near":
        pick = np.argsort(np.linalg.norm(pos[:, :2] - [side / 2, side / 2 + 500.0], axis=1))[:k]
    else:
        pick = rng.choice(n, k, replace=False)
    if pattern != "mesh":
        new = lv.copy()
        up = new[pick] < g.imposter_level
        new[pick] = np.where(up, new[pick] + 1, new[pick] - 1)
    u = sc.set_levels([new])
    st = sc.stats()
    # The same levels built from nothing.
    sc2 = fresh()
    sc2.origin
    t = time.perf_counter()
    u2 = sc2.set_levels([new])
    scratch = time.perf_counter() - t
    return {"arrangement": arrangement, "pattern": pattern, "instances": n, "first_update_s": first,
            "changed_instances": u["changed_instances"], "change_s": u["build_s"],
            "rebuilt_chunks": u["rebuilt_chunks"], "chunks": st["chunks"], "top_rebuilt": u["top_rebuilt"],
            "scratch_s": u2["build_s"], "scratch_total_s": scratch, "triangles": st["triangles"],
            "per_level": st["instances_per_level"]}


def run_isolated(fn, *args):
    ctx = mp.get_context("spawn")
    with ctx.Pool(1) as pool:
        return pool.apply(fn, args)


# ----------------------------------------------------------------------------------------------
# Driver
# ----------------------------------------------------------------------------------------------

def ensure_packs():
    missing = [n for n, p in PACKS.items() if not p.exists()]
    if not missing:
        return
    from instlod.bake.pipeline import bake_file
    BUILD.mkdir(exist_ok=True)
    for name in missing:
        print(f"baking assets/{name}.glb -> {PACKS[name]}", flush=True)
        bake_file(ROOT / "assets" / f"{name}.glb", PACKS[name])


def ms(x):
    return f"{x * 1e3:.1f}"


def mb(x):
    return f"{x / 1e6:.0f}"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--quick", action="store_true", help="skip the slow parts (LOD0 baseline, 16 spp coverage)")
    ap.add_argument("--no-mitsuba", action="store_true")
    ap.add_argument("--lod0-cap", type=int, default=200, help="masts in the flattened-LOD0 baseline")
    ap.add_argument("--samples", type=int, default=16, help="samples per pixel of the coverage comparison")
    ap.add_argument("--out", default=str(BUILD / "bench_runtime.json"))
    args = ap.parse_args(argv)
    ensure_packs()
    if not (ROOT / "assets" / "demo_ground.json").exists():
        raise SystemExit("assets/demo_ground.json missing: run assets/make_demo_scene.py")
    results = {"machine": {"cpus": os.cpu_count(), "load_avg_start": os.getloadavg()}, "args": vars(args)}
    th, rep = args.threads, args.repeat

    print(f"# instlod runtime benchmark ({W}x{H} primary rays, {th} threads, load {os.getloadavg()[0]:.2f})\n")
    frames = []
    for kind in ("masts", "demo"):
        for arrangement in ("combined", "instanced", "flat"):
            frames.append(run_isolated(measure_ours, kind, arrangement, "lod", 2000, th, rep))
            print(f"  {kind} {arrangement}: first frame {frames[-1]['first_frame_s']:.3f} s", flush=True)
        frames.append(run_isolated(measure_ours, kind, "instanced", "full", 2000, th, rep))
    if not args.quick:
        frames.append(run_isolated(measure_ours, "masts", "flat", "full", args.lod0_cap, th, max(2, rep // 2)))
    results["frames"] = frames
    peers = []
    if not args.no_mitsuba:
        for kind in ("masts", "demo"):
            try:
                peers.append(run_isolated(measure_mitsuba, kind, th, rep))
            except Exception as err:  # noqa: BLE001 (report and carry on)
                peers.append({"kind": kind, "error": f"{type(err).__name__}: {err}"})
    results["mitsuba"] = peers
    raw = [run_isolated(measure_raw_embree, kind, th, rep) for kind in ("masts", "demo")]
    results["raw_embree"] = raw

    print("\n## Frames (first frame = select + build + trace; trace = hits only, median)\n")
    print("| scene | arrangement | levels | instances | per level (imposter last) | embree tris | select ms | "
          "build ms | first frame ms | trace ms | trace cpu ms | render ms | rays shot | scene MB | RSS MB |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for f in frames:
        print(f"| {f['kind']} | {f['arrangement']} | {f['mode']} | {f['instances']} | {f['instances_per_level']} | "
              f"{f['triangles']:,} | {ms(f['select_s'])} | {ms(f['build_s'])} | {ms(f['first_frame_s'])} | "
              f"{ms(f['trace_s'])} | {ms(f['trace_cpu_s'])} | {ms(f['render_s'])} | {f['rays_shot']} | "
              f"{mb(f['scene_bytes'])} | {mb(f['memory_bytes'])} |")
    print("\n## Peers on the same rays\n")
    print("| scene | peer | triangles | build ms | first frame ms | trace ms | hits | RSS MB |")
    print("|---|---|---|---|---|---|---|---|")
    for p in peers:
        if "error" in p:
            print(f"| {p['kind']} | Mitsuba 3 instanced LOD0 | - | {p['error']} | | | | |")
            continue
        print(f"| {p['kind']} | Mitsuba 3 llvm_ad_rgb, instanced, LOD0 | {p['triangles_lod0']:,} | {ms(p['build_s'])} | "
              f"{ms(p['first_frame_s'])} | {ms(p['trace_s'])} | {p['hits']} | {mb(p['memory_bytes'])} |")
    for r in raw:
        print(f"| {r['kind']} | raw embreex, one scene of the selected levels, all {W * H} rays | "
              f"{r['triangles']:,} | {ms(r['build_s'])} | - | {ms(r['trace_s'])} | {r['hits']} | "
              f"{mb(r['memory_bytes'])} |")

    print("\n## LOD selection (Scene.select, 1 camera, error mode with hysteresis; median of runs)\n")
    sel = [run_isolated(measure_selection, n, 7) for n in (10_000, 100_000, 1_000_000)]
    results["selection"] = sel
    print("| instances | select ms | select cpu ms | finalize (once) ms |")
    print("|---|---|---|---|")
    for s in sel:
        print(f"| {s['instances']:,} | {ms(s['select_s'])} | {ms(s['select_cpu_s'])} | {ms(s['finalize_s'])} |")

    print("\n## LOD change: 1e5 trees, 10 % change level (one level up or down), rebuild vs from scratch\n")
    chg = [run_isolated(measure_lod_change, a, 100_000, th, p) for p in ("mesh", "near", "random")
           for a in ("combined", "instanced", "flat") if not (args.quick and a == "flat")]
    results["lod_change"] = chg
    print("| arrangement | which 10 % | changed | rebuild ms | chunks rebuilt | top rebuilt | from scratch ms | "
          "embree tris | per level |")
    print("|---|---|---|---|---|---|---|---|---|")
    for c in chg:
        print(f"| {c['arrangement']} | {c['pattern']} | {c['changed_instances']} | {ms(c['change_s'])} | "
              f"{c['rebuilt_chunks']}/{c['chunks']} | {c['top_rebuilt']} | {ms(c['scratch_s'])} | "
              f"{c['triangles']:,} | {c['per_level']} |")

    if not args.quick:
        print(f"\n## LOD frame vs LOD0 frame (coverage AOV, {args.samples} spp)\n")
        cov = [run_isolated(measure_coverage, kind, th, args.samples) for kind in ("masts", "demo")]
        results["coverage"] = cov
        print("| scene | coverage LOD / LOD0 | mean abs diff per pixel | mean abs diff (covered px) | "
              "px with diff > 0.25 | px covered at LOD0 | centre-sample instance agreement |")
        print("|---|---|---|---|---|---|---|")
        for c in cov:
            print(f"| {c['kind']} | {c['coverage_ratio']:.3f} | {c['mean_abs_diff_per_pixel']:.4f} | "
                  f"{c['mean_abs_diff_where_covered']:.3f} | {c['pixels_diff_over_0.25']} | {c['pixels_covered_lod0']} | "
                  f"{c['centre_instance_agreement']:.3f} |")
    results["machine"]["load_avg_end"] = os.getloadavg()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(results, indent=2, default=float))
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    sys.exit(main())
