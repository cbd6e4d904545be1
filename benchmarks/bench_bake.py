#!/usr/bin/env python3
"""Bake time per stage against the bare pymeshlab decimation of the same levels.

For each mesh: one ``bake_file`` with ``BakeSettings(imposter=False)`` (otherwise defaults), timed per
stage by wrapping the functions each stage calls (:class:`StageTimer`: wall and CPU), and, in the same
process, the **bare decimation**: the pymeshlab decimation calls the pipeline made, replayed alone.
:class:`StageTimer` logs every ``pipeline._decimate`` call of the bake (ratio; UV-keeping variant on
the material groups, or positions-only variant on the merged mesh, which ``build_levels`` also tries
for textured sources with ``reunwrap="auto"``), and :func:`bare_decimation` repeats exactly those
``meshing_decimation_quadric_edge_collapse[_with_texture]`` calls (:data:`instlod.bake.decimate.QUADRIC`,
same inputs and targets), timing only the filter calls.  Two baselines:

* ``bare, same calls``: all the logged calls (for a textured source in auto mode: both variants of
  every level);
* ``bare, one call per level``: the UV-keeping calls only (what one decimation per level costs; equal
  to the first for untextured sources), so the cost of trying both variants shows.

Target: the levels stage (decimate + measure + vertex split and normals; the appearance re-unwrap and
colour bake of the positions-only levels is reported apart) within 2x ``bare, same calls``.  Ratios
use CPU time of this process (``time.process_time``): the filters are single-threaded, and CPU time
moves far less than wall time when other work shares the 2 cores; wall times are printed as well.

Meshes: ``assets/tower.glb`` (also baked with the imposter on, a separate column), and two
generated >= 200k-triangle meshes (deterministic): ``sphere327k`` (icosphere(7) with smooth noise
displacement, untextured: the plain decimator) and ``spot375k`` (Keenan Crane's spot from
../shared/realassets, midpoint-subdivided 3x and displaced, textured GLB: both variants).  Missing
sources are skipped with a note.  If the target is missed (or with ``--always-profile``): a cProfile
of the bake, top functions by own time.

    python benchmarks/bench_bake.py [--only tower,sphere327k,spot375k] [--repeat 1] [--json out.json]
"""
from __future__ import annotations

import argparse
import cProfile
import contextlib
import io
import json
import math
import os
import pstats
import shutil
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
REALASSETS = ROOT.parent / "shared" / "realassets"
TARGET_RATIO = 2.0


# ----------------------------------------------------------------------------------------------
# Inputs
# ----------------------------------------------------------------------------------------------

def make_sphere327k(path: Path) -> Path:
    """icosphere(7) (327,680 triangles), radius 1, displaced by 24 seeded sine waves (0.5-2 %)."""
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=7)
    v = m.vertices
    rng = np.random.default_rng(7)
    k = rng.normal(size=(24, 3)) * 3.0
    phase = rng.uniform(0.0, 2 * np.pi, 24)
    amp = rng.uniform(0.005, 0.02, 24)
    d = (amp * np.sin(v @ k.T + phase)).sum(axis=1)
    trimesh.Trimesh(v * (1.0 + d)[:, None], m.faces, process=False).export(path)
    return path


def make_spot375k(path: Path) -> Path | None:
    """spot (5,856 triangles, UV seams, texture) midpoint-subdivided 3x (374,784 triangles) and displaced
    radially by a function of position (so seam duplicates move together)."""
    import trimesh
    from PIL import Image

    src = REALASSETS / "spot" / "spot_triangulated.obj"
    if not src.is_file():
        return None
    m = trimesh.load(str(src), process=False)
    for _ in range(3):
        m = m.subdivide()
    v = m.vertices
    d = 0.004 * np.sin(40 * v[:, 0]) * np.sin(40 * v[:, 1]) * np.sin(40 * v[:, 2])
    r = v - v.mean(axis=0)
    v2 = v + r / np.linalg.norm(r, axis=1, keepdims=True) * d[:, None]
    vis = trimesh.visual.TextureVisuals(uv=m.visual.uv, image=Image.open(src.parent / "spot_texture.png"))
    trimesh.Trimesh(v2, m.faces, visual=vis, process=False).export(path)
    return path


def inputs(workdir: Path, only: set[str] | None) -> list[tuple[str, Path | None, str]]:
    """(name, path or None, note)."""
    out = []
    want = lambda n: only is None or n in only  # noqa: E731
    if want("tower"):
        p = ROOT / "assets" / "tower.glb"
        out.append(("tower", p if p.is_file() else None, "" if p.is_file() else "assets/tower.glb missing"))
    if want("sphere327k"):
        out.append(("sphere327k", make_sphere327k(workdir / "sphere327k.ply"), ""))
    if want("spot375k"):
        p = make_spot375k(workdir / "spot375k.glb")
        out.append(("spot375k", p, "" if p else "../shared/realassets/spot missing"))
    return out


# ----------------------------------------------------------------------------------------------
# Stage timer: wrap the functions the stages call (this process only; undone on exit)
# ----------------------------------------------------------------------------------------------

class StageTimer(contextlib.AbstractContextManager):
    """Accumulated wall and CPU (this process) time of selected callees of the bake, by label, and a
    log of the decimation calls (``decimations``: ratio, variant, triangles out)."""

    def __init__(self):
        import pymeshlab

        from instlod.bake import appearance, atlas, decimate, load, pipeline

        self.seconds: dict[str, float] = defaultdict(float)
        self.cpu: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self.decimations: list[dict] = []
        self._merged: list = []  # the lists _merge_plain returned (kept alive, compared by identity)
        R = decimate.Reference
        self._targets = [
            (pipeline, "load_groups", "load"),
            (pipeline, "build_levels", "levels"),
            (pipeline, "_merge_plain", "merge"),  # positions-only variant's input, once per bake
            (pipeline, "_decimate", "decimate"),
            (R, "__init__", "measure.prep"),  # LOD0 merged, sampled, put in a MeshSet (once)
            (R, "measure", "measure"),
            (pipeline, "groups_to_level", "split"),
            (pipeline, "_with_appearance", "appearance"),  # uv check; re-unwrap + colour bake when kept plain
            (pipeline, "write_source_pack", "write"),
            (atlas, "bake_imposter", "imposter"),
            (pymeshlab.MeshSet, "meshing_decimation_quadric_edge_collapse", "dec.filter"),
            (pymeshlab.MeshSet, "meshing_decimation_quadric_edge_collapse_with_texture", "dec.filter"),
            (decimate, "_write_ply_wedge", "dec.ply_write"),
            (pymeshlab.MeshSet, "load_new_mesh", "dec.ply_load"),
            (pymeshlab.MeshSet, "compute_scalar_by_distance_from_another_mesh_per_vertex", "meas.distance"),
            (decimate, "surface_samples", "meas.samples"),
            (load, "wedges_to_level_arrays", "split.wedges"),
            (load, "smooth_wedge_normals", "split.normals"),
            (appearance, "uv_problem", "app.uv_check"),
            (appearance, "bake_level_appearance", "app.rebake"),
        ]
        self._saved = []

    def _wrap(self, fn, label):
        def timed(*a, **kw):
            t, c = time.perf_counter(), time.process_time()
            try:
                out = fn(*a, **kw)
            finally:
                self.seconds[label] += time.perf_counter() - t
                self.cpu[label] += time.process_time() - c
                self.calls[label] += 1
            if label == "merge":
                self._merged.append(out)
            elif label == "decimate":
                source, ratio = a[0], a[1]
                plain = any(source is m for m in self._merged)
                self.decimations.append({"ratio": float(ratio), "variant": "plain" if plain else "uv",
                                         "triangles": int(sum(len(g.faces) for g in out))})
            return out
        return timed

    def __enter__(self):
        for owner, name, label in self._targets:
            fn = owner.__dict__.get(name) if isinstance(owner, type) else getattr(owner, name, None)
            if fn is None:  # the bake code moves on; time what exists
                print(f"note: {getattr(owner, '__name__', owner)}.{name} not found, not timed", file=sys.stderr)
                continue
            self._saved.append((owner, name, fn))
            setattr(owner, name, self._wrap(fn, label))
        return self

    def __exit__(self, *exc):
        for owner, name, fn in reversed(self._saved):
            setattr(owner, name, fn)
        self._saved.clear()
        self._merged.clear()
        return False


# ----------------------------------------------------------------------------------------------
# The measured runs
# ----------------------------------------------------------------------------------------------

def bake_once(src: Path, out: Path, imposter: bool) -> dict:
    from instlod.bake.pipeline import BakeSettings, bake_file

    with StageTimer() as st:
        t, c = time.perf_counter(), time.process_time()
        r = bake_file(src, out, BakeSettings(imposter=imposter))
        wall, cpu_all = time.perf_counter() - t, time.process_time() - c
    cpu = dict(st.cpu)
    cpu["total"] = sum(cpu.get(k, 0.0) for k in ("load", "levels", "imposter", "write"))
    cpu["bake_file"] = cpu_all
    wall_s = dict(st.seconds)
    wall_s["bake_file"] = wall
    return {"seconds": r["seconds"], "wall": wall_s, "cpu": cpu, "calls": dict(st.calls),
            "decimations": st.decimations,
            "levels": [{k: lv[k] for k in ("triangles", "error_max", "error_rms", "uv_source")}
                       for lv in r["levels"]]}


def bare_decimation(src: Path, decimations: list[dict]) -> dict:
    """The pipeline's decimation filter calls, replayed alone (input set-up untimed).

    ``decimations``: the bake's log (:class:`StageTimer`).  Each entry is one ``pipeline._decimate``
    call: variant "uv" on LOD0's cleaned groups (texture-aware filter from a wedge-UV PLY for groups
    with UVs, plain filter from numpy arrays otherwise), variant "plain" on ``pipeline._merge_plain`` of
    them (plain filter); per group target ``round(ratio * faces)``, groups already at or below it are
    not decimated (as :func:`instlod.bake.decimate.decimate_group`); the QUADRIC parameters.
    Returns wall and CPU seconds of the filter calls per variant and the triangles of each call.
    """
    import pymeshlab as ml

    from instlod.bake.decimate import QUADRIC, _write_ply_wedge
    from instlod.bake.load import load_groups
    from instlod.bake.pipeline import _merge_plain

    groups = load_groups(src)[0]
    sources = {"uv": groups, "plain": _merge_plain(groups)}
    wall = defaultdict(float)
    cpu = defaultdict(float)
    tris = []
    with tempfile.TemporaryDirectory(prefix="bench-bare-") as tmp:
        for call in decimations:
            n = 0
            for i, g in enumerate(sources[call["variant"]]):
                target = max(1, int(round(call["ratio"] * len(g.faces))))
                if target >= len(g.faces):
                    n += len(g.faces)
                    continue
                ms = ml.MeshSet()
                if g.wedge_uvs is not None:
                    ply = Path(tmp) / f"g{i}.ply"
                    _write_ply_wedge(ply, g.positions, g.faces, g.wedge_uvs)
                    ms.load_new_mesh(str(ply))
                    t, c = time.perf_counter(), time.process_time()
                    ms.meshing_decimation_quadric_edge_collapse_with_texture(
                        targetfacenum=target, extratcoordw=1.0, **QUADRIC)
                else:
                    ms.add_mesh(ml.Mesh(g.positions, g.faces))
                    t, c = time.perf_counter(), time.process_time()
                    ms.meshing_decimation_quadric_edge_collapse(
                        targetfacenum=target, preservetopology=False, autoclean=True, **QUADRIC)
                wall[call["variant"]] += time.perf_counter() - t
                cpu[call["variant"]] += time.process_time() - c
                n += ms.current_mesh().face_number()
                del ms
            tris.append(n)
    return {"seconds": {"same": sum(wall.values()), "one": wall["uv"]},
            "cpu": {"same": sum(cpu.values()), "one": cpu["uv"]},
            "triangles": tris, "calls": len(decimations)}


def profile_bake(src: Path, out: Path, top: int = 14) -> list[dict]:
    from instlod.bake.pipeline import BakeSettings, bake_file

    pr = cProfile.Profile()
    pr.enable()
    bake_file(src, out, BakeSettings(imposter=False))
    pr.disable()
    st = pstats.Stats(pr, stream=io.StringIO())
    rows = []
    for (file, line, fn), (cc, nc, tt, ct, _callers) in st.stats.items():
        where = fn if file == "~" else f"{Path(file).parent.name}/{Path(file).name}:{line}({fn})"
        if fn == "filter_function":  # pymeshlab binds every filter to one wrapper
            where = "pymeshlab filters (decimation + distance)"
        rows.append({"function": where, "calls": nc, "own_s": tt, "cum_s": ct})
    rows.sort(key=lambda r: -r["own_s"])
    return rows[:top]


# ----------------------------------------------------------------------------------------------
# Report
# ----------------------------------------------------------------------------------------------

def _f(x, nd=2):
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{nd}f}"


def table(header: list[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def _levels_only(t: dict) -> float:
    """decimate + measure + split: the levels stage without the appearance stage."""
    return t.get("levels", 0.0) - t.get("appearance", 0.0)


def warm_up() -> None:
    """One small textured and plain decimation and one measure, untimed (first-call costs: pymeshlab's
    plugin set-up, imports), so the first mesh does not pay them inside the bake."""
    import dataclasses

    import trimesh

    from instlod.bake.decimate import Reference, decimate_group
    from instlod.bake.load import Group

    m = trimesh.creation.icosphere(3)
    f = np.asarray(m.faces, dtype=np.int64)
    g = Group(0, np.asarray(m.vertices), f, np.asarray(m.vertices)[f][..., :2] * 0.5 + 0.5, None)
    decimate_group(g, len(f) // 2)
    d = decimate_group(dataclasses.replace(g, wedge_uvs=None), len(f) // 2)
    Reference([g], samples=1000).measure([d])


def run_mesh(name: str, src: Path, workdir: Path, args) -> dict:
    from instlod.bake.load import load_groups

    load_groups(src)  # untimed warm-up: imports (trimesh), file cache
    bakes, bares = [], []
    for _ in range(args.repeat):  # interleaved, so a burst of other load hits both sides
        b = bake_once(src, workdir / f"{name}.lodpack", imposter=False)
        bakes.append(b)
        bares.append(bare_decimation(src, b["decimations"]))
    bake = min(bakes, key=lambda r: _levels_only(r["cpu"]))
    bare = min(bares, key=lambda r: r["cpu"]["same"])
    bare_wall = min(bares, key=lambda r: r["seconds"]["same"])["seconds"]
    res = {"name": name, "source": str(src), "bake": bake, "bare": bare, "bare_wall_best": bare_wall,
           "bare_triangles_match": all(x["triangles"] == [d["triangles"] for d in b["decimations"]]
                                       for x, b in zip(bares, bakes)),
           "load_avg": os.getloadavg()[0]}
    if name == "tower" and not args.no_imposter:
        try:
            res["bake_imposter"] = bake_once(src, workdir / f"{name}-imp.lodpack", imposter=True)
        except Exception as err:  # the imposter stage is optional here
            res["bake_imposter"] = {"error": f"{err.__class__.__name__}: {err}"}
    c, w = bake["cpu"], bake["wall"]
    bake_wall = min(_levels_only(b["wall"]) for b in bakes)
    res["ratio_same_cpu"] = _levels_only(c) / bare["cpu"]["same"]
    res["ratio_one_cpu"] = _levels_only(c) / bare["cpu"]["one"]
    res["ratio_with_app_cpu"] = c["levels"] / bare["cpu"]["same"]
    res["ratio_total_cpu"] = c["total"] / bare["cpu"]["same"]
    res["ratio_same_wall"] = bake_wall / bare_wall["same"]
    res["ratio_one_wall"] = bake_wall / bare_wall["one"]
    res["levels_wall_best"] = bake_wall
    res["target_met"] = res["ratio_same_cpu"] <= TARGET_RATIO
    if (not res["target_met"] and not args.no_profile) or args.always_profile:
        print(f"[{name}] profiling ...", file=sys.stderr, flush=True)
        res["profile"] = profile_bake(src, workdir / f"{name}-prof.lodpack")
    return res


def _kept(r: dict) -> str:
    """LOD0/1/2 triangles; ``xatlas`` marks a re-unwrapped level (the positions-only variant kept, or
    UVs found unusable)."""
    lv = r["bake"]["levels"]
    out = [str(lv[0]["triangles"])]
    for x in lv[1:]:
        out.append(f"{x['triangles']}" + (" xatlas" if x["uv_source"] == "xatlas" else ""))
    return " / ".join(out)


def report(results: list[dict], load_before, load_after) -> None:
    print("## Bake time per stage vs bare pymeshlab decimation (CPU seconds)\n")
    rows = []
    for r in results:
        c, b = r["bake"]["cpu"], r["bare"]["cpu"]
        imp = r.get("bake_imposter")
        imp_col = "-"
        if imp is not None:
            imp_col = (imp["error"][:60] if "error" in imp else
                       f"{imp['cpu']['total']:.2f} (imposter {imp['cpu']['imposter']:.2f})")
        g = lambda k: c.get(k, 0.0)  # noqa: E731
        rows.append([r["name"], _kept(r), len(r["bake"]["decimations"]), _f(g("load")), _f(g("decimate")),
                     _f(g("measure") + g("measure.prep")), _f(g("split")), _f(_levels_only(c)), _f(g("appearance")),
                     _f(g("write")), _f(g("total")), imp_col, _f(b["same"]), _f(b["one"]),
                     f"**{r['ratio_same_cpu']:.2f}x**", f"{r['ratio_one_cpu']:.2f}x",
                     f"{r['ratio_with_app_cpu']:.2f}x", f"{r['ratio_total_cpu']:.2f}x",
                     "yes" if r["target_met"] else "**no**"])
    print(table(["mesh", "triangles LOD0/1/2", "decimation calls", "load", "decimate", "measure",
                 "split+normals", "levels", "appearance", "write", "total", "total with imposter",
                 "bare, same calls", "bare, one call per level (textured only)", "levels / bare same calls",
                 "levels / bare one call", "levels+appearance / bare same calls", "total / bare same calls",
                 f"levels <= {TARGET_RATIO:g}x bare"], rows))
    print("\n`triangles`: `xatlas` marks a level the pipeline re-unwrapped and colour-baked from LOD0 (it "
          "kept the positions-only variant). `decimation calls`: `pipeline._decimate` calls of the bake "
          "(one per level and variant). `levels` = decimate + measure + split (vertex split and normals of "
          "each level, LOD0's too; plus the one-off merge for the positions-only variant), without "
          "`appearance` (the UV check of every level, and the re-unwrap and colour bake of the levels kept "
          "plain), which is counted in `total`. `bare, same calls` = the bake's decimation filter calls "
          "replayed alone (same inputs, targets, `QUADRIC` parameters; filter calls only timed); "
          "`bare, one call per level (textured only)` = only the UV-keeping calls (the per-group textured "
          "decimation; for untextured sources the same as the first). `total` = load + levels + appearance + "
          "write (+ imposter). CPU time of this process (`time.process_time`). Load average before/after: "
          f"{load_before:.2f} / {load_after:.2f}.")
    bad = [r["name"] for r in results if not r["bare_triangles_match"]]
    if bad:
        print(f"\nWARNING: the bare replay gave other triangle counts than the bake's calls for {bad}.")

    print("\n## The same in wall seconds (fastest of the repeats)\n")
    rows = []
    for r in results:
        w, bw = r["bake"]["wall"], r["bare_wall_best"]
        rows.append([r["name"], _f(w.get("bake_file")), _f(r["levels_wall_best"]), _f(w.get("appearance", 0.0)),
                     _f(bw["same"]), _f(bw["one"]), f"{r['ratio_same_wall']:.2f}x", f"{r['ratio_one_wall']:.2f}x",
                     f"{r['load_avg']:.2f}"])
    print(table(["mesh", "bake_file", "levels", "appearance", "bare, same calls", "bare, one call per level",
                 "levels / bare same calls", "levels / bare one call", "load average after"], rows))

    print("\n## Where the levels stage goes (CPU seconds of the bake's callees)\n")
    rows = []
    for r in results:
        g = lambda k: r["bake"]["cpu"].get(k, 0.0)  # noqa: E731
        dec_other = g("decimate") - g("dec.filter") - g("dec.ply_write") - g("dec.ply_load")
        meas = g("measure") + g("measure.prep")
        meas_other = meas - g("meas.distance") - g("meas.samples")
        lv_other = _levels_only(r["bake"]["cpu"]) - g("decimate") - meas - g("split")
        rows.append([r["name"], _f(g("dec.filter")), _f(g("dec.ply_write")), _f(g("dec.ply_load")), _f(dec_other),
                     _f(g("meas.samples")), _f(g("meas.distance")), _f(meas_other), _f(g("split.wedges")),
                     _f(g("split.normals")), _f(g("split") - g("split.wedges") - g("split.normals")),
                     _f(lv_other), _f(g("app.uv_check")), _f(g("app.rebake"))])
    print(table(["mesh", "decimation filter", "PLY write (`_write_ply_wedge`)", "PLY load", "decimate other",
                 "`surface_samples`", "distance filter", "measure other (Mesh copies, concat)",
                 "wedge split (`wedges_to_level_arrays`)", "`smooth_wedge_normals`", "split other",
                 "levels other (`_merge_plain`, selection)", "appearance: `uv_problem`",
                 "appearance: re-unwrap + bake"], rows))

    for r in (x for x in results if "profile" in x):
        print(f"\n### cProfile of the bake of {r['name']} (imposter off; top functions by own time)\n")
        print(table(["function", "calls", "own s", "cumulative s"],
                    [[p["function"], p["calls"], _f(p["own_s"]), _f(p["cum_s"])] for p in r["profile"]]))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", help="comma-separated subset of: tower,sphere327k,spot375k")
    ap.add_argument("--repeat", type=int, default=1, help="runs per measurement, interleaved; the fastest is kept")
    ap.add_argument("--no-imposter", action="store_true", help="skip the tower bake with the imposter on")
    ap.add_argument("--no-profile", action="store_true", help="skip the cProfile when the target is missed")
    ap.add_argument("--always-profile", action="store_true", help="profile even when the target is met")
    ap.add_argument("--json", type=Path, help="also write the results as JSON here")
    args = ap.parse_args(argv)
    only = set(args.only.split(",")) if args.only else None

    load_before = os.getloadavg()[0]
    workdir = Path(tempfile.mkdtemp(prefix="bench-bake-"))
    warm_up()
    results = []
    try:
        for name, src, note in inputs(workdir, only):
            if src is None:
                print(f"skipping {name}: {note}", file=sys.stderr)
                continue
            print(f"[{name}] baking ...", file=sys.stderr, flush=True)
            results.append(run_mesh(name, src, workdir, args))
    finally:
        shutil.rmtree(workdir, ignore_errors=True)
    report(results, load_before, os.getloadavg()[0])
    if args.json:
        args.json.write_text(json.dumps(results, indent=2, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
