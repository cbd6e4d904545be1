"""Hits: what a ray query returns, and how a traversal's raw hits become attributes.

A traversal (the peeled embreex one, :mod:`instlod.runtime.traverse`, or the compiled tracer,
:mod:`instlod.runtime.native`) reports per ray a :class:`RawHits` entry: distance, what was hit
(group, instance, level, triangle), where on it (barycentrics, or tile coordinates on a card) and the
geometric normal.  :func:`resolve` turns those into :class:`Hits` (world points, normals, UV, base
colour), vectorised per (group, level), the same for every traversal.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from instlod.runtime.materials import card_texels_xy, pack_look


@dataclass
class Hits:
    """What :func:`trace` returns; one entry per ray.  World space, float64 positions, world units.

    Attributes
    ----------
    distance : (n,) float64 distance along the unit ray direction; ``inf`` on a miss.
    point : (n, 3) float64 world hit point (``origin + distance * direction``); NaN on a miss.
        (``point``, the normals, ``uv`` and ``base_color`` are None when traced with
        ``attributes=False``.)
    instance : (n,) int64 instance id (groups numbered consecutively in the order they were added);
        -1 on a miss or a terrain hit.
    group : (n,) int32 group index; -1 likewise.
    level : (n,) int16 the level hit (0 .. L-1 mesh, L = the group's imposter); -1 likewise.
    triangle : (n,) int64 triangle index within that level (cards: 0); -1 on a miss.
    normal_geometric : (n, 3) float32 world unit normal of the triangle hit, outward (counter-clockwise
        front); for a card, the card's normal toward the camera it faces.  0 on a miss.
    normal_shading : (n, 3) float32 world unit shading normal (interpolated vertex normals, or the
        imposter's baked normal), turned to face the ray.  0 on a miss.
    uv : (n, 2) float32 texture coordinates (origin bottom-left); NaN where the level has none.
    base_color : (n, 4) float32 linear RGBA (material factor x texture; cards: the baked albedo).
    terrain : (n,) bool the hit is the terrain.
    """

    distance: np.ndarray
    point: np.ndarray
    instance: np.ndarray
    group: np.ndarray
    level: np.ndarray
    triangle: np.ndarray
    normal_geometric: np.ndarray
    normal_shading: np.ndarray
    uv: np.ndarray
    base_color: np.ndarray
    terrain: np.ndarray

    @property
    def hit(self) -> np.ndarray:
        """(n,) bool: the ray hit something (instance or terrain)."""
        return np.isfinite(self.distance)


@dataclass
class RawHits:
    """Per ray, what a traversal hit (before attributes).  n rays.

    t : (n,) float64 distance along the unit direction, world units; inf on a miss.
    terrain : (n,) bool the hit is the terrain.
    group : (n,) int32 group index; -1 for a miss or the terrain.
    inst : (n,) int64 instance index within its group; -1 likewise.
    level : (n,) int16 level hit (0 .. L-1 mesh, L the imposter); -1 likewise.
    tri : (n,) int64 triangle within the level (the terrain's triangle for terrain hits; 0 on a card);
        -1 on a miss.
    u, v : (n,) float32 barycentrics of the triangle's vertices 1 and 2; on a card, its tile
        coordinates (x, y) in [-1, 1] of view ``view``.
    ng : (n, 3) float32 geometric normal, not normalised: object space of the instance where
        ``ng_object``, else world.
    ng_object : (n,) bool.
    view : (n,) int16 the imposter view of a card hit; -1 otherwise.
    """

    t: np.ndarray
    terrain: np.ndarray
    group: np.ndarray
    inst: np.ndarray
    level: np.ndarray
    tri: np.ndarray
    u: np.ndarray
    v: np.ndarray
    ng: np.ndarray
    ng_object: np.ndarray
    view: np.ndarray

    @classmethod
    def misses(cls, n: int) -> "RawHits":
        return cls(np.full(n, np.inf), np.zeros(n, bool), np.full(n, -1, np.int32), np.full(n, -1, np.int64),
                   np.full(n, -1, np.int16), np.full(n, -1, np.int64), np.zeros(n, np.float32),
                   np.zeros(n, np.float32), np.zeros((n, 3), np.float32), np.zeros(n, bool),
                   np.full(n, -1, np.int16))


@dataclass
class CameraHits:
    """What :func:`trace_camera` returns: hits of the rays it shot, and where they belong.

    pixels : (P,) int64 flat pixel indices (``row * width + col``) that were shot (all others cannot
        hit anything: no box covers them); samples : S rays per pixel; ray ``k`` belongs to pixel
        ``pixels[k // S]``, sample ``k % S``; hits : :class:`Hits` of the P S rays.
    """

    pixels: np.ndarray
    samples: int
    hits: Hits


def concat_hits(parts: list) -> Hits:
    """Concatenate :class:`Hits` of consecutive ray batches."""
    if len(parts) == 1:
        return parts[0]
    return Hits(*[None if getattr(parts[0], f) is None else np.concatenate([getattr(p, f) for p in parts])
                  for f in Hits.__dataclass_fields__])




def _normalize(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.divide(v, n, out=np.zeros_like(v), where=n > 0)


def resolve(groups, up: str, origin: np.ndarray, terrain_color, raw: RawHits, o_rel: np.ndarray,
            d: np.ndarray, attributes: bool = True) -> Hits:
    """:class:`Hits` of ``raw`` for rays ``o_rel`` (n, 3) float64 (relative to ``origin`` (3,) world)
    along unit ``d`` (n, 3); ``groups`` the scene's instance groups, ``terrain_color`` (3,) linear RGB
    (or None without terrain).  Without ``attributes`` only distance, instance, group, level, triangle
    and terrain are filled (the rest None)."""
    n = raw.t.shape[0]
    t = raw.t
    hit = np.isfinite(t)
    terrain = raw.terrain
    inst_hit = np.flatnonzero(raw.group >= 0)
    instance = np.full(n, -1, np.int64)
    if inst_hit.size:
        firsts = np.array([g.first for g in groups], dtype=np.int64)
        instance[inst_hit] = firsts[raw.group[inst_hit]] + raw.inst[inst_hit]
    if not attributes:
        return Hits(t, None, instance, raw.group, raw.level, raw.tri, None, None, None, None, terrain)
    point = np.full((n, 3), np.nan)
    point[hit] = origin + (o_rel[hit] + t[hit, None] * d[hit])
    ng = np.zeros((n, 3), np.float32)
    ns = np.zeros((n, 3), np.float32)
    uv = np.full((n, 2), np.nan, np.float32)
    color = np.zeros((n, 4), np.float32)
    if terrain.any():
        tn = _normalize(raw.ng[terrain])
        ng[terrain] = tn
        ns[terrain] = tn
        color[terrain, :3] = terrain_color
        color[terrain, 3] = 1.0
    if inst_hit.size:
        g_of = raw.group[inst_hit].astype(np.int64)
        l_of = raw.level[inst_hit].astype(np.int64)
        key = g_of * 1024 + l_of
        for kval in np.unique(key):
            sel = inst_hit[key == kval]
            gi, lvl = int(kval // 1024), int(kval % 1024)
            g = groups[gi]
            inst = raw.inst[sel]
            rot = g.rotations(inst, up)
            ngw = raw.ng[sel].astype(np.float64)
            obj = raw.ng_object[sel]
            # Object-space normals to world: the rotation alone (a uniform scale drops out).
            ngw[obj] = np.einsum("kij,kj->ki", rot[obj], ngw[obj])
            if lvl == g.imposter_level:
                imp = g.pack.imposter
                rgb, _, nrm = card_texels_xy(imp, raw.view[sel].astype(np.int64), raw.u[sel].astype(np.float64),
                                             raw.v[sel].astype(np.float64))
                color[sel, :3] = rgb
                color[sel, 3] = 1.0
                ns_w = np.einsum("kij,kj->ki", rot, nrm.astype(np.float64))
                # The card's geometric normal: toward where the ray came from.
                ngw = _normalize(ngw)
                flip = np.einsum("ki,ki->k", ngw, d[sel]) > 0
                ngw[flip] *= -1
            else:
                look = pack_look(g.pack)
                lv = g.pack.levels[lvl]
                tr = raw.tri[sel]
                corner = lv.indices[tr]
                u = raw.u[sel][:, None].astype(np.float64)
                v = raw.v[sel][:, None].astype(np.float64)
                if lv.normals is not None:
                    nn = lv.normals
                    n_obj = (1 - u - v) * nn[corner[:, 0]] + u * nn[corner[:, 1]] + v * nn[corner[:, 2]]
                    ns_w = np.einsum("kij,kj->ki", rot, n_obj)
                else:
                    ns_w = ngw.copy()
                uvs = look.uvs_at(lvl, tr, raw.u[sel], raw.v[sel])
                if uvs is not None:
                    uv[sel] = uvs
                mat = look.face_materials(lvl)[tr]
                color[sel] = look.texel(mat, uvs)
            ng[sel] = _normalize(ngw).astype(np.float32)
            ns[sel] = _normalize(ns_w).astype(np.float32)
    # Shading normals face the ray.
    hi = np.flatnonzero(hit)
    flip = hi[np.einsum("ki,ki->k", ns[hi], d[hi].astype(np.float32)) > 0]
    ns[flip] *= -1
    return Hits(t, point, instance, raw.group, raw.level, raw.tri, ng, ns, uv, color, terrain)
