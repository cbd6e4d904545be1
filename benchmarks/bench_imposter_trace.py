#!/usr/bin/env python3
"""Trace time of imposters from two packs of one asset (say, uncalibrated and calibrated slabs), in one
process: bench_tracer.py's 2,000 masts layout, every instance at the imposter, 640 x 360 primary
rays, 2 threads; per pack the median of 7 traces, the packs alternated ``--rounds`` times.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_imposter_trace.py \\
        out/bench-accuracy/packs/tower.lodpack out/bench-accuracy-slab2/packs/tower.lodpack
"""
from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("packs", nargs=2, type=Path)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args(argv)

    import bench_tracer as bt  # noqa: PLC0415  (its masts layout)

    from instlod.harness.tradeoff import _median_time  # noqa: PLC0415
    from instlod.runtime import Camera, LodSettings, Scene, load_pack  # noqa: PLC0415
    from instlod.runtime.trace import trace_camera  # noqa: PLC0415

    pos, yaw = bt.mast_layout()
    cam = Camera.look_at([1350.0, -40.0, 2.0], [1350.0, 1000.0, 12.0], width=640, height=360, fov_y_deg=60.0)
    times: dict[Path, list[float]] = {p: [] for p in args.packs}
    for _ in range(args.rounds):
        for path in args.packs:
            sc = Scene(threads=2)
            pack = load_pack(path)
            sc.add_group(pack, pos, yaw_deg=yaw)
            sc.update(cam, LodSettings())
            sc.set_levels([np.full(g.n, len(pack.levels)) for g in sc.groups])
            arr = sc.arrangement_snapshot()
            trace_camera(arr, cam, threads=2, attributes=False)
            times[path].append(_median_time(lambda: trace_camera(arr, cam, threads=2, attributes=False), 7))
    a, b = (statistics.median(times[p]) for p in args.packs)
    for p in args.packs:
        print(f"{p}: {statistics.median(times[p]) * 1e3:.2f} ms (rounds: "
              f"{', '.join(f'{t * 1e3:.2f}' for t in times[p])})")
    print(f"second / first: {b / a:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
