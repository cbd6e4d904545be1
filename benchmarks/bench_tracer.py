"""The compiled tracer against the embreex one and Mitsuba 3 (true instancing), same rays, one run.

    .venv/bin/python benchmarks/bench_tracer.py [--scenes masts,demo,mixed] [--scaling 1e3,1e4,1e5,1e6]
        [--threads 2] [--repeat 7] [--paired-rounds 15] [--no-mitsuba] [--no-embreex]
        [--json out/bench_tracer.json]

Every configuration is measured in a fresh spawned process (first frame and peak memory are its own).
Per scene and configuration, 640 x 360 primary rays, 1 sample a pixel:

* ``first frame``: load the packs, select, build, trace once (Mitsuba: build + the first, kernel-
  compiling trace);
* ``trace``: median of ``--repeat`` traces of the camera's rays, distances and ids only:
  instlod ``trace_camera(..., attributes=False)`` (rays generated in the call; the compiled tracer
  makes them in compiled code), Mitsuba ``ray_intersect_preliminary`` on the same rays built once in
  numpy (its fastest path: the rays are already evaluated);
* ``trace, given rays``: instlod ``Scene.trace`` on those prebuilt rays (the harness's ``hit-ray`` path);
* ``memory``: peak resident size above the size after imports;
* ``nothing drawn`` (compiled tracer): the same scene and rays with no instance drawn
  (``Scene.set_levels`` all -1): ray generation, the top level's instance boxes, the terrain, the
  outputs.  No choice of levels can trace below it: it bounds what LOD can buy on the scene.
* ``every instance the imposter`` (compiled tracer): the relief imposter for every instance that
  has one, and the same with flat cards (``INSTLOD_FLAT_CARDS=1``: one plane and one texel a ray, the
  least any imposter met in a user-geometry callback can cost): what an imposter costs a ray
  against a mesh level, on the same boxes.
* ``same process`` (``--paired-rounds``): per scene, LOD0, 1 px / 16 px, nothing drawn and every
  instance the relief imposter (``Scene.set_levels`` between them) and Mitsuba on the same rays, all
  in one process, interleaved in a rotating order: median times and the median over rounds of each
  one's ratio to LOD0 in the same round (a process here can run up to 1.5x faster or slower than the
  one before it; within one process the ratios hold).

Hits are compared ray by ray with the compiled tracer at full detail: the same instance (or both
nothing) on the fraction reported; Mitsuba does not alpha-test, so rays it ends on a MASK or BLEND
material are left out of its comparison (the demo's leaf cards).

Scenes
  masts : 2,000 copies of assets/tower.glb (49,728 triangles) on a jittered 60 m grid, camera 2 m up at
          the field's edge (the runtime benchmark's).
  demo  : assets/demo_scene.json (towers, trees, houses on 4 km of terrain) at 640 x 360.
  mixed : 4,100 opaque instances on 3 km: 1,500 lattice towers, 2,000 vehicles (CesiumMilkTruck) and
          600 statues (spot), from ../shared/realassets (the house stands in for each where missing),
          camera 25 m up looking ~3 km out.
Scaling: 1e3 .. 1e6 towers ~30 m apart on a square, camera 25 m up at one edge: first update (build),
a 10 m camera move (update, median of 5, and how many instances changed level), a trace, and a level
change of 10 % of the instances by one level; compiled tracer, and the embreex tracer up to 1e5.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing as mp
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from instlod.harness.peers import _Placements, mitsuba_scene
from instlod.harness.tradeoff import _median_time, _peak_rss_bytes as _peak, _rss_bytes as _rss  # the harness's own

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "out"
PACK_DIR = OUT / "bench-packs"
REAL = ROOT.parent / "shared" / "realassets"
W, H = 640, 360


# ----------------------------------------------------------------------------------------------
# Packs and scenes
# ----------------------------------------------------------------------------------------------

def pack_path(name: str) -> Path:
    """A baked pack of a bundled or real asset, baked once into out/bench-packs/ (content-cached)."""
    sources = {"tower": ROOT / "assets" / "tower.glb", "tree": ROOT / "assets" / "tree.glb",
               "house": ROOT / "assets" / "house.glb", "truck": REAL / "CesiumMilkTruck.glb",
               "spot": REAL / "spot" / "spot_triangulated.obj"}
    src = sources[name]
    if not src.exists():
        return pack_path("house")
    out = PACK_DIR / f"{name}.lodpack"
    if not out.exists():
        PACK_DIR.mkdir(parents=True, exist_ok=True)
        print(f"baking {src} -> {out}", file=sys.stderr, flush=True)
        subprocess.run([str(Path(sys.executable).with_name("instlod")), "bake", str(src), "-o", str(out), "-q"],
                       check=True)
    return out


def ensure_demo_packs() -> None:
    for name in ("tower", "tree", "house"):
        out = OUT / f"{name}.lodpack"
        if not out.exists():
            OUT.mkdir(exist_ok=True)
            subprocess.run([str(Path(sys.executable).with_name("instlod")), "bake", str(ROOT / "assets" / f"{name}.glb"),
                            "-o", str(out), "-q"], check=True)


def mast_layout(n=2000, spacing=60.0, seed=7):
    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(n)))
    x, y = np.meshgrid(np.arange(side) * spacing, np.arange(side) * spacing)
    p = np.column_stack([x.ravel(), y.ravel(), np.zeros(side * side)])[:n]
    p[:, :2] += rng.uniform(-spacing / 4, spacing / 4, (n, 2))
    return p, rng.uniform(0, 360, n)


def build(kind: str, tracer: str | None, threads: int):
    """(scene, camera, lod settings) of a benchmark scene, packs freshly opened."""
    from instlod.runtime import Camera, LodSettings, Scene, load_pack
    if kind == "masts":
        sc = Scene(arrangement=tracer, threads=threads)
        pos, yaw = mast_layout()
        sc.add_group(load_pack(pack_path("tower")), pos, yaw_deg=yaw)
        cam = Camera.look_at([1350.0, -40.0, 2.0], [1350.0, 1000.0, 12.0], width=W, height=H, fov_y_deg=60.0)
        return sc, cam, LodSettings()
    if kind == "demo":
        from instlod.runtime.scenefile import load_scene_file
        sf = load_scene_file(ROOT / "assets" / "demo_scene.json", arrangement=tracer, threads=threads)
        return sf.scene, dataclasses.replace(sf.camera, width=W, height=H), sf.lod
    if kind == "mixed":
        rng = np.random.default_rng(11)
        sc = Scene(arrangement=tracer, threads=threads)
        for name, n in (("tower", 1500), ("truck", 2000), ("spot", 600)):
            p = np.column_stack([rng.uniform(0, 3000, n), rng.uniform(0, 3000, n), np.zeros(n)])
            scale = 4.0 if name == "spot" else 1.0  # spot is ~1 unit: a statue of ~4 m
            sc.add_group(load_pack(pack_path(name)), p, yaw_deg=rng.uniform(0, 360, n), scale=scale)
        cam = Camera.look_at([1500.0, -30.0, 25.0], [1500.0, 3000.0, 0.0], width=W, height=H, fov_y_deg=60.0)
        return sc, cam, LodSettings()
    raise ValueError(kind)


def imposter_levels(sc) -> list:
    """Per group (n,) int16 levels: every instance the imposter (LOD0 for a pack without one)."""
    return [np.full(g.n, len(g.pack.levels) if g.pack.imposter is not None else 0, np.int16) for g in sc.groups]


def mitsuba_trace(sc, cam, threads):
    """(Mitsuba's instanced LOD0 scene's table, ``go``): ``go()`` traces ``cam``'s rays (built once,
    scene-relative float32) with ``ray_intersect_preliminary`` and returns (t, registry ids) as numpy,
    so the kernel has finished when it returns.  ``mi.set_variant`` and the thread count set here."""
    import drjit as dr
    import mitsuba as mi
    mi.set_variant("llvm_ad_rgb")
    dr.set_thread_count(threads)
    scene, table = mitsuba_scene(_Placements(sc))
    o, d = cam.rays()
    o32, d32 = (o - sc.origin).astype(np.float32), d.astype(np.float32)
    ray = mi.Ray3f(mi.Point3f(*[mi.Float(np.ascontiguousarray(o32[:, k])) for k in range(3)]),
                   mi.Vector3f(*[mi.Float(np.ascontiguousarray(d32[:, k])) for k in range(3)]))
    dr.eval(ray)

    def go():
        si = scene.ray_intersect_preliminary(ray)
        inst = dr.reinterpret_array(mi.UInt32, si.instance)
        dr.eval(si.t, si.prim_index, inst)
        return np.array(si.t), np.array(inst, dtype=np.int64)
    return table, go


# ----------------------------------------------------------------------------------------------
# Measurements (each in a fresh process)
# ----------------------------------------------------------------------------------------------

def measure_instlod(kind, tracer, mode, threads, repeat):
    import instlod.runtime  # noqa: F401  (imports before the baseline)
    from instlod.runtime import LodSettings
    from instlod.runtime.trace import trace_camera
    base = _rss()
    t0 = time.perf_counter()
    sc, cam, lod = build(kind, tracer, threads)
    if mode == "flat":  # this process's imposters are flat cards (read when the first instance shows one)
        os.environ["INSTLOD_FLAT_CARDS"] = "1"
    if mode == "full":
        lod = LodSettings(mode="full")
    upd = sc.update(cam, lod)
    if mode == "none":
        sc.set_levels([np.full(g.n, -1) for g in sc.groups])
    if mode in ("relief", "flat"):
        sc.set_levels(imposter_levels(sc))
    arr = sc.arrangement_snapshot()
    trace_camera(arr, cam, threads=threads, attributes=False)
    first = time.perf_counter() - t0
    trace = _median_time(lambda: trace_camera(arr, cam, threads=threads, attributes=False), repeat)
    o, d = cam.rays()
    given = _median_time(lambda: sc.trace(o, d, threads=threads, attributes=False), repeat)
    h = sc.trace(o, d, threads=threads, attributes=False)
    st = sc.stats()
    alpha = _alpha_hits(sc, h)
    return {"kind": kind, "who": f"instlod {sc.arrangement}", "mode": mode, "first_frame_s": first,
            "update_s": upd["update_s"] + upd["build_s"], "trace_s": trace, "trace_given_s": given,
            "memory_bytes": _peak() - base, "instances": st["instances"],
            "instances_per_level": st["instances_per_level"], "triangles": st["instanced_triangles"],
            "instance": h.instance.tolist(), "alpha_hit": alpha.tolist()}


def _alpha_hits(sc, h) -> np.ndarray:
    """(n,) bool: the ray ends on a MASK/BLEND material (or an imposter card)."""
    from instlod.runtime.materials import pack_look
    out = np.zeros(h.instance.shape, bool)
    for gi, g in enumerate(sc.groups):
        sel = np.flatnonzero(h.group == gi)
        if sel.size == 0:
            continue
        look = pack_look(g.pack)
        lv = h.level[sel]
        card = lv == g.imposter_level
        out[sel[card]] = True
        for level in np.unique(lv[~card]):
            s = sel[lv == level]
            out[s] = look.alpha_test[look.face_materials(int(level))[h.triangle[s]]]
    return out


def measure_mitsuba(kind, threads, repeat):
    import mitsuba as mi
    mi.set_variant("llvm_ad_rgb")  # before the baseline, as the imports
    base = _rss()
    t0 = time.perf_counter()
    sc, cam, _ = build(kind, "combined", threads)
    table, go = mitsuba_trace(sc, cam, threads)
    go()
    first = time.perf_counter() - t0
    trace = _median_time(go, repeat)
    t, r = go()
    inst = np.where((r > 0) & (r < table.size), table[np.clip(r, 0, table.size - 1)], -1)
    inst = np.where(np.isfinite(t), inst, -1)
    return {"kind": kind, "who": "Mitsuba 3 llvm_ad_rgb (instanced)", "mode": "full", "first_frame_s": first,
            "update_s": 0.0, "trace_s": trace, "trace_given_s": trace, "memory_bytes": _peak() - base,
            "instances": int(sum(g.n for g in sc.groups)), "instances_per_level": None,
            "triangles": int(sum(g.n * g.pack.levels[0].triangles for g in sc.groups)),
            "instance": inst.tolist(), "alpha_hit": None}


PAIRED = ("full", "lod", "none", "relief")


def measure_paired(kind, threads, rounds, mitsuba):
    """Trace times of one scene at LOD0, 1 px / 16 px, nothing drawn and every instance the relief
    imposter (``Scene.set_levels`` between them) and of Mitsuba on the same rays, all in this one
    process, the configurations interleaved ``rounds`` times in a rotating order: per configuration the
    median time and the median over rounds of its ratio to LOD0 in the same round (robust to a machine
    whose speed drifts between processes or minutes)."""
    from instlod.runtime.trace import trace_camera
    sc, cam, lod = build(kind, "native", threads)
    sc.update(cam, lod)
    levels = {"lod": [g.level.copy() for g in sc.groups], "full": [np.zeros(g.n, np.int16) for g in sc.groups],
              "none": [np.full(g.n, -1, np.int16) for g in sc.groups],
              "relief": imposter_levels(sc)}
    go = {}
    for name in PAIRED:
        def run(name=name):
            sc.set_levels(levels[name])
            arr = sc.arrangement_snapshot()
            t = time.perf_counter()
            trace_camera(arr, cam, threads=threads, attributes=False)
            return time.perf_counter() - t
        go[name] = run
    if mitsuba:
        _, mi_go = mitsuba_trace(sc, cam, threads)

        def run_mi():
            t = time.perf_counter()
            mi_go()
            return time.perf_counter() - t
        go["mitsuba"] = run_mi
    names = list(go)
    for name in names:  # warm: first builds, kernels compiled
        go[name]()
        go[name]()
    times = {n: [] for n in names}
    for r in range(rounds):
        for name in names[r % len(names):] + names[:r % len(names)]:
            times[name].append(go[name]())
    return {"kind": kind, "rounds": rounds,
            "median_s": {n: statistics.median(v) for n, v in times.items()},
            "vs_lod0": {n: statistics.median([a / b for a, b in zip(v, times["full"])]) for n, v in times.items()}}


def measure_scaling(n, tracer, threads):
    from instlod.runtime import Camera, LodSettings, Scene, load_pack
    from instlod.runtime.trace import trace_camera
    rng = np.random.default_rng(1)
    side = 30.0 * np.sqrt(n)
    p = np.column_stack([rng.uniform(0, side, n), rng.uniform(0, side, n), np.zeros(n)])
    pack = load_pack(pack_path("tower"))
    base = _rss()
    sc = Scene(arrangement=tracer, threads=threads)
    sc.add_group(pack, p, yaw_deg=rng.uniform(0, 360, n))
    cam = Camera.look_at([side / 2, -50.0, 25.0], [side / 2, side / 2, 0.0], width=W, height=H)
    lod = LodSettings(error_px=1.0, imposter_px=16.0)
    t = time.perf_counter()
    sc.update(cam, lod)
    first = time.perf_counter() - t
    arr = sc.arrangement_snapshot()
    trace = _median_time(lambda: trace_camera(arr, cam, threads=threads, attributes=False), 3)
    moves, changed = [], []
    for k in range(1, 6):
        c = dataclasses.replace(cam, position=cam.position + [0.0, 10.0 * k, 0.0])
        t = time.perf_counter()
        u = sc.update(c, lod)
        moves.append(time.perf_counter() - t)
        changed.append(u["changed_instances"])
    # A level change of 10 % of the instances by one level (mesh levels up, the imposter down).
    lv = sc.groups[0].level.copy()
    sel = rng.choice(n, n // 10, replace=False)
    top = sc.groups[0].imposter_level
    lv[sel] = np.where(lv[sel] < top, lv[sel] + 1, lv[sel] - 1)
    t = time.perf_counter()
    sc.set_levels([lv])
    change = time.perf_counter() - t
    return {"n": n, "who": sc.arrangement, "first_update_s": first, "trace_s": trace,
            "move_update_s": statistics.median(moves), "move_changed": int(statistics.median(changed)),
            "change_10pct_s": change, "memory_bytes": _peak() - base,
            "instances_per_level": sc.stats()["instances_per_level"]}


def run_isolated(fn, *args):
    ctx = mp.get_context("spawn")
    with ctx.Pool(1) as pool:
        return pool.apply(fn, args)


# ----------------------------------------------------------------------------------------------
# Driver
# ----------------------------------------------------------------------------------------------

def agreement(a: list, b: list, skip=None) -> float:
    a, b = np.asarray(a), np.asarray(b)
    keep = np.ones(a.shape, bool) if skip is None else ~np.asarray(skip)
    return float((a[keep] == b[keep]).mean())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default="masts,demo,mixed")
    ap.add_argument("--scaling", default="1e3,1e4,1e5,1e6")
    ap.add_argument("--embreex-scaling-max", type=float, default=1e5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--no-mitsuba", action="store_true")
    ap.add_argument("--no-embreex", action="store_true")
    ap.add_argument("--paired-rounds", type=int, default=15,
                    help="rounds of the same-process comparison per scene (0: none) [15]")
    ap.add_argument("--json", default=str(OUT / "bench_tracer.json"))
    a = ap.parse_args(argv)
    from instlod.runtime import native
    ok, why = native.available()
    if not ok:
        sys.exit(f"the compiled tracer is not available: {why}")
    ensure_demo_packs()
    load = os.getloadavg()[0]
    rows, scaling = [], []
    for kind in [s for s in a.scenes.split(",") if s]:
        ref = None
        for tracer, mode in [("native", "full"), ("native", "lod"), ("native", "none"), ("native", "relief"),
                             ("native", "flat")] + (
                [] if a.no_embreex else [("combined", "full"), ("combined", "lod")]):
            print(f"{kind}: instlod {tracer} {mode}", file=sys.stderr, flush=True)
            r = run_isolated(measure_instlod, kind, tracer, mode, a.threads, a.repeat)
            if ref is None:
                ref = r
            r["same_hits"] = agreement(r["instance"], ref["instance"])
            rows.append(r)
        if not a.no_mitsuba:
            print(f"{kind}: Mitsuba", file=sys.stderr, flush=True)
            try:
                r = run_isolated(measure_mitsuba, kind, a.threads, a.repeat)
            except Exception as err:  # noqa: BLE001
                print(f"  Mitsuba failed: {type(err).__name__}: {err}", file=sys.stderr)
            else:
                r["same_hits"] = agreement(r["instance"], ref["instance"], skip=ref["alpha_hit"])
                rows.append(r)
    paired = []
    for kind in [s for s in a.scenes.split(",") if s] if a.paired_rounds > 0 else []:
        print(f"{kind}: paired, one process", file=sys.stderr, flush=True)
        try:
            paired.append(run_isolated(measure_paired, kind, a.threads, a.paired_rounds, not a.no_mitsuba))
        except Exception as err:  # noqa: BLE001 (Mitsuba missing: without it)
            print(f"  with Mitsuba failed ({type(err).__name__}: {err}); without", file=sys.stderr)
            paired.append(run_isolated(measure_paired, kind, a.threads, a.paired_rounds, False))
    for n in [int(float(x)) for x in a.scaling.split(",") if x]:
        for tracer in ["native"] + ([] if a.no_embreex or n > a.embreex_scaling_max else ["combined"]):
            print(f"scaling {n:g}: {tracer}", file=sys.stderr, flush=True)
            scaling.append(run_isolated(measure_scaling, n, tracer, a.threads))
    print(report(rows, scaling, a, load, paired))
    Path(a.json).parent.mkdir(parents=True, exist_ok=True)
    for r in rows:
        r.pop("instance", None)
        r.pop("alpha_hit", None)
    Path(a.json).write_text(json.dumps({"rows": rows, "scaling": scaling, "paired": paired, "threads": a.threads,
                                        "load_before": load, "load_after": os.getloadavg()[0]}, indent=1))
    return 0


def report(rows, scaling, a, load, paired=()) -> str:
    out = [f"{a.threads} threads, {W} x {H} rays, 1 sample a pixel; load average {load:.2f} before, "
           f"{os.getloadavg()[0]:.2f} after.", ""]
    for kind in dict.fromkeys(r["kind"] for r in rows):
        rs = [r for r in rows if r["kind"] == kind]
        mi = next((r for r in rs if r["who"].startswith("Mitsuba")), None)
        full = next(r for r in rs if r["who"] == "instlod native" and r["mode"] == "full")
        out += [f"**{kind}** ({full['instances']:,} instances)", "",
                "| tracer | levels | triangles | first frame s | trace ms | trace, given rays ms | vs Mitsuba full "
                "| vs own full | same hits | memory MB |", "|---|---|---|---|---|---|---|---|---|---|"]
        for r in rs:
            own = next(x for x in rs if x["who"] == r["who"] and x["mode"] == "full")
            vs_mi = f"{r['trace_s'] / mi['trace_s']:.2f}x" if mi else "-"
            lv = {"full": "LOD0", "none": "nothing drawn (the floor)", "relief": "every instance the imposter",
                  "flat": "every instance the imposter, flat cards"}.get(
                r["mode"], "1 px / 16 px " + str(r["instances_per_level"]))
            same = "-" if r["mode"] == "none" else f"{100 * r['same_hits']:.2f} %"
            out.append(f"| {r['who']} | {lv} | {r['triangles']:,} | {r['first_frame_s']:.2f} | "
                       f"{r['trace_s'] * 1e3:.1f} | {r['trace_given_s'] * 1e3:.1f} | {vs_mi} | "
                       f"{own['trace_s'] / r['trace_s']:.2f}x faster | {same} | "
                       f"{r['memory_bytes'] / 1e6:.0f} |")
        floor = next((r for r in rs if r["mode"] == "none"), None)
        if floor:
            out.append(f"\nNothing drawn traces in {floor['trace_s'] / full['trace_s']:.2f} of LOD0's time: "
                       f"3x faster than LOD0 ({full['trace_s'] * 1e3 / 3:.1f} ms) is "
                       f"{'below' if full['trace_s'] / 3 < floor['trace_s'] else 'above'} that floor"
                       + (f", half Mitsuba's ({mi['trace_s'] * 1e3 / 2:.1f} ms) "
                          f"{'below' if mi['trace_s'] / 2 < floor['trace_s'] else 'above'} it." if mi else "."))
        relief = next((r for r in rs if r["mode"] == "relief"), None)
        flat = next((r for r in rs if r["mode"] == "flat"), None)
        if floor and relief and flat:
            above = lambda r: (r["trace_s"] - floor["trace_s"]) * 1e3  # noqa: E731
            out.append(f"Above that floor: LOD0 {above(full):.1f} ms, every instance the relief imposter "
                       f"{above(relief):.1f} ms, flat cards {above(flat):.1f} ms (the least an imposter met "
                       "in a callback costs).")
        out.append("")
    if paired:
        labels = {"full": "LOD0", "lod": "1 px / 16 px", "none": "nothing drawn", "relief": "every instance the imposter",
                  "mitsuba": "Mitsuba LOD0"}
        names = [n for n in labels if any(n in p["median_s"] for p in paired)]
        out += [f"**Same process** (every configuration of a scene traced in one process, interleaved "
                f"{paired[0]['rounds']} rounds; median ms, and in brackets the median over rounds of the ratio to "
                "LOD0 traced in the same round)", "",
                "| scene | " + " | ".join(labels[n] for n in names) + " | LOD0 vs Mitsuba (target <= 1.5x) |",
                "|---|" + "---|" * (len(names) + 1)]
        for p in paired:
            cells = [f"{p['median_s'][n] * 1e3:.1f} ({p['vs_lod0'][n]:.2f})" if n in p["median_s"] else "-" for n in names]
            vs_mi = f"{1.0 / p['vs_lod0']['mitsuba']:.2f}x" if "mitsuba" in p["vs_lod0"] else "-"
            out.append(f"| {p['kind']} | " + " | ".join(cells) + f" | {vs_mi} |")
        out.append("")
    if scaling:
        out += ["**Scaling** (towers ~30 m apart, 1 px / 16 px)", "",
                "| instances | tracer | first update s | 10 m move: update ms (changed) | 10 % level change ms "
                "| trace ms | memory MB |", "|---|---|---|---|---|---|---|"]
        for s in scaling:
            out.append(f"| {s['n']:,} | {s['who']} | {s['first_update_s']:.2f} | {s['move_update_s'] * 1e3:.1f} "
                       f"({s['move_changed']}) | {s['change_10pct_s'] * 1e3:.1f} | {s['trace_s'] * 1e3:.1f} | "
                       f"{s['memory_bytes'] / 1e6:.0f} |")
    return "\n".join(out)


if __name__ == "__main__":
    sys.exit(main())
