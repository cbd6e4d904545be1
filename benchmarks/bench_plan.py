#!/usr/bin/env python3
"""Scene-aware packs against default packs, side by side in one run (issue 12's targets).

Scenes (``assets/make_plan_scenes.py``, written into ``out/bench-plan/``): **far** = 400 towers
(``assets/tower.glb``) 2.5-4.5 km from every camera position of a 200 x 200 x 60 m ``camera_region``;
**near** = one tower 60 m away with a short ``camera_path``.  Measured:

1. **Bake** (each bake a fresh ``instlod bake`` process, as a user runs it; interleaved default /
   scene-aware, ``--repeat`` times, fastest kept): wall seconds of the process, its CPU seconds
   (``RUSAGE_CHILDREN``: the bake is single-threaded, CPU time moves less than wall time on the shared
   machine) and the bake's own stage seconds (``--json``).  Target: scene-aware <= 50 % of default.
2. **Bytes**: the two files.  Target: scene-aware <= 30 % of default.
3. **Frame** at 16 spp (``instlod.harness.tradeoff.accuracy_frame``) of the far scene's camera: the
   default pack's frames with seeds 1 and 11 are the references; the noise floor is the default
   pack's own frames with seeds 2-9 against them (16 pairs); the scene-aware pack's frames with the
   same seeds 2-9 are compared the same way (``coverage_error``, ``coverage_bias``, 4 x 4 blocks).
   Target: the scene-aware mean within the floor's mean plus two standard errors of it.  Both are also
   compared with the LOD0-everywhere frame (``mode: full`` on the default pack, seed 1), for scale:
   coverage error and bias against it.
4. **Memory** of a far-only frame (each pack in a fresh process: load the scene, render once at 1 spp):
   peak resident size above the size after imports (the compiled tracer and Embree loaded; the frame's
   ray and output buffers are most of it), ``pack_bytes`` read, and which level arrays were read
   (none: the frame is all imposters; the scene-aware pack holds none).
5. **Plan**: ``instlod plan`` of both scenes (the near tower keeps LOD0), and 300 random cameras in
   the far scene's region: plan misses (target 0).

    .venv/bin/python benchmarks/bench_plan.py [--repeat 3] [--json out/bench-plan/result.json]
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "out" / "bench-plan"
INSTLOD = [str(Path(sys.executable).with_name("instlod"))]
TOWER = ROOT / "assets" / "tower.glb"


def say(s: str) -> None:
    print(s, file=sys.stderr, flush=True)


def timed(cmd: list[str]) -> tuple[float, float, str]:
    """(wall s, CPU s of the child, stdout) of one command in a fresh process."""
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    wall = time.perf_counter() - t
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    if res.returncode != 0:
        raise SystemExit(f"{' '.join(map(str, cmd))} failed ({res.returncode}):\n{res.stderr[-2000:]}")
    return wall, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime), res.stdout


def write_scenes() -> dict[str, Path]:
    sys.path.insert(0, str(ROOT / "assets"))
    import make_plan_scenes as mps  # noqa: PLC0415

    OUT.mkdir(parents=True, exist_ok=True)
    scenes = {}
    for kind, folder in (("full", "full"), ("aware", "aware")):
        doc = mps.far_towers(".")
        doc["packs"]["tower"] = f"{folder}/tower.lodpack"
        scenes[f"far_{kind}"] = OUT / f"far_{kind}.json"
        scenes[f"far_{kind}"].write_text(json.dumps(doc))
    near = mps.near_tower(".")
    near["packs"]["tower"] = "full/tower.lodpack"
    scenes["near"] = OUT / "near.json"
    scenes["near"].write_text(json.dumps(near))
    return scenes


def bakes(scenes: dict, repeat: int) -> dict:
    full_out, aware_out = OUT / "full" / "tower.lodpack", OUT / "aware" / "tower.lodpack"
    cmds = {"default": [*INSTLOD, "bake", str(TOWER), "-o", str(full_out), "--json", "-q"],
            "scene-aware": [*INSTLOD, "bake", str(TOWER), "-o", str(aware_out), "--for-scene",
                            str(scenes["far_aware"]), "--json", "-q"]}
    runs = {k: [] for k in cmds}
    for i in range(repeat):
        for name, cmd in cmds.items():
            wall, cpu, out = timed(cmd)
            doc = json.loads(out)
            runs[name].append({"wall_s": wall, "cpu_s": cpu, "stage_total_s": doc["seconds"]["total"],
                               "seconds": doc["seconds"]})
            say(f"  bake {name} {i + 1}/{repeat}: wall {wall:.2f} s, cpu {cpu:.2f} s, "
                f"stages {doc['seconds']['total']:.2f} s")
    best = {k: {m: min(r[m] for r in v) for m in ("wall_s", "cpu_s", "stage_total_s")} for k, v in runs.items()}
    for k, v in runs.items():
        best[k]["seconds"] = min(v, key=lambda r: r["stage_total_s"])["seconds"]
    best["bytes"] = {"default": full_out.stat().st_size, "scene-aware": aware_out.stat().st_size}
    best["runs"] = runs
    return best


FRAME_CHILD = r"""
import json, sys, numpy as np
from instlod.runtime import native
from instlod.runtime.scenefile import load_scene_file
native.available()  # the compiled tracer and Embree loaded before the baseline
def rss():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096
r0 = rss()
sf = load_scene_file(sys.argv[1])
res = sf.scene.render(sf.camera, lod=sf.lod, samples=1)
st = sf.scene.stats()
levels = sorted({n for g in sf.scene.groups for n in g.pack._reader._cache if n.startswith("levels/")})
# VmHWM, this process's own peak (ru_maxrss would carry over the parent's peak at fork, across exec)
with open("/proc/self/status") as f:
    peak = next(int(line.split()[1]) * 1024 for line in f if line.startswith("VmHWM:"))
print(json.dumps({"rss_peak_above_start_bytes": peak - r0, "pack_bytes": st["pack_bytes"],
                  "scene_bytes": st["scene_bytes"], "level_arrays_read": levels,
                  "instances_per_level": st["instances_per_level"], "plan_misses": st["plan_misses"]}))
"""


def memory(scenes: dict) -> dict:
    out = {}
    for kind in ("full", "aware"):
        _, _, text = timed([sys.executable, "-c", FRAME_CHILD, str(scenes[f"far_{kind}"])])
        out["default" if kind == "full" else "scene-aware"] = json.loads(text)
    return out


def covered_area(pack_path: Path) -> float:
    """Mean over the views of an atlas's covered area: sum of alpha x texel area, object units^2."""
    from instlod.runtime import load_pack  # noqa: PLC0415

    imp = load_pack(pack_path).imposter
    a = imp.albedo[..., 3].astype("float64") / 255.0
    return float((a.sum(axis=(1, 2)) * (2.0 * imp.half_extent / imp.tile) ** 2).mean())


def tile_study(scenes: dict, tiles: list[int]) -> list[dict]:
    import numpy as np  # noqa: PLC0415

    sys.path.insert(0, str(ROOT / "assets"))
    import make_plan_scenes as mps  # noqa: PLC0415

    rows = []
    for t in tiles:
        out = OUT / f"tile{t}" / "tower.lodpack"
        timed([*INSTLOD, "bake", str(TOWER), "-o", str(out), "--imposter-tile-px", str(t), "-q"])
        doc = mps.far_towers(".")
        doc["packs"]["tower"] = f"tile{t}/tower.lodpack"
        scenes[f"far_tile{t}"] = OUT / f"far_tile{t}.json"
        scenes[f"far_tile{t}"].write_text(json.dumps(doc))
        fr = frames(scenes, other=f"far_tile{t}")
        rows.append({"tile": t, "covered_area": covered_area(out), "coverage_error": fr["aware_mean"],
                     "coverage_bias": float(np.mean(fr["aware_coverage_bias"])), "floor": fr["floor_mean"]})
        say(f"  tile {t}: area {rows[-1]['covered_area']:.2f}, coverage_error {fr['aware_mean']:.4f}")
    return rows


def frames(scenes: dict, samples: int = 16, other: str = "far_aware") -> dict:
    import dataclasses  # noqa: PLC0415

    import numpy as np  # noqa: PLC0415

    from instlod.harness.tradeoff import accuracy_frame, coverage_bias, coverage_error  # noqa: PLC0415
    from instlod.runtime.scenefile import load_scene_file  # noqa: PLC0415

    def frame(scene_file, seed, full=False):
        sf = load_scene_file(scene_file)
        lod = dataclasses.replace(sf.lod, mode="full") if full else sf.lod
        sf.scene.update(sf.camera, lod)
        return accuracy_frame(sf.scene, sf.camera, samples=samples, seed=seed).coverage

    refs = [frame(scenes["far_full"], s) for s in (1, 11)]
    lod0 = frame(scenes["far_full"], 1, full=True)
    seeds = tuple(range(2, 10))
    full = [frame(scenes["far_full"], s) for s in seeds]
    aware = [frame(scenes[other], s) for s in seeds]
    fe = [coverage_error(c, r) for c in full for r in refs]
    ae = [coverage_error(c, r) for c in aware for r in refs]
    out = {"samples": samples, "seeds": list(seeds), "reference_seeds": [1, 11],
           "covered_px_reference": float(refs[0].sum()),
           "floor_coverage_error": fe, "aware_coverage_error": ae,
           "floor_coverage_bias": [coverage_bias(c, r) for c in full for r in refs],
           "aware_coverage_bias": [coverage_bias(c, r) for c in aware for r in refs],
           "default_vs_lod0_coverage_error": [coverage_error(c, lod0) for c in full],
           "aware_vs_lod0_coverage_error": [coverage_error(c, lod0) for c in aware],
           "default_vs_lod0_coverage_bias": [coverage_bias(c, lod0) for c in full],
           "aware_vs_lod0_coverage_bias": [coverage_bias(c, lod0) for c in aware]}
    out["floor_mean"], out["aware_mean"] = float(np.mean(fe)), float(np.mean(ae))
    out["floor_stderr"] = float(np.std(fe, ddof=1) / np.sqrt(len(fe)))
    out["within_floor"] = out["aware_mean"] <= out["floor_mean"] + 2.0 * out["floor_stderr"]
    return out


def plans(scenes: dict, cameras: int = 300) -> dict:
    import numpy as np  # noqa: PLC0415

    from instlod.runtime.camera import Camera  # noqa: PLC0415
    from instlod.runtime.plan import plan_scene  # noqa: PLC0415
    from instlod.runtime.scenefile import load_scene_file, read_scene_file  # noqa: PLC0415

    out = {}
    for name in ("near", "far_full"):
        p = plan_scene(read_scene_file(scenes[name])).packs[0]
        out[name] = {k: p[k] for k in ("levels_selectable", "imposter_selectable", "imposter_px_max",
                                       "atlas_tile_px", "distance_min_world", "distance_max_world",
                                       "bytes_now", "bytes_scene_aware", "bake_seconds_saved_estimate")}
    sf = load_scene_file(scenes["far_aware"])
    lo, hi = sf.camera_region
    rng = np.random.default_rng(12)
    misses = 0
    for _ in range(cameras):
        pos = rng.uniform(lo, hi)
        cam = Camera.look_at(pos, [rng.uniform(-500, 500), 3500.0, 20.0], [0, 0, 1], width=sf.camera.width,
                             height=sf.camera.height, fov_y_deg=60)
        sf.scene.update(cam, sf.lod)
        misses += sf.scene.stats()["plan_misses"]
    out["far_region_cameras"] = cameras
    out["far_region_plan_misses"] = misses
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--tile-study", default="", help="also full bakes at these tiles (comma-separated), see 6.")
    a = ap.parse_args(argv)
    os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
    with open("/proc/loadavg") as f:
        load_before = f.read().split()[:3]
    scenes = write_scenes()
    say("baking (default and scene-aware, interleaved)")
    b = bakes(scenes, a.repeat)
    say("frames (16 spp)")
    fr = frames(scenes)
    say("memory of a far-only frame")
    mem = memory(scenes)
    say("plans")
    pl = plans(scenes)
    tiles = [int(x) for x in a.tile_study.split(",") if x.strip()]
    study = []
    if tiles:
        say("tile study")
        study = tile_study(scenes, tiles)
    with open("/proc/loadavg") as f:
        load_after = f.read().split()[:3]
    d, s = b["default"], b["scene-aware"]
    bytes_ratio = b["bytes"]["scene-aware"] / b["bytes"]["default"]
    ratios = {m: s[m] / d[m] for m in ("wall_s", "cpu_s", "stage_total_s")}
    result = {"bake": b, "bytes_ratio": bytes_ratio, "bake_ratios": ratios, "frames": fr, "memory": mem,
              "plans": pl, "tile_study": study, "load_average": {"before": load_before, "after": load_after}}
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(result, indent=1, sort_keys=True))

    def stages(x):
        sec = x["seconds"]
        return ", ".join(f"{k} {sec[k]:.2f}" for k in ("load", "levels", "coverage", "imposter", "calibrate", "write")
                         if k in sec)

    print(f"load average {' '.join(load_before)} before, {' '.join(load_after)} after; fastest of {a.repeat}\n")
    print("| tower pack | bytes | bake wall s | bake CPU s | bake stages s (load, levels, coverage, imposter, calibrate, write) |")
    print("|---|---|---|---|---|")
    for name in ("default", "scene-aware"):
        x = b[name]
        print(f"| {name} | {b['bytes'][name]:,} | {x['wall_s']:.2f} | {x['cpu_s']:.2f} | "
              f"{x['stage_total_s']:.2f} ({stages(x)}) |")
    print(f"| **scene-aware / default** | **{bytes_ratio:.1%}** (target <= 30 %) | **{ratios['wall_s']:.0%}** "
          f"(target <= 50 %) | {ratios['cpu_s']:.0%} | {ratios['stage_total_s']:.0%} |\n")
    import numpy as np  # noqa: PLC0415

    def stat(xs, sign=""):
        return f"{np.mean(xs):{sign}.4f} (min {np.min(xs):{sign}.4f}, max {np.max(xs):{sign}.4f})"

    print("| frame, 16 spp, far scene: vs the default pack's seeds 1 and 11 | coverage_error, 16 pairs | "
          "coverage_bias | coverage_error vs LOD0 | coverage_bias vs LOD0 |")
    print("|---|---|---|---|---|")
    print(f"| default pack, seeds 2-9 (the noise floor) | {stat(fr['floor_coverage_error'])} | "
          f"{stat(fr['floor_coverage_bias'], '+')} | {stat(fr['default_vs_lod0_coverage_error'])} | "
          f"{stat(fr['default_vs_lod0_coverage_bias'], '+')} |")
    print(f"| scene-aware pack, seeds 2-9 | {stat(fr['aware_coverage_error'])} | "
          f"{stat(fr['aware_coverage_bias'], '+')} | {stat(fr['aware_vs_lod0_coverage_error'])} | "
          f"{stat(fr['aware_vs_lod0_coverage_bias'], '+')} |")
    print(f"\nscene-aware mean {fr['aware_mean']:.4f} vs floor {fr['floor_mean']:.4f} + 2 x {fr['floor_stderr']:.4f}: "
          f"{'within' if fr['within_floor'] else 'NOT within'} the noise floor "
          f"({fr['covered_px_reference']:.0f} px covered in the reference)\n")
    print("| far-only frame, fresh process | peak RSS above start MB | pack bytes read | level arrays read | per level |")
    print("|---|---|---|---|---|")
    for name in ("default", "scene-aware"):
        m = mem[name]
        print(f"| {name} | {m['rss_peak_above_start_bytes'] / 1e6:.1f} | {m['pack_bytes']:,} | "
              f"{len(m['level_arrays_read'])} | {m['instances_per_level']} |")
    near, far = pl["near"], pl["far_full"]
    print(f"\nplan, near tower: levels {near['levels_selectable']}, imposter {near['imposter_selectable']}, "
          f"{near['distance_min_world']:.1f}-{near['distance_max_world']:.1f} m (keeps LOD0: "
          f"{0 in near['levels_selectable']})")
    print(f"plan, far towers: levels {far['levels_selectable']}, imposter {far['imposter_selectable']} up to "
          f"{far['imposter_px_max']:.1f} px, tile {far['atlas_tile_px']}, "
          f"{far['distance_min_world']:.0f}-{far['distance_max_world']:.0f} m; estimated bytes "
          f"{far['bytes_scene_aware']:,} of {far['bytes_now']:,}, bake ~{far['bake_seconds_saved_estimate']:.2f} s saved")
    print(f"far region, {pl['far_region_cameras']} random cameras with the scene-aware pack: "
          f"{pl['far_region_plan_misses']} plan misses")
    if study:
        print("\n| atlas of the far frame | covered area per view (mean of 16), object units^2 | "
              "coverage_error vs default seeds 1, 11 (floor) | coverage_bias |")
        print("|---|---|---|---|")
        print(f"| default, 128 texels | {covered_area(OUT / 'full' / 'tower.lodpack'):.2f} | "
              f"{fr['floor_mean']:.4f} (the floor) | {np.mean(fr['floor_coverage_bias']):+.4f} |")
        print(f"| scene-aware, 40 texels resampled from 128 | {covered_area(OUT / 'aware' / 'tower.lodpack'):.2f} | "
              f"{fr['aware_mean']:.4f} | {np.mean(fr['aware_coverage_bias']):+.4f} |")
        for r in study:
            print(f"| rendered at {r['tile']} texels | {r['covered_area']:.2f} | {r['coverage_error']:.4f} | "
                  f"{r['coverage_bias']:+.4f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
