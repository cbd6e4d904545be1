"""Peers for ``instlod bench --peers``: the same scene at full detail, traced by other libraries.

* **trimesh**: the way a trimesh user does it today: every instance's LOD0 copied and transformed
  (``Trimesh.copy().apply_transform``), all concatenated with the terrain into one ``Trimesh``
  (``trimesh.util.concatenate``), traced with ``trimesh.ray.ray_pyembree.RayMeshIntersector``
  (embreex underneath) by ``intersects_first``, one call a frame (trimesh does not thread it).
* **Mitsuba 3** (``llvm_ad_rgb``): true instancing, one ``shapegroup`` per pack holding its LOD0
  and one ``instance`` per placement, plus the terrain mesh; ``scene.ray_intersect_preliminary`` on
  ray batches evaluated first (``dr.eval(ray)``; otherwise every call recompiles its kernel).

Both read LOD0 from the same packs and place it with the runtime's own transforms (after snapping
onto the terrain), and shoot the runtime's camera rays (``Camera.rays``) with the same stratified
samples as ``instlod bench`` (:func:`instlod.harness.tradeoff.stratified_offsets`), so their coverage
is comparable with the reference's.  Neither library alpha-tests during traversal, so MASK
and BLEND materials (the demo's leaf cards) are tested here, after each hit, by the runtime's own
rule (:func:`instlod.runtime.materials.accept_mesh_hits`), and rejected rays are continued from just
behind the hit.

These are benchmark extras (``pip install instlod[benchmarks]``), never runtime dependencies; both
are imported lazily, inside the functions, and :func:`available` says which are installed.
"""
from __future__ import annotations

import importlib.util
import time

import numpy as np

from instlod.runtime.materials import accept_mesh_hits

#: Alpha layers a peer ray may pass through before it gives up (as the runtime's MAX_ALPHA_LAYERS).
MAX_LAYERS = 64
#: Bytes embree holds per vertex and per triangle (the runtime's measured constants).
EMBREE_BYTES_PER_VERTEX = 16
EMBREE_BYTES_PER_TRIANGLE = 75


def available() -> dict:
    """{peer name: None if importable, else a one-line note of what to install}."""
    out = {}
    out["trimesh"] = None if (importlib.util.find_spec("trimesh") and importlib.util.find_spec("embreex")) \
        else "trimesh with embreex is not installed (pip install 'instlod[benchmarks]')"
    out["mitsuba"] = None if importlib.util.find_spec("mitsuba") and importlib.util.find_spec("drjit") \
        else "mitsuba is not installed (pip install 'instlod[benchmarks]', needs mitsuba>=3.5)"
    return out


# ----------------------------------------------------------------------------------------------
# Shared: placements, alpha, sampling
# ----------------------------------------------------------------------------------------------

class _Placements:
    """Every instance's LOD0 placement, numbered as the runtime numbers instances."""

    def __init__(self, scene):
        scene.origin  # finalise: snaps instances onto the terrain
        self.scene = scene
        self.groups = scene.groups
        self.first = np.array([g.first for g in scene.groups] + [scene.n_instances], dtype=np.int64)
        self.linear = []   # per group (N, 3, 3) world = p + A x
        for g in scene.groups:
            idx = np.arange(g.n)
            self.linear.append(g.rotations(idx, scene.up) * g.scales(idx)[:, None, None])

    def group_of(self, instance: np.ndarray) -> np.ndarray:
        return np.searchsorted(self.first, instance, side="right") - 1


def mitsuba_scene(pl: "_Placements"):
    """(Mitsuba 3 scene, table) of the placements' LOD0 with true instancing (a ``shapegroup`` per
    pack, an ``instance`` per placement, scene-relative float32) and the terrain; ``table[registry id]``
    is the instance number of a top-level shape (-1: the terrain).  ``mi.set_variant`` first."""
    import drjit as dr  # noqa: PLC0415
    import mitsuba as mi  # noqa: PLC0415

    origin = pl.scene.origin
    doc = {"type": "scene"}
    for gi, g in enumerate(pl.groups):
        lv = g.pack.levels[0]
        mesh = mi.Mesh(f"m{gi}", lv.vertices, lv.triangles)
        prm = mi.traverse(mesh)
        prm["vertex_positions"] = mi.Float(np.ascontiguousarray(lv.positions, dtype=np.float32).ravel())
        prm["faces"] = mi.UInt(np.ascontiguousarray(lv.indices, dtype=np.uint32).ravel())
        prm.update()
        sg = mi.load_dict({"type": "shapegroup", "m": mesh})
        doc[f"sg{gi}"] = sg
        for i in range(g.n):
            m = np.eye(4)
            m[:3, :3] = pl.linear[gi][i]
            m[:3, 3] = g.positions[i] - origin
            doc[f"i{g.first + i}"] = {"type": "instance", "shapegroup": sg, "to_world": mi.ScalarTransform4f(m)}
    if pl.scene.terrain is not None:
        verts, idx = pl.scene.terrain.mesh(origin)
        tm = mi.Mesh("terrain", len(verts), len(idx))
        prm = mi.traverse(tm)
        prm["vertex_positions"] = mi.Float(np.ascontiguousarray(verts, dtype=np.float32).ravel())
        prm["faces"] = mi.UInt(np.ascontiguousarray(idx, dtype=np.uint32).ravel())
        prm.update()
        doc["terrain"] = tm
    scene = mi.load_dict(doc)
    # Registry ids of the top-level shapes -> instance numbers (-1: the terrain).
    reg = np.array(dr.reinterpret_array(mi.UInt32, scene.shapes_dr()), dtype=np.int64)
    table = np.full(int(reg.max()) + 1 if reg.size else 1, -1, np.int64)
    for r, s in zip(reg, scene.shapes()):
        name = s.id()
        if name.startswith("i") and name[1:].isdigit():
            table[r] = int(name[1:])
    return scene, table


def _sample_rays(camera, samples: int, seed: int):
    from instlod.harness.tradeoff import stratified_offsets  # noqa: PLC0415

    px = np.arange(camera.width * camera.height, dtype=np.int64)
    return camera.rays(stratified_offsets(px, samples, seed), px)


def _accuracy(trace_fn, camera, samples: int, seed: int, batch: int = 1 << 18) -> dict:
    """Coverage (H, W) and mean instance-hit depth (H, W) from ``trace_fn(o, d, keys)`` returning
    (instance (n,) int64, -1 none/terrain; distance (n,) float64)."""
    o, d = _sample_rays(camera, samples, seed)
    n = o.shape[0]
    inst = np.empty(n, np.int64)
    dist = np.empty(n)
    keys = np.arange(n, dtype=np.uint64) + np.uint64(seed) * np.uint64(1 << 40)
    for a in range(0, n, batch):
        inst[a:a + batch], dist[a:a + batch] = trace_fn(o[a:a + batch], d[a:a + batch], keys[a:a + batch])
    h, w = camera.height, camera.width
    hit = (inst >= 0).reshape(-1, samples)
    cov = hit.mean(axis=1).astype(np.float32)
    nh = hit.sum(axis=1)
    z = np.where(hit, dist.reshape(-1, samples), 0.0).sum(axis=1)
    depth = np.where(nh > 0, z / np.maximum(nh, 1), np.inf).astype(np.float32)
    return {"coverage": cov.reshape(h, w), "depth": depth.reshape(h, w)}


def _rss_bytes() -> int:
    from instlod.harness.tradeoff import _rss_bytes as rss  # noqa: PLC0415

    return rss()


def _peak_bytes() -> int:
    from instlod.harness.tradeoff import _peak_rss_bytes as peak  # noqa: PLC0415

    return peak()


def _layered_trace(hits, pl, o: np.ndarray, d: np.ndarray, keys: np.ndarray, *, rel_step: float,
                   abs_step: float) -> tuple[np.ndarray, np.ndarray]:
    """A peer's nearest accepted hits with the runtime's alpha rule: ``hits(o, d)`` gives (t (k,) inf on
    a miss, instance (k,) -1 off instances, triangle within its pack's LOD0, u, v); a rejected
    (transparent) hit continues ``t * (1 + rel_step) + abs_step`` further.  Returns (instance (n,)
    int64, distance (n,) float64, inf for none)."""
    n = o.shape[0]
    inst = np.full(n, -1, np.int64)
    dist = np.full(n, np.inf)
    live = np.arange(n)
    cur = o.astype(np.float64).copy()
    travelled = np.zeros(n)
    for _ in range(MAX_LAYERS):
        t, ii, prim, uu, vv = hits(cur[live], d[live])
        hit = np.isfinite(t)
        live, t, ii, prim, uu, vv = live[hit], t[hit], ii[hit], prim[hit], uu[hit], vv[hit]
        if live.size == 0:
            break
        keep = np.ones(live.size, bool)
        on_inst = np.flatnonzero(ii >= 0)
        grp = pl.group_of(ii[on_inst])
        for gi in np.unique(grp):
            rows = on_inst[grp == gi]
            keep[rows] = accept_mesh_hits(pl.groups[gi].pack, 0, prim[rows], uu[rows].astype(np.float32),
                                          vv[rows].astype(np.float32), keys[live[rows]], ii[rows])
        done = live[keep]
        dist[done] = travelled[done] + t[keep]
        inst[done] = ii[keep]
        rej = live[~keep]
        step = t[~keep] * (1.0 + rel_step) + abs_step
        cur[rej] += step[:, None] * d[rej]
        travelled[rej] += step
        live = rej
        if live.size == 0:
            break
    return inst, dist


def _time_path(first_hit, path: list, t0: float, *, hit_samples, samples: int, accuracy_frames,
               hit_seed, repeat: int) -> tuple[float, list, float | None]:
    """Time a peer the way the harness times instlod: (first frame s since ``t0``, per-frame trace s
    over the rest of the path, median s on the reference's instance-hit rays or None)."""
    from instlod.harness.tradeoff import _median_time, sample_rays  # noqa: PLC0415

    o, d = path[0].rays()
    first_hit(o, d)
    first_frame_s = time.perf_counter() - t0
    trace_s = []
    for cam in path[1:] or path[:1]:
        t = time.perf_counter()
        o, d = cam.rays()
        first_hit(o, d)
        trace_s.append(time.perf_counter() - t)
    hit_trace_s = None
    if hit_samples is not None and len(hit_samples):
        ho, hd = sample_rays(path[max(int(i) for i in accuracy_frames)], hit_samples, samples, hit_seed)
        hit_trace_s = _median_time(lambda: first_hit(ho, hd), repeat)
    return first_frame_s, trace_s, hit_trace_s


def _result(name, *, first_frame_s, trace_s, hit_trace_s, hit_rays, memory, scene_bytes, triangles,
            rays, acc, threads, note) -> dict:
    return {"peer": name, "error_px": 0.0, "imposter_px": 0.0, "reference": False, "floor": False,
            "triangles": int(triangles), "scene_bytes": scene_bytes, "memory_bytes": memory,
            "first_frame_s": first_frame_s, "frame_s": float(np.mean(trace_s)), "update_s": 0.0,
            "trace_s": float(np.mean(trace_s)), "rays": rays, "rays_per_s": rays / float(np.mean(trace_s)),
            "hit_rays": hit_rays, "hit_trace_s": hit_trace_s, "threads": threads, "note": note,
            "accuracy": acc}


def _stack(frames: list) -> dict:
    return {"coverage": np.stack([f["coverage"] for f in frames]), "depth": np.stack([f["depth"] for f in frames]),
            "image": None}


# ----------------------------------------------------------------------------------------------
# trimesh
# ----------------------------------------------------------------------------------------------

def measure_trimesh(scene_file, path: list, *, samples: int, accuracy_frames, seed: int,
                    hit_samples: np.ndarray | None, hit_seed: int = 0, threads: int | None = None, repeat: int = 3,
                    isolated: bool = True) -> dict:
    """The trimesh peer (see the module docstring); figures as :func:`instlod.harness.tradeoff.
    measure_setting`'s, plus ``accuracy`` {"coverage", "depth"} stacked over ``accuracy_frames``."""
    import trimesh  # noqa: PLC0415
    from trimesh.ray.ray_pyembree import RayMeshIntersector  # noqa: PLC0415

    from instlod.runtime.scenefile import load_scene_file  # noqa: PLC0415

    rss0 = _rss_bytes()
    t0 = time.perf_counter()
    sf = load_scene_file(scene_file)
    pl = _Placements(sf.scene)
    parts, starts = [], [0]
    for gi, g in enumerate(pl.groups):
        lv = g.pack.levels[0]
        base = trimesh.Trimesh(lv.positions.astype(np.float64), lv.indices, process=False)
        for i in range(g.n):
            m = np.eye(4)
            m[:3, :3] = pl.linear[gi][i]
            m[:3, 3] = g.positions[i]
            parts.append(base.copy().apply_transform(m))
            starts.append(starts[-1] + lv.triangles)
    inst_tris = starts[-1]
    if sf.scene.terrain is not None:
        verts, idx = sf.scene.terrain.mesh(sf.scene.origin)
        parts.append(trimesh.Trimesh(verts.astype(np.float64) + sf.scene.origin, idx, process=False))
    mesh = trimesh.util.concatenate(parts)
    del parts
    rmi = RayMeshIntersector(mesh)
    starts = np.asarray(starts, dtype=np.int64)
    faces, vertices = mesh.faces, mesh.vertices
    # What RayMeshIntersector.intersects_first does, on its embreex scene built once: the method itself
    # re-hashes the whole mesh to validate that cache on every call (seconds a call at 27 M triangles
    # without xxhash), which is not tracing, and the accuracy frames make hundreds of calls.
    from trimesh.ray.ray_pyembree import _embree_dtype  # noqa: PLC0415
    scene = rmi._scene

    def first_hit(o, d):
        return scene.run(np.array(o, dtype=_embree_dtype), trimesh.util.unitize(np.array(d, dtype=_embree_dtype)))

    first_frame_s, trace_s, hit_trace_s = _time_path(
        first_hit, path, t0, hit_samples=hit_samples, samples=samples, accuracy_frames=accuracy_frames,
        hit_seed=hit_seed, repeat=repeat)
    memory = _peak_bytes() - rss0 if isolated else None
    scene_bytes = int(vertices.nbytes + faces.nbytes + EMBREE_BYTES_PER_VERTEX * len(vertices)
                      + EMBREE_BYTES_PER_TRIANGLE * len(faces))

    def hits(o, d):
        tri = first_hit(o, d)
        t = np.full(len(o), np.inf)
        inst = np.full(len(o), -1, np.int64)
        prim = np.full(len(o), -1, np.int64)
        u, v = np.zeros(len(o)), np.zeros(len(o))
        h = np.flatnonzero(tri >= 0)
        t[h], u[h], v[h] = _ray_triangle(o[h], d[h], vertices[faces[tri[h]]])
        on_inst = h[tri[h] < inst_tris]
        inst[on_inst] = np.searchsorted(starts, tri[on_inst], side="right") - 1
        prim[on_inst] = tri[on_inst] - starts[inst[on_inst]]
        return t, inst, prim, u, v

    def trace_fn(o, d, keys):
        # continuation step past a rejected (transparent) hit: t * (1 + 1e-7) + 1e-6 * the mesh's size
        return _layered_trace(hits, pl, o, d, keys, rel_step=1e-7, abs_step=1e-6 * float(mesh.scale))

    acc = []
    want = sorted(set(int(i) for i in accuracy_frames))
    for k in want:
        acc.append(_accuracy(trace_fn, path[k], samples, seed))
    return _result("trimesh", first_frame_s=first_frame_s, trace_s=trace_s, hit_trace_s=hit_trace_s,
                   hit_rays=0 if hit_samples is None else int(len(hit_samples)), memory=memory,
                   scene_bytes=scene_bytes, triangles=inst_tris, rays=path[0].width * path[0].height,
                   acc=_stack(acc), threads=1,
                   note=f"flattened: {len(faces):,} triangles in one embreex scene (terrain included); "
                        "intersects_first, 1 thread")


def _ray_triangle(o: np.ndarray, d: np.ndarray, tri: np.ndarray):
    """Möller-Trumbore in float64: rays (k, 3) against their triangles (k, 3, 3) -> (t, u, v) (k,),
    ``u``, ``v`` the barycentrics of vertices 1 and 2 (the lines' intersection: no range check)."""
    e1 = tri[:, 1] - tri[:, 0]
    e2 = tri[:, 2] - tri[:, 0]
    p = np.cross(d, e2)
    det = np.einsum("ki,ki->k", e1, p)
    det = np.where(np.abs(det) < 1e-300, 1e-300, det)
    s = o - tri[:, 0]
    u = np.einsum("ki,ki->k", s, p) / det
    q = np.cross(s, e1)
    v = np.einsum("ki,ki->k", d, q) / det
    t = np.einsum("ki,ki->k", e2, q) / det
    return t, u, v


# ----------------------------------------------------------------------------------------------
# Mitsuba 3
# ----------------------------------------------------------------------------------------------

def measure_mitsuba(scene_file, path: list, *, samples: int, accuracy_frames, seed: int,
                    hit_samples: np.ndarray | None, hit_seed: int = 0, threads: int | None = None, repeat: int = 3,
                    isolated: bool = True) -> dict:
    """The Mitsuba 3 peer (see the module docstring); figures as the trimesh peer's."""
    import drjit as dr  # noqa: PLC0415
    import mitsuba as mi  # noqa: PLC0415

    from instlod.runtime.embree import default_threads  # noqa: PLC0415
    from instlod.runtime.scenefile import load_scene_file  # noqa: PLC0415

    mi.set_variant("llvm_ad_rgb")
    threads = threads or default_threads()
    dr.set_thread_count(threads)
    rss0 = _rss_bytes()
    t0 = time.perf_counter()
    sf = load_scene_file(scene_file)
    pl = _Placements(sf.scene)
    origin = sf.scene.origin
    scene, table = mitsuba_scene(pl)
    extent = float(np.abs(np.asarray(scene.bbox().max) - np.asarray(scene.bbox().min)).max())

    def intersect(o, d):
        o32 = np.ascontiguousarray((o - origin).astype(np.float32))
        d32 = np.ascontiguousarray(d.astype(np.float32))
        ray = mi.Ray3f(mi.Point3f(*[mi.Float(np.ascontiguousarray(o32[:, k])) for k in range(3)]),
                       mi.Vector3f(*[mi.Float(np.ascontiguousarray(d32[:, k])) for k in range(3)]))
        dr.eval(ray)
        si = scene.ray_intersect_preliminary(ray)
        inst_reg = dr.reinterpret_array(mi.UInt32, si.instance)
        dr.eval(si.t, si.prim_index, si.prim_uv, inst_reg)
        t = np.array(si.t, dtype=np.float64)
        r = np.array(inst_reg, dtype=np.int64)
        inst = np.where((r > 0) & (r < table.size), table[np.clip(r, 0, table.size - 1)], -1)
        u = np.array(si.prim_uv.x, dtype=np.float64)
        v = np.array(si.prim_uv.y, dtype=np.float64)
        return t, inst, np.array(si.prim_index, dtype=np.int64), u, v

    first_frame_s, trace_s, hit_trace_s = _time_path(
        intersect, path, t0, hit_samples=hit_samples, samples=samples, accuracy_frames=accuracy_frames,
        hit_seed=hit_seed, repeat=repeat)
    memory = _peak_bytes() - rss0 if isolated else None

    def trace_fn(o, d, keys):
        return _layered_trace(intersect, pl, o, d, keys, rel_step=1e-6, abs_step=1e-6 * extent)

    acc = [_accuracy(trace_fn, path[k], samples, seed) for k in sorted(set(int(i) for i in accuracy_frames))]
    lod0 = int(sum(g.n * g.pack.levels[0].triangles for g in pl.groups))
    return _result("mitsuba", first_frame_s=first_frame_s, trace_s=trace_s, hit_trace_s=hit_trace_s,
                   hit_rays=0 if hit_samples is None else int(len(hit_samples)), memory=memory,
                   scene_bytes=None, triangles=lod0, rays=path[0].width * path[0].height, acc=_stack(acc),
                   threads=threads,
                   note="llvm_ad_rgb, shapegroup + instance per placement, ray_intersect_preliminary; "
                        "first frame includes the kernel compile")
