#!/usr/bin/env python3
"""Two builds of the compiled tracer against each other: the same hits, bit for bit, and which is faster.

    cp runtime/_native*.so /tmp/a.so                      # the build before a change
    (edit runtime/native/tracer.cpp) && .venv/bin/python setup.py build_ext --inplace
    cp runtime/_native*.so /tmp/b.so                      # the build after it
    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/ab_tracer.py /tmp/a.so /tmp/b.so [--scenes masts,mixed,demo]
        [--rounds 6] [--threads 2] [--no-hits] [--no-time]

Both libraries must be of this runtime's ABI (``runtime/native.py``'s ``ABI_VERSION``).  Each
measurement runs in a fresh process that loads one of them (``native._library_path``) and builds the
scenes of ``benchmarks/bench_tracer.py``.

* **Hits**: per scene, the camera's 640 x 360 rays at the scene's own LOD selection and with every
  instance the imposter: distance, instance, level, triangle, both normals, UV, base colour, and
  line of sight (``Scene.occluded``, 3 km); every array compared for equality (NaN equal to NaN).
* **Time**: per process and scene, LOD0, every instance the imposter and nothing drawn traced in
  turn 25 times in one process; the medians over those rounds of imposter / LOD0 and LOD0 / nothing
  drawn (ratios taken within a round: on these machines a process can run up to 1.5x faster or
  slower than the one before it, and within one process the ratios hold to a few per cent).  The
  libraries alternate over ``--rounds`` processes each, in alternating order; the table gives the
  median and the range of each ratio.  A change to the imposter shows in the first ratio, a change
  to the mesh levels' path in the second.
"""
from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

_PRELUDE = r'''
import sys, time, statistics, numpy as np
from pathlib import Path
from instlod.runtime import native
native._library_path = lambda *a, **k: Path(sys.argv[1])
sys.path.insert(0, {bench!r})
import bench_tracer as bt
scenes, threads = sys.argv[2].split(","), int(sys.argv[3])
'''

_HITS = _PRELUDE + r'''
out = {{}}
for kind in scenes:
    sc, cam, lod = bt.build(kind, "native", threads)
    sc.update(cam, lod)
    o, d = cam.rays()
    levels = {{"lod": [g.level.copy() for g in sc.groups],
              "imposter": bt.imposter_levels(sc)}}
    for name, lv in levels.items():
        sc.set_levels(lv)
        h = sc.trace(o, d, threads=threads, attributes=True)
        for f in ("distance", "instance", "level", "triangle", "normal_geometric", "normal_shading", "uv",
                  "base_color"):
            out[f"{{kind}} {{name}} {{f}}"] = np.asarray(getattr(h, f))
        out[f"{{kind}} {{name}} occluded"] = sc.occluded(o, d, np.full(len(o), 3000.0), threads=threads)
np.savez(sys.argv[4], **out)
'''

_TIME = _PRELUDE + r'''
from instlod.runtime.trace import trace_camera
res = {{}}
for kind in scenes:
    sc, cam, lod = bt.build(kind, "native", threads)
    sc.update(cam, lod)
    lv = {{"full": [np.zeros(g.n, np.int16) for g in sc.groups],
          "none": [np.full(g.n, -1, np.int16) for g in sc.groups],
          "imposter": bt.imposter_levels(sc)}}

    def run(name):
        sc.set_levels(lv[name])
        arr = sc.arrangement_snapshot()
        t = time.perf_counter()
        trace_camera(arr, cam, threads=threads, attributes=False)
        return time.perf_counter() - t
    for name in lv:
        run(name), run(name)
    imp, full = [], []
    for _ in range(25):
        a, b, c = run("full"), run("imposter"), run("none")
        imp.append(b / a)
        full.append(a / c)
    res[kind] = (statistics.median(imp), statistics.median(full))
print(repr(res))
'''


def _run(code: str, lib: str, scenes: str, threads: int, *extra: str) -> str:
    out = subprocess.run([sys.executable, "-c", code, lib, scenes, str(threads), *extra], capture_output=True,
                         text=True, env={**os.environ, "OPENBLAS_NUM_THREADS": "1"})
    if out.returncode != 0:
        sys.exit(f"{lib}: {out.stderr.strip().splitlines()[-1] if out.stderr.strip() else 'failed'}")
    return out.stdout


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a", help="the compiled library before (a copy of runtime/_native*.so)")
    ap.add_argument("b", help="the compiled library after")
    ap.add_argument("--scenes", default="masts,mixed,demo")
    ap.add_argument("--rounds", type=int, default=6, help="processes a library [6]")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--no-hits", action="store_true")
    ap.add_argument("--no-time", action="store_true")
    args = ap.parse_args(argv)
    libs = [str(Path(p).resolve()) for p in (args.a, args.b)]
    for p in libs:
        if not Path(p).is_file():
            sys.exit(f"{p}: no such file")
    bench = str(ROOT / "benchmarks")
    sys.path.insert(0, bench)
    import bench_tracer  # noqa: PLC0415 (packs baked once, before the processes start)

    bench_tracer.ensure_demo_packs()
    ok = True
    if not args.no_hits:
        with tempfile.TemporaryDirectory(prefix="instlod-ab-") as tmp:
            got = []
            for k, lib in enumerate(libs):
                f = str(Path(tmp) / f"{k}.npz")
                _run(_HITS.format(bench=bench), lib, args.scenes, args.threads, f)
                got.append(dict(np.load(f)))
        a, b = got
        differ = [k for k in a if not np.array_equal(a[k], b[k], equal_nan=a[k].dtype.kind == "f")]
        print(f"hits: {len(a)} arrays, {len(differ)} differ" + (": " + ", ".join(differ[:8]) if differ else ""))
        for k in differ[:8]:
            x, y = a[k].reshape(len(a[k]), -1), b[k].reshape(len(b[k]), -1)
            same = (x == y) | ((x != x) & (y != y)) if x.dtype.kind == "f" else x == y
            print(f"  {k}: {int((~same.all(axis=1)).sum())} of {len(x)} rays")
        ok = not differ
    if not args.no_time:
        res = {lib: [] for lib in libs}
        for r in range(args.rounds):
            for lib in (libs if r % 2 == 0 else libs[::-1]):
                res[lib].append(eval(_run(_TIME.format(bench=bench), lib, args.scenes, args.threads)))  # noqa: S307 (our own repr)
        print("\n| scene | ratio | A (median, range) | B (median, range) | B / A |\n|---|---|---|---|---|")
        for kind in args.scenes.split(","):
            for j, label in enumerate(("imposter everywhere / LOD0", "LOD0 / nothing drawn")):
                va = [x[kind][j] for x in res[libs[0]]]
                vb = [x[kind][j] for x in res[libs[1]]]
                ma, mb = statistics.median(va), statistics.median(vb)
                print(f"| {kind} | {label} | {ma:.3f} ({min(va):.3f}-{max(va):.3f}) | "
                      f"{mb:.3f} ({min(vb):.3f}-{max(vb):.3f}) | {mb / ma:.3f} |")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
