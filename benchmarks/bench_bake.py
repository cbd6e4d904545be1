#!/usr/bin/env python3
"""Bake time per stage against the bare pymeshlab decimation of the same levels.

For each mesh: one ``bake_file`` with ``BakeSettings(imposter=False)`` (otherwise defaults), timed per
stage by wrapping the functions each stage calls (:class:`StageTimer`: wall and CPU), and, in the same
process, the bare decimation: the same ``meshing_decimation_quadric_edge_collapse[_with_texture]``
calls with :data:`instlod.bake.decimate.QUADRIC` on the same groups and targets, only the filter call
timed.  Target: the levels stage (decimate + measure + vertex split; the appearance re-unwrap is
reported apart) within 2x the bare time.  Ratios use CPU time of this process: the filters are
single-threaded, and CPU time moves far less than wall time when other work shares the 2 cores.

Meshes: ``assets/tower.glb`` (also baked with the imposter on, a separate column), and two
generated >= 200k-triangle meshes (deterministic): ``sphere327k`` (icosphere(7) with smooth noise
displacement, untextured: the plain decimator) and ``spot375k`` (Keenan Crane's spot from
../shared/realassets, midpoint-subdivided 3x and displaced, textured GLB: the texture-aware decimator
and its OBJ hand-off).  Missing sources are skipped with a note.

If the target is missed: a cProfile of the bake (top functions by own time) and a prototype of the
levels stage with cheaper plumbing (same filters, same samples; see :func:`fast_levels`) whose
result is checked against the pipeline's.

    python benchmarks/bench_bake.py [--only tower,sphere327k,spot375k] [--repeat 1] [--json out.json]
"""
from __future__ import annotations

import argparse
import cProfile
import contextlib
import io
import json
import math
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
    """Accumulated wall and CPU (this process) time of selected callees of the bake, by label."""

    def __init__(self):
        import pymeshlab

        from instlod.bake import decimate, load, pipeline

        from instlod.bake import imposter

        self.seconds: dict[str, float] = defaultdict(float)
        self.cpu: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self._targets = [
            (pipeline, "load_groups", "load"),
            (pipeline, "build_levels", "levels"),
            (pipeline, "_decimate", "decimate"),
            (pipeline, "measure_error", "measure"),
            (pipeline, "write_source_pack", "write"),
            (pipeline, "_with_appearance", "appearance"),  # re-unwrap + colour bake, when a level needs it
            (imposter, "bake_imposter", "imposter"),
            (pymeshlab.MeshSet, "meshing_decimation_quadric_edge_collapse", "dec.filter"),
            (pymeshlab.MeshSet, "meshing_decimation_quadric_edge_collapse_with_texture", "dec.filter"),
            (pymeshlab.MeshSet, "load_new_mesh", "dec.obj_load"),
            (decimate, "_write_obj", "dec.obj_write"),
            (pymeshlab.MeshSet, "compute_scalar_by_distance_from_another_mesh_per_vertex", "meas.distance"),
            (decimate, "surface_samples", "meas.samples"),
            (load, "wedges_to_level_arrays", "split.wedges"),
            (load, "smooth_wedge_normals", "split.normals"),
            (pipeline, "groups_to_level", "split"),
        ]
        self._saved = []

    def _wrap(self, fn, label):
        def timed(*a, **kw):
            t, c = time.perf_counter(), time.process_time()
            try:
                return fn(*a, **kw)
            finally:
                self.seconds[label] += time.perf_counter() - t
                self.cpu[label] += time.process_time() - c
                self.calls[label] += 1
        return timed

    def __enter__(self):
        for owner, name, label in self._targets:
            fn = getattr(owner, name, None)
            if fn is None:  # the bake code moves on; time what exists
                continue
            self._saved.append((owner, name, fn))
            setattr(owner, name, self._wrap(fn, label))
        return self

    def __exit__(self, *exc):
        for owner, name, fn in reversed(self._saved):
            setattr(owner, name, fn)
        self._saved.clear()
        return False


# ----------------------------------------------------------------------------------------------
# The measured runs
# ----------------------------------------------------------------------------------------------

def bake_once(src: Path, out: Path, imposter: bool) -> dict:
    from instlod.bake.pipeline import BakeSettings, bake_file

    with StageTimer() as st:
        t = time.perf_counter()
        r = bake_file(src, out, BakeSettings(imposter=imposter))
        wall = time.perf_counter() - t
    cpu = dict(st.cpu)
    cpu["total"] = sum(cpu.get(k, 0.0) for k in ("load", "levels", "imposter", "write"))
    return {"seconds": r["seconds"], "wall": wall, "breakdown": dict(st.seconds), "cpu": cpu,
            "calls": dict(st.calls),
            "levels": [{k: lv[k] for k in ("triangles", "error_max", "error_rms")} for lv in r["levels"]]}


def _default_settings():
    from instlod.bake.pipeline import BakeSettings

    return BakeSettings(imposter=False)


def bare_decimation(src: Path, ratios: tuple[float, ...] | None = None) -> dict:
    """The pipeline's decimation filter calls for the same levels, timed alone (input set-up untimed).

    Mirrors :func:`instlod.bake.pipeline._decimate` / :func:`instlod.bake.decimate.decimate_group`:
    each level from LOD0's groups, target ``round(ratio * faces)`` per group, plain filter from numpy
    arrays, textured filter from an OBJ (the only input it accepts), the QUADRIC parameters.
    Returns wall and CPU seconds of the filter calls.
    """
    import pymeshlab as ml

    from instlod.bake.decimate import QUADRIC, _write_obj
    from instlod.bake.load import load_groups

    ratios = _default_settings().ratios if ratios is None else ratios
    groups = load_groups(src)[0]
    wall = cpu = 0.0
    tris = []
    with tempfile.TemporaryDirectory(prefix="bench-bare-") as tmp:
        for ratio in ratios:
            n = 0
            for i, g in enumerate(groups):
                target = max(1, int(round(ratio * len(g.faces))))
                if target >= len(g.faces):
                    n += len(g.faces)
                    continue
                ms = ml.MeshSet()
                if g.wedge_uvs is not None:
                    obj = Path(tmp) / f"g{i}.obj"
                    _write_obj(obj, g.positions, g.faces, g.wedge_uvs)
                    ms.load_new_mesh(str(obj))
                    t, c = time.perf_counter(), time.process_time()
                    ms.meshing_decimation_quadric_edge_collapse_with_texture(
                        targetfacenum=target, extratcoordw=1.0, **QUADRIC)
                else:
                    ms.add_mesh(ml.Mesh(g.positions, g.faces))
                    t, c = time.perf_counter(), time.process_time()
                    ms.meshing_decimation_quadric_edge_collapse(
                        targetfacenum=target, preservetopology=False, autoclean=True, **QUADRIC)
                wall += time.perf_counter() - t
                cpu += time.process_time() - c
                n += ms.current_mesh().face_number()
                del ms
            tris.append(n)
    return {"seconds": wall, "cpu": cpu, "triangles": tris}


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
# Prototype: the levels stage with cheaper plumbing (same filters, same parameters, same samples)
# ----------------------------------------------------------------------------------------------

def write_ply_wedge(path: Path, positions: np.ndarray, faces: np.ndarray, wedge_uvs: np.ndarray) -> None:
    """Binary PLY (float64 positions, per-face ``texcoord`` lists of wedge UVs), written by numpy in one go
    instead of one formatted line per element.  VCG reads ``texcoord`` only as float32, and stores wedge
    UVs as float32 from the OBJ too, so pymeshlab gets bit-identical input either way."""
    nf = len(faces)
    header = "\n".join([
        "ply", "format binary_little_endian 1.0", f"element vertex {len(positions)}",
        "property double x", "property double y", "property double z", f"element face {nf}",
        "property list uchar int vertex_indices", "property list uchar float texcoord",
        "property int texnumber", "end_header"]) + "\n"
    rec = np.zeros(nf, dtype=[("n", "u1"), ("i", "<i4", (3,)), ("m", "u1"), ("t", "<f4", (6,)), ("tn", "<i4")])
    rec["n"], rec["i"], rec["m"], rec["t"] = 3, faces, 6, wedge_uvs.reshape(nf, 6)
    with open(path, "wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(np.ascontiguousarray(positions, dtype="<f8").tobytes())
        fh.write(rec.tobytes())


def fast_decimate_group(group, target_faces: int, tmp: Path, timer: dict):
    import pymeshlab as ml

    from instlod.bake.decimate import QUADRIC
    from instlod.bake.load import Group

    target_faces = max(1, int(target_faces))
    if target_faces >= len(group.faces):
        return group
    ms = ml.MeshSet()
    t = time.process_time()
    if group.wedge_uvs is not None:
        ply = tmp / "g.ply"
        write_ply_wedge(ply, group.positions, group.faces, group.wedge_uvs)
        ms.load_new_mesh(str(ply))
        timer["dec.io"] += time.process_time() - t
        t = time.process_time()
        ms.meshing_decimation_quadric_edge_collapse_with_texture(targetfacenum=target_faces, extratcoordw=1.0,
                                                                 **QUADRIC)
        timer["dec.filter"] += time.process_time() - t
        m = ms.current_mesh()
        faces = m.face_matrix().astype(np.int64)
        wuv = m.wedge_tex_coord_matrix().reshape(-1, 3, 2).astype(np.float64)
    else:
        ms.add_mesh(ml.Mesh(group.positions, group.faces))
        timer["dec.io"] += time.process_time() - t
        t = time.process_time()
        ms.meshing_decimation_quadric_edge_collapse(targetfacenum=target_faces, preservetopology=False,
                                                    autoclean=True, **QUADRIC)
        timer["dec.filter"] += time.process_time() - t
        m = ms.current_mesh()
        faces = m.face_matrix().astype(np.int64)
        wuv = None
    pos = m.vertex_matrix().astype(np.float64)
    used = np.zeros(len(pos), bool)
    used[faces.reshape(-1)] = True
    remap = np.cumsum(used) - 1
    return Group(group.material, pos[used], remap[faces], wuv, None)


def _part1by2(x: np.ndarray) -> np.ndarray:
    """Spread the low 21 bits of each uint64 to every third bit (Morton code helper)."""
    x = x & np.uint64(0x1FFFFF)
    for shift, mask in ((32, 0x1F00000000FFFF), (16, 0x1F0000FF0000FF), (8, 0x100F00F00F00F00F),
                        (4, 0x10C30C30C30C30C3), (2, 0x1249249249249249)):
        x = (x | (x << np.uint64(shift))) & np.uint64(mask)
    return x


def morton_order(points: np.ndarray) -> np.ndarray:
    """Indices that put ``points`` (k, 3) in Z-order on a 2^21 grid over their box."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    q = ((points - lo) / np.maximum(hi - lo, 1e-300) * (2 ** 21 - 1)).astype(np.uint64)
    code = _part1by2(q[:, 0]) | (_part1by2(q[:, 1]) << np.uint64(1)) | (_part1by2(q[:, 2]) << np.uint64(2))
    return np.argsort(code, kind="stable")


class SampleCache:
    """Wraps :func:`instlod.bake.decimate.surface_samples` (whatever sampling policy the pipeline's
    ``measure_error`` asks it for): the same points, computed once per distinct mesh (LOD0 is sampled
    again for every level otherwise) and returned in Z-order, which makes pymeshlab's closest-face grid
    queries cache-friendly.  Same set of points, so the same max; the RMS may differ in the last bits."""

    def __init__(self, fn):
        self.fn = fn
        self.cache: dict = {}

    def __call__(self, positions, faces, n_face, **kw):
        key = (positions.shape, faces.shape, n_face, tuple(sorted(kw.items())),
               hash(positions.tobytes()), hash(faces.tobytes()))
        if key not in self.cache:
            pts = self.fn(positions, faces, n_face, **kw)
            self.cache[key] = pts[morton_order(pts)] if len(pts) else pts
        return self.cache[key]


def fast_wedges_to_level_arrays(positions, faces, wedge_uvs, wedge_normals):
    """:func:`instlod.bake.load.wedges_to_level_arrays` with the wedge keys compared as float32 bit
    patterns (+0.0 folded onto -0.0) sorted by ``np.lexsort`` over uint64 words instead of
    ``np.unique(axis=0)`` on float64 rows.  Same vertices, same order."""
    nf = len(faces)
    cols = 1 + (2 if wedge_uvs is not None else 0) + (3 if wedge_normals is not None else 0)
    width = cols + (cols % 2)  # whole uint64 words
    key = np.zeros((nf * 3, width), np.float32)
    key[:, 0] = faces.reshape(-1).astype(np.uint32).view(np.float32)
    c = 1
    if wedge_uvs is not None:
        key[:, c:c + 2] = wedge_uvs.reshape(-1, 2).astype(np.float32) + np.float32(0.0)
        c += 2
    if wedge_normals is not None:
        key[:, c:c + 3] = wedge_normals.reshape(-1, 3).astype(np.float32) + np.float32(0.0)
    words = key.view(np.uint64)
    order = np.lexsort(words.T[::-1])
    ws = words[order]
    new = np.ones(len(order), bool)
    new[1:] = (ws[1:] != ws[:-1]).any(axis=1)
    gid = np.cumsum(new) - 1
    inverse = np.empty_like(gid)
    inverse[order] = gid
    first = order[new]  # lexsort is stable: the first wedge of each class
    o = np.argsort(first, kind="stable")
    rank = np.empty_like(o)
    rank[o] = np.arange(len(o))
    new_idx = rank[inverse]
    src_wedge = first[o]
    pos = positions[faces.reshape(-1)[src_wedge]].astype(np.float32)
    uvs = None if wedge_uvs is None else wedge_uvs.reshape(-1, 2)[src_wedge].astype(np.float32)
    normals = None if wedge_normals is None else wedge_normals.reshape(-1, 3)[src_wedge].astype(np.float32)
    return pos, new_idx.reshape(nf, 3).astype(np.uint32), normals, uvs


def fast_smooth_wedge_normals(positions: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """:func:`instlod.bake.load.smooth_wedge_normals` with ``np.bincount`` instead of ``np.add.at``."""
    a, b, c = positions[faces[:, 0]], positions[faces[:, 1]], positions[faces[:, 2]]
    fn = np.cross(b - a, c - a)
    idx = faces.reshape(-1)
    w = np.repeat(fn, 3, axis=0)
    vn = np.stack([np.bincount(idx, weights=w[:, k], minlength=len(positions)) for k in range(3)], axis=1)
    ln = np.linalg.norm(vn, axis=1, keepdims=True)
    vn = np.divide(vn, ln, out=np.zeros_like(vn), where=ln > 0)
    wn = vn[faces]
    fnn = fn / np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)
    flat = np.linalg.norm(wn, axis=2) < 0.5
    wn[flat] = np.broadcast_to(fnn[:, None, :], wn.shape)[flat]
    return wn


def _measure_job(lod0, level, samples: int):
    from instlod.bake.decimate import measure_error

    return measure_error(lod0, level, samples=samples)


def fast_levels(src: Path, ratios: tuple[float, ...] | None = None, samples: int | None = None, *,
                parallel: bool = False) -> dict:
    """The levels stage (ratio mode) with cheaper plumbing around the same filters and the pipeline's
    own ``measure_error``: binary-PLY hand-off to the textured decimator, :class:`SampleCache` (LOD0
    sampled once, Z-ordered samples), lexsort wedge split, bincount normals.

    ``parallel``: each level's ``measure_error`` runs in a 2-process pool (fork) while this process
    decimates the next level; errors are collected at the end (fine in ratio mode; in max-error mode
    the next level would be decimated speculatively).
    """
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    from instlod.bake import decimate as D
    from instlod.bake import load as L
    from instlod.bake.pipeline import MIN_REDUCTION

    ratios = _default_settings().ratios if ratios is None else ratios
    samples = _default_settings().hausdorff_samples if samples is None else samples
    groups = L.load_groups(src)[0]
    timer: dict[str, float] = defaultdict(float)
    saved = (L.wedges_to_level_arrays, L.smooth_wedge_normals, D.surface_samples)
    L.wedges_to_level_arrays, L.smooth_wedge_normals = fast_wedges_to_level_arrays, fast_smooth_wedge_normals
    D.surface_samples = SampleCache(saved[2])
    pool = ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("fork")) if parallel else None
    pending = []
    t_all, c_all = time.perf_counter(), time.process_time()
    try:
        t = time.process_time()
        L.groups_to_level(groups, "source")
        timer["split"] += time.process_time() - t
        n_prev = sum(len(g.faces) for g in groups)
        with tempfile.TemporaryDirectory(prefix="bench-fast-") as tmp:
            for ratio in ratios:
                t = time.process_time()
                reduced = [d for d in (fast_decimate_group(g, round(ratio * len(g.faces)), Path(tmp), timer)
                                       for g in groups) if len(d.faces)]
                timer["decimate"] += time.process_time() - t
                n = sum(len(g.faces) for g in reduced)
                if not reduced or n > MIN_REDUCTION * n_prev:
                    break
                t = time.process_time()
                pending.append((n, pool.submit(_measure_job, groups, reduced, samples) if pool
                                else _measure_job(groups, reduced, samples)))
                timer["measure"] += time.process_time() - t
                t = time.process_time()
                L.groups_to_level(reduced, "decimated")
                timer["split"] += time.process_time() - t
                n_prev = n
        levels = []
        for n, err in pending:
            err = err.result() if pool else err
            levels.append({"triangles": n, "error_max": err.max, "error_rms": err.rms})
    finally:
        L.wedges_to_level_arrays, L.smooth_wedge_normals, D.surface_samples = saved
        if pool is not None:
            pool.shutdown()
    return {"seconds": time.perf_counter() - t_all, "cpu": time.process_time() - c_all,
            "stages": dict(timer), "levels": levels}


def check_fast_equivalence(groups) -> dict:
    """The fast wedge split and normals against the pipeline's on real groups (must be identical)."""
    from instlod.bake import load as L

    same_split, max_dn = True, 0.0
    for g in groups:
        wn_a = L.smooth_wedge_normals(g.positions, g.faces)
        wn_b = fast_smooth_wedge_normals(g.positions, g.faces)
        max_dn = max(max_dn, float(np.abs(wn_a - wn_b).max()))
        a = L.wedges_to_level_arrays(g.positions, g.faces, g.wedge_uvs, wn_a)
        b = fast_wedges_to_level_arrays(g.positions, g.faces, g.wedge_uvs, wn_a)
        same_split &= all((x is None and y is None) or np.array_equal(x, y) for x, y in zip(a, b))
    return {"split_identical": bool(same_split), "normals_max_abs_diff": max_dn}


# ----------------------------------------------------------------------------------------------
# Report
# ----------------------------------------------------------------------------------------------

def _f(x, nd=2):
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{nd}f}"


def table(header: list[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def _same_levels(a: list[dict], b: list[dict]) -> bool:
    return len(a) == len(b) and all(
        x["triangles"] == y["triangles"] and x["error_max"] == y["error_max"]
        and math.isclose(x["error_rms"], y["error_rms"], rel_tol=1e-9) for x, y in zip(a, b))


def run_mesh(name: str, src: Path, workdir: Path, args) -> dict:
    from instlod.bake.load import load_groups

    load_groups(src)  # untimed warm-up: imports (trimesh), file cache
    bakes, bares = [], []
    for _ in range(args.repeat):  # interleaved, so a burst of other load hits both sides
        bakes.append(bake_once(src, workdir / f"{name}.lodpack", imposter=False))
        bares.append(bare_decimation(src))
    bake = min(bakes, key=lambda r: r["cpu"]["levels"])
    bare = min(bares, key=lambda r: r["cpu"])
    res = {"name": name, "source": str(src), "bake": bake, "bare": bare,
           "bare_triangles_match": bare["triangles"] == [lv["triangles"] for lv in bake["levels"][1:]]}
    if name == "tower" and not args.no_imposter:
        try:
            res["bake_imposter"] = bake_once(src, workdir / f"{name}-imp.lodpack", imposter=True)
        except Exception as err:  # the imposter stage is optional here
            res["bake_imposter"] = {"error": f"{err.__class__.__name__}: {err}"}
    app_cpu = bake["cpu"].get("appearance", 0.0)
    app_wall = bake["breakdown"].get("appearance", 0.0)
    res["ratio_levels_cpu"] = (bake["cpu"]["levels"] - app_cpu) / bare["cpu"]
    res["ratio_levels_wall"] = (bake["seconds"]["levels"] - app_wall) / bare["seconds"]
    res["ratio_total_cpu"] = bake["cpu"]["total"] / bare["cpu"]
    res["target_met"] = res["ratio_levels_cpu"] <= TARGET_RATIO
    if (not res["target_met"] and not args.no_profile) or args.always_profile:
        print(f"[{name}] profiling and prototyping ...", file=sys.stderr, flush=True)
        res["profile"] = profile_bake(src, workdir / f"{name}-prof.lodpack")
        res["fast"] = min((fast_levels(src) for _ in range(args.repeat)), key=lambda r: r["cpu"])
        res["fast_parallel"] = min((fast_levels(src, parallel=True) for _ in range(args.repeat)),
                                   key=lambda r: r["seconds"])
        res["fast_check"] = check_fast_equivalence(load_groups(src)[0])
    return res


def report(results: list[dict], load_before, load_after) -> None:
    print("## Bake time per stage vs bare pymeshlab decimation (CPU seconds)\n")
    rows = []
    for r in results:
        c, b = r["bake"]["cpu"], r["bare"]
        lv = r["bake"]["levels"]
        imp = r.get("bake_imposter")
        imp_col = "-"
        if imp is not None:
            imp_col = (imp["error"][:60] if "error" in imp else
                       f"{imp['cpu']['total']:.2f} (imposter {imp['cpu']['imposter']:.2f}; "
                       f"wall {imp['seconds']['imposter']:.2f})")
        app = c.get("appearance", 0.0)
        split = c["levels"] - c["decimate"] - c["measure"] - app
        rows.append([r["name"], " / ".join(str(x["triangles"]) for x in lv), _f(c["load"]), _f(c["decimate"]),
                     _f(c["measure"]), _f(split), _f(app), _f(c["levels"] - app), _f(c["write"]), _f(c["total"]),
                     imp_col,
                     _f(b["cpu"]), f"**{r['ratio_levels_cpu']:.2f}x**", f"{r['ratio_levels_wall']:.2f}x",
                     f"{r['ratio_total_cpu']:.2f}x", "yes" if r["target_met"] else "**no**"])
    print(table(["mesh", "triangles LOD0/1/2", "load", "decimate", "measure", "split+normals",
                 "appearance (re-unwrap)", "levels", "write", "total", "total with imposter", "bare decimation",
                 "levels / bare", "levels / bare (wall)", "total / bare", f"levels <= {TARGET_RATIO:g}x bare"], rows))
    print("\n`levels` = decimate + measure + split (vertex split and normals of each level, LOD0's too), without "
          "`appearance` (the pipeline's re-unwrap and colour bake of levels whose UVs it finds unusable, a stage of "
          "its own, counted in `total`); "
          "`bare decimation` = the same decimation filter calls alone (`QUADRIC` parameters, same targets); "
          "`total` = load + levels + write (+ imposter). CPU time of this process (`time.process_time`): the "
          "filters are single-threaded, and CPU time is far less disturbed by other load on the 2 cores than "
          f"wall time. Load average before/after: {load_before:.2f} / {load_after:.2f}.")
    bad = [r["name"] for r in results if not r["bare_triangles_match"]]
    if bad:
        print(f"\nWARNING: bare decimation gave other triangle counts than the bake for {bad}.")

    print("\n## Where the levels stage goes (CPU seconds of the bake's callees)\n")
    rows = []
    for r in results:
        g = lambda k: r["bake"]["cpu"].get(k, 0.0)  # noqa: E731
        dec_other = g("decimate") - g("dec.filter") - g("dec.obj_write") - g("dec.obj_load")
        meas_other = g("measure") - g("meas.distance") - g("meas.samples")
        rows.append([r["name"], _f(g("dec.filter")), _f(g("dec.obj_write")), _f(g("dec.obj_load")), _f(dec_other),
                     _f(g("meas.samples")), _f(g("meas.distance")), _f(meas_other), _f(g("split.wedges")),
                     _f(g("split.normals")), _f(g("split") - g("split.wedges") - g("split.normals"))])
    print(table(["mesh", "decimation filter", "OBJ write (`_write_obj`)", "OBJ load", "decimate other",
                 "`surface_samples`", "distance filter", "measure other (Mesh copies, concat)",
                 "wedge split (`wedges_to_level_arrays`)", "`smooth_wedge_normals`", "split other"], rows))

    prof = [r for r in results if "profile" in r]
    for r in prof:
        print(f"\n### cProfile of the bake of {r['name']} (imposter off; top functions by own time)\n")
        print(table(["function", "calls", "own s", "cumulative s"],
                    [[p["function"], p["calls"], _f(p["own_s"]), _f(p["cum_s"])] for p in r["profile"]]))
    if prof:
        print("\n## Prototype: the levels stage with cheaper plumbing (same filters, parameters, targets, samples)\n")
        rows = []
        for r in prof:
            f, fp, b = r["fast"], r["fast_parallel"], r["bare"]
            st = f["stages"]
            same = _same_levels(f["levels"], r["bake"]["levels"][1:]) and _same_levels(fp["levels"], f["levels"])
            rows.append([r["name"], _f(r["bake"]["cpu"]["levels"]), _f(f["cpu"]), _f(st.get("dec.io", 0.0)),
                         _f(st.get("decimate", 0.0)), _f(st.get("measure", 0.0)), _f(st.get("split", 0.0)),
                         f"**{f['cpu'] / b['cpu']:.2f}x**", _f(fp["seconds"]),
                         f"**{fp['seconds'] / b['seconds']:.2f}x**",
                         "yes" if same else "**NO**",
                         "yes" if r["fast_check"]["split_identical"] else "**NO**",
                         f"{r['fast_check']['normals_max_abs_diff']:.1e}"])
        print(table(["mesh", "levels, pipeline (CPU)", "levels, prototype (CPU)", "of which hand-off",
                     "decimate", "measure", "split+normals", "prototype / bare (CPU)",
                     "prototype + 2-process measure (wall)", "that / bare (wall)", "same triangles and errors",
                     "same vertex split", "normals max diff"], rows))
        print("\nPrototype = binary-PLY hand-off to the textured decimator instead of the OBJ text; the "
              "pipeline's own `measure_error`, with its `surface_samples` computed once per mesh (LOD0 is "
              "otherwise re-sampled for every level) and returned in Z-order (cache-friendly grid queries); "
              "wedge split by `np.lexsort` over the float32 bit patterns instead of `np.unique(axis=0)` on "
              "float64 rows; normals by `np.bincount` instead of `np.add.at`. The 2-process column also runs "
              "each level's `measure_error` in a fork pool while the main process decimates the next level "
              "(wall time; only as good as the second core is free).")


def main(argv=None) -> int:
    import os

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", help="comma-separated subset of: tower,sphere327k,spot375k")
    ap.add_argument("--repeat", type=int, default=1, help="runs per measurement, interleaved; the fastest is kept")
    ap.add_argument("--no-imposter", action="store_true", help="skip the tower bake with the imposter on")
    ap.add_argument("--no-profile", action="store_true",
                    help="skip cProfile and the prototype when the target is missed")
    ap.add_argument("--always-profile", action="store_true", help="profile and prototype even when the target is met")
    ap.add_argument("--json", type=Path, help="also write the results as JSON here")
    args = ap.parse_args(argv)
    only = set(args.only.split(",")) if args.only else None

    load_before = os.getloadavg()[0]
    workdir = Path(tempfile.mkdtemp(prefix="bench-bake-"))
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
