"""How instances become traceable geometry for embreex (the peeled arrangement).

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
from typing import TYPE_CHECKING

import numpy as np

from instlod.runtime.embree import TriangleScene, box_meshes
from instlod.runtime.lod import card_facing
from instlod.runtime.pack import Pack

if TYPE_CHECKING:  # pragma: no cover
    from instlod.runtime.scene import InstanceGroup

#: Imposter cards reach at most this many half-extents from the imposter centre: a card's corners
#: are ``q + tau f`` with ``|q| <= sqrt(2) h`` on the view plane and ``|tau| <= |q| / |f . n|``, and the
#: nearest baked view keeps ``|f . n| >= 0.65`` (clamped at 0.65 in :func:`card_corners`).
CARD_REACH = 1.4143 * (1.0 + 1.0 / 0.65)
#: Arrangements (see the module docstring).
ARRANGEMENTS = ("combined", "flat", "instanced")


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


class PeeledArrangement:
    """The embreex arrangement of a :class:`~instlod.runtime.scene.Scene`: blocks, chunks and top levels.

    ``mode`` is one of :data:`ARRANGEMENTS`.  The scene owns the instances and their selection; this
    object owns what embree holds for them, rebuilds what a level change touches (:meth:`apply`) and
    hands out immutable :class:`Arrangement` snapshots for tracing.
    """

    #: Imposter cards here are flattened triangles facing the camera: chunks must hold their reach.
    needs_card_reach = True

    def __init__(self, scene, mode: str, deep_min_triangles: int, chunk_instances: int):
        self.scene = scene
        self.mode = mode
        self.deep_min_triangles = int(deep_min_triangles)
        self.chunk_instances = max(1, int(chunk_instances))
        self.blocks: list = []
        self._mesh_blocks: dict = {}
        self.chunks: list[Chunk] = []
        self.top_chunk: TopLevel | None = None
        self.top_deep: TopLevel | None = None
        self._terrain_block: TerrainBlock | None = None
        self._arrangement: Arrangement | None = None

    # The scene's state this arrangement reads.
    @property
    def groups(self):
        return self.scene.groups

    @property
    def up(self) -> str:
        return self.scene.up

    @property
    def _origin(self) -> np.ndarray:
        return self.scene._origin

    @property
    def _eps(self) -> float:
        return self.scene._eps

    @property
    def _margin(self) -> float:
        return self.scene._margin

    @property
    def n_instances(self) -> int:
        return self.scene.n_instances

    def _horizontal_axes_index(self) -> tuple[int, int]:
        return self.scene._horizontal_axes_index()

    def prepare(self) -> None:
        """Once, when the scene is finalised: the fixed chunk cells (from the instances' reach boxes)."""
        self._make_chunks()

    def prepare_terrain(self, terrain, frame: np.ndarray) -> None:
        """The terrain's embree block, in the terrain's own frame ``frame`` (3,) float64 world."""
        verts, idx = terrain.mesh(frame)
        self._terrain_block = TerrainBlock(terrain, frame - self._origin, TriangleScene([(verts, idx)]))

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

    def _is_deep(self, g: InstanceGroup, levels: np.ndarray) -> np.ndarray:
        mesh = (levels >= 0) & (levels < g.n_levels)
        if self.mode == "flat":
            return np.zeros(levels.shape, bool)
        if self.mode == "instanced":
            return mesh
        tris = g.levels.triangles[np.clip(levels, 0, g.n_levels - 1)]
        return mesh & (tris >= self.deep_min_triangles)

    def _card_state(self, g: InstanceGroup, idx: np.ndarray, camera) -> tuple[np.ndarray, np.ndarray]:
        """(view (k,) int16, azimuth (k,) float32) that cards of instances ``idx`` should have now."""
        imp = g.pack.imposter
        if camera is None:
            if self.scene._last_view is None:
                v = np.tile(np.array([0.0, 0.0, 1.0]), (len(idx), 1))
                return imp.nearest_view(v).astype(np.int16), np.zeros(len(idx), np.float32)
            cam_rel = self.scene._last_view[0] - self._origin
        else:
            cam_rel = camera.position - self._origin
        rot = g.rotations(idx, self.up)
        centre = g.positions[idx] - self._origin + g.scales(idx)[:, None] * (rot @ imp.center)
        to_cam = np.einsum("kji,kj->ki", rot, cam_rel - centre)  # world -> object (rotation only)
        _, az = card_facing(to_cam)
        view = imp.nearest_view(to_cam).astype(np.int16)
        return view, az.astype(np.float32)

    def apply(self, new_levels: list, camera, settings) -> tuple[int, int, bool, float]:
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
        s = self.scene
        self._arrangement = Arrangement(self._origin, [self.top_chunk, self.top_deep], list(self.blocks),
                                        self._terrain_block, self.groups, self.up, s._extent, s._box_lo,
                                        s._box_hi)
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

    def snapshot(self) -> Arrangement | None:
        """The arrangement as of the last :meth:`apply` (None before the first)."""
        return self._arrangement

    def stats(self) -> dict:
        """What embree holds: blocks, references, triangles and estimated bytes (see
        :meth:`instlod.runtime.scene.Scene.stats` for the keys)."""
        blocks = [b for b in self.blocks if b is not None]
        tops = [t for t in (self.top_chunk, self.top_deep) if t is not None]
        tri_blocks = sum(b.scene.triangles for b in blocks)
        tri_top = sum(t.scene.triangles for t in tops if t.scene is not None)
        tb = self._terrain_block
        tri_terrain = tb.scene.triangles if tb is not None else 0
        embree_bytes = sum(b.scene.nbytes for b in blocks)
        embree_bytes += sum(t.scene.nbytes for t in tops if t.scene is not None)
        embree_bytes += tb.scene.nbytes if tb is not None else 0
        ref_bytes = 0
        for t in tops:
            for a in (t.kind, t.block, t.group, t.inst, t.lo, t.hi, t.frame_origin, t.to_block):
                ref_bytes += a.nbytes
        return {
            "chunks": len(self.chunks),
            "chunk_blocks": sum(1 for b in blocks if b.kind == "chunk"),
            "mesh_blocks": sum(1 for b in blocks if b.kind == "mesh"),
            "references": sum(t.n for t in tops),
            "triangles": tri_top + tri_blocks + tri_terrain,
            "triangles_top": tri_top,
            "triangles_blocks": tri_blocks,
            "triangles_terrain": tri_terrain,
            "embree_bytes": embree_bytes,
            "reference_bytes": ref_bytes,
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
