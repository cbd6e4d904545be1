#!/usr/bin/env python3
"""Decimator quality and speed at equal triangle counts: ours (the pipeline's levels, as
:func:`instlod.bake.pipeline.build_levels` makes them) against meshoptimizer's ``simplify`` and
fast-simplification.

Every backend gets the same input: the pipeline's cleaned material groups and materials
(``load_groups``: duplicate vertices merged by position, degenerate and duplicate faces dropped).
``ours`` is the pipeline itself, ``build_levels(groups, BakeSettings(ratios=--ratios), radius,
materials=materials)``, so whatever it does per level is what is measured: for textured sources
(``reunwrap="auto"``, the default) each level is decimated twice, UV-keeping per group and
positions-only on all groups merged, and the positions-only one is kept (and re-unwrapped) when its
error_max is under ``PLAIN_ADVANTAGE`` of the other's.  The other backends decimate one group at a time
to the same ratios; their per-group targets are rescaled until their total is within 0.5 % of ours (at
most 4 tries; the achieved counts are printed).  A ratio the pipeline gives no level for (its chain
stopped: too few triangles, or too little reduction) is run unmatched and marked.
The error is OUR measure, :class:`instlod.bake.decimate.Reference` (what ``measure_error`` and the
pipeline use; symmetric; every vertex and ``--samples`` area-weighted points of each side, distance to
the other side), prepared once per mesh, reported as max and RMS in % of the bounding-sphere radius.
Time is the CPU time of the decimation calls (all single-threaded), per level; for ``ours`` all of the
pipeline's ``_decimate`` calls for that level (both variants where it tries both).

Backends (no attribute weights anywhere; positions only unless stated):

* ``ours``: the pipeline's level (above); the kept variant is shown (``uv`` / ``plain``).
* ``pm-uv``: :func:`instlod.bake.decimate.decimate_group` per group: the texture-aware filter (UV seams
  kept) for groups with UVs, the plain one otherwise; ``QUADRIC`` parameters (boundary preserved,
  optimal placement).  The pipeline's UV-keeping variant alone (= ``ours`` for untextured sources).
* ``pm-plain``: the same per group, forced to the plain filter (UVs dropped): pymeshlab on positions alone.
* ``meshopt``: ``meshoptimizer.simplify`` (PyPI ``meshoptimizer``), options 0 (borders not locked but
  only collapsed along themselves), ``target_error`` = FLT_MAX so only the count stops it; vertices stay
  where they were (meshoptimizer never moves a vertex).
* ``meshopt-prune``: the same with ``SIMPLIFY_PRUNE`` (drops small disconnected parts it can't simplify).
* ``fast-simpl``: ``fast_simplification.simplify(points, faces, target_count=...)``, defaults (agg 7,
  borders not preserved).

    python benchmarks/bench_decimators.py [--samples 200000] [--only tower,spot] [--no-big] [--json out.json]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
REALASSETS = ROOT.parent / "shared" / "realassets"

#: name -> (path, class).  Classes group the verdict: lattice/thin parts, cards, smooth organic, hard surface.
MESHES = {
    "tower": (ROOT / "assets" / "tower.glb", "lattice / thin struts"),
    "tree": (ROOT / "assets" / "tree.glb", "cards + thin branches"),
    "house": (ROOT / "assets" / "house.glb", "hard surface"),
    "Duck": (REALASSETS / "Duck.glb", "smooth organic"),
    "CesiumMilkTruck": (REALASSETS / "CesiumMilkTruck.glb", "hard surface"),
    "pine_tree": (REALASSETS / "pine_tree.glb", "cards + thin branches"),
    "spot": (REALASSETS / "spot" / "spot_triangulated.obj", "smooth organic"),
    "spider": (REALASSETS / "spider" / "spider.obj", "lattice / thin struts"),
    "soup": (REALASSETS / "soup.stl", "tiny / triangle soup"),
    "BoxTextured": (REALASSETS / "BoxTextured.glb", "tiny / triangle soup"),
}
BIG = "sphere327k"  # generated: icosphere(7) with smooth noise, 327,680 triangles ("smooth organic")

FLT_MAX = float(np.finfo(np.float32).max)
#: Matching aims within MATCH_TOL of ours; levels within RANK_TOL are ranked (a few triangles either way
#: on a small mesh: collapses come two triangles at a time, per group).
MATCH_TOL = 0.005
RANK_TOL = 0.02


# ----------------------------------------------------------------------------------------------
# Backends: (group, target_faces) -> group; all return compacted Groups (positions, faces)
# ----------------------------------------------------------------------------------------------

def _compact(material: int, pos: np.ndarray, faces: np.ndarray):
    from instlod.bake.load import Group

    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    used = np.zeros(len(pos), bool)
    used[faces.reshape(-1)] = True
    remap = np.cumsum(used) - 1
    return Group(material, np.asarray(pos, dtype=np.float64)[used], remap[faces], None, None)


def dec_pm_uv(g, target: int):
    from instlod.bake.decimate import decimate_group

    return decimate_group(g, target)


def dec_pm_plain(g, target: int):
    from instlod.bake.decimate import decimate_group

    return decimate_group(dataclasses.replace(g, wedge_uvs=None, wedge_normals=None), target)


def _meshopt(g, target: int, options: int):
    import meshoptimizer as mo

    if target >= len(g.faces):
        return g
    idx = np.ascontiguousarray(g.faces.reshape(-1), dtype=np.uint32)  # flat: the wrapper counts len()
    dest = np.empty_like(idx)
    n = mo.simplify(dest, idx, np.ascontiguousarray(g.positions, dtype=np.float32),
                    target_index_count=3 * max(1, int(target)), target_error=FLT_MAX, options=options)
    return _compact(g.material, g.positions, dest[:n])


def dec_meshopt(g, target: int):
    return _meshopt(g, target, 0)


def dec_meshopt_prune(g, target: int):
    import meshoptimizer as mo

    return _meshopt(g, target, mo.SIMPLIFY_PRUNE)


def dec_fast(g, target: int):
    import fast_simplification

    if target >= len(g.faces):
        return g
    pts, faces = fast_simplification.simplify(g.positions, g.faces.astype(np.int32),
                                              target_count=max(1, int(target)))
    return _compact(g.material, pts, faces)


BACKENDS = {"ours": None, "pm-uv": dec_pm_uv, "pm-plain": dec_pm_plain, "meshopt": dec_meshopt,
            "meshopt-prune": dec_meshopt_prune, "fast-simpl": dec_fast}


# ----------------------------------------------------------------------------------------------
# Runs
# ----------------------------------------------------------------------------------------------

def _tris(groups) -> int:
    return sum(len(g.faces) for g in groups)


def decimate_all(fn, groups, targets) -> tuple[list, float]:
    t = time.process_time()
    out = [fn(g, t_g) for g, t_g in zip(groups, targets)]
    return [g for g in out if len(g.faces)], time.process_time() - t


def run_matched(fn, groups, ratio: float, want: int | None) -> dict:
    """Per-group targets ``round(ratio * faces)`` (as the pipeline), rescaled until the total is within
    MATCH_TOL of ``want`` (None: no matching).  Keeps the closest run."""
    base = [max(1, round(ratio * len(g.faces))) for g in groups]
    scale, best = 1.0, None
    for attempt in range(4 if want else 1):
        targets = [max(1, min(len(g.faces), round(b * scale))) for g, b in zip(groups, base)]
        out, secs = decimate_all(fn, groups, targets)
        n = _tris(out)
        if best is None or abs(n - (want or n)) < abs(best["triangles"] - (want or n)):
            best = {"groups": out, "triangles": n, "cpu_s": secs, "tries": attempt + 1}
        if not want or abs(n - want) <= MATCH_TOL * want or n == 0:
            break
        scale *= want / n
    return best


def pipeline_levels(groups, materials, ratios, radius: float) -> dict[float, dict]:
    """ours: the pipeline's ``build_levels`` (default settings but ``ratios``) on the cleaned groups and
    materials.  Returns ratio -> {"groups", "triangles", "cpu_s" (all ``_decimate`` calls at that ratio),
    "calls", "variant" ("uv" / "plain": which decimation was kept), "uv_source"}; ratios the chain
    stopped before are missing."""
    from instlod.bake import pipeline

    calls = []  # (ratio, plain?, out, cpu)
    merged = []
    real_decimate, real_merge = pipeline._decimate, pipeline._merge_plain

    def merge(gs):
        out = real_merge(gs)
        merged.append(out)
        return out

    def decimate(source, ratio):
        t = time.process_time()
        out = real_decimate(source, ratio)
        calls.append((float(ratio), any(source is m for m in merged), out, time.process_time() - t))
        return out

    pipeline._decimate, pipeline._merge_plain = decimate, merge
    try:
        levels = pipeline.build_levels(groups, pipeline.BakeSettings(ratios=tuple(ratios), imposter=False), radius,
                                       materials=materials)
    finally:
        pipeline._decimate, pipeline._merge_plain = real_decimate, real_merge
    res = {}
    for lv in levels[1:]:
        mine = [c for c in calls if c[0] == lv.ratio]
        kept = [c for c in mine if c[2] is lv.groups]
        res[lv.ratio] = {"groups": lv.groups, "triangles": _tris(lv.groups), "cpu_s": sum(c[3] for c in mine),
                         "calls": len(mine), "tries": 1, "variant": ("plain" if kept and kept[0][1] else "uv"),
                         "uv_source": lv.data.uv_source}
    return res


def make_sphere327k(path: Path) -> Path:
    from bench_bake import make_sphere327k as make  # noqa: PLC0415 (the same input as the bake benchmark)

    return make(path)


def warm_up(backends: list[str]) -> None:
    """One small textured and plain decimation per backend, untimed (first-call costs: plugin set-up,
    imports)."""
    import trimesh

    from instlod.bake.load import Group

    m = trimesh.creation.icosphere(3)
    f = np.asarray(m.faces, dtype=np.int64)
    g = Group(0, np.asarray(m.vertices), f, np.asarray(m.vertices)[f][..., :2] * 0.5 + 0.5, None)
    for b in backends:
        if BACKENDS[b] is None:
            continue
        BACKENDS[b](g, len(f) // 2)
        BACKENDS[b](dataclasses.replace(g, wedge_uvs=None), len(f) // 2)


def bench_mesh(name: str, path: Path, cls: str, ratios, samples: int, backends: list[str]) -> dict:
    from instlod.bake.decimate import Reference
    from instlod.bake.load import load_groups
    from instlod.bake.pipeline import bounds_of

    groups, materials, _ = load_groups(path)
    radius = bounds_of(np.concatenate([g.positions for g in groups]))["radius"]
    n0 = _tris(groups)
    textured = any(m.texture is not None for m in materials)
    res = {"name": name, "class": cls, "triangles": n0, "groups": len(groups),
           "textured_groups": sum(g.wedge_uvs is not None for g in groups), "textured": textured,
           "radius": radius, "levels": []}
    ours = pipeline_levels(groups, materials, ratios, radius)
    ref_mesh = Reference(groups, samples=samples)
    for ratio in ratios:
        row = {"ratio": ratio, "target": round(ratio * n0), "backends": {}, "pipeline_level": ratio in ours}
        ref = ours.get(ratio) or {"groups": groups, "triangles": n0, "cpu_s": 0.0, "calls": 0, "tries": 0,
                                  "variant": None, "uv_source": None}
        want = ref["triangles"] if ratio in ours else None
        for b in backends:
            r = ref if b == "ours" else run_matched(BACKENDS[b], groups, ratio, want)
            entry = {"triangles": r["triangles"], "cpu_s": r["cpu_s"], "tries": r["tries"]}
            if b == "ours":
                entry.update(calls=r["calls"], variant=r["variant"], uv_source=r["uv_source"])
            if r["triangles"] and r["triangles"] < n0:
                t = time.process_time()
                e = ref_mesh.measure(r["groups"])
                entry.update(max_rel=e.max / radius, rms_rel=e.rms / radius, measure_s=time.process_time() - t)
            else:
                entry.update(max_rel=None, rms_rel=None)
            row["backends"][b] = entry
        res["levels"].append(row)
    return res


# ----------------------------------------------------------------------------------------------
# Report
# ----------------------------------------------------------------------------------------------

def table(header: list[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def _pct(x) -> str:
    if x is None:
        return "-"
    return f"{100 * x:.3f}" if x < 0.01 else f"{100 * x:.2f}"


def report(results: list[dict], backends: list[str], samples: int) -> None:
    print(f"## Measured error at equal triangle counts (% of bounding-sphere radius; max / RMS; "
          f"`Reference.measure` with {samples:,} area samples each way)\n")
    rows = []
    for r in results:
        for lv in r["levels"]:
            cells, best, best_max = [], None, math.inf
            has = lv.get("pipeline_level", True)
            want = lv["backends"]["ours"]["triangles"]
            for b in backends:
                e = lv["backends"][b]
                mark = ("" if not has or abs(e["triangles"] - want) <= MATCH_TOL * max(want, 1)
                        else f" ({e['triangles']} tris)")
                ranked = not has or abs(e["triangles"] - want) <= RANK_TOL * max(want, 1)
                cells.append(f"{_pct(e['max_rel'])} / {_pct(e['rms_rel'])}{mark}")
                if e["max_rel"] is not None and e["max_rel"] < best_max and ranked:
                    best, best_max = b, e["max_rel"]
            uv = f"{r['textured_groups']}/{r['groups']}"
            kept = lv["backends"]["ours"].get("variant") or "no level"
            rows.append([r["name"], r["class"], uv, f"{r['triangles']} -> {want if has else '(no level)'}",
                         f"{lv['ratio']:g}", kept, *cells, best or "-"])
    print(table(["mesh", "class", "groups with UVs", "triangles (ours)", "ratio", "ours kept", *backends,
                 "lowest max"], rows))
    print("\nA count in brackets: that backend could not be brought within 0.5 % of ours (it stopped "
          "short, or overshot); it is ranked (here and in the summary) only within 2 %. `-`: not reduced. "
          "`triangles (ours)` is what the pipeline's level has, the count all backends are matched to (it "
          "stops short of the ratio where boundaries are kept, e.g. foliage cards); `(no level)`: the "
          "pipeline's chain stopped before this ratio (too few triangles or too little reduction), the others "
          "ran unmatched at the ratio. `ours kept`: `uv` = the UV-keeping decimation (texture-aware filter on "
          "groups with UVs, seams kept, UVs carried; the only one for untextured sources), `plain` = the "
          "positions-only decimation of all groups merged (textured sources; the pipeline then re-unwraps it "
          "and bakes LOD0's colour onto it). `pm-uv` is the UV-keeping decimation alone; every other column "
          "is positions only.")

    print("\n## Decimation time (CPU ms per level, all groups)\n")
    rows = []
    for r in results:
        for lv in r["levels"]:
            rows.append([r["name"], r["triangles"], f"{lv['ratio']:g}", lv["backends"]["ours"].get("calls", 0),
                         *[f"{1e3 * lv['backends'][b]['cpu_s']:.1f}" for b in backends]])
    print(table(["mesh", "LOD0 triangles", "ratio", "ours: decimations", *backends], rows))
    print("\n`ours` = all the pipeline's decimation calls for the level (`ours: decimations`: 2 where it "
          "tries both variants of a textured source), including the wedge-UV PLY hand-off of textured "
          "groups, as the pipeline does it; `pm-uv` includes that hand-off too; the others get numpy arrays "
          "directly. `0` for `ours`: no level at that ratio.")

    for ref in [b for b in ("ours", "pm-plain") if b in backends]:
        what = ("ours (the pipeline's levels)" if ref == "ours" else
                "pymeshlab on positions alone (the like-for-like geometric comparison)")
        print(f"\n## Summary by class: max error relative to {what}\n")
        print(summary(results, backends, ref))
    print("\nGeometric mean of backend / reference max error over the levels where both are reduced and "
          "within 2 % in count (< 1 = lower error than the reference); `wins` = levels with a lower max.")


def summary(results: list[dict], backends: list[str], ref: str) -> str:
    classes = sorted({r["class"] for r in results})
    rows = []
    for cls in classes:
        cells = []
        for b in backends:
            ratios, wins = [], 0
            for r in (x for x in results if x["class"] == cls):
                for lv in r["levels"]:
                    o, e = lv["backends"][ref], lv["backends"][b]
                    want = lv["backends"]["ours"]["triangles"]
                    ok = all(x["max_rel"] is not None and abs(x["triangles"] - want) <= RANK_TOL * want
                             for x in (o, e))
                    if ok and o["max_rel"] > 0:
                        ratios.append(max(e["max_rel"], 1e-12) / o["max_rel"])
                        wins += e["max_rel"] < o["max_rel"]
            cells.append("-" if not ratios else
                         f"{math.exp(np.mean(np.log(ratios))):.2f}x ({wins}/{len(ratios)} wins)")
        rows.append([cls, ", ".join(sorted({r["name"] for r in results if r["class"] == cls})), *cells])
    return table(["class", "meshes", *backends], rows)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--samples", type=int, default=200_000, help="area samples each way for the error")
    ap.add_argument("--ratios", type=float, nargs="+", default=[0.5, 0.1])
    ap.add_argument("--only", help=f"comma-separated subset of: {','.join(list(MESHES) + [BIG])}")
    ap.add_argument("--backends", default=",".join(BACKENDS), help="comma-separated subset of the backends")
    ap.add_argument("--no-big", action="store_true", help=f"skip the generated {BIG}")
    ap.add_argument("--json", type=Path, help="also write the results as JSON here")
    args = ap.parse_args(argv)
    only = set(args.only.split(",")) if args.only else None
    backends = [b for b in args.backends.split(",") if b]
    if "ours" not in backends:
        backends.insert(0, "ours")
    bad = [b for b in backends if b not in BACKENDS]
    if bad:
        ap.error(f"unknown backends {bad}; choose from {list(BACKENDS)}")

    warm_up(backends)
    results = []
    with tempfile.TemporaryDirectory(prefix="bench-dec-") as tmp:
        todo = [(n, p, c) for n, (p, c) in MESHES.items()]
        if not args.no_big:
            todo.append((BIG, None, "smooth organic"))
        for name, path, cls in todo:
            if only is not None and name not in only:
                continue
            if path is None:
                path = make_sphere327k(Path(tmp) / f"{BIG}.ply")
            if not path.is_file():
                print(f"skipping {name}: {path} missing", file=sys.stderr)
                continue
            t = time.perf_counter()
            results.append(bench_mesh(name, path, cls, args.ratios, args.samples, backends))
            print(f"[{name}] {time.perf_counter() - t:.1f} s", file=sys.stderr, flush=True)
    report(results, backends, args.samples)
    if args.json:
        args.json.write_text(json.dumps(results, indent=2, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
