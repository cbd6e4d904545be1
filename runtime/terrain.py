"""An optional heightfield ground: a regular grid of heights, triangulated, traced like any geometry.

World placement: sample ``heights[row, col]`` sits at ``origin_h1 + col * spacing_h1`` along the
world horizontal axis ``h1`` and ``origin_h2 + row * spacing_h2`` along ``h2`` (see
:func:`instlod.runtime.lod.horizontal_axes`: for +Z up, h1 = +X and h2 = +Y), at height ``heights``
along the up axis.  Every grid cell is split along the diagonal from ``(row, col)`` to
``(row + 1, col + 1)``; both triangles face up (counter-clockwise seen from above).

``stride`` > 1 traces a coarser grid (every ``stride``-th sample, plus the last row and column), and
:meth:`Terrain.height_at` evaluates that same triangulation, from the very float32 vertices handed to
embree, so instances snapped onto it stand on the surface actually traced.
"""
from __future__ import annotations

import numpy as np

from instlod.runtime.lod import horizontal_axes, up_vector


def _sample_lines(n: int, stride: int) -> np.ndarray:
    idx = np.arange(0, n, stride, dtype=np.int64)
    if idx[-1] != n - 1:
        idx = np.append(idx, n - 1)
    return idx


class Terrain:
    """A heightfield.

    Parameters
    ----------
    heights : (R, C) float array, world units along the up axis, R, C >= 2, finite.
    origin : (2,) world coordinates (h1, h2) of sample (0, 0).
    spacing : grid spacing (world units), one number or (along h1 / columns, along h2 / rows).
    up : the world up axis (as the scene's).
    stride : trace every ``stride``-th sample (>= 1).
    color : (3,) linear RGB base colour.
    """

    def __init__(self, heights, *, origin=(0.0, 0.0), spacing=1.0, up: str = "+Z", stride: int = 1,
                 color=(0.30, 0.36, 0.22)):
        h = np.asarray(heights, dtype=np.float64)
        if h.ndim != 2 or h.shape[0] < 2 or h.shape[1] < 2:
            raise ValueError(f"terrain heights must be a (rows, cols) array with at least 2 x 2 samples, "
                             f"not shape {h.shape}")
        if not np.isfinite(h).all():
            raise ValueError("terrain heights must all be finite")
        sp = np.broadcast_to(np.asarray(spacing, dtype=np.float64), (2,)).copy()
        if not (np.isfinite(sp).all() and (sp > 0).all()):
            raise ValueError(f"terrain spacing must be > 0, not {spacing!r}")
        o = np.asarray(origin, dtype=np.float64).reshape(-1)
        if o.shape != (2,) or not np.isfinite(o).all():
            raise ValueError(f"terrain origin must be 2 finite numbers (h1, h2), not {origin!r}")
        if type(stride) is not int or stride < 1:
            raise ValueError(f"terrain stride must be an integer >= 1, not {stride!r}")
        self.heights = h
        self.origin = o
        self.spacing = sp
        self.up = up
        self.stride = stride
        self.color = np.asarray(color, dtype=np.float32).reshape(3)
        self.h1, self.h2 = horizontal_axes(up)
        self.w = up_vector(up)
        self.rows = _sample_lines(h.shape[0], stride)
        self.cols = _sample_lines(h.shape[1], stride)
        self._frame = None  # (frame origin (3,) f64 world, local float32 heights (r, c))

    # -- geometry ----------------------------------------------------------------------------

    @property
    def triangles(self) -> int:
        return 2 * (len(self.rows) - 1) * (len(self.cols) - 1)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) (3,) float64 world axis-aligned box of the traced surface."""
        a = self.origin[0] + self.spacing[0] * self.cols[[0, -1]]
        b = self.origin[1] + self.spacing[1] * self.rows[[0, -1]]
        sub = self.heights[np.ix_(self.rows, self.cols)]
        pts = []
        for x in a:
            for y in b:
                for z in (sub.min(), sub.max()):
                    pts.append(x * self.h1 + y * self.h2 + z * self.w)
        pts = np.array(pts)
        return pts.min(axis=0), pts.max(axis=0)

    def frame_origin(self) -> np.ndarray:
        """(3,) float64 world: the local frame's origin (the box centre)."""
        lo, hi = self.bounds()
        return (lo + hi) / 2.0

    def mesh(self, frame_origin: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Vertices (r c, 3) float32 relative to ``frame_origin`` (3,) float64 world, and indices
        (2 (r-1) (c-1), 3) uint32 of the traced grid.  Remembers the frame for :meth:`height_at`."""
        fo = np.asarray(frame_origin, dtype=np.float64)
        xs = self.origin[0] + self.spacing[0] * self.cols.astype(np.float64)
        ys = self.origin[1] + self.spacing[1] * self.rows.astype(np.float64)
        zs = self.heights[np.ix_(self.rows, self.cols)]
        pts = (xs[None, :, None] * self.h1 + ys[:, None, None] * self.h2 + zs[..., None] * self.w) - fo
        verts = pts.reshape(-1, 3).astype(np.float32)
        self._frame = (fo.copy(), verts.reshape(len(self.rows), len(self.cols), 3))
        nr, nc = len(self.rows), len(self.cols)
        i = np.arange(nr * nc, dtype=np.uint32).reshape(nr, nc)
        a, b = i[:-1, :-1].ravel(), i[:-1, 1:].ravel()
        c, d = i[1:, :-1].ravel(), i[1:, 1:].ravel()
        idx = np.empty((2 * a.size, 3), np.uint32)
        idx[0::2] = np.stack([a, b, d], axis=1)
        idx[1::2] = np.stack([a, d, c], axis=1)
        return verts, idx

    def height_at(self, h1: np.ndarray, h2: np.ndarray) -> np.ndarray:
        """Height (world units along up) of the traced surface at world horizontal coordinates
        ``h1``, ``h2`` (N,) float64; NaN outside the grid.  Uses the float32 vertices of the last
        :meth:`mesh` (building one around the terrain's own centre if none was made)."""
        if self._frame is None:
            self.mesh(self.frame_origin())
        fo, verts = self._frame
        # Heights along up of the traced vertices, back in world units (float64).
        zv = verts.astype(np.float64) @ self.w + float(fo @ self.w)
        xs = self.origin[0] + self.spacing[0] * self.cols.astype(np.float64)
        ys = self.origin[1] + self.spacing[1] * self.rows.astype(np.float64)
        x = np.asarray(h1, dtype=np.float64)
        y = np.asarray(h2, dtype=np.float64)
        ci = np.clip(np.searchsorted(xs, x, side="right") - 1, 0, len(xs) - 2)
        ri = np.clip(np.searchsorted(ys, y, side="right") - 1, 0, len(ys) - 2)
        fc = (x - xs[ci]) / (xs[ci + 1] - xs[ci])
        fr = (y - ys[ri]) / (ys[ri + 1] - ys[ri])
        za, zb = zv[ri, ci], zv[ri, ci + 1]
        zc, zd = zv[ri + 1, ci], zv[ri + 1, ci + 1]
        upper = fc >= fr  # triangle (a, b, d)
        z = np.where(upper, za + fc * (zb - za) + fr * (zd - zb), za + fr * (zc - za) + fc * (zd - zc))
        outside = (x < xs[0]) | (x > xs[-1]) | (y < ys[0]) | (y > ys[-1]) | ~np.isfinite(x) | ~np.isfinite(y)
        return np.where(outside, np.nan, z)

    def snap(self, positions: np.ndarray, offset: float = 0.0) -> np.ndarray:
        """(N, 3) float64 world ``positions`` with the up coordinate replaced by the traced surface's
        :meth:`height_at` plus ``offset`` (world units); positions outside the grid are kept as they
        are.  What ``on_terrain`` groups get (the scene and the plan both call this)."""
        p = np.asarray(positions, dtype=np.float64)
        z = self.height_at(p @ self.h1, p @ self.h2)
        z = np.where(np.isnan(z), p @ self.w, z + float(offset))
        return p + (z - p @ self.w)[:, None] * self.w
