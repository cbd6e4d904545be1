"""Thin wrappers over embreex: build a triangle scene once, intersect float32 ray batches.

Facts this module is built around (measured on a 2-core x86_64 machine; `docs/runtime.md` has the figures):

* embreex takes float32 only, has no instancing, and a scene commits once at its first ``run()``;
  geometry added later is ignored.  So a :class:`TriangleScene` is immutable: build a new one.
* Copying triangles into a scene is a per-element loop inside embreex: ~0.32 us a vertex and
  ~0.37 us a triangle here; the BVH build at commit adds ~0.1 us a triangle.
* Memory: vertex buffer 16 bytes a vertex, index buffer 12 bytes a triangle, BVH ~63 bytes a triangle
  (measured from the process's resident size on a 2M-triangle grid).
* ``run(..., dists=tfar, output=1)`` traces each ray over ``[0, tfar)`` and returns u, v, Ng (not
  normalised; outward for counter-clockwise triangles), tfar (1e37 on a miss), primID, geomID.  It
  releases the GIL, so threads trace in parallel.  A ray starting on a surface hits it at 0.

Coordinates handed to embree must be small: every scene lives in a local frame chosen (in float64)
by its owner, so float32 keeps sub-millimetre precision wherever the world is.
"""
from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from embreex import mesh_construction as _mc
from embreex import rtcore_scene as _rs

#: Estimated bytes embree holds per vertex and per triangle (buffers + BVH), measured here.
BYTES_PER_VERTEX = 16
BYTES_PER_TRIANGLE = 12 + 63
#: tfar of a miss as embreex reports it.
MISS = np.float32(1e37)
#: Rays per thread below which one thread traces alone (threads cost more than they save).
MIN_RAYS_PER_THREAD = 2048

_pool_lock = threading.Lock()
_pool: ThreadPoolExecutor | None = None
_pool_threads = 0


def default_threads() -> int:
    """Threads used for tracing: ``INSTLOD_THREADS`` if set, else the number of usable cores."""
    env = os.environ.get("INSTLOD_THREADS")
    if env:
        return max(1, int(env))
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover (not Linux)
        return max(1, os.cpu_count() or 1)


def thread_pool(threads: int) -> ThreadPoolExecutor:
    """A shared pool with at least ``threads`` workers (created on first use)."""
    global _pool, _pool_threads
    with _pool_lock:
        if _pool is None or _pool_threads < threads:
            if _pool is not None:
                _pool.shutdown(wait=False)
            _pool = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="instlod-trace")
            _pool_threads = threads
        return _pool


def split(n: int, threads: int) -> list[slice]:
    """``threads`` (or fewer) contiguous slices covering ``range(n)``."""
    parts = max(1, min(threads, n // MIN_RAYS_PER_THREAD))
    edges = np.linspace(0, n, parts + 1).astype(np.int64)
    return [slice(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:])]


class TriangleScene:
    """An immutable embree scene of triangle meshes in a local float32 frame.

    Parameters
    ----------
    meshes : sequence of (vertices (n, 3) float32-convertible, indices (m, 3) uint32) pairs; mesh k
        gets geomID k.  Empty meshes are kept as placeholders (no geometry, the id is skipped) so
        that ids stay stable: use :attr:`geom_ids` to map.

    The scene is committed here (one dummy ray) so that later concurrent ``run()`` calls never race
    on the lazy commit.
    """

    def __init__(self, meshes):
        self._scene = _rs.EmbreeScene()
        self.triangles = 0
        self.vertices = 0
        self.geom_ids: list[int] = []  # position in ``meshes`` -> embree geomID (-1 if empty)
        gid = 0
        for verts, idx in meshes:
            verts = np.ascontiguousarray(verts, dtype=np.float32)
            idx = np.ascontiguousarray(idx, dtype=np.uint32)
            if len(idx) == 0 or len(verts) == 0:
                self.geom_ids.append(-1)
                continue
            _mc.TriangleMesh(self._scene, verts, idx)
            self.geom_ids.append(gid)
            gid += 1
            self.triangles += len(idx)
            self.vertices += len(verts)
        self.n_geometries = gid
        # Commit now, single-threaded.
        self._scene.run(np.zeros((1, 3), np.float32), np.ones((1, 3), np.float32))

    @property
    def nbytes(self) -> int:
        """Estimated bytes embree holds for this scene (see the module constants)."""
        return BYTES_PER_VERTEX * self.vertices + BYTES_PER_TRIANGLE * self.triangles

    def intersect(self, origins: np.ndarray, directions: np.ndarray, tfar: np.ndarray | None = None,
                  threads: int = 1) -> dict:
        """Nearest hits of rays over ``[0, tfar)``.

        Parameters
        ----------
        origins, directions : (n, 3) float32 in this scene's frame (directions need not be unit; t is
            then in units of the direction's length).
        tfar : (n,) float32 upper limits, or None for unlimited.  Not modified.
        threads : split the batch over this many threads.

        Returns
        -------
        dict with ``t`` (n,) float32 (``MISS`` where nothing was hit), ``prim`` (n,) int32, ``geom`` (n,)
        int32 (-1 on a miss), ``u``, ``v`` (n,) float32 barycentrics of vertices 1 and 2, ``ng`` (n, 3)
        float32 geometric normal (not normalised).
        """
        o = np.ascontiguousarray(origins, dtype=np.float32)
        d = np.ascontiguousarray(directions, dtype=np.float32)
        n = o.shape[0]
        tf = np.full(n, MISS, np.float32) if tfar is None else np.array(tfar, dtype=np.float32)
        np.minimum(tf, MISS, out=tf)
        if n == 0 or self.triangles == 0:
            return {"t": np.full(n, MISS, np.float32), "prim": np.full(n, -1, np.int32),
                    "geom": np.full(n, -1, np.int32), "u": np.zeros(n, np.float32),
                    "v": np.zeros(n, np.float32), "ng": np.zeros((n, 3), np.float32)}
        parts = split(n, threads) if threads > 1 else [slice(0, n)]
        if len(parts) == 1:
            r = self._scene.run(o, d, dists=tf, output=1)
            return {"t": r["tfar"], "prim": r["primID"], "geom": r["geomID"], "u": r["u"], "v": r["v"],
                    "ng": r["Ng"]}
        pool = thread_pool(len(parts))
        futs = [pool.submit(self._scene.run, o[s], d[s], tf[s].copy(), "INTERSECT", 1) for s in parts]
        rs = [f.result() for f in futs]
        return {"t": np.concatenate([r["tfar"] for r in rs]), "prim": np.concatenate([r["primID"] for r in rs]),
                "geom": np.concatenate([r["geomID"] for r in rs]), "u": np.concatenate([r["u"] for r in rs]),
                "v": np.concatenate([r["v"] for r in rs]), "ng": np.concatenate([r["Ng"] for r in rs])}


#: The 12 outward (counter-clockwise) triangles of a box whose corners are numbered by bits
#: (x: 1, y: 2, z: 4) between ``lo`` and ``hi``.
BOX_TRIANGLES = np.array([
    [0, 2, 3], [0, 3, 1],  # -z
    [4, 5, 7], [4, 7, 6],  # +z
    [0, 1, 5], [0, 5, 4],  # -y
    [2, 6, 7], [2, 7, 3],  # +y
    [0, 4, 6], [0, 6, 2],  # -x
    [1, 3, 7], [1, 7, 5],  # +x
], dtype=np.uint32)
_CORNER_BITS = np.array([[(k >> a) & 1 for a in range(3)] for k in range(8)], dtype=bool)


def box_meshes(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closed boxes as one mesh: ``lo``, ``hi`` (N, 3) -> vertices (8 N, 3) float32 and indices
    (12 N, 3) uint32; triangle ``12 i + k`` belongs to box ``i``; outward normals."""
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    corners = np.where(_CORNER_BITS[None, :, :], hi[:, None, :], lo[:, None, :])  # (N, 8, 3)
    idx = BOX_TRIANGLES[None, :, :] + (8 * np.arange(len(lo), dtype=np.uint32))[:, None, None]
    return corners.reshape(-1, 3).astype(np.float32), idx.reshape(-1, 3)


def ray_box(origins: np.ndarray, directions: np.ndarray, lo: np.ndarray, hi: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray]:
    """Slab test: (t_enter, t_exit) (n,) float64 of rays (n, 3) against boxes ``lo``, ``hi`` (n, 3)
    (one box per ray); ``t_enter > t_exit`` where the line misses.  Parallel axes handled."""
    o = np.asarray(origins, dtype=np.float64)
    d = np.asarray(directions, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t1 = (lo - o) * inv
        t2 = (hi - o) * inv
    tmin = np.minimum(t1, t2)
    tmax = np.maximum(t1, t2)
    # 0 * inf = nan where the origin lies on a slab plane of a parallel axis: treat as inside.
    tmin = np.where(np.isnan(tmin), -np.inf, tmin)
    tmax = np.where(np.isnan(tmax), np.inf, tmax)
    return tmin.max(axis=1), tmax.min(axis=1)
