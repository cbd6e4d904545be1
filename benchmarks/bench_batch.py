"""Batch bake figures: a cached re-run against the first run, and -j 2 against -j 1.

    python benchmarks/bench_batch.py                      # generated meshes + ../shared/realassets
    python benchmarks/bench_batch.py --assets 8 --no-imposter --no-real

Each run is the real command line (``instlod bake DIR... -o OUT/ -j N --json``) in a fresh process,
timed from outside, so interpreter start, imports and the forkserver are included as CI sees them:

1. ``-j 1`` into an empty folder;
2. ``-j 2`` into another empty folder (packs must be byte-identical to run 1's);
3. ``-j 2`` again over the unchanged sources (everything must be ``cached``).

Printed: the three wall times, the speed-up 1/2 and the ratio 3/2 (the target is under 5 %).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from meshes import uv_sphere  # noqa: E402 (the tests' one sphere builder)
REAL = ROOT.parent / "shared" / "realassets"
INSTLOD = Path(sys.executable).with_name("instlod")


def noisy_sphere(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A bumpy UV sphere with about 4 n^2 triangles (bumps give the decimator real work): the tests'
    sphere (``tests/meshes.py``) with 5 % radial noise."""
    return uv_sphere(n - 1, 2 * n, bumps=0.05, seed=seed)


def write_assets(folder: Path, count: int, n: int) -> int:
    """``count`` meshes (OBJ, PLY, STL in turn) of about 4 n^2 triangles; returns total triangles."""
    folder.mkdir(parents=True, exist_ok=True)
    total = 0
    for k in range(count):
        pos, faces = noisy_sphere(n + 4 * k, seed=k)
        total += len(faces)
        kind = ("obj", "ply", "stl")[k % 3]
        path = folder / f"mesh{k:02d}.{kind}"
        if kind == "obj":
            path.write_text("".join(f"v {x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in pos)
                            + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in faces))
        elif kind == "ply":
            head = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(pos)}\nproperty float x\n"
                    f"property float y\nproperty float z\nelement face {len(faces)}\n"
                    f"property list uchar int vertex_indices\nend_header\n").encode()
            rec = np.zeros(len(faces), dtype=[("n", "u1"), ("i", "<i4", 3)])
            rec["n"], rec["i"] = 3, faces
            path.write_bytes(head + pos.astype("<f4").tobytes() + rec.tobytes())
        else:
            rec = np.zeros(len(faces), dtype=[("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")])
            rec["v"] = pos[faces]
            path.write_bytes(b"\0" * 80 + np.uint32(len(faces)).tobytes() + rec.tobytes())
    return total


def run(inputs: list[Path], out: Path, jobs: int, extra: list[str]) -> tuple[float, dict]:
    cmd = [str(INSTLOD), "bake", *map(str, inputs), "-o", f"{out}/", "-j", str(jobs), "--json", *extra]
    t = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    dt = time.perf_counter() - t
    if proc.returncode not in (0, 6):
        sys.exit(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr}")
    return dt, json.loads(proc.stdout)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--assets", type=int, default=8, help="generated meshes [8]")
    ap.add_argument("--n", type=int, default=60, help="sphere resolution: about 4 n^2 triangles [60]")
    ap.add_argument("--imposter", action=argparse.BooleanOptionalAction, default=True)
    ap.add_argument("--real", action=argparse.BooleanOptionalAction, default=True,
                    help=f"also bake {REAL} if present")
    args = ap.parse_args(argv)

    with tempfile.TemporaryDirectory(prefix="instlod-bench-") as tmp:
        tmp = Path(tmp)
        tris = write_assets(tmp / "gen", args.assets, args.n)
        inputs = [tmp / "gen"]
        if args.real and REAL.is_dir():
            inputs.append(REAL)
        extra = [] if args.imposter else ["--no-imposter"]
        t1, j1 = run(inputs, tmp / "out1", 1, extra)
        t2, j2 = run(inputs, tmp / "out2", 2, extra)
        t3, j3 = run(inputs, tmp / "out2", 2, extra)
        n = j1["summary"]["total"]
        same = all((tmp / "out1" / Path(a["output"]).relative_to(tmp / "out2")).read_bytes()
                   == Path(a["output"]).read_bytes() for a in j2["assets"] if a["status"] == "ok")
        print(f"assets: {n} ({args.assets} generated, {tris} triangles; real: {len(inputs) > 1}); "
              f"imposter {'on' if args.imposter else 'off'}; cores {len(os.sched_getaffinity(0))}")
        print(f"failed: {j1['summary']['failed']} " + "; ".join(a["error"] for a in j1["assets"] if a["error"]))
        print(f"run 1  -j 1, empty output   : {t1:7.2f} s")
        print(f"run 2  -j 2, empty output   : {t2:7.2f} s   speed-up over -j 1: {t1 / t2:.2f}x")
        print(f"run 3  -j 2, nothing changed: {t3:7.2f} s   {100 * t3 / t2:.1f} % of run 2 "
              f"({j3['summary']['cached']} cached, {j3['summary']['ok']} baked)")
        print(f"packs of -j 1 and -j 2 byte-identical: {same}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
