"""Ray queries against a scene: arbitrary rays (:func:`trace`) and a camera's primary rays
(:func:`trace_camera`).

Rays are world space, float64, world units; they are rebased to the scene's local origin (float64)
and traced in batches (one batch per job, jobs shared by threads) by the scene's traversal
(:mod:`instlod.runtime.traverse`), then resolved into :class:`~instlod.runtime.hits.Hits`
(:func:`instlod.runtime.hits.resolve`).
"""
from __future__ import annotations

import functools

import numpy as np

from instlod.runtime.embree import thread_pool
from instlod.runtime.hits import CameraHits, Hits, RawHits, concat_hits, resolve
from instlod.runtime.sampling import Stratified
from instlod.runtime.traverse import _State, _traverse, _traverse_camera, identify

__all__ = ["trace", "trace_camera", "occluded", "ray_seeds", "Hits", "CameraHits", "concat_hits", "camera_masks",
           "screen_rects", "rect_mask"]


def _resolve(arr, st, o_rel, d, attributes):
    terrain_color = arr.terrain.terrain.color if arr.terrain is not None else None
    return resolve(arr.groups, arr.up, arr.origin, terrain_color, identify(arr, st), o_rel, d, attributes)


def _native(arr) -> bool:
    return getattr(arr, "kind", None) == "native"


#: Rays per call of the compiled tracer (bounds the memory of one call; its threads share each call).
NATIVE_BATCH_RAYS = 1 << 18


@functools.lru_cache(maxsize=8)
def tile_order(width: int, height: int) -> np.ndarray:
    """(H W,) int64 flat pixel indices, 4 x 4 tile by 4 x 4 tile (row-major within and between tiles):
    16 consecutive camera rays are then a coherent packet.  Read-only (cached)."""
    ty, tx = np.divmod(np.arange(height * width, dtype=np.int64), width)
    order = np.lexsort((tx % 4, ty % 4, tx // 4, ty // 4)).astype(np.int64)
    order.flags.writeable = False
    return order


def _native_camera(arr, camera, *, offsets, get_off, seeds, threads, t_max, consume, batch_rays, attributes):
    """trace_camera with the compiled tracer: every pixel, in 4 x 4 tiles (coherent packets); the rays
    are generated in compiled code when the offsets are the pixel centre or a :class:`Stratified`."""
    pixels = tile_order(camera.width, camera.height)
    if offsets is None:
        pattern = (1, None)
    elif isinstance(offsets, Stratified):
        pattern = (offsets.samples, offsets.seed)
    else:
        pattern = None
    s = pattern[0] if pattern else int(np.asarray(get_off(pixels[:1])).shape[-2])
    per = max(16, (max(batch_rays, 16 * s) // s) // 16 * 16)
    tm = np.inf if t_max is None else float(t_max)
    results = []
    for i in range(0, pixels.size, per):
        px = pixels[i:i + per]
        if pattern is not None:
            samples, seed = pattern
            raw, o, d = arr.trace_camera_raw(camera, px, samples, None if samples == 1 else seed, seeds, tm, threads,
                                             attributes)
        else:
            o, d = camera.rays(np.asarray(get_off(px), dtype=np.float64), px)
            raw = arr.trace_raw(o, d, np.full(o.shape[0], tm), ray_seeds(px, s, seeds), threads)
        hits = resolve(arr.groups, arr.up, arr.origin, arr.terrain_color, raw,
                       (o - arr.origin) if attributes else None, d, attributes)
        if consume is not None:
            consume(px, s, hits)
        else:
            results.append(hits)
    if consume is not None:
        return None
    if not results:
        raw = RawHits.misses(0)
        results = [resolve(arr.groups, arr.up, arr.origin, arr.terrain_color, raw, np.zeros((0, 3)),
                           np.zeros((0, 3)), attributes)]
    return CameraHits(pixels, s, concat_hits(results))


def ray_seeds(pixels: np.ndarray, samples: int, seeds=None) -> np.ndarray:
    """(P S,) uint64 alpha-test seeds of the S samples of each of ``pixels`` (P,), in ray order
    (pixel-major): ``pixel S + sample`` by default, else ``pixel 1000003 + seeds[sample]``."""
    px = np.repeat(np.asarray(pixels, dtype=np.int64), samples)
    sample = np.tile(np.arange(samples), np.size(pixels))
    if seeds is None:
        return (px * samples + sample).astype(np.uint64)
    return px.astype(np.uint64) * np.uint64(1000003) + np.asarray(seeds).astype(np.uint64)[sample]


def camera_masks(arr, camera):
    """Per-pixel masks for ``camera``: (flat (H W,) bool, deep (H W,) bool, terrain (H W,) bool,
    chunk rectangles (5, C) int64 [x0, x1, y0, y1, width], chunk order nearest first)."""
    cam_rel = camera.position - arr.origin
    hw = camera.width * camera.height
    lo_f, hi_f = [], []
    for g in arr.groups:
        flat = (g.level >= 0) & ~g.deep
        cards = g.level == g.imposter_level
        mesh = flat & ~cards
        if mesh.any():
            lo_f.append(g.box_lo[mesh])
            hi_f.append(g.box_hi[mesh])
        if cards.any():
            lo_f.append(g.card_lo[cards].astype(np.float64))
            hi_f.append(g.card_hi[cards].astype(np.float64))
    top_c, top_d = arr.tops
    flat = np.zeros(hw, bool)
    rect_c = np.zeros((5, 0), np.int64)
    order = np.zeros(0, np.int64)
    if lo_f and top_c is not None and top_c.scene is not None:
        flat = rect_mask(camera, np.concatenate(lo_f), np.concatenate(hi_f), cam_rel)
        rect_c = np.vstack([screen_rects(camera, top_c.lo, top_c.hi, cam_rel),
                            np.full((1, top_c.n), camera.width, np.int64)])
        centre = (top_c.lo + top_c.hi) / 2.0
        order = np.argsort(np.linalg.norm(centre - cam_rel, axis=1))
        order = order[top_c.block[order] >= 0]
    deep = np.zeros(hw, bool)
    if top_d is not None and top_d.scene is not None:
        deep = rect_mask(camera, top_d.lo, top_d.hi, cam_rel)
    terrain = np.zeros(hw, bool)
    if arr.terrain is not None:
        t_lo, t_hi = arr.terrain.terrain.bounds()
        terrain = rect_mask(camera, (t_lo - arr.origin)[None], (t_hi - arr.origin)[None], cam_rel)
    return flat, deep, terrain, rect_c, order


#: Rays per job: bounds the memory of one batch and gives the threads work to share.
BATCH_RAYS = 1 << 16


def trace_camera(arr, camera, *, offsets=None, seeds=None, threads: int = 1, t_max=None,
                 consume=None, batch_rays: int = BATCH_RAYS, attributes: bool = True):
    """A camera's primary rays, shot only through pixels that some box can cover.

    Parameters
    ----------
    arr : the scene's arrangement.
    camera : :class:`~instlod.runtime.camera.Camera`.
    offsets : (S, 2) sample offsets in [0, 1)^2 within each pixel (default: the centre), or a
        function of a batch's pixels (P,) returning (P, S, 2).
    seeds : (S,) integers added to the coverage hash per sample (default: ``pixel * S + sample``).
    threads : threads sharing the batches.
    t_max : farthest distance (world units).
    consume : if given, ``consume(pixels, S, hits)`` is called for each batch (from worker threads;
        batches hold disjoint pixels) and nothing is returned; else the hits are gathered.
    batch_rays : rays per batch.
    attributes : resolve normals, UV, colour and points; if False only distance, instance, group,
        level, triangle and terrain (the others are None).

    Returns
    -------
    :class:`CameraHits`, or None with ``consume``.  (The compiled tracer shoots every pixel, tile by
    tile; the embreex one only the pixels some box can cover, in row order.)
    """
    if callable(offsets):
        get_off = offsets
    else:
        off0 = np.array([[0.5, 0.5]]) if offsets is None else np.asarray(offsets, dtype=np.float64)
        get_off = lambda px: np.broadcast_to(off0, (px.size,) + off0.shape)  # noqa: E731
    if _native(arr):
        return _native_camera(arr, camera, offsets=offsets, get_off=get_off, seeds=seeds, threads=threads, t_max=t_max,
                              consume=consume, batch_rays=max(batch_rays, NATIVE_BATCH_RAYS), attributes=attributes)
    flat, deep, terrain, rect_c, order = camera_masks(arr, camera)
    pixels = np.flatnonzero(flat | deep | terrain)
    s = int(np.asarray(get_off(pixels[:1] if pixels.size else np.zeros(1, np.int64))).shape[-2])
    per = max(1, min(batch_rays // s, -(-pixels.size // max(threads, 1))))
    batches = [pixels[i:i + per] for i in range(0, pixels.size, per)]

    def job(px):
        off = np.asarray(get_off(px), dtype=np.float64)
        o, d = camera.rays(off, px)
        n = o.shape[0]
        ray_pixel = np.repeat(px, s)
        seed = ray_seeds(px, s, seeds)
        tmax = np.full(n, np.inf) if t_max is None else np.full(n, float(t_max))
        o_rel = o - arr.origin
        st = _traverse_camera(arr, o_rel, d, tmax, seed, ray_pixel, flat[ray_pixel], deep[ray_pixel],
                              rect_c, order)
        hits = _resolve(arr, st, o_rel, d, attributes)
        if consume is not None:
            consume(px, s, hits)
            return None
        return hits

    if threads > 1 and len(batches) > 1:
        pool = thread_pool(threads)
        results = [f.result() for f in [pool.submit(job, b) for b in batches]]
    else:
        results = [job(b) for b in batches]
    if consume is not None:
        return None
    if not results:
        results = [_resolve(arr, _State(0, np.zeros(0)), np.zeros((0, 3)), np.zeros((0, 3)), attributes)]
    return CameraHits(pixels, s, concat_hits(results))


def screen_rects(camera, lo: np.ndarray, hi: np.ndarray, cam_rel: np.ndarray) -> np.ndarray:
    """Pixel rectangles (4, N) int64 ``x0, x1, y0, y1`` (half-open, clipped) that contain the
    projections of boxes ``lo``, ``hi`` (N, 3) (same frame as ``cam_rel`` (3,)); empty (x0 >= x1)
    for boxes behind the camera.  Interval arithmetic on the box's camera-space bounds, with depth
    clipped to the part in front of the eye, so it is conservative for boxes around the camera."""
    c = (lo + hi) / 2.0 - cam_rel
    e = (hi - lo) / 2.0
    f, r, u = camera.forward, camera.right, camera.up
    cx, cy, cz = c @ r, c @ u, c @ f
    ex, ey, ez = e @ np.abs(r), e @ np.abs(u), e @ np.abs(f)
    xl, xh, yl, yh, zl, zh = cx - ex, cx + ex, cy - ey, cy + ey, cz - ez, cz + ez
    w, hgt = camera.width, camera.height
    if camera.orthographic:
        tx, ty = camera.half_height * camera.aspect, camera.half_height
        sxl, sxh, syl, syh = xl / tx, xh / tx, yl / ty, yh / ty
        behind = zh < 0
        full = np.zeros(c.shape[0], bool)
    else:
        t = np.tan(np.radians(camera.fov_y_deg) / 2.0)
        tx, ty = t * camera.aspect, t
        # The part of the box in front of the eye: Z in [max(zl, near), zh].
        near = 1e-9 * (1.0 + np.abs(cz))
        behind = zh <= near
        full = np.zeros(c.shape[0], bool)
        z_lo = np.maximum(zl, near)
        with np.errstate(divide="ignore", invalid="ignore"):
            sxl = np.where(xl >= 0, xl / zh, xl / z_lo) / tx
            sxh = np.where(xh >= 0, xh / z_lo, xh / zh) / tx
            syl = np.where(yl >= 0, yl / zh, yl / z_lo) / ty
            syh = np.where(yh >= 0, yh / z_lo, yh / zh) / ty
    x0 = np.floor((sxl + 1.0) * 0.5 * w)
    x1 = np.ceil((sxh + 1.0) * 0.5 * w)
    y0 = np.floor((1.0 - syh) * 0.5 * hgt)
    y1 = np.ceil((1.0 - syl) * 0.5 * hgt)
    out = np.stack([np.clip(x0, 0, w), np.clip(x1, 0, w), np.clip(y0, 0, hgt), np.clip(y1, 0, hgt)])
    out = np.nan_to_num(out, nan=0.0).astype(np.int64)
    out[:, full] = np.array([0, w, 0, hgt])[:, None]
    out[:, behind] = 0
    return out


def rect_mask(camera, lo: np.ndarray, hi: np.ndarray, cam_rel: np.ndarray) -> np.ndarray:
    """(H W,) bool flat mask of the pixels inside any of the boxes' :func:`screen_rects`."""
    w, h = camera.width, camera.height
    x0, x1, y0, y1 = screen_rects(camera, lo, hi, cam_rel)
    ok = (x0 < x1) & (y0 < y1)
    x0, x1, y0, y1 = x0[ok], x1[ok], y0[ok], y1[ok]
    stride = w + 1
    idx = np.concatenate([y0 * stride + x0, y0 * stride + x1, y1 * stride + x0, y1 * stride + x1])
    wts = np.concatenate([np.ones(x0.size), -np.ones(x0.size), -np.ones(x0.size), np.ones(x0.size)])
    diff = np.bincount(idx, weights=wts, minlength=(h + 1) * stride).reshape(h + 1, stride)
    cover = diff.cumsum(axis=0).cumsum(axis=1)[:h, :w]
    return (cover > 0.5).reshape(-1)


def _rays(origins, directions, t_max, seeds):
    """Checked rays: (origins (n, 3) float64, unit directions (n, 3), tmax (n,) float64 (-1 where the
    direction is zero: not traced), seeds (n,) uint64, good (n,) bool).  Raises ValueError for shapes
    that are not (n, 3), and for NaN or infinite origins or directions, or a NaN t_max (an infinite
    t_max is unlimited)."""
    o = np.asarray(origins, dtype=np.float64)
    dd = np.asarray(directions, dtype=np.float64)
    if o.ndim != 2 or o.shape[1] != 3 or dd.shape != o.shape:
        raise ValueError(f"origins and directions must both be (n, 3), not {o.shape} and {dd.shape}")
    n = o.shape[0]
    if t_max is None:
        tmax = np.full(n, np.inf)
    else:
        tmax = np.broadcast_to(np.asarray(t_max, dtype=np.float64), (n,)).copy()
    finite = np.isfinite(o).all(axis=1) & np.isfinite(dd).all(axis=1) & ~np.isnan(tmax)
    if not finite.all():
        raise ValueError(f"ray origins, directions and t_max must be finite (ray {int(np.flatnonzero(~finite)[0])} "
                         f"is not): nothing traced")
    length = np.linalg.norm(dd, axis=1)
    good = (length > 0) & np.isfinite(length)
    d = np.divide(dd, length[:, None], out=np.zeros_like(dd), where=good[:, None])
    tmax = np.where(good, tmax, -1.0)
    seeds = np.arange(n, dtype=np.uint64) if seeds is None else np.broadcast_to(
        np.asarray(seeds).astype(np.uint64), (n,))
    return o, d, tmax, seeds, good


def _given(origins, directions, t_max, seeds):
    """Rays for the compiled tracer, which checks and normalises them itself: (origins (n, 3) float64,
    directions (n, 3) float64 as given, tmax (n,) float64, seeds (n,) uint64)."""
    o = np.asarray(origins, dtype=np.float64)
    dd = np.asarray(directions, dtype=np.float64)
    if o.ndim != 2 or o.shape[1] != 3 or dd.shape != o.shape:
        raise ValueError(f"origins and directions must both be (n, 3), not {o.shape} and {dd.shape}")
    n = o.shape[0]
    tmax = np.full(n, np.inf) if t_max is None else np.broadcast_to(np.asarray(t_max, dtype=np.float64), (n,))
    seeds = np.arange(n, dtype=np.uint64) if seeds is None else np.broadcast_to(
        np.asarray(seeds).astype(np.uint64), (n,))
    return o, dd, tmax, seeds


def occluded(arr, origins, directions, t_max, *, seeds=None, threads: int = 1) -> np.ndarray:
    """(n,) bool: something (an instance at its current level, or the terrain) lies on each ray within
    ``t_max`` (n,) or a number, world units.  The same rays and alpha rule as :func:`trace`."""
    if _native(arr):
        o, dd, tmax, seeds = _given(origins, directions, t_max, seeds)
        n = o.shape[0]
        parts = [slice(i, min(i + NATIVE_BATCH_RAYS, n)) for i in range(0, n, NATIVE_BATCH_RAYS)]
        if not parts:
            return np.zeros(0, bool)
        return np.concatenate([arr.occluded(o[p], dd[p], tmax[p], seeds[p], threads, checked=True) for p in parts])
    o, d, tmax, seeds, good = _rays(origins, directions, t_max, seeds)
    hits = trace(arr, o, d, t_max=np.where(good, tmax, 0.0), seeds=seeds, threads=threads, attributes=False)
    return hits.hit & good


def trace(arr, origins, directions, *, t_max=None, seeds=None, threads: int = 1, attributes: bool = True) -> Hits:
    """Nearest hits of arbitrary rays.

    Parameters
    ----------
    arr : the scene's :class:`~instlod.runtime.scene.Arrangement` (``Scene.trace`` passes it).
    origins : (n, 3) float64 world ray origins, world units.
    directions : (n, 3) world directions (normalised here; a zero vector misses).
    t_max : (n,) or a number: farthest distance to look (world units); default unlimited.
    seeds : (n,) integers for the stochastic alpha test (default: the ray index); rays with the same
        seed make the same coverage decisions.
    threads : split the rays over this many threads (embree releases the GIL).
    attributes : also resolve points, normals, UV and base colour (else those fields are None).

    Returns
    -------
    :class:`Hits`.
    """
    if _native(arr):
        o, dd, tmax, seeds = _given(origins, directions, t_max, seeds)
        n = o.shape[0]
        parts = [slice(i, min(i + NATIVE_BATCH_RAYS, n)) for i in range(0, n, NATIVE_BATCH_RAYS)] or [slice(0, 0)]
        out = []
        for p in parts:
            raw = arr.trace_raw(o[p], dd[p], tmax[p], seeds[p], threads, checked=True, attributes=attributes)
            if attributes:  # resolving needs the unit directions (zero ones stay zero: those rays missed)
                length = np.linalg.norm(dd[p], axis=1, keepdims=True)
                d = np.divide(dd[p], length, out=np.zeros_like(dd[p]), where=length > 0)
                out.append(resolve(arr.groups, arr.up, arr.origin, arr.terrain_color, raw, o[p] - arr.origin, d, True))
            else:
                out.append(resolve(arr.groups, arr.up, arr.origin, arr.terrain_color, raw, o[p], dd[p], False))
        return concat_hits(out)
    o, d, tmax, seeds, good = _rays(origins, directions, t_max, seeds)
    n = o.shape[0]
    o_rel = np.where(good[:, None], o - arr.origin, 0.0)
    per = max(1, min(BATCH_RAYS, -(-n // max(threads, 1))))
    parts = [slice(i, min(i + per, n)) for i in range(0, n, per)] or [slice(0, 0)]

    def job(sl):
        st = _traverse(arr, o_rel[sl], d[sl], tmax[sl], seeds[sl])
        st.kind[tmax[sl] < 0] = -1
        return _resolve(arr, st, o_rel[sl], d[sl], attributes)

    if threads > 1 and len(parts) > 1:
        pool = thread_pool(threads)
        return concat_hits([f.result() for f in [pool.submit(job, p) for p in parts]])
    return concat_hits([job(p) for p in parts])
