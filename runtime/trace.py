"""Ray queries against a scene's arrangement: the peeling traversal, alpha coverage, hit attributes.

Rays are world space, float64, world units.  :func:`trace` rebases them to the scene's local origin
(float64), then, per batch of rays (one batch per thread):

1. the terrain block, if any, is traced first (its hit bounds everything else);
2. references whose (inflated) box contains the ray origin are traced;
3. the top level is peeled: each ray finds the next reference box it enters before its best hit so
   far (embree with ``tfar = best - cursor``), that reference's block is traced from the entry point,
   and the ray's cursor moves just past the face; a ray is done when no box is entered before its
   best hit;
4. inside a block, a hit on a surface with alpha (a card texel, a MASK or BLEND material) is
   accepted or passed through: MASK compares with the cutoff, BLEND and cards compare a per-ray hash
   with the alpha (stochastic coverage, so ``k`` samples of a texel of alpha ``a`` see it about
   ``a k`` times).  A rejected hit continues from just behind it, with an offset measured in the
   block's own small coordinates, so it is as robust 1e7 units from the origin as at the origin.

Then hits are resolved into :class:`Hits` (instance, level, normals, UV, base colour).
"""
from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np

from instlod.runtime.embree import hash_uniform, ray_box, thread_pool

_F32_EPS = 2.0 ** -23
#: Alpha layers a ray may pass inside one block, and top-level peeling steps, before it gives up.
MAX_ALPHA_LAYERS = 64
MAX_PEEL_STEPS = 100_000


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
    triangle : (n,) int64 triangle index within that level (cards: 0 or 1); -1 on a miss.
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


# ----------------------------------------------------------------------------------------------
# Materials: alpha and colour lookups, cached per pack
# ----------------------------------------------------------------------------------------------

_SRGB_TO_LINEAR = np.where(np.arange(256) / 255.0 <= 0.04045, np.arange(256) / 255.0 / 12.92,
                           ((np.arange(256) / 255.0 + 0.055) / 1.055) ** 2.4).astype(np.float32)
_ALPHA_CODES = {"OPAQUE": 0, "MASK": 1, "BLEND": 2}


class _PackLook:
    """Per-pack lookups for shading: material tables, per-level face materials."""

    def __init__(self, pack):
        self.pack = pack
        mats = pack.materials
        self.factor = np.array([m.base_color_factor for m in mats], dtype=np.float32).reshape(-1, 4)
        self.mode = np.array([_ALPHA_CODES[m.alpha_mode] for m in mats], dtype=np.int8)
        self.cutoff = np.array([m.alpha_cutoff for m in mats], dtype=np.float32)
        self.textured = np.array([m.texture_blob is not None for m in mats], dtype=bool)
        # A material needs the alpha test if it is not OPAQUE and can be transparent somewhere.
        self.alpha_test = (self.mode != 0) & (self.textured | (self.factor[:, 3] < 1.0))
        self._face_mat: dict[int, np.ndarray] = {}

    def face_materials(self, level: int) -> np.ndarray:
        fm = self._face_mat.get(level)
        if fm is None:
            fm = self.pack.levels[level].face_materials()
            self._face_mat[level] = fm
        return fm

    def uvs_at(self, level: int, tri: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray | None:
        lv = self.pack.levels[level]
        uvs = lv.uvs
        if uvs is None:
            return None
        corner = lv.indices[tri]
        w0 = (1.0 - u - v)[:, None]
        return (w0 * uvs[corner[:, 0]] + u[:, None] * uvs[corner[:, 1]] + v[:, None] * uvs[corner[:, 2]]
                ).astype(np.float32)

    def texel(self, material: np.ndarray, uv: np.ndarray | None) -> np.ndarray:
        """(k, 4) float32 linear RGBA of ``material`` (k,) at ``uv`` (k, 2) (nearest texel, repeat)."""
        out = np.repeat(self.factor[material][:, None, :], 1, axis=1)[:, 0, :].copy()
        if uv is None:
            return out
        for m in np.unique(material[self.textured[material]]):
            sel = np.flatnonzero(material == m)
            tex = self.pack.materials[m].base_color_texture
            h, w = tex.shape[:2]
            uu = uv[sel, 0] - np.floor(uv[sel, 0])
            vv = uv[sel, 1] - np.floor(uv[sel, 1])
            col = np.minimum((uu * w).astype(np.int64), w - 1)
            row = np.minimum(((1.0 - vv) * h).astype(np.int64), h - 1)
            t = tex[row, col]
            rgb = _SRGB_TO_LINEAR[t[:, :3]]
            a = t[:, 3].astype(np.float32) / 255.0
            out[sel, :3] *= rgb
            out[sel, 3] *= a
        return out


_LOOKS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def pack_look(pack) -> _PackLook:
    lk = _LOOKS.get(pack)
    if lk is None:
        lk = _PackLook(pack)
        _LOOKS[pack] = lk
    return lk


def card_xy(imp, views: np.ndarray, tri: np.ndarray, u: np.ndarray, v: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray]:
    """Tile coordinates (x, y) in [-1, 1] (k,) of hits on cards: a card's corners are the preimages
    of its view's alpha-bounds corners (x0, y0), (x1, y0), (x1, y1), (x0, y1) and the projection is
    affine, so a hit's coordinates are its barycentrics (``u``, ``v`` of vertices 1, 2 of triangle
    ``tri`` (0: corners 0 1 2, 1: corners 0 2 3)) applied to the rectangle's corners."""
    b = imp.alpha_bounds[views].astype(np.float64)
    t = imp.tile
    x0, x1 = 2.0 * b[:, 1] / t - 1.0, 2.0 * b[:, 3] / t - 1.0
    y0, y1 = 1.0 - 2.0 * b[:, 2] / t, 1.0 - 2.0 * b[:, 0] / t
    u = u.astype(np.float64)
    v = v.astype(np.float64)
    first = tri == 0
    # Triangle 0: (x0, y0), (x1, y0), (x1, y1); triangle 1: (x0, y0), (x1, y1), (x0, y1).
    x = np.where(first, x0 + (x1 - x0) * (u + v), x0 + (x1 - x0) * u)
    y = np.where(first, y0 + (y1 - y0) * v, y0 + (y1 - y0) * (u + v))
    return x, y


def card_texels_xy(imp, views: np.ndarray, x: np.ndarray, y: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest texels of views ``views`` (k,) at tile coordinates ``x``, ``y`` (k,): (linear RGB
    (k, 3) float32, alpha (k,) float32 (0 outside the tile), object-space normal (k, 3) float32)."""
    t = imp.tile
    col = np.floor((x + 1.0) * t / 2.0).astype(np.int64)
    row = np.floor((1.0 - y) * t / 2.0).astype(np.int64)
    inside = (col >= 0) & (col < t) & (row >= 0) & (row < t)
    col = np.clip(col, 0, t - 1)
    row = np.clip(row, 0, t - 1)
    alb = imp.albedo[views, row, col]
    alpha = np.where(inside, alb[:, 3].astype(np.float32) / 255.0, 0.0).astype(np.float32)
    return _SRGB_TO_LINEAR[alb[:, :3]], alpha, imp.normal[views, row, col]


def card_texels(imp, views: np.ndarray, points_obj: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest texels of imposter views ``views`` (k,) at object-space points (k, 3): (linear RGB
    (k, 3) float32, alpha (k,) float32, object-space normal (k, 3) float32)."""
    r = imp._right[views]
    u = imp._up[views]
    dlt = points_obj - imp.center
    x = np.einsum("ki,ki->k", dlt, r) / imp.half_extent
    y = np.einsum("ki,ki->k", dlt, u) / imp.half_extent
    return card_texels_xy(imp, views, x, y)


# ----------------------------------------------------------------------------------------------
# Block tracing with alpha continuation
# ----------------------------------------------------------------------------------------------

def _alpha_accept(arr, block, geom, prim, u, v, ob, db, t, seeds, inst_key, layer):
    """(k,) bool: accept these hits inside ``block``?  Everything here is in the block's frame."""
    k = prim.size
    accept = np.ones(k, bool)
    if block.kind == "mesh":
        look = pack_look(block.pack)
        if not look.alpha_test.any():
            return accept
        mat = look.face_materials(block.level)[prim]
        test = look.alpha_test[mat]
        if not test.any():
            return accept
        sel = np.flatnonzero(test)
        uv = look.uvs_at(block.level, prim[sel], u[sel], v[sel])
        alpha = look.texel(mat[sel], uv)[:, 3]
        accept[sel] = _coverage(look, mat[sel], alpha, seeds[sel], inst_key[sel], prim[sel], layer)
        return accept
    # chunk: per geometry
    for gi in np.unique(geom):
        sel = np.flatnonzero(geom == gi)
        cg = block.geoms[gi]
        g = arr.groups[cg.group]
        member = prim[sel] // cg.tris_per
        inst = cg.members[member]
        if cg.level == g.imposter_level:
            imp = g.pack.imposter
            views = cg.card_view[member].astype(np.int64)
            x, y = card_xy(imp, views, prim[sel] % 2, u[sel], v[sel])
            _, alpha, _ = card_texels_xy(imp, views, x, y)
            h = hash_uniform(seeds[sel], g.first + inst, layer, 0x5EED)
            accept[sel] = h < alpha
            continue
        look = pack_look(g.pack)
        if not look.alpha_test.any():
            continue
        tri = prim[sel] % cg.tris_per
        mat = look.face_materials(cg.level)[tri]
        test = look.alpha_test[mat]
        if not test.any():
            continue
        s2 = np.flatnonzero(test)
        uv = look.uvs_at(cg.level, tri[s2], u[sel][s2], v[sel][s2])
        alpha = look.texel(mat[s2], uv)[:, 3]
        accept[sel[s2]] = _coverage(look, mat[s2], alpha, seeds[sel][s2], (g.first + inst)[s2], tri[s2], layer)
    return accept


def _coverage(look, mat, alpha, seeds, inst_key, prim, layer):
    mode = look.mode[mat]
    h = hash_uniform(seeds, inst_key, layer, prim)
    return np.where(mode == 1, alpha >= look.cutoff[mat], h < alpha)


def _trace_block(arr, block, ob, db, limit, seeds, inst_key, ref_scale):
    """Nearest accepted hit of k rays in one block.

    ob, db : (k, 3) float32 block-frame origins and directions (directions' length: block units per
    world unit; the frame is local, so float32 is exact enough); limit : (k,) float64 world-unit
    distance limit; seeds : (k,) uint64; inst_key : (k,) int64 (for the coverage hash of deep mesh
    blocks); ref_scale : (k,) float64 block units per world unit along the ray (|db|).
    Returns (t (k,) float64 world units or inf, geom, prim, u, v, ng).
    """
    k = ob.shape[0]
    t_hit = np.full(k, np.inf)
    geom = np.full(k, -1, np.int32)
    prim = np.full(k, -1, np.int32)
    uu = np.zeros(k, np.float32)
    vv = np.zeros(k, np.float32)
    ng = np.zeros((k, 3), np.float32)
    # Continuation offset: a few float32 steps at the block's coordinate magnitude (small: the block
    # frame is local), in world units along the ray.
    mag = None
    r = block.scene.intersect(ob, db, np.minimum(limit, 1e37))
    for layer in range(MAX_ALPHA_LAYERS):
        hit = np.flatnonzero(r["geom"] >= 0)
        if layer == 0:
            idx = hit
            t_off = np.zeros(k)
            th = r["t"][hit].astype(np.float64)
        else:
            idx = active[hit]
            th = t_off[idx] + r["t"][hit].astype(np.float64)
        if idx.size == 0:
            break
        g_, p_, u_, v_ = r["geom"][hit], r["prim"][hit], r["u"][hit], r["v"][hit]
        acc = _alpha_accept(arr, block, g_, p_, u_, v_, ob[idx], db[idx], th, seeds[idx], inst_key[idx], layer)
        if acc.all():
            a, sel = idx, hit
        else:
            a, sel = idx[acc], hit[acc]
        t_hit[a] = th[acc] if a.size != th.size else th
        geom[a], prim[a], uu[a], vv[a] = r["geom"][sel], r["prim"][sel], r["u"][sel], r["v"][sel]
        ng[a] = r["ng"][sel]
        if a.size == idx.size:
            break
        rej = ~acc
        ri = idx[rej]
        if mag is None:
            mag = block_size(block) + np.abs(ob).max(axis=1)
        t_off[ri] = th[rej] + 16.0 * _F32_EPS * (mag[ri] + th[rej] * ref_scale[ri]) / ref_scale[ri]
        lim = limit[ri] - t_off[ri]
        ok = lim > 0
        active, lim = ri[ok], lim[ok]
        if active.size == 0:
            break
        p = ob[active] + (t_off[active, None] * db[active]).astype(np.float32)
        r = block.scene.intersect(p, db[active], np.minimum(lim, 1e37))
    return t_hit, geom, prim, uu, vv, ng


def block_size(block) -> float:
    sz = getattr(block, "_size", None)
    if sz is None:
        if block.kind == "mesh":
            sz = float(block.pack.radius + np.abs(block.pack.center).max())
        else:
            sz = 1e-9
        block._size = sz
    return sz


# ----------------------------------------------------------------------------------------------
# The traversal
# ----------------------------------------------------------------------------------------------

class _State:
    """Best hit so far of each ray: ``kind`` -1 none, 0 chunk block, 1 deep block, 2 terrain."""

    def __init__(self, n: int, tmax: np.ndarray):
        self.t = tmax.copy()
        self.kind = np.full(n, -1, np.int8)
        self.block = np.full(n, -1, np.int32)
        self.ref = np.full(n, -1, np.int64)
        self.geom = np.full(n, -1, np.int32)
        self.prim = np.full(n, -1, np.int32)
        self.u = np.zeros(n, np.float32)
        self.v = np.zeros(n, np.float32)
        self.ng = np.zeros((n, 3), np.float32)

    FIELDS = ("t", "kind", "block", "ref", "geom", "prim", "u", "v", "ng")

    def take(self, rays, t, kind, block, ref, geom, prim, u, v, ng, unique: bool = False):
        """Keep candidate hits that beat the current best (several candidates per ray allowed
        unless ``unique``)."""
        if rays.size == 0:
            return
        if unique:
            sel = np.flatnonzero(t < self.t[rays])
        else:
            order = np.lexsort((t, rays))
            rs = rays[order]
            first = np.ones(rs.size, bool)
            first[1:] = rs[1:] != rs[:-1]
            sel = order[first]
            better = t[sel] < self.t[rays[sel]]
            sel = sel[better]
        r = rays[sel]
        self.t[r] = t[sel]
        for name, val in (("kind", kind), ("block", block), ("ref", ref)):
            getattr(self, name)[r] = val[sel] if np.ndim(val) else val
        self.geom[r] = geom[sel]
        self.prim[r] = prim[sel]
        self.u[r] = u[sel]
        self.v[r] = v[sel]
        self.ng[r] = ng[sel]


def _process(arr, st: _State, top, o, d, seeds, rays, refs, t_start, unique: bool = False):
    """Trace rays ``rays`` in the blocks of ``top``'s references ``refs`` from ``t_start`` (world);
    ``unique``: no ray appears twice."""
    blk = top.block[refs]
    ok = (blk >= 0) & (t_start < st.t[rays])
    if not ok.all():
        rays, refs, t_start, blk = rays[ok], refs[ok], t_start[ok], blk[ok]
    if rays.size == 0:
        return
    first = blk[0]
    if (blk == first).all():
        starts, ends = [0], [blk.size]
    else:
        order = np.argsort(blk, kind="stable")
        rays, refs, t_start, blk = rays[order], refs[order], t_start[order], blk[order]
        cuts = np.flatnonzero(blk[1:] != blk[:-1]) + 1
        starts = np.concatenate([[0], cuts])
        ends = np.concatenate([cuts, [blk.size]])
    m32, inv_s = _top_maps(top)
    cand = []
    for a, b in zip(starts, ends):
        block = arr.blocks[int(blk[a])]
        r, f, ts = rays[a:b], refs[a:b], t_start[a:b]
        dr = d[r]
        rel = (o[r] + ts[:, None] * dr - top.frame_origin[f]).astype(np.float32)
        if block.kind == "mesh":
            m = m32[f]
            ob = np.einsum("kij,kj->ki", m, rel)
            db = np.einsum("kij,kj->ki", m, dr.astype(np.float32))
            scale = inv_s[f]
            inst_key = _global_ids(arr, top.group[f], top.inst[f])
        else:
            ob, db = rel, dr.astype(np.float32)
            scale = np.ones(r.size)
            inst_key = np.zeros(r.size, np.int64)
        th, geom, prim, u, v, ng = _trace_block(arr, block, ob, db, st.t[r] - ts, seeds[r], inst_key, scale)
        hit = np.flatnonzero(th < np.inf)
        cand.append((r[hit], th[hit] + ts[hit], f[hit], np.full(hit.size, blk[a], np.int32), geom[hit],
                     prim[hit], u[hit], v[hit], ng[hit]))
    if cand:
        cols = cand[0] if len(cand) == 1 else [np.concatenate(c) for c in zip(*cand)]
        st.take(cols[0], cols[1], int(top.kind[0]) if top.n else 0, cols[3], cols[2], *cols[4:],
                unique=unique)


def _top_maps(top):
    """(float32 (R, 3, 3) world -> block maps, (R,) float64 block units per world unit), cached."""
    maps = getattr(top, "_maps", None)
    if maps is None:
        maps = (top.to_block.astype(np.float32), np.linalg.norm(top.to_block[:, 0, :], axis=1))
        top._maps = maps
    return maps


def _global_ids(arr, group: np.ndarray, inst: np.ndarray) -> np.ndarray:
    firsts = getattr(arr, "_firsts", None)
    if firsts is None:
        firsts = np.array([g.first for g in arr.groups], dtype=np.int64)
        arr._firsts = firsts
    return firsts[group] + inst


def _offsets(arr) -> tuple[float, float]:
    """(eps, pad): the peeling step past a face and the padding of the scene box, world units."""
    eps = 8.0 * _F32_EPS * arr.extent
    return eps, 64.0 * 8.0 * eps + eps


def _peel(arr, st: _State, top, o, d, d32, seeds, rays, cursor, origin_inside: bool):
    """Peel one top level for rays ``rays`` starting at ``cursor`` (their (k,) distances).

    With ``origin_inside``, references whose box contains a ray's origin are traced first (rays
    whose cursor is 0 only)."""
    if top is None or top.scene is None or rays.size == 0:
        return
    eps, _ = _offsets(arr)
    cur = np.zeros(o.shape[0])
    cur[rays] = cursor
    if origin_inside:
        ins = rays[cursor <= 0]
        if ins.size:
            if np.all(o[ins] == o[ins[0]]):
                _, boxes = top.grid.containing(o[ins[:1]], eps)
                pr = np.repeat(ins, boxes.size)
                pb = np.tile(boxes, ins.size)
            else:
                pi, pb = top.grid.containing(o[ins], eps)
                pr = ins[pi]
            _process(arr, st, top, o, d, seeds, pr, pb, np.zeros(pr.size))
    # The top level's frame is the scene's: float32 coordinates there are steps of about
    # extent * 2^-23, and the peeling step ``eps`` is 8 of them.  The peeled origins are formed in
    # float64 and only then cast: a ray starting 1e6 extents away would otherwise lose its position.
    active = rays
    for _ in range(MAX_PEEL_STEPS):
        lim = st.t[active] - cur[active]
        keep = lim > 0
        if not keep.all():
            active, lim = active[keep], lim[keep]
        if active.size == 0:
            break
        da = d32[active]
        p = (o[active] + cur[active, None] * d[active]).astype(np.float32)
        r = top.scene.intersect(p, da, np.minimum(lim, 1e37))
        hit = np.flatnonzero(r["geom"] >= 0)
        active = active[hit]
        if active.size == 0:
            break
        th = cur[active] + r["t"][hit].astype(np.float64)
        ref = (r["prim"][hit] // 12).astype(np.int64)
        entry = np.einsum("ki,ki->k", r["ng"][hit], da[hit]) < 0
        if entry.any():
            _process(arr, st, top, o, d, seeds, active[entry], ref[entry], np.maximum(th[entry] - eps, 0.0),
                     unique=True)
        nxt = th + eps
        if top.lonely is not None:
            # A box that touches no other holds no other box's entry: step past its exit at once.
            jump = np.flatnonzero(entry & top.lonely[ref])
            if jump.size:
                ra, rr = active[jump], ref[jump]
                lo32, hi32 = _top_bounds32(top)
                t_exit = _box_exit(o[ra], d[ra], lo32[rr].astype(np.float64), hi32[rr].astype(np.float64))
                nxt[jump] = np.maximum(nxt[jump], t_exit + eps)
        cur[active] = nxt


def _top_bounds32(top):
    b = getattr(top, "_bounds32", None)
    if b is None:
        b = (top.lo.astype(np.float32), top.hi.astype(np.float32))
        top._bounds32 = b
    return b


def _box_exit(o, d, lo, hi) -> np.ndarray:
    """(k,) float64 distance at which rays (origins, directions (k, 3), scene frame) leave boxes
    ((k, 3) corners: embree's float32 boxes), in float64 so that origins far from the scene keep their
    precision (the caller adds a margin); NaN-safe for axis-parallel rays."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        a = (lo - o) * inv
        b = (hi - o) * inv
    return np.fmin.reduce(np.fmax(a, b), axis=1).astype(np.float64)


def _trace_terrain(arr, st, o, d32, tmax):
    tb = arr.terrain
    if tb is None:
        return
    r = tb.scene.intersect(o - tb.origin, d32, np.minimum(tmax, 1e37))
    hit = (r["geom"] >= 0) & (r["t"] < tmax)
    idx = np.flatnonzero(hit)
    st.take(idx, r["t"][hit].astype(np.float64), 2, -1, -1, r["geom"][hit], r["prim"][hit], r["u"][hit],
            r["v"][hit], r["ng"][hit], unique=True)


def _traverse(arr, o: np.ndarray, d: np.ndarray, tmax: np.ndarray, seeds: np.ndarray) -> _State:
    """Nearest accepted hits of rays ``o``, ``d`` ((n, 3) float64 scene-relative, unit directions)."""
    n = o.shape[0]
    st = _State(n, tmax)
    if n == 0:
        return st
    d32 = d.astype(np.float32)
    _trace_terrain(arr, st, o, d32, tmax)
    _, pad = _offsets(arr)
    t0, t1 = ray_box(o, d, np.broadcast_to(arr.box_lo - pad, o.shape), np.broadcast_to(arr.box_hi + pad, o.shape))
    live = (t0 <= t1) & (t1 >= 0) & (t0 < st.t)
    rays = np.flatnonzero(live)
    cursor = np.maximum(t0[rays], 0.0)
    for top in arr.tops:
        _peel(arr, st, top, o, d, d32, seeds, rays, cursor, True)
    return st


def _traverse_camera(arr, o, d, tmax, seeds, pixels, flat_ok, deep_ok, rect_c, chunk_order) -> _State:
    """Like :func:`_traverse` for a camera's primary rays: ``pixels`` (n,) the flat pixel of each ray,
    ``flat_ok`` / ``deep_ok`` (n,) bool whether a flat / deep instance's box covers it, ``rect_c``
    (4, C) the chunks' pixel rectangles, ``chunk_order`` the chunks nearest first.  Chunks are found
    by these rectangles instead of peeling; deep instances are peeled as usual."""
    n = o.shape[0]
    st = _State(n, tmax)
    if n == 0:
        return st
    d32 = d.astype(np.float32)
    _trace_terrain(arr, st, o, d32, tmax)
    top_c, top_d = arr.tops
    if flat_ok.any() and top_c is not None and top_c.scene is not None:
        fl = np.flatnonzero(flat_ok)
        width = rect_c_width(rect_c)
        col, row = pixels[fl] % width, pixels[fl] // width
        for c in chunk_order:
            x0, x1, y0, y1 = rect_c[:4, c]
            sel = fl[(col >= x0) & (col < x1) & (row >= y0) & (row < y1)]
            if sel.size == 0:
                continue
            te, tx = ray_box(o[sel], d[sel], np.broadcast_to(top_c.lo[c], (sel.size, 3)),
                             np.broadcast_to(top_c.hi[c], (sel.size, 3)))
            ok = (te <= tx) & (tx >= 0) & (te < st.t[sel])
            sel, te = sel[ok], te[ok]
            _process(arr, st, top_c, o, d, seeds, sel, np.full(sel.size, c, np.int64), np.maximum(te, 0.0),
                     unique=True)
    if deep_ok.any() and top_d is not None and top_d.scene is not None:
        rays = np.flatnonzero(deep_ok)
        _peel(arr, st, top_d, o, d, d32, seeds, rays, np.zeros(rays.size), True)
    return st


def rect_c_width(rect_c: np.ndarray) -> int:
    return int(rect_c[4, 0]) if rect_c.shape[1] else 1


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
    :class:`CameraHits`, or None with ``consume``.
    """
    flat, deep, terrain, rect_c, order = camera_masks(arr, camera)
    pixels = np.flatnonzero(flat | deep | terrain)
    if callable(offsets):
        get_off = offsets
    else:
        off0 = np.array([[0.5, 0.5]]) if offsets is None else np.asarray(offsets, dtype=np.float64)
        get_off = lambda px: np.broadcast_to(off0, (px.size,) + off0.shape)  # noqa: E731
    s = int(np.asarray(get_off(pixels[:1] if pixels.size else np.zeros(1, np.int64))).shape[-2])
    per = max(1, min(batch_rays // s, -(-pixels.size // max(threads, 1))))
    batches = [pixels[i:i + per] for i in range(0, pixels.size, per)]

    def job(px):
        off = np.asarray(get_off(px), dtype=np.float64)
        o, d = camera.rays(off, px)
        n = o.shape[0]
        ray_pixel = np.repeat(px, s)
        sample = np.tile(np.arange(s), px.size)
        if seeds is None:
            seed = (ray_pixel * s + sample).astype(np.uint64)
        else:
            seed = (ray_pixel.astype(np.uint64) * np.uint64(1000003)
                    + np.asarray(seeds).astype(np.uint64)[sample])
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


def concat_hits(parts: list) -> Hits:
    """Concatenate :class:`Hits` of consecutive ray batches."""
    if len(parts) == 1:
        return parts[0]
    return Hits(*[None if getattr(parts[0], f) is None else np.concatenate([getattr(p, f) for p in parts])
                  for f in Hits.__dataclass_fields__])


def _concat_states(sts):
    st = _State(0, np.zeros(0))
    for name in _State.FIELDS:
        setattr(st, name, np.concatenate([getattr(x, name) for x in sts]))
    return st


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


# ----------------------------------------------------------------------------------------------
# Resolving hits into attributes
# ----------------------------------------------------------------------------------------------

def _normalize(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.divide(v, n, out=np.zeros_like(v), where=n > 0)


def _resolve(arr, st: _State, o_rel: np.ndarray, d: np.ndarray, attributes: bool = True) -> Hits:
    n = o_rel.shape[0]
    hit = st.kind != -1
    t = np.where(hit, st.t, np.inf)
    instance = np.full(n, -1, np.int64)
    group = np.full(n, -1, np.int32)
    level = np.full(n, -1, np.int16)
    tri = np.full(n, -1, np.int64)
    terrain = st.kind == 2
    tri[terrain] = st.prim[terrain]
    if attributes:
        point = np.full((n, 3), np.nan)
        point[hit] = arr.origin + (o_rel[hit] + t[hit, None] * d[hit])
        ng = np.zeros((n, 3), np.float32)
        ns = np.zeros((n, 3), np.float32)
        uv = np.full((n, 2), np.nan, np.float32)
        color = np.zeros((n, 4), np.float32)
        if terrain.any():
            tn = _normalize(st.ng[terrain])
            ng[terrain] = tn
            ns[terrain] = tn
            color[terrain, :3] = arr.terrain.terrain.color
            color[terrain, 3] = 1.0
    else:
        point = ng = ns = uv = color = None
    top = arr.tops[1]
    inst_hit = np.flatnonzero((st.kind == 0) | (st.kind == 1))
    if inst_hit.size:
        blocks = st.block[inst_hit]
        refs = st.ref[inst_hit]
        g_of = np.full(inst_hit.size, -1, np.int64)
        i_of = np.full(inst_hit.size, -1, np.int64)
        l_of = np.full(inst_hit.size, -1, np.int64)
        t_of = np.full(inst_hit.size, -1, np.int64)
        view_of = np.full(inst_hit.size, -1, np.int64)
        ng_world = st.ng[inst_hit].astype(np.float64)
        kinds = st.kind[inst_hit]
        deep = np.flatnonzero(kinds == 1)
        if deep.size:
            g_of[deep] = top.group[refs[deep]]
            i_of[deep] = top.inst[refs[deep]]
            block_level = np.array([getattr(b, "level", -1) if b is not None else -1 for b in arr.blocks])
            l_of[deep] = block_level[blocks[deep]]
            t_of[deep] = st.prim[inst_hit[deep]]
        chunk = np.flatnonzero(kinds == 0)
        for b in np.unique(blocks[chunk]):
            blk = arr.blocks[int(b)]
            sel_b = chunk[blocks[chunk] == b]
            geoms = st.geom[inst_hit[sel_b]]
            for gi in np.unique(geoms):
                sel = sel_b[geoms == gi]
                cg = blk.geoms[int(gi)]
                prim = st.prim[inst_hit[sel]].astype(np.int64)
                member = prim // cg.tris_per
                g_of[sel] = cg.group
                i_of[sel] = cg.members[member]
                l_of[sel] = cg.level
                t_of[sel] = prim % cg.tris_per
                if cg.card_view is not None:
                    view_of[sel] = cg.card_view[member]
        firsts = np.array([g.first for g in arr.groups], dtype=np.int64)
        instance[inst_hit] = firsts[g_of] + i_of
        group[inst_hit] = g_of
        level[inst_hit] = l_of
        tri[inst_hit] = t_of
        if not attributes:
            return Hits(t, point, instance, group, level, tri, ng, ns, uv, color, terrain)
        # Per (group, level): attributes.
        key = g_of * 1024 + l_of
        for kval in np.unique(key):
            sel = np.flatnonzero(key == kval)
            gi, lvl = int(kval // 1024), int(kval % 1024)
            g = arr.groups[gi]
            inst = i_of[sel]
            rays = inst_hit[sel]
            rot = g.rotations(inst, arr.up)
            is_deep = kinds[sel] == 1
            ngw = ng_world[sel]
            # Deep hits carry object-space normals: rotate them to world (scale drops out).
            ngw[is_deep] = np.einsum("kij,kj->ki", rot[is_deep], ngw[is_deep])
            if lvl == g.imposter_level:
                imp = g.pack.imposter
                x, y = card_xy(imp, view_of[sel], t_of[sel], st.u[rays], st.v[rays])
                rgb, alpha, nrm = card_texels_xy(imp, view_of[sel], x, y)
                color[rays, :3] = rgb
                color[rays, 3] = 1.0
                ns_w = np.einsum("kij,kj->ki", rot, nrm.astype(np.float64))
                # The card's geometric normal: toward the camera it faces.
                ngw = _normalize(ngw)
                flip = np.einsum("ki,ki->k", ngw, d[rays]) > 0
                ngw[flip] *= -1
            else:
                look = pack_look(g.pack)
                lv = g.pack.levels[lvl]
                tr = t_of[sel]
                corner = lv.indices[tr]
                u = st.u[rays][:, None].astype(np.float64)
                v = st.v[rays][:, None].astype(np.float64)
                if lv.normals is not None:
                    nn = lv.normals
                    n_obj = (1 - u - v) * nn[corner[:, 0]] + u * nn[corner[:, 1]] + v * nn[corner[:, 2]]
                    ns_w = np.einsum("kij,kj->ki", rot, n_obj)
                else:
                    ns_w = ngw.copy()
                uvs = look.uvs_at(lvl, tr, st.u[rays], st.v[rays])
                if uvs is not None:
                    uv[rays] = uvs
                mat = look.face_materials(lvl)[tr]
                color[rays] = look.texel(mat, uvs)
            ng[rays] = _normalize(ngw).astype(np.float32)
            ns[rays] = _normalize(ns_w).astype(np.float32)
    if not attributes:
        return Hits(t, point, instance, group, level, tri, ng, ns, uv, color, terrain)
    # Shading normals face the ray.
    hi = np.flatnonzero(hit)
    flip = hi[np.einsum("ki,ki->k", ns[hi], d[hi].astype(np.float32)) > 0]
    ns[flip] *= -1
    return Hits(t, point, instance, group, level, tri, ng, ns, uv, color, terrain)


# ----------------------------------------------------------------------------------------------
# The entry point
# ----------------------------------------------------------------------------------------------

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
    o = np.asarray(origins, dtype=np.float64)
    dd = np.asarray(directions, dtype=np.float64)
    if o.ndim != 2 or o.shape[1] != 3 or dd.shape != o.shape:
        raise ValueError(f"origins and directions must both be (n, 3), not {o.shape} and {dd.shape}")
    n = o.shape[0]
    length = np.linalg.norm(dd, axis=1)
    good = (length > 0) & np.isfinite(length) & np.isfinite(o).all(axis=1)
    d = np.divide(dd, length[:, None], out=np.zeros_like(dd), where=good[:, None])
    tmax = np.full(n, np.inf) if t_max is None else np.broadcast_to(np.asarray(t_max, dtype=np.float64), (n,)).copy()
    tmax = np.where(good, tmax, -1.0)
    seeds = np.arange(n, dtype=np.uint64) if seeds is None else np.broadcast_to(
        np.asarray(seeds).astype(np.uint64), (n,))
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
