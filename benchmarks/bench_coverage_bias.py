#!/usr/bin/env python3
"""Coverage bias of 1 px / 16 px against LOD0 on `bench_accuracy.py`'s scenes, measured precisely.

`bench_accuracy.py` (like `instlod bench`) compares one 16-spp seed of a setting with another seed of
LOD0: on its scenes, whose instances cover 10-50 pixels, that moves a row's bias by several points.
This measures the same scenes with ``--seeds`` seeds of 16 stratified samples a pixel, *the same*
rays and alpha draws for LOD0 and for 1 px / 16 px (common random numbers), and reports the bias of
the pixels covered (sum over seeds) and, as its noise floor, LOD0 against LOD0 with other seeds.  The
scenes' camera only (no path, no hysteresis history), the compiled tracer, 2 threads.

Each ``--packs`` folder is measured on the same scene files (``--scenes``, from a `bench_accuracy.py`
output folder: they name their packs ``../packs/NAME.lodpack``), so packs baked differently (say,
uncalibrated and calibrated imposters) are compared on identical layouts:

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_coverage_bias.py \\
        --scenes out/bench-accuracy/scenes --packs out/bench-accuracy/packs,out/bench-accuracy-slab2/packs \\
        --only tower-ground,tower-low,tower-high,tower-steep,pine_tree-ground [--seeds 8]
"""
from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np


def pixels_covered(scene_path: Path, settings, seeds) -> np.ndarray:
    """(N,) per instance, the pixels its samples cover, summed over ``seeds`` (16 spp each)."""
    from instlod.runtime.sampling import Stratified  # noqa: PLC0415
    from instlod.runtime.scenefile import load_scene_file  # noqa: PLC0415
    from instlod.runtime.trace import trace_camera  # noqa: PLC0415

    sf = load_scene_file(scene_path, arrangement="native", threads=2)
    sc, cam = sf.scene, sf.camera
    n = sum(g.n for g in sc.groups)
    sc.update(cam, settings, force=True)
    arr = sc.arrangement_snapshot()
    out = np.zeros(n)
    for s in seeds:
        ch = trace_camera(arr, cam, offsets=Stratified(16, s), seeds=np.arange(16) + 1000 * s, threads=2,
                          attributes=False)
        i = ch.hits.instance
        out += np.bincount(i[i >= 0], minlength=n) / 16.0
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=Path, required=True, help="a bench_accuracy.py output's scenes/ folder")
    ap.add_argument("--packs", required=True, help="comma-separated packs/ folders to compare")
    ap.add_argument("--only", default=None, help="comma-separated scene names (default: every one)")
    ap.add_argument("--seeds", type=int, default=8)
    args = ap.parse_args(argv)

    from instlod.runtime.lod import LodSettings  # noqa: PLC0415

    names = args.only.split(",") if args.only else sorted(p.stem for p in args.scenes.glob("*.json"))
    folders = [Path(p).resolve() for p in args.packs.split(",")]
    seeds, other = range(1, 1 + args.seeds), range(101, 101 + args.seeds)
    lod = LodSettings(error_px=1.0, imposter_px=16.0, hysteresis=0.1)
    print("| scene | pixels LOD0 covers, summed over the seeds | noise floor: LOD0, other seeds | "
          + " | ".join(f"bias, packs {f.parent.name}/{f.name}" for f in folders) + " |")
    print("|---|---|---|" + "---|" * len(folders))
    with tempfile.TemporaryDirectory(prefix="instlod-bias-") as tmp:
        roots = []
        for i, f in enumerate(folders):  # the same scene files over each packs folder
            root = Path(tmp) / f"v{i}"
            shutil.copytree(args.scenes, root / "scenes")
            os.symlink(f, root / "packs")
            roots.append(root)
        for name in names:
            full = LodSettings(mode="full")
            ref = pixels_covered(roots[0] / "scenes" / f"{name}.json", full, seeds).sum()
            ref2 = pixels_covered(roots[0] / "scenes" / f"{name}.json", full, other).sum()
            cells = []
            for root in roots:
                r = pixels_covered(root / "scenes" / f"{name}.json", full, seeds).sum()
                got = pixels_covered(root / "scenes" / f"{name}.json", lod, seeds).sum()
                cells.append(f"{100 * (got / r - 1):+.2f} %")
            print(f"| {name} | {ref:.1f} | {100 * (ref2 / ref - 1):+.2f} % | " + " | ".join(cells) + " |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
