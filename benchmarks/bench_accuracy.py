#!/usr/bin/env python3
"""Coverage accuracy of 1 px / 16 px on every asset, one asset class per scene, from low and high cameras.

For every asset under ``assets/`` and ``../shared/realassets`` (missing ones are skipped): bake a default
pack (cached in ``OUT/packs``; ``--rebake`` to redo), scale it to a bounding radius of ``--radius-m``
metres (every class then shows the same range of on-screen sizes), scatter ``--instances`` of it with
random yaw over 4 x 4 km of flat ground, and measure with ``instlod bench``'s own harness
(:func:`instlod.harness.report.run_bench`: LOD0 everywhere with two seeds for the noise floor, then
1 px / 16 px, hysteresis 0.1, 16 spp, in this process) from four cameras:

* ``ground``: 2 m above the ground, looking level (the horizon across the frame);
* ``low``: 25 m up, looking at the ground 3 km out;
* ``high``: 900 m up, 25 degrees down;
* ``steep``: 400 m up, 60 degrees down.

Targets (issue 11): ``|coverage_bias| <= 3 %`` and ``coverage_error <= floor + 0.03`` for every asset and
camera, and the same on the demo scene (``assets/demo_scene.json`` from 60 m up and
``assets/demo_ground.json`` from 1.8 m, per group).  Trace time: the relief imposters against the flat
ray-facing cards of before (``INSTLOD_FLAT_CARDS=1``), same packs, same run: at most +10 %.

    .venv/bin/python benchmarks/bench_accuracy.py [--only NAME,...] [--cameras ground,low,...]
        [--width 320 --height 180] [--instances 400] [-o out/bench-accuracy] [--rebake] [--no-flat]
        [--imposter-layout default|dense] [--layouts N]

``--layouts N`` measures every asset and camera on N random layouts (seeds 7, 8, ...; the first is the
single-layout run's) and judges the row by their mean: one layout's bias moves by several points
between layouts (the tower from the ground: +16.6 / +18.6 / +7.3 % on seeds 7, 8, 9).

``--imposter-layout dense`` bakes the packs with the dense imposter layout (``instlod bake
--imposter-layout dense``: 4 x 16 views) into ``out/bench-accuracy-dense`` by default, so its packs never
clash with the default layout's.  Every bake's wall time is kept beside its pack (``NAME.bake.json``,
read again when the pack is cached), and each row records the pack's atlas bytes (the imposter blobs as
stored) and that bake time.

Writes ``OUT/accuracy.json`` and prints the table.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
REAL = ROOT.parent / "shared" / "realassets"

#: (name, path relative to the root or to ../shared/realassets, class)
ASSETS = [("tower", ROOT / "assets" / "tower.glb", "lattice tower"),
          ("tree", ROOT / "assets" / "tree.glb", "alpha-card tree"),
          ("house", ROOT / "assets" / "house.glb", "building"),
          ("BoxTextured", REAL / "BoxTextured.glb", "textured box"),
          ("Duck", REAL / "Duck.glb", "statue"),
          ("CesiumMilkTruck", REAL / "CesiumMilkTruck.glb", "textured vehicle"),
          ("pine_tree", REAL / "pine_tree.glb", "alpha-card conifer"),
          ("spot", REAL / "spot" / "spot_triangulated.obj", "scanned animal"),
          ("spider", REAL / "spider" / "spider.obj", "thin legs"),
          ("soup", REAL / "soup.stl", "triangle soup")]

#: name -> (camera position, look-at point) over the field [0, 4000] x [0, 4000], +Z up.
CAMERAS = {
    "ground": ([2000.0, 10.0, 2.0], [2000.0, 3000.0, 2.0]),
    "low": ([2000.0, 10.0, 25.0], [2000.0, 3010.0, 0.0]),
    "high": ([2000.0, 2000.0 - 900.0 / math.tan(math.radians(25.0)), 900.0], [2000.0, 2000.0, 0.0]),
    "steep": ([2000.0, 2000.0 - 400.0 / math.tan(math.radians(60.0)), 400.0], [2000.0, 2000.0, 0.0]),
}

BIAS_MAX = 0.03
ERROR_OVER_FLOOR_MAX = 0.03


def bake(name: str, src: Path, out: Path, rebake: bool, layout: str = "default") -> tuple[Path, dict]:
    """The pack (baked if missing or ``rebake``) and its record: ``bake_s`` (wall seconds of the bake
    that made it; None if it was made elsewhere), ``imposter_s`` (its imposter stage), ``atlas_bytes``
    (the imposter blobs as stored), ``file_bytes``, ``layout``."""
    from instlod.bake.pipeline import BakeSettings, bake_file
    from instlod.runtime.pack import load_pack

    pack = out / f"{name}.lodpack"
    side = out / f"{name}.bake.json"
    if rebake or not pack.exists():
        out.mkdir(parents=True, exist_ok=True)
        t = time.perf_counter()
        summary = bake_file(src, pack, BakeSettings(imposter_layout=layout))
        wall = time.perf_counter() - t
        side.write_text(json.dumps({"bake_s": wall, "imposter_s": summary["seconds"].get("imposter"),
                                    "layout": layout}) + "\n")
        print(f"baked {name} ({layout} imposter layout) in {wall:.1f} s", file=sys.stderr)
    rec = json.loads(side.read_text()) if side.exists() else {"bake_s": None, "imposter_s": None}
    p = load_pack(pack)
    imp = p.imposter
    got = "none" if imp is None else ("dense" if imp.n_views == 64 else "default")
    if got != layout:
        raise SystemExit(f"{pack}: holds the {got} imposter layout, not {layout} (--rebake, or another -o)")
    parts = p.parts()
    rec.update(layout=layout, atlas_bytes=parts["atlas"]["bytes"], atlas_decoded_bytes=parts["atlas"]["decoded_bytes"],
               file_bytes=p.info()["file_bytes"])
    return pack, rec


def scene_file(folder: Path, name: str, pack: Path, camera: str, *, radius_m: float, instances: int,
               width: int, height: int, seed: int = 7) -> Path:
    from instlod.runtime.pack import load_pack

    p = load_pack(pack)
    scale = radius_m / p.radius
    rng = np.random.default_rng(seed)
    pos = np.column_stack([rng.uniform(0.0, 4000.0, instances), rng.uniform(60.0, 4000.0, instances),
                           np.zeros(instances)])
    pos[:, 2] = -scale * (p.bbox_min[1])  # object y (up) minimum on the ground
    eye, at = CAMERAS[camera]
    doc = {"comment": f"bench_accuracy: {instances} x {name} on flat ground, camera {camera}", "up": "+Z",
           "packs": {name: os.path.relpath(pack, folder)},
           "terrain": {"heights": [[0.0, 0.0], [0.0, 0.0]], "origin": [-1000.0, -1000.0], "spacing": 6000.0},
           "instances": [{"pack": name, "positions": pos.tolist(),
                          "yaw_deg": rng.uniform(0.0, 360.0, instances).tolist(), "scale": scale}],
           "camera": {"position": eye, "look_at": at, "fov_y_deg": 50.0, "width": width, "height": height},
           "lod": {"mode": "error", "error_px": 1.0, "imposter_px": 16.0, "hysteresis": 0.1}}
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{name}-{camera}.json"
    path.write_text(json.dumps(doc))
    return path


def measure(scene: Path, *, width: int, height: int, flat: bool, frames: int) -> dict:
    """The 1 px / 16 px row, the reference and the floor of ``instlod bench`` on ``scene``."""
    from instlod.harness import report

    os.environ["INSTLOD_FLAT_CARDS"] = "1" if flat else "0"
    try:
        rows, meta = report.run_bench(scene, budgets=[1.0], imposters=[16.0], hysteresis=[0.1], width=width,
                                      height=height, samples=16, frames=frames, accuracy_frames=2,
                                      isolate=False)
    finally:
        os.environ.pop("INSTLOD_FLAT_CARDS", None)
    ref = next(r for r in rows if r.get("reference"))
    floor = next(r for r in rows if r.get("floor"))
    lod = next(r for r in rows if not r.get("reference") and not r.get("floor"))
    groups = []
    for k, g in enumerate(meta["groups"]):
        m, f = lod["groups"][k], floor["groups"][k]
        groups.append({"group": g["name"], "bias": m["coverage_bias"], "error": m["coverage_error"],
                       "floor": f["coverage_error"], "reference_px": m["reference_coverage_px"]})
    return {"bias": lod["coverage_bias"], "error": lod["coverage_error"], "floor": floor["coverage_error"],
            "trace_ms": lod["trace_s"] * 1e3, "ref_trace_ms": ref["trace_s"] * 1e3,
            "levels": lod["instances_per_level"], "triangles": lod["triangles"], "groups": groups}


def mean_of_layouts(runs: list) -> dict:
    """One row from the runs of several layouts: the mean bias, error and floor (of the layouts where
    the class is on screen), the first layout's times and levels, and every layout's own figures."""
    if len(runs) == 1:
        return runs[0]
    seen = [x for x in runs if x["bias"] is not None and x["error"] is not None and x["floor"] is not None]
    out = dict(runs[0])
    for key in ("bias", "error", "floor"):
        out[key] = float(np.mean([x[key] for x in seen])) if seen else None
    out["layouts"] = [{k: x[k] for k in ("bias", "error", "floor", "levels")} for x in runs]
    return out


def verdict(bias, error, floor) -> bool:
    if bias is None or error is None or floor is None:
        return True  # nothing of it on screen
    return abs(bias) <= BIAS_MAX and error <= floor + ERROR_OVER_FLOOR_MAX


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--only", default="")
    ap.add_argument("--cameras", default=",".join(CAMERAS))
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=180)
    ap.add_argument("--instances", type=int, default=400)
    ap.add_argument("--radius-m", type=float, default=6.0)
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("-o", "--out", default=None,
                    help="output folder [out/bench-accuracy; out/bench-accuracy-dense with --imposter-layout dense]")
    ap.add_argument("--imposter-layout", choices=("default", "dense"), default="default",
                    help="the imposter layout the packs are baked with (instlod bake --imposter-layout)")
    ap.add_argument("--rebake", action="store_true")
    ap.add_argument("--no-flat", action="store_true", help="skip the flat-card comparison")
    ap.add_argument("--no-demo", action="store_true")
    ap.add_argument("--layouts", type=int, default=1,
                    help="random layouts a scene (seeds 7, 8, ...): a row is their mean, with the spread [1]")
    args = ap.parse_args(argv)
    if args.layouts < 1:
        ap.error("--layouts must be at least 1")
    only = {s for s in args.only.split(",") if s}
    cams = [c for c in args.cameras.split(",") if c]
    out = Path(args.out or ROOT / "out" / ("bench-accuracy" if args.imposter_layout == "default"
                                            else f"bench-accuracy-{args.imposter_layout}"))
    results = []
    print(f"{'asset':<16} {'class':<20} {'camera':<7} | {'bias':>7} {'error':>7} {'floor':>7} {'ok':>3} | "
          f"{'flat bias':>9} {'flat err':>8} | {'trace ms':>8} {'flat ms':>7} {'ratio':>5} | levels")
    for name, src, klass in ASSETS:
        if only and name not in only:
            continue
        if not src.exists():
            print(f"skip {name}: {src} is missing", file=sys.stderr)
            continue
        pack, baked = bake(name, src, out / "packs", args.rebake, args.imposter_layout)
        bs = "-" if baked["bake_s"] is None else f"{baked['bake_s']:.1f}"
        print(f"{name:<16} pack: atlas {baked['atlas_bytes']} bytes, file {baked['file_bytes']} bytes, "
              f"bake {bs} s ({baked['layout']} layout)", flush=True)
        for cam in cams:
            runs = []
            for k in range(args.layouts):  # the first layout is the single-layout run's (seed 7)
                sc = scene_file(out / "scenes", name, pack, cam, radius_m=args.radius_m, instances=args.instances,
                                width=args.width, height=args.height, seed=7 + k)
                runs.append(measure(sc, width=args.width, height=args.height, flat=False, frames=args.frames))
                if k == 0:
                    f = None if args.no_flat else measure(sc, width=args.width, height=args.height, flat=True,
                                                          frames=args.frames)
            r = mean_of_layouts(runs)
            ok = verdict(r["bias"], r["error"], r["floor"])
            results.append({"asset": name, "class": klass, "camera": cam, **r, "ok": ok, "pack": baked,
                            "flat": None if f is None else {k: f[k] for k in ("bias", "error", "floor", "trace_ms")}})
            if len(runs) > 1:
                print(f"{'':<16} {'':<20} {'':<7} | layouts (seeds 7-{6 + len(runs)}): bias "
                      + " / ".join("-" if x["bias"] is None else f"{x['bias']:+.2%}" for x in runs), flush=True)
            fb = "-" if f is None else f"{f['bias']:+.2%}"
            fe = "-" if f is None else f"{f['error']:.4f}"
            fm = "-" if f is None else f"{f['trace_ms']:.1f}"
            ratio = "-" if f is None else f"{r['trace_ms'] / f['trace_ms']:.2f}"
            print(f"{name:<16} {klass:<20} {cam:<7} | {r['bias']:>+7.2%} {r['error']:>7.4f} {r['floor']:>7.4f} "
                  f"{'yes' if ok else 'NO':>3} | {fb:>9} {fe:>8} | {r['trace_ms']:>8.1f} {fm:>7} {ratio:>5} | "
                  f"{r['levels']}", flush=True)
    if not args.no_demo and not only:
        for scene in (ROOT / "assets" / "demo_scene.json", ROOT / "assets" / "demo_ground.json"):
            if not all((scene.parent / p).exists() for p in json.loads(scene.read_text())["packs"].values()):
                print(f"skip {scene.name}: its packs are not baked (make demo)", file=sys.stderr)
                continue
            r = measure(scene, width=args.width, height=args.height, flat=False, frames=args.frames)
            f = None if args.no_flat else measure(scene, width=args.width, height=args.height, flat=True,
                                                  frames=args.frames)
            rows = [("frame", r["bias"], r["error"], r["floor"], None if f is None else f["bias"])]
            rows += [(g["group"], g["bias"], g["error"], g["floor"],
                      None if f is None else f["groups"][k]["bias"]) for k, g in enumerate(r["groups"])]
            for label, b, e, fl, fb in rows:
                ok = verdict(b, e, fl)
                results.append({"asset": f"demo:{label}", "class": scene.name, "camera": "scene", "bias": b,
                                "error": e, "floor": fl, "ok": ok, "trace_ms": r["trace_ms"],
                                "flat": None if f is None else {"bias": fb, "trace_ms": f["trace_ms"]}})
                ratio = "-" if f is None else f"{r['trace_ms'] / f['trace_ms']:.2f}"
                fm = "-" if f is None else f"{f['trace_ms']:.1f}"
                bs = "-" if b is None else f"{b:+.2%}"
                es = "-" if e is None else f"{e:.4f}"
                fls = "-" if fl is None else f"{fl:.4f}"
                fbs = "-" if fb is None else f"{fb:+.2%}"
                print(f"{'demo:' + label:<16} {scene.name:<20} {'scene':<7} | {bs:>7} {es:>7} {fls:>7} "
                      f"{'yes' if ok else 'NO':>3} | {fbs:>9} {'':>8} | {r['trace_ms']:>8.1f} {fm:>7} {ratio:>5} |",
                      flush=True)
    if results:
        worst_bias = max(results, key=lambda x: -1 if x["bias"] is None else abs(x["bias"]))
        worst_err = max(results, key=lambda x: -1 if x["error"] is None else x["error"] - x["floor"])
        ratios = [x["trace_ms"] / x["flat"]["trace_ms"] for x in results if x.get("flat") and x["flat"].get("trace_ms")]
        print(f"\nworst |bias|: {worst_bias['asset']} {worst_bias['camera']} {worst_bias['bias']:+.2%} (target <= 3 %); "
              f"worst error over the floor: {worst_err['asset']} {worst_err['camera']} "
              f"{worst_err['error'] - worst_err['floor']:+.4f} (target <= 0.03); "
              f"met: {sum(x['ok'] for x in results)} of {len(results)}")
        if ratios:
            print(f"trace time, relief / flat cards: median {np.median(ratios):.2f}, worst {max(ratios):.2f} "
                  f"(target <= 1.10)")
        out.mkdir(parents=True, exist_ok=True)
        (out / "accuracy.json").write_text(json.dumps(results, indent=1, default=float) + "\n")


if __name__ == "__main__":
    main()
