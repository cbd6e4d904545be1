"""The scene: instance groups, per-instance level selection, and the embree arrangement.

World space is float64, world units, with a configurable up axis (default +Z).  Everything handed to
embree is rebased in float64 to a local origin first (the scene's :attr:`Scene.origin`, then each
chunk's or object's own frame), so a scene placed 1e7 units from the world origin traces as well as
one at the origin.

The arrangement (``docs/runtime.md`` has the measurements behind it)
--------------------------------------------------------------------
embreex has no instancing: every triangle in a scene is a copy, made at ~0.5 us, and a scene cannot
change once traced.  So geometry is kept in *blocks*, each an immutable embree scene in its own
local frame, reached through a *top level*: one embree scene of boxes, one box per *reference*.

* **Shared object-space blocks** (one per (pack, level), built the first time an instance uses that
  level): a *deep* reference is one instance's box; a ray entering it is carried into object space by
  the instance's inverse transform and traced in the shared block.  Changing such an instance's level
  changes only the reference's block index: nothing is rebuilt.
* **Chunk blocks**: instances in a fixed spatial grid cell, flattened (copied, transformed) at their
  levels into one embree scene in the chunk's frame; a *chunk* reference is the cell's box (fixed:
  the union of all its instances' boxes).  A level change rebuilds only the chunks it touches.
  Imposter cards (two triangles each, facing the camera) always live in chunks.

``arrangement`` chooses who goes where: ``"flat"`` (all instances in chunks), ``"instanced"`` (every
mesh level deep, imposters in chunks) or ``"combined"`` (the default: a mesh level with at least
``deep_min_triangles`` triangles is deep, lighter levels and imposters are flattened).

Tracing (:mod:`instlod.runtime.trace`) peels the top level: each ray finds the next box it enters
(closer than its best hit so far), traces that reference's block, and carries on, until no box is
entered before its nearest hit.  Boxes that overlap get different inflation margins, so no two boxes
are entered at the same distance along a ray (which a peeling step could skip).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from instlod.runtime.embree import TriangleScene, box_meshes, default_threads
from instlod.runtime.lod import (LodSettings, PackLevels, card_facing, check_rotations,
                                 frustum_visible, select_levels, up_rotation, up_vector, yaw_matrices)
from instlod.runtime.pack import Pack

#: Imposter cards reach at most this many half-extents from the imposter centre: a card's corners
#: are ``q + tau f`` with ``|q| <= sqrt(2) h`` on the view plane and ``|tau| <= |q| / |f . n|``, and the
#: nearest baked view keeps ``|f . n| >= 0.65`` (clamped at 0.65 in :func:`card_corners`).
CARD_REACH = 1.4143 * (1.0 + 1.0 / 0.65)
#: Arrangements (see the module docstring).
ARRANGEMENTS = ("combined", "flat", "instanced")
#: float32 unit roundoff.
_F32_EPS = 2.0 ** -23


class InstanceGroup:
    """One pack placed many times.

    Parameters
    ----------
    pack : the opened pack (its arrays are read only when an instance first uses a level).
    positions : (N, 3) float64 world positions of each instance's object origin, world units.
    yaw_deg : (N,) or a number: rotation about the world up axis, degrees, counter-clockwise seen from
        above; or None.  Exclusive with ``rotation``.
    rotation : (N, 3, 3) world-space rotation matrices applied after the up mapping, or None.
    scale : (N,) or a number: uniform scale (> 0).
    on_terrain : snap each instance's up coordinate onto the scene's terrain (plus ``terrain_offset``).
    name : label for stats.
    """

    def __init__(self, pack: Pack, positions, *, yaw_deg=None, rotation=None, scale=1.0,
                 on_terrain: bool = False, terrain_offset: float = 0.0, name: str | None = None):
        if not isinstance(pack, Pack):
            raise TypeError(f"pack must be an instlod Pack, not {pack!r}")
        p = np.array(positions, dtype=np.float64)
        if p.ndim == 1 and p.size == 3:
            p = p[None, :]
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"positions must be (N, 3), not shape {p.shape}")
        if not np.isfinite(p).all():
            raise ValueError("positions must all be finite")
        n = p.shape[0]
        self.pack = pack
        self.name = name or pack.source.get("name") or pack.path.name
        self.positions = p
        self.n = n
        if yaw_deg is not None and rotation is not None:
            raise ValueError("give yaw_deg or rotation, not both")
        self.yaw = None
        self.rotation = None
        if yaw_deg is not None:
            y = np.broadcast_to(np.asarray(yaw_deg, dtype=np.float64), (n,))
            if not np.isfinite(y).all():
                raise ValueError("yaw_deg must be finite")
            self.yaw = np.radians(y)
        if rotation is not None:
            r = np.array(rotation, dtype=np.float64)
            if r.shape == (3, 3):
                r = np.broadcast_to(r, (n, 3, 3)).copy()
            if r.shape != (n, 3, 3) or not check_rotations(r):
                raise ValueError(f"rotation must be (N, 3, 3) proper rotation matrices (N = {n})")
            self.rotation = r
        s = np.asarray(scale, dtype=np.float64)
        if s.ndim == 0:
            if not (s > 0 and np.isfinite(s)):
                raise ValueError(f"scale must be a finite number > 0, not {float(s)!r}")
            self.scale = float(s)
        else:
            if s.shape != (n,) or not (np.isfinite(s).all() and (s > 0).all()):
                raise ValueError(f"scale must be a number or (N,) finite numbers > 0 (N = {n})")
            self.scale = s.copy()
        self.on_terrain = bool(on_terrain)
        self.terrain_offset = float(terrain_offset)
        lv = pack.levels
        self.levels = PackLevels(np.array([x.error_max for x in lv]), float(pack.radius),
                                 pack.manifest.get("imposter") is not None,
                                 np.array([x.triangles for x in lv], dtype=np.int64))
        self.n_levels = len(lv)
        self.imposter_level = self.n_levels
        # State, filled by the scene.
        self.first = 0          # global id of instance 0
        self.level = np.full(n, -1, np.int16)
        self.deep = np.zeros(n, bool)
        self.card_view = np.full(n, -1, np.int16)
        self.card_azimuth = np.zeros(n, np.float32)
        self.chunk = np.zeros(n, np.int32)

    # -- transforms ------------------------------------------------------------------------

    def scales(self, idx: np.ndarray) -> np.ndarray:
        """(k,) float64 scales of instances ``idx``."""
        if np.ndim(self.scale) == 0:
            return np.full(len(idx), self.scale)
        return self.scale[idx]

    def rotations(self, idx: np.ndarray, up: str) -> np.ndarray:
        """(k, 3, 3) float64 ``R @ U`` (object -> world rotation, no scale) of instances ``idx``."""
        u = up_rotation(up)
        if self.rotation is not None:
            return self.rotation[idx] @ u
        if self.yaw is not None:
            return yaw_matrices(self.yaw[idx], up_vector(up)) @ u
        return np.broadcast_to(u, (len(idx), 3, 3)).copy()

    def __repr__(self) -> str:
        return f"InstanceGroup({self.name!r}, n={self.n}, levels={self.n_levels})"


@dataclass
class MeshBlock:
    """A shared object-space scene of one pack level."""

    pack: Pack
    level: int
    scene: TriangleScene
    kind: str = "mesh"
    users: int = 0


@dataclass
class ChunkGeom:
    """One embree geometry of a chunk: the chunk's instances of one group at one level."""

    group: int
    level: int              # mesh level, or the group's imposter level
    members: np.ndarray     # (k,) int64 instance indices within the group
    tris_per: int           # triangles per instance (2 for a card)
    card_view: np.ndarray | None = None  # (k,) int16 baked view of each card


@dataclass
class ChunkBlock:
    """Flattened instances of one grid cell, in the chunk's frame."""

    chunk: int
    origin: np.ndarray      # (3,) float64, scene-relative
    scene: TriangleScene
    geoms: list             # ChunkGeom per embree geomID
    kind: str = "chunk"


@dataclass
class TerrainBlock:
    terrain: object
    origin: np.ndarray      # (3,) float64, scene-relative
    scene: TriangleScene
    kind: str = "terrain"


@dataclass
class Chunk:
    """A fixed spatial cell: its members per group and its box (scene-relative float64)."""

    id: int
    members: dict           # group index -> (k,) int64 instance indices
    lo: np.ndarray
    hi: np.ndarray
    colour: int             # 0..8, distinct among neighbouring cells
    block: int = -1         # index into Scene.blocks, -1 when it holds no flat instance
    dirty: bool = True


@dataclass
class TopLevel:
    """References of one kind and the embree scene of their boxes (12 triangles each, in order).

    Arrays (R references): ``kind`` (R,) int8 (0 chunk, 1 deep instance), ``block`` (R,) int32 index
    into the block list (-1: nothing to trace), ``group``/``inst`` (R,) (deep: the instance; chunk: -1
    and the chunk id), ``lo``/``hi`` (R, 3) float64 scene-relative inflated boxes (the traced ones, up
    to float32 rounding), ``frame_origin`` (R, 3) float64 scene-relative origin of the block frame,
    ``to_block`` (R, 3, 3) float64 world -> block linear maps (identity for chunks, ``(R U)^T / s`` for
    deep instances); ``grid`` answers "which boxes contain this point".
    """

    scene: TriangleScene | None
    kind: np.ndarray
    block: np.ndarray
    group: np.ndarray
    inst: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    frame_origin: np.ndarray
    to_block: np.ndarray
    grid: object = None
    lonely: np.ndarray | None = None   # (R,) bool: the box touches no other (peeling may skip it whole)

    @property
    def n(self) -> int:
        return int(self.kind.size)


def _make_top(lo, hi, kind, group, inst, frame_origin, to_block, axes) -> TopLevel:
    scene = None
    if len(lo):
        verts, idx = box_meshes(lo, hi)
        scene = TriangleScene([(verts, idx)])
    return TopLevel(scene, kind, np.full(len(lo), -1, np.int32), group, inst, lo, hi, frame_origin,
                    to_block, BoxGrid(lo, hi, axes))


@dataclass
class Arrangement:
    """An immutable snapshot of what :func:`instlod.runtime.trace.trace` needs."""

    origin: np.ndarray              # (3,) float64 world: the scene's local origin
    tops: list                      # [chunk TopLevel, deep TopLevel], peeled independently
    blocks: list
    terrain: TerrainBlock | None
    groups: list
    up: str
    extent: float                   # magnitude of scene-relative coordinates (for offsets)
    box_lo: np.ndarray              # (3,) scene-relative box of everything traceable
    box_hi: np.ndarray


class BoxGrid:
    """Uniform 2D grid over two world axes of (R,) boxes, for "which boxes contain this point"."""

    def __init__(self, lo: np.ndarray, hi: np.ndarray, axes: tuple[int, int], max_cells: int = 1 << 18):
        self.lo, self.hi, self.axes = lo, hi, axes
        r = lo.shape[0]
        a, b = axes
        if r == 0:
            self.empty = True
            return
        self.empty = False
        g_lo = np.array([lo[:, a].min(), lo[:, b].min()])
        g_hi = np.array([hi[:, a].max(), hi[:, b].max()])
        size = np.maximum(g_hi - g_lo, 1e-9)
        ext = np.maximum(hi[:, [a, b]] - lo[:, [a, b]], 1e-9)
        cell = max(float(np.median(ext.max(axis=1))) * 2.0, float(np.sqrt(size[0] * size[1] / max_cells)))
        self.cell = cell
        self.g_lo = g_lo
        self.dims = np.maximum(np.ceil(size / cell).astype(np.int64), 1)
        c0 = np.clip(((lo[:, [a, b]] - g_lo) / cell).astype(np.int64), 0, self.dims - 1)
        c1 = np.clip(((hi[:, [a, b]] - g_lo) / cell).astype(np.int64), 0, self.dims - 1)
        nx = c1[:, 0] - c0[:, 0] + 1
        ny = c1[:, 1] - c0[:, 1] + 1
        counts = nx * ny
        box = np.repeat(np.arange(r), counts)
        start = np.repeat(np.cumsum(counts) - counts, counts)
        k = np.arange(box.size) - start
        cx = c0[box, 0] + k % nx[box]
        cy = c0[box, 1] + k // nx[box]
        cid = cx * self.dims[1] + cy
        order = np.argsort(cid, kind="stable")
        self.box_of = box[order]
        self.offsets = np.searchsorted(cid[order], np.arange(self.dims[0] * self.dims[1] + 1))

    def containing(self, points: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
        """Pairs (point index (P,) int64, box index (P,) int64) with the point inside the box grown by
        ``tol``.  ``points`` (n, 3) float64 scene-relative."""
        if self.empty or len(points) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        a, b = self.axes
        c = np.floor((points[:, [a, b]] - self.g_lo) / self.cell).astype(np.int64)
        inside_grid = np.all((c >= 0) & (c < self.dims), axis=1)
        pid = np.flatnonzero(inside_grid)
        cid = c[pid, 0] * self.dims[1] + c[pid, 1]
        s, e = self.offsets[cid], self.offsets[cid + 1]
        cnt = e - s
        rp = np.repeat(pid, cnt)
        start = np.repeat(s - (np.cumsum(cnt) - cnt), cnt)
        bx = self.box_of[start + np.arange(rp.size)]
        p = points[rp]
        ok = np.all((p >= self.lo[bx] - tol) & (p <= self.hi[bx] + tol), axis=1)
        return rp[ok], bx[ok]


def _grid_colours(ix: np.ndarray, iy: np.ndarray) -> np.ndarray:
    """0..8 colours of 2D cells such that the 8 neighbours of a cell all differ from it."""
    return (ix % 3) + 3 * (iy % 3)


def _colour_overlaps(lo: np.ndarray, hi: np.ndarray, n_colours: int, axes: tuple[int, int], gap: float
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Colours (R,) int in [0, n_colours) such that boxes closer than ``gap`` mostly get different
    colours (vectorised greedy recolouring of conflicting pairs; a few conflicts may remain when a
    box touches more than ``n_colours`` others), and (R,) bool: the box touches no other."""
    r = lo.shape[0]
    if r == 0:
        return np.zeros(0, np.int64), np.zeros(0, bool)
    grid = BoxGrid(lo - gap, hi + gap, axes)
    a_list, b_list = [], []
    if not grid.empty:
        # Boxes sharing a grid cell are candidate pairs: pair each entry of a cell's list with the
        # entries ``shift`` places after it in the same list (cells hold few boxes).
        bo = grid.box_of
        cnt = np.diff(grid.offsets)
        big = int(cnt.max()) if cnt.size else 0
        if big > 1:
            pos = np.arange(bo.size) - np.repeat(grid.offsets[:-1], cnt)
            cnt_of = np.repeat(cnt, cnt)
            for shift in range(1, min(big, 64)):
                i = np.flatnonzero(pos + shift < cnt_of)
                a_list.append(bo[i])
                b_list.append(bo[i + shift])
    if not a_list:
        return np.zeros(r, np.int64), np.ones(r, bool)
    a = np.concatenate(a_list)
    b = np.concatenate(b_list)
    touch = np.all((lo[a] - gap <= hi[b]) & (lo[b] - gap <= hi[a]), axis=1) & (a != b)
    a, b = a[touch], b[touch]
    lonely = np.ones(r, bool)
    lonely[a] = False
    lonely[b] = False
    colour = (np.arange(r) * 2654435761 % 4294967296) % n_colours
    for round_ in range(32):
        bad = colour[a] == colour[b]
        if not bad.any():
            break
        hi_end = np.maximum(a[bad], b[bad])
        colour[hi_end] = (colour[hi_end] + 1 + round_ + hi_end) % n_colours
    return colour, lonely


class Scene:
    """Instances of packs in a world, with per-instance LOD, traced with embree.

    Parameters
    ----------
    up : world up axis, ``"+Z"`` (default), ``"+Y"``, ``"+X"`` or negated.
    arrangement : ``"combined"`` (default), ``"flat"`` or ``"instanced"`` (see the module docstring).
    deep_min_triangles : in ``"combined"``, mesh levels with at least this many triangles are traced
        through shared object-space blocks; lighter ones are flattened into chunks.
    chunk_instances : target number of instances per chunk cell.
    threads : threads for tracing (default: all usable cores).
    origin : (3,) float64 world local origin; default the centre of the instances' box.
    """

    def __init__(self, *, up: str = "+Z", arrangement: str = "combined", deep_min_triangles: int = 1024,
                 chunk_instances: int = 2048, threads: int | None = None, origin=None):
        up_vector(up)  # validates
        if arrangement not in ARRANGEMENTS:
            raise ValueError(f"arrangement must be one of {ARRANGEMENTS}, not {arrangement!r}")
        self.up = up
        self.arrangement = arrangement
        self.deep_min_triangles = int(deep_min_triangles)
        self.chunk_instances = max(1, int(chunk_instances))
        self.threads = threads or default_threads()
        self.groups: list[InstanceGroup] = []
        self.terrain = None
        self._origin_given = None if origin is None else np.asarray(origin, dtype=np.float64).reshape(3)
        self._final = False
        self.blocks: list = []
        self._mesh_blocks: dict = {}
        self.chunks: list[Chunk] = []
        self.top_chunk: TopLevel | None = None
        self.top_deep: TopLevel | None = None
        self._terrain_block: TerrainBlock | None = None
        self._last_view = None           # (position, forward, key, settings) of the last selection
        self.settings: LodSettings | None = None
        self.last_update: dict = {}
        self._arrangement: Arrangement | None = None

    # -- building ----------------------------------------------------------------------------

    def add_group(self, pack: Pack, positions, **kwargs) -> InstanceGroup:
        """Add ``pack`` at ``positions`` (see :class:`InstanceGroup` for the keywords).  Returns the group."""
        if self._final:
            raise RuntimeError("add groups before the first update/trace/render")
        g = InstanceGroup(pack, positions, **kwargs)
        g.first = sum(x.n for x in self.groups)
        self.groups.append(g)
        return g

    def set_terrain(self, terrain) -> None:
        """Use ``terrain`` (:class:`instlod.runtime.terrain.Terrain`, same up axis) as the ground."""
        if self._final:
            raise RuntimeError("set the terrain before the first update/trace/render")
        if terrain.up != self.up:
            raise ValueError(f"terrain up {terrain.up!r} differs from the scene's {self.up!r}")
        self.terrain = terrain

    @property
    def n_instances(self) -> int:
        return sum(g.n for g in self.groups)

    @property
    def origin(self) -> np.ndarray:
        """(3,) float64 world: the local origin all embree coordinates are relative to."""
        self._finalize()
        return self._origin

    def _finalize(self) -> None:
        if self._final:
            return
        w = up_vector(self.up)
        if self.terrain is not None:
            t_lo, t_hi = self.terrain.bounds()
            self._terrain_frame = (t_lo + t_hi) / 2.0
            verts_unused = self.terrain.mesh(self._terrain_frame)  # fixes the traced float32 vertices
            del verts_unused
            h1, h2 = self.terrain.h1, self.terrain.h2
            for g in self.groups:
                if g.on_terrain:
                    z = self.terrain.height_at(g.positions @ h1, g.positions @ h2)
                    z = np.where(np.isnan(z), g.positions @ w, z + g.terrain_offset)
                    g.positions = g.positions + (z - g.positions @ w)[:, None] * w
        if self._origin_given is not None:
            origin = self._origin_given
        elif self.groups:
            allp = np.concatenate([g.positions for g in self.groups])
            origin = (allp.min(axis=0) + allp.max(axis=0)) / 2.0
        elif self.terrain is not None:
            origin = self._terrain_frame
        else:
            origin = np.zeros(3)
        self._origin = np.asarray(origin, dtype=np.float64)
        # World bounding-sphere centres (SoA float32, scene-relative) and level-independent boxes.
        lo_all, hi_all = [], []
        for g in self.groups:
            idx = np.arange(g.n)
            rot = g.rotations(idx, self.up)
            s = g.scales(idx)
            c_obj = g.pack.center
            rel = g.positions - self._origin
            centres = rel + s[:, None] * (rot @ c_obj)
            g.centres = np.ascontiguousarray(centres.T.astype(np.float32))
            g.radius_world = g.pack.radius * (g.scale if np.ndim(g.scale) == 0 else g.scale)
            # LOD0 box grown by the largest measured level error: every level's vertices lie inside.
            grow = float(g.levels.errors.max()) + 1e-6 * max(g.pack.radius, 1e-12)
            b_lo = g.pack.bbox_min - grow
            b_hi = g.pack.bbox_max + grow
            bc, bh = (b_lo + b_hi) / 2.0, (b_hi - b_lo) / 2.0
            cw = rel + s[:, None] * (rot @ bc)
            hw = s[:, None] * (np.abs(rot) @ bh)
            g.box_lo = cw - hw
            g.box_hi = cw + hw
            g.reach_lo, g.reach_hi = g.box_lo, g.box_hi
            if g.levels.has_imposter:
                # Any card of this instance lies within CARD_REACH half-extents of the imposter centre.
                imp = g.pack.imposter
                ic = rel + s[:, None] * (rot @ imp.center)
                reach = (CARD_REACH * imp.half_extent * s)[:, None]
                g.reach_lo = np.minimum(g.box_lo, ic - reach)
                g.reach_hi = np.maximum(g.box_hi, ic + reach)
                g.card_lo = np.zeros((g.n, 3), np.float32)
                g.card_hi = np.zeros((g.n, 3), np.float32)
            lo_all.append(g.reach_lo)
            hi_all.append(g.reach_hi)
        self._make_chunks()
        lo = np.concatenate(lo_all) if lo_all else np.zeros((0, 3))
        hi = np.concatenate(hi_all) if hi_all else np.zeros((0, 3))
        del lo_all, hi_all
        for g in self.groups:
            del g.reach_lo, g.reach_hi
        if self.terrain is not None:
            t_lo, t_hi = self.terrain.bounds()
            lo = np.concatenate([lo, (t_lo - self._origin)[None]])
            hi = np.concatenate([hi, (t_hi - self._origin)[None]])
        if len(lo):
            self._box_lo, self._box_hi = lo.min(axis=0), hi.max(axis=0)
        else:
            self._box_lo, self._box_hi = np.zeros(3), np.zeros(3)
        self._extent = float(max(np.abs(self._box_lo).max(), np.abs(self._box_hi).max(), 1e-9))
        # Offsets and margins (scene-relative units): float32 steps at the scene's magnitude.
        self._eps = 8.0 * _F32_EPS * self._extent
        self._margin = 8.0 * self._eps
        if self.terrain is not None:
            tb_origin = self._terrain_frame - self._origin
            verts, idx = self.terrain.mesh(self._terrain_frame)
            self._terrain_block = TerrainBlock(self.terrain, tb_origin, TriangleScene([(verts, idx)]))
        self._final = True

    def _horizontal_axes_index(self) -> tuple[int, int]:
        axis = int(np.argmax(np.abs(up_vector(self.up))))
        return tuple(a for a in range(3) if a != axis)

    def _make_chunks(self) -> None:
        n = self.n_instances
        self.chunks = []
        if n == 0:
            return
        a, b = self._horizontal_axes_index()
        cent = np.concatenate([g.centres.T.astype(np.float64) for g in self.groups])
        lo = cent[:, [a, b]].min(axis=0)
        size = np.maximum(cent[:, [a, b]].max(axis=0) - lo, 1e-9)
        cells = max(1, math.ceil(n / self.chunk_instances))
        ratio = size[0] / size[1]
        nx = max(1, min(cells, round(math.sqrt(cells * ratio))))
        ny = max(1, math.ceil(cells / nx))
        ix = np.minimum((((cent[:, a] - lo[0]) / size[0]) * nx).astype(np.int64), nx - 1)
        iy = np.minimum((((cent[:, b] - lo[1]) / size[1]) * ny).astype(np.int64), ny - 1)
        cell = ix * ny + iy
        used, inverse = np.unique(cell, return_inverse=True)
        colours = _grid_colours(used // ny, used % ny)
        box_lo = np.concatenate([g.reach_lo for g in self.groups])
        box_hi = np.concatenate([g.reach_hi for g in self.groups])
        order = np.argsort(inverse, kind="stable")
        starts = np.searchsorted(inverse[order], np.arange(used.size + 1))
        c_lo = np.minimum.reduceat(box_lo[order], starts[:-1], axis=0)
        c_hi = np.maximum.reduceat(box_hi[order], starts[:-1], axis=0)
        firsts = np.array([g.first for g in self.groups] + [n])
        gid_of = np.searchsorted(firsts, order, side="right") - 1
        for c in range(used.size):
            sl = slice(starts[c], starts[c + 1])
            members = {}
            ids, gids = order[sl], gid_of[sl]
            for gi in np.unique(gids):
                members[int(gi)] = (ids[gids == gi] - firsts[gi]).astype(np.int64)
            self.chunks.append(Chunk(c, members, c_lo[c], c_hi[c], int(colours[c])))
        off = 0
        for g in self.groups:
            g.chunk = inverse[off:off + g.n].astype(np.int32)
            off += g.n

    # -- selection -------------------------------------------------------------------------

    def _needs_update(self, camera, settings: LodSettings) -> bool:
        if self._last_view is None:
            return True
        pos, fwd, key, s = self._last_view
        if key != camera.key() or s != settings:
            return True
        if np.linalg.norm(camera.position - pos) > settings.move_threshold:
            return True
        cosang = float(np.clip(camera.forward @ fwd, -1.0, 1.0))
        return math.degrees(math.acos(cosang)) > settings.turn_threshold_deg

    def select(self, camera, settings: LodSettings) -> list[np.ndarray]:
        """Levels each instance would get for ``camera`` (per group, (N,) int16; -1 culled), with
        hysteresis against the current levels.  Pure: changes nothing."""
        self._finalize()
        view = camera.view_params()
        cam = (camera.position - self._origin).astype(np.float32)
        planes = camera.frustum_planes() if settings.frustum_cull else None
        out = []
        for g in self.groups:
            c = g.centres
            dx = c[0] - cam[0]
            d2 = dx * dx
            np.subtract(c[1], cam[1], out=dx)
            d2 += dx * dx
            np.subtract(c[2], cam[2], out=dx)
            dx *= dx
            d2 += dx
            d = np.sqrt(d2, out=d2)
            cur = g.level if (g.level >= 0).any() else None
            lv = select_levels(d, g.scale, g.levels, view, settings, cur)
            if planes is not None:
                rel = c.T.astype(np.float64) - (camera.position - self._origin)
                vis = frustum_visible(rel, np.broadcast_to(g.radius_world, (g.n,)), planes)
                lv = np.where(vis, lv, np.int16(-1))
            out.append(lv)
        return out

    def update(self, camera, settings: LodSettings | None = None, *, force: bool = False) -> dict:
        """Select levels for ``camera`` and rebuild what changed, in one step.

        Re-selects only if the camera moved more than ``settings.move_threshold`` or turned more than
        ``settings.turn_threshold_deg`` since the last selection (or its lens, resolution or the
        settings changed), or ``force``.  Returns this update's figures: ``reselected``, ``update_s``
        (selection), ``build_s`` (embree building, including the one-time preparation of the scene on
        the first call, also given alone as ``finalize_s``), ``changed_instances`` (level, arrangement
        or card changes), ``rebuilt_chunks``, ``top_rebuilt`` (the deep references' top level).
        """
        settings = settings or self.settings or LodSettings()
        t_final = time.perf_counter()
        self._finalize()
        t_final = time.perf_counter() - t_final
        t0 = time.perf_counter()
        if not force and self._arrangement is not None and not self._needs_update(camera, settings):
            self.last_update = {"reselected": False, "update_s": time.perf_counter() - t0, "build_s": 0.0,
                                "changed_instances": 0, "rebuilt_chunks": 0, "top_rebuilt": False}
            return self.last_update
        new_levels = self.select(camera, settings)
        self.settings = settings
        self._last_view = (camera.position.copy(), camera.forward.copy(), camera.key(), settings)
        t_select = time.perf_counter() - t0
        changed, rebuilt, top_rebuilt, t_build = self._apply(new_levels, camera, settings)
        self.last_update = {"reselected": True, "update_s": t_select, "build_s": t_build + t_final,
                            "finalize_s": t_final, "changed_instances": changed, "rebuilt_chunks": rebuilt,
                            "top_rebuilt": top_rebuilt}
        return self.last_update

    def set_levels(self, levels) -> dict:
        """Impose levels (list of (N,) int arrays per group; -1 = none) and rebuild; no camera needed
        (imposter cards then face the last camera, or +Z of object space if there was none)."""
        self._finalize()
        lv = [np.asarray(x, dtype=np.int16) for x in levels]
        for g, x in zip(self.groups, lv):
            if x.shape != (g.n,) or (x < -1).any() or (x > g.imposter_level).any() or (
                    (x == g.imposter_level).any() and not g.levels.has_imposter):
                raise ValueError(f"levels for group {g.name!r} must be (N,) in -1..{g.imposter_level}")
        changed, rebuilt, top_rebuilt, t_build = self._apply(lv, None, self.settings or LodSettings())
        self.last_update = {"reselected": True, "update_s": 0.0, "build_s": t_build,
                            "changed_instances": changed, "rebuilt_chunks": rebuilt, "top_rebuilt": top_rebuilt}
        return self.last_update

    # -- arrangement -----------------------------------------------------------------------

    def _is_deep(self, g: InstanceGroup, levels: np.ndarray) -> np.ndarray:
        mesh = (levels >= 0) & (levels < g.n_levels)
        if self.arrangement == "flat":
            return np.zeros(levels.shape, bool)
        if self.arrangement == "instanced":
            return mesh
        tris = g.levels.triangles[np.clip(levels, 0, g.n_levels - 1)]
        return mesh & (tris >= self.deep_min_triangles)

    def _card_state(self, g: InstanceGroup, idx: np.ndarray, camera) -> tuple[np.ndarray, np.ndarray]:
        """(view (k,) int16, azimuth (k,) float32) that cards of instances ``idx`` should have now."""
        imp = g.pack.imposter
        if camera is None:
            if self._last_view is None:
                v = np.tile(np.array([0.0, 0.0, 1.0]), (len(idx), 1))
                return imp.nearest_view(v).astype(np.int16), np.zeros(len(idx), np.float32)
            cam_rel = self._last_view[0] - self._origin
        else:
            cam_rel = camera.position - self._origin
        rot = g.rotations(idx, self.up)
        centre = g.positions[idx] - self._origin + g.scales(idx)[:, None] * (rot @ imp.center)
        to_cam = np.einsum("kji,kj->ki", rot, cam_rel - centre)  # world -> object (rotation only)
        _, az = card_facing(to_cam)
        view = imp.nearest_view(to_cam).astype(np.int16)
        return view, az.astype(np.float32)

    def _apply(self, new_levels: list, camera, settings: LodSettings) -> tuple[int, int, bool, float]:
        """Take the new levels: mark dirty chunks, remap or rebuild the top level, rebuild chunks."""
        t0 = time.perf_counter()
        changed_total = 0
        dirty = np.zeros(len(self.chunks), bool)
        deep_changed = self.top_deep is None
        for gi, (g, lv) in enumerate(zip(self.groups, new_levels)):
            deep = self._is_deep(g, lv)
            flat_now = (lv >= 0) & ~deep
            flat_before = (g.level >= 0) & ~g.deep
            changed = (lv != g.level) | (deep != g.deep)
            # Cards to (re)face: new cards, and old ones the camera has turned away from.
            imp = np.flatnonzero(lv == g.imposter_level)
            if imp.size:
                view, az = self._card_state(g, imp, camera)
                turn = np.abs((az - g.card_azimuth[imp] + np.pi) % (2 * np.pi) - np.pi)
                stale = (g.card_view[imp] != view) | (turn > math.radians(settings.card_turn_deg)) | changed[imp]
                upd = imp[stale]
                g.card_view[upd] = view[stale]
                g.card_azimuth[upd] = az[stale]
                changed[upd] = True
            touched = changed & (flat_now | flat_before)
            dirty[np.unique(g.chunk[touched])] = True
            if (deep != g.deep).any():
                deep_changed = True
            changed_total += int(changed.sum())
            g.level = lv.astype(np.int16)
            g.deep = deep
        rebuilt = 0
        for c in self.chunks:
            if dirty[c.id] or c.dirty:
                self._build_chunk(c)
                rebuilt += 1
        top_rebuilt = False
        if self.top_chunk is None:
            self._build_top_chunks()
        if deep_changed:
            self._build_top_deep()
            top_rebuilt = True
        self._remap_top()
        self._release_unused_blocks()
        self._arrangement = Arrangement(self._origin, [self.top_chunk, self.top_deep], list(self.blocks),
                                        self._terrain_block, self.groups, self.up, self._extent,
                                        self._box_lo, self._box_hi)
        return changed_total, rebuilt, top_rebuilt, time.perf_counter() - t0

    def _mesh_block(self, g: InstanceGroup, level: int) -> int:
        key = (id(g.pack), level)
        bi = self._mesh_blocks.get(key)
        if bi is None:
            lvl = g.pack.levels[level]
            blk = MeshBlock(g.pack, level, TriangleScene([(lvl.positions, lvl.indices)]))
            bi = self._add_block(blk)
            self._mesh_blocks[key] = bi
        return bi

    def _add_block(self, blk) -> int:
        for i, b in enumerate(self.blocks):
            if b is None:
                self.blocks[i] = blk
                return i
        self.blocks.append(blk)
        return len(self.blocks) - 1

    def _build_chunk(self, c: Chunk) -> None:
        """Flatten the chunk's flat instances at their levels into a new embree scene."""
        if c.block >= 0:
            self.blocks[c.block] = None
            c.block = -1
        origin = (c.lo + c.hi) / 2.0
        meshes, geoms = [], []
        for gi, members in c.members.items():
            g = self.groups[gi]
            lv = g.level[members]
            flat = (lv >= 0) & ~g.deep[members]
            if not flat.any():
                continue
            m_flat = members[flat]
            lv_flat = lv[flat]
            for level in np.unique(lv_flat):
                ids = m_flat[lv_flat == level]
                if level == g.imposter_level:
                    verts, idx = card_meshes(g, ids, self.up, self._origin + origin)
                    geoms.append(ChunkGeom(gi, int(level), ids, 2, g.card_view[ids].copy()))
                    quad = verts.reshape(-1, 4, 3).astype(np.float64) + origin
                    grow = 4.0 * self._eps
                    g.card_lo[ids] = quad.min(axis=1) - grow
                    g.card_hi[ids] = quad.max(axis=1) + grow
                else:
                    verts, idx = flatten_level(g, int(level), ids, self.up, self._origin + origin)
                    geoms.append(ChunkGeom(gi, int(level), ids, int(g.levels.triangles[level])))
                meshes.append((verts, idx))
        c.dirty = False
        if not meshes:
            return
        scene = TriangleScene(meshes)
        geoms = [gm for gm, k in zip(geoms, scene.geom_ids) if k >= 0]
        c.block = self._add_block(ChunkBlock(c.id, origin, scene, geoms))

    def _build_top_chunks(self) -> None:
        """The chunks' boxes (all chunks, fixed): built once."""
        axes = self._horizontal_axes_index()
        ch = self.chunks
        nc = len(ch)
        lo = np.array([c.lo for c in ch]).reshape(-1, 3)
        hi = np.array([c.hi for c in ch]).reshape(-1, 3)
        m = self._margin * (1.0 + np.array([c.colour for c in ch], dtype=np.float64))[:, None]
        lo, hi = lo - m, hi + m
        frame_origin = np.array([(c.lo + c.hi) / 2.0 for c in ch]).reshape(-1, 3)
        self.top_chunk = _make_top(lo, hi, np.zeros(nc, np.int8), np.full(nc, -1, np.int64),
                                   np.arange(nc, dtype=np.int64), frame_origin,
                                   np.broadcast_to(np.eye(3), (nc, 3, 3)).copy(), axes)

    def _build_top_deep(self) -> None:
        """The deep instances' boxes into a new top-level embree scene."""
        axes = self._horizontal_axes_index()
        deep_g, deep_i = [], []
        for gi, g in enumerate(self.groups):
            ids = np.flatnonzero(g.deep)
            deep_g.append(np.full(ids.size, gi, np.int64))
            deep_i.append(ids)
        deep_g = np.concatenate(deep_g) if deep_g else np.zeros(0, np.int64)
        deep_i = np.concatenate(deep_i) if deep_i else np.zeros(0, np.int64)
        nd = deep_g.size
        lo = np.zeros((nd, 3))
        hi = np.zeros((nd, 3))
        to_block = np.zeros((nd, 3, 3))
        frame_origin = np.zeros((nd, 3))
        for gi, g in enumerate(self.groups):
            sel = np.flatnonzero(deep_g == gi)
            if sel.size:
                ids = deep_i[sel]
                lo[sel] = g.box_lo[ids]
                hi[sel] = g.box_hi[ids]
                to_block[sel] = np.transpose(g.rotations(ids, self.up), (0, 2, 1)) / g.scales(ids)[:, None, None]
                frame_origin[sel] = g.positions[ids] - self._origin
        # Margins from 8 colours, distinct among boxes that touch: no two boxes a ray enters at the
        # same distance.
        colours, lonely = _colour_overlaps(lo, hi, 8, axes, 20 * self._margin)
        m = self._margin * (1.0 + colours)[:, None]
        self.top_deep = _make_top(lo - m, hi + m, np.ones(nd, np.int8), deep_g, deep_i, frame_origin,
                                  to_block, axes)
        self.top_deep.lonely = lonely

    def _remap_top(self) -> None:
        """Point every reference at its block (deep: the shared block of its current level)."""
        tc = self.top_chunk
        tc.block[:] = np.array([c.block for c in self.chunks], dtype=np.int32).reshape(-1)
        for b in self._mesh_blocks.values():
            self.blocks[b].users = 0
        top = self.top_deep
        for gi, g in enumerate(self.groups):
            sel = np.flatnonzero(top.group == gi)
            if sel.size == 0:
                continue
            lv = g.level[top.inst[sel]]
            for level in np.unique(lv):
                bi = self._mesh_block(g, int(level))
                top.block[sel[lv == level]] = bi
                self.blocks[bi].users += int((lv == level).sum())

    def _release_unused_blocks(self) -> None:
        for key, bi in list(self._mesh_blocks.items()):
            if self.blocks[bi].users == 0:
                self.blocks[bi] = None
                del self._mesh_blocks[key]

    def arrangement_snapshot(self) -> Arrangement:
        """The current arrangement; builds one at full detail (LOD0, no imposters) if no update ran."""
        self._finalize()
        if self._arrangement is None:
            self.set_levels([np.zeros(g.n, np.int16) for g in self.groups])
        return self._arrangement

    # -- queries -----------------------------------------------------------------------------

    def trace(self, origins, directions, *, t_max=None, seeds=None, threads: int | None = None,
              attributes: bool = True):
        """Trace arbitrary rays (world space, float64) against the current arrangement.

        See :func:`instlod.runtime.trace.trace` for the arguments and the returned
        :class:`~instlod.runtime.trace.Hits`.  Without a prior :meth:`update`, everything is traced at
        LOD0 (no imposters).
        """
        from instlod.runtime.trace import trace  # noqa: PLC0415 (trace imports this module)

        return trace(self.arrangement_snapshot(), origins, directions, t_max=t_max, seeds=seeds,
                     threads=threads or self.threads, attributes=attributes)

    def render(self, camera, **kwargs):
        """Render ``camera`` (updating the selection first); see :func:`instlod.runtime.render.render`."""
        from instlod.runtime.render import render  # noqa: PLC0415

        return render(self, camera, **kwargs)

    def stats(self) -> dict:
        """Figures of the current arrangement.

        ``instances`` = ``sum(instances_per_level) + culled``; ``instances_per_level`` lists mesh
        levels 0.. (up to the most any pack has) then the imposter last; ``triangles`` = the triangles
        held by embree (``triangles_top + triangles_blocks + triangles_terrain``); ``instanced_triangles``
        the triangles the instances stand for at their levels; ``scene_bytes`` =
        ``embree_bytes + pack_bytes + instance_bytes``.
        """
        self._finalize()
        max_levels = max((g.n_levels for g in self.groups), default=1)
        per = np.zeros(max_levels + 1, np.int64)
        culled = 0
        inst_tris = 0
        deep = 0
        for g in self.groups:
            lv = g.level
            culled += int((lv < 0).sum())
            counts = np.bincount(lv[lv >= 0], minlength=g.n_levels + 1)
            per[:g.n_levels] += counts[:g.n_levels]
            per[-1] += counts[g.n_levels]
            inst_tris += int((counts[:g.n_levels] * g.levels.triangles).sum()) + 2 * int(counts[g.n_levels])
            deep += int(g.deep.sum())
        blocks = [b for b in self.blocks if b is not None]
        tri_blocks = sum(b.scene.triangles for b in blocks)
        tops = [t for t in (self.top_chunk, self.top_deep) if t is not None]
        tri_top = sum(t.scene.triangles for t in tops if t.scene is not None)
        tri_terrain = self._terrain_block.scene.triangles if self._terrain_block is not None else 0
        embree_bytes = sum(b.scene.nbytes for b in blocks)
        embree_bytes += sum(t.scene.nbytes for t in tops if t.scene is not None)
        embree_bytes += self._terrain_block.scene.nbytes if self._terrain_block is not None else 0
        seen, pack_bytes = set(), 0
        for g in self.groups:
            if id(g.pack) not in seen:
                seen.add(id(g.pack))
                pack_bytes += g.pack.loaded_bytes
        inst_bytes = 0
        for g in self.groups:
            for a in (g.positions, g.centres, g.box_lo, g.box_hi, g.level, g.deep, g.card_view,
                      g.card_azimuth, g.chunk, g.yaw, g.rotation, g.scale, getattr(g, "card_lo", None),
                      getattr(g, "card_hi", None)):
                inst_bytes += getattr(a, "nbytes", 0)
        for t in tops:
            for a in (t.kind, t.block, t.group, t.inst, t.lo, t.hi, t.frame_origin, t.to_block):
                inst_bytes += a.nbytes
        return {
            "instances": self.n_instances,
            "instances_per_level": per.tolist(),
            "culled": culled,
            "deep_instances": deep,
            "chunks": len(self.chunks),
            "chunk_blocks": sum(1 for b in blocks if b.kind == "chunk"),
            "mesh_blocks": sum(1 for b in blocks if b.kind == "mesh"),
            "references": sum(t.n for t in tops),
            "triangles": tri_top + tri_blocks + tri_terrain,
            "triangles_top": tri_top,
            "triangles_blocks": tri_blocks,
            "triangles_terrain": tri_terrain,
            "instanced_triangles": inst_tris,
            "scene_bytes": embree_bytes + pack_bytes + inst_bytes,
            "embree_bytes": embree_bytes,
            "pack_bytes": pack_bytes,
            "instance_bytes": inst_bytes,
            "arrangement": self.arrangement,
        }


# ----------------------------------------------------------------------------------------------
# Flattening (pure numpy): world geometry of instances at a level, in a chunk's frame
# ----------------------------------------------------------------------------------------------

def flatten_level(g: InstanceGroup, level: int, ids: np.ndarray, up: str, frame_origin: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Instances ``ids`` of group ``g`` at mesh ``level``: vertices (k V, 3) float32 relative to
    ``frame_origin`` (3,) float64 world, indices (k T, 3) uint32; instance j's triangles are
    ``j T .. j T + T - 1`` in the level's order."""
    lvl = g.pack.levels[level]
    p = lvl.positions.astype(np.float64)
    a = g.rotations(ids, up) * g.scales(ids)[:, None, None]
    off = g.positions[ids] - frame_origin
    verts = np.einsum("kij,vj->kvi", a, p) + off[:, None, :]
    nv = p.shape[0]
    idx = lvl.indices[None, :, :] + (np.arange(len(ids), dtype=np.uint32) * np.uint32(nv))[:, None, None]
    return verts.reshape(-1, 3).astype(np.float32), idx.reshape(-1, 3)


def card_corners(imp, views: np.ndarray, azimuth: np.ndarray) -> np.ndarray:
    """Object-space corners (k, 4, 3) float64 of upright cards.

    A card lies in the vertical plane (object space: containing +Y) through the imposter centre with
    horizontal normal at ``azimuth`` (radians about +Y from +Z), and covers exactly the texels of
    view ``views`` (k,) whose alpha bounds are non-empty: its corners are the points of that plane
    that the view's orthographic projection (along the view's forward direction) maps to the corners
    of the alpha-bounds rectangle.
    """
    n = np.stack([np.sin(azimuth), np.zeros_like(azimuth), np.cos(azimuth)], axis=1)
    f, r, u = imp._forward[views], imp._right[views], imp._up[views]
    b = imp.alpha_bounds[views].astype(np.float64)  # row0, col0, row1, col1
    t = imp.tile
    x0, x1 = 2.0 * b[:, 1] / t - 1.0, 2.0 * b[:, 3] / t - 1.0
    y0, y1 = 1.0 - 2.0 * b[:, 2] / t, 1.0 - 2.0 * b[:, 0] / t
    xs = np.stack([x0, x1, x1, x0], axis=1)
    ys = np.stack([y0, y0, y1, y1], axis=1)
    h = imp.half_extent
    q = h * (xs[..., None] * r[:, None, :] + ys[..., None] * u[:, None, :])  # (k, 4, 3) on the view plane
    fn = np.einsum("ki,ki->k", f, n)
    fn = np.where(fn < 0, np.minimum(fn, -0.65), np.maximum(fn, 0.65))
    tau = -np.einsum("kci,ki->kc", q, n) / fn[:, None]
    return imp.center + q + tau[..., None] * f[:, None, :]


def card_meshes(g: InstanceGroup, ids: np.ndarray, up: str, frame_origin: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """Imposter cards of instances ``ids`` (their ``card_view`` / ``card_azimuth``): vertices
    (4 k, 3) float32 relative to ``frame_origin`` (3,) world, indices (2 k, 3) uint32."""
    imp = g.pack.imposter
    corners = card_corners(imp, g.card_view[ids].astype(np.int64), g.card_azimuth[ids].astype(np.float64))
    a = g.rotations(ids, up) * g.scales(ids)[:, None, None]
    verts = np.einsum("kij,kcj->kci", a, corners) + (g.positions[ids] - frame_origin)[:, None, :]
    idx = np.array([[0, 1, 2], [0, 2, 3]], np.uint32)[None] + (4 * np.arange(len(ids), dtype=np.uint32))[:, None, None]
    return verts.reshape(-1, 3).astype(np.float32), idx.reshape(-1, 3)
