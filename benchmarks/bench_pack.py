#!/usr/bin/env python3
"""Smaller packs: geometry bytes, bake time and load time of ``--geometry raw`` (format 1.1, instlod 0.2's
packs), ``quantized`` (the default: 16-bit grids + meshopt, format 1.4) and ``lossless`` (meshopt on
the unsnapped floats), side by side in one run.

For each mesh (the files of ``../shared/realassets``; ``--bundled`` adds ``assets/*.glb``):

* **bake**: ``bake_file(src, out, BakeSettings(geometry=mode))`` with every other setting at its
  default (imposter on), the modes interleaved ``--repeat`` times, fastest kept; CPU seconds of this
  process (``time.process_time``: the bake is single-threaded, and CPU time moves far less than wall
  time when other jobs share the cores; wall seconds are in the JSON) and the ``write`` stage alone
  (where the encoding happens), wall milliseconds;
* **geometry bytes**: the stored bytes of every level blob (``levels/*``: positions, indices, normals,
  UVs), and the whole file;
* **load**: ``load_pack`` plus reading every level's positions, indices, normals and UVs (checksums,
  decoding, checks), a fresh ``Pack`` each time, fastest of ``--load-repeat``: **warm**, the file in
  the page cache, CPU milliseconds; **cold**, the file's pages evicted first
  (``posix_fadvise(POSIX_FADV_DONTNEED)``, so it is read from the disk, or from what caches the disk
  below this machine), wall milliseconds.

Targets (issue 13): quantized geometry >= 3x smaller than raw on every real mesh; bake time up <= 10 %
(the total over the meshes); load time no worse (the total).  The bakes are the same but for the
write stage (quantization happens there, after the errors are measured), so their measured errors and
triangle counts are checked to be equal across the modes.

    python benchmarks/bench_pack.py [--repeat 2] [--load-repeat 30] [--bundled] [--only Duck,spot]
                                    [--modes raw,quantized,lossless] [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
REALASSETS = ROOT.parent / "shared" / "realassets"
SUFFIXES = (".glb", ".gltf", ".obj", ".stl", ".ply")
TARGET_GEOMETRY_RATIO = 3.0
TARGET_BAKE_RATIO = 1.10


def sources(bundled: bool, only: list[str] | None) -> list[tuple[str, Path, bool]]:
    """(name, path, real) of the meshes to measure."""
    out = []
    if REALASSETS.exists():
        out += [(p.stem, p, True) for p in sorted(REALASSETS.rglob("*")) if p.suffix.lower() in SUFFIXES]
    else:
        print(f"note: {REALASSETS} is missing: no real meshes", file=sys.stderr)
    if bundled:
        out += [(p.stem, p, False) for p in sorted((ROOT / "assets").glob("*.glb"))]
    if only:
        out = [s for s in out if s[0] in only]
    return out


def geometry_bytes(path: Path) -> int:
    from instlod.runtime.pack import load_pack  # noqa: PLC0415

    return sum(b["nbytes"] for name, b in load_pack(path).manifest["blobs"].items() if name.startswith("levels/"))


def _evict(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
    finally:
        os.close(fd)


def load_seconds(path: Path, repeat: int, *, cold: bool = False) -> float:
    """Fastest seconds of opening ``path`` and reading every level's arrays: CPU seconds with the file
    in the page cache, or wall seconds with its pages evicted before each load (``cold``)."""
    from instlod.runtime.pack import load_pack  # noqa: PLC0415

    clock = time.perf_counter if cold else time.process_time
    best = float("inf")
    for _ in range(repeat):
        if cold:
            _evict(path)
        t = clock()
        pack = load_pack(path)
        for lv in pack.levels:
            lv.positions, lv.indices, lv.normals, lv.uvs
        best = min(best, clock() - t)
    return best


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=2, help="bakes per mesh and mode, interleaved [2]")
    ap.add_argument("--load-repeat", type=int, default=30, help="loads per pack [30]")
    ap.add_argument("--bundled", action="store_true", help="also assets/*.glb")
    ap.add_argument("--only", default=None, help="comma-separated mesh names")
    ap.add_argument("--modes", default="raw,quantized,lossless", help="geometry modes [raw,quantized,lossless]")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    modes = args.modes.split(",")
    if "raw" not in modes or "quantized" not in modes:
        ap.error("--modes needs raw and quantized (the ratios are quantized against raw)")

    from instlod.bake.pipeline import BakeSettings, bake_file  # noqa: PLC0415

    meshes = sources(args.bundled, args.only.split(",") if args.only else None)
    rows = []
    with tempfile.TemporaryDirectory(prefix="instlod-bench-pack-") as tmp:
        tmp = Path(tmp)
        if meshes:  # warm-up: imports, the first OpenGL context
            bake_file(meshes[0][1], tmp / "warm.lodpack", BakeSettings())
        for name, src, real in meshes:
            print(f"{name}: baking {args.repeat} x {len(modes)}", file=sys.stderr)
            best = {m: {"cpu": float("inf"), "wall": float("inf"), "write": float("inf")} for m in modes}
            summaries = {}
            for _ in range(args.repeat):
                for m in modes:
                    out = tmp / f"{name}.{m}.lodpack"
                    t, w = time.process_time(), time.perf_counter()
                    s = bake_file(src, out, BakeSettings(geometry=m))
                    cpu, wall = time.process_time() - t, time.perf_counter() - w
                    b = best[m]
                    b["cpu"], b["wall"] = min(b["cpu"], cpu), min(b["wall"], wall)
                    b["write"] = min(b["write"], s["seconds"]["write"])
                    summaries[m] = s
            levels = {m: [(lv["triangles"], lv["error_max"]) for lv in summaries[m]["levels"]] for m in modes}
            same = all(levels[m] == levels["raw"] for m in modes)
            row = {"mesh": name, "real": real, "triangles": [t for t, _ in levels["raw"]], "same_levels": same}
            for m in modes:
                p = tmp / f"{name}.{m}.lodpack"
                row[m] = {"geometry_bytes": geometry_bytes(p), "file_bytes": p.stat().st_size,
                          "bake_cpu_s": best[m]["cpu"], "bake_wall_s": best[m]["wall"],
                          "write_s": best[m]["write"], "load_cpu_s": load_seconds(p, args.load_repeat),
                          "load_cold_s": load_seconds(p, max(3, args.load_repeat // 3), cold=True)}
            rows.append(row)

    def ratio(a, b):
        return a / b if b else float("nan")

    cols = ["mesh", "triangles LOD0/1/2", "geometry raw", "quantized", "raw / quantized"]
    if "lossless" in modes:
        cols += ["lossless", "raw / lossless"]
    cols += ["file raw -> quantized", "bake raw s", "bake quantized s", "quantized / raw",
             "write raw ms", "write quantized ms", "load raw ms", "load quantized ms", "quantized / raw",
             "cold load raw ms", "cold load quantized ms", "quantized / raw"]
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    for r in rows:
        raw, q = r["raw"], r["quantized"]
        cells = [r["mesh"] + ("" if r["real"] else " (bundled)"), " / ".join(str(t) for t in r["triangles"]),
                 f"{raw['geometry_bytes']:,}", f"{q['geometry_bytes']:,}",
                 f"**{ratio(raw['geometry_bytes'], q['geometry_bytes']):.2f}x**"]
        if "lossless" in modes:
            ll = r["lossless"]
            cells += [f"{ll['geometry_bytes']:,}", f"{ratio(raw['geometry_bytes'], ll['geometry_bytes']):.2f}x"]
        cells += [f"{raw['file_bytes'] / 1e6:.2f} -> {q['file_bytes'] / 1e6:.2f} MB",
                  f"{raw['bake_cpu_s']:.2f}", f"{q['bake_cpu_s']:.2f}", f"{ratio(q['bake_cpu_s'], raw['bake_cpu_s']):.3f}",
                  f"{raw['write_s'] * 1e3:.1f}", f"{q['write_s'] * 1e3:.1f}",
                  f"{raw['load_cpu_s'] * 1e3:.2f}", f"{q['load_cpu_s'] * 1e3:.2f}",
                  f"{ratio(q['load_cpu_s'], raw['load_cpu_s']):.2f}",
                  f"{raw['load_cold_s'] * 1e3:.2f}", f"{q['load_cold_s'] * 1e3:.2f}",
                  f"{ratio(q['load_cold_s'], raw['load_cold_s']):.2f}"]
        print("| " + " | ".join(cells) + " |")
    real = [r for r in rows if r["real"]] or rows
    tot = {m: {k: sum(r[m][k] for r in real) for k in ("geometry_bytes", "bake_cpu_s", "load_cpu_s", "load_cold_s")}
           for m in modes}
    geo_min = min((ratio(r["raw"]["geometry_bytes"], r["quantized"]["geometry_bytes"]) for r in real), default=float("nan"))
    bake_r = ratio(tot["quantized"]["bake_cpu_s"], tot["raw"]["bake_cpu_s"])
    load_r = ratio(tot["quantized"]["load_cpu_s"], tot["raw"]["load_cpu_s"])
    print()
    print(f"real meshes ({len(real)}): geometry {tot['raw']['geometry_bytes']:,} -> {tot['quantized']['geometry_bytes']:,} "
          f"bytes ({ratio(tot['raw']['geometry_bytes'], tot['quantized']['geometry_bytes']):.2f}x; smallest ratio "
          f"{geo_min:.2f}x, target >= {TARGET_GEOMETRY_RATIO:g}x: {'met' if geo_min >= TARGET_GEOMETRY_RATIO else 'MISSED'})")
    print(f"bake CPU {tot['raw']['bake_cpu_s']:.2f} s -> {tot['quantized']['bake_cpu_s']:.2f} s ({bake_r:.3f}x, target "
          f"<= {TARGET_BAKE_RATIO:.2f}: {'met' if bake_r <= TARGET_BAKE_RATIO else 'MISSED'})")
    cold_r = ratio(tot["quantized"]["load_cold_s"], tot["raw"]["load_cold_s"])
    print(f"load, warm (CPU) {tot['raw']['load_cpu_s'] * 1e3:.2f} ms -> {tot['quantized']['load_cpu_s'] * 1e3:.2f} ms "
          f"({load_r:.2f}x, target <= 1: {'met' if load_r <= 1.0 else 'MISSED'}); cold (wall) "
          f"{tot['raw']['load_cold_s'] * 1e3:.2f} ms -> {tot['quantized']['load_cold_s'] * 1e3:.2f} ms ({cold_r:.2f}x)")
    print(f"levels identical across modes (triangles, measured error): {all(r['same_levels'] for r in rows)}")
    print(f"load average {os.getloadavg()[0]:.2f}", file=sys.stderr)
    if args.json:
        args.json.write_text(json.dumps({"rows": rows, "totals": tot, "modes": modes, "repeat": args.repeat,
                                         "load_repeat": args.load_repeat}, indent=1))
    ok = geo_min >= TARGET_GEOMETRY_RATIO and bake_r <= TARGET_BAKE_RATIO and load_r <= 1.0
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
