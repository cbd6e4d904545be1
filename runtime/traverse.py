"""The peeled traversal over embreex: what :func:`instlod.runtime.trace.trace` runs when the compiled
tracer is not in use.

Per batch of rays (scene-relative float64, unit directions):

1. the terrain block, if any, is traced first (its hit bounds everything else);
2. references whose (inflated) box contains the ray origin are traced;
3. the top level is peeled: each ray finds the next reference box it enters before its best hit so
   far (embree with ``tfar = best - cursor``), that reference's block is traced from the entry point,
   and the ray's cursor moves just past the face; a ray is done when no box is entered before its
   best hit;
4. inside a block, a hit on a surface with alpha (a card texel, a MASK or BLEND material) is kept or
   passed through by the one alpha rule (:func:`instlod.runtime.materials.accept`).  A rejected hit
   continues from just behind it, with an offset measured in the block's own small coordinates, so
   it is as robust 1e7 units from the origin as at the origin.

:func:`identify` turns the traversal's state into :class:`~instlod.runtime.hits.RawHits`.
"""
from __future__ import annotations

import numpy as np

from instlod.runtime.embree import ray_box
from instlod.runtime.hits import RawHits
from instlod.runtime.materials import accept_card_hits, accept_mesh_hits, card_xy

_F32_EPS = 2.0 ** -23
#: Alpha layers a ray may pass inside one block, and top-level peeling steps, before it gives up.
MAX_ALPHA_LAYERS = 64
MAX_PEEL_STEPS = 100_000


# ----------------------------------------------------------------------------------------------
# Block tracing with alpha continuation
# ----------------------------------------------------------------------------------------------

def _accept(arr, block, geom, prim, u, v, seeds, inst_key):
    """(k,) bool: keep these hits inside ``block`` (the alpha rule)?  ``inst_key``: the global
    instance ids of deep mesh blocks (chunk blocks know their own members)."""
    if block.kind == "mesh":
        return accept_mesh_hits(block.pack, block.level, prim, u, v, seeds, inst_key)
    keep = np.ones(prim.size, bool)
    for gi in np.unique(geom):
        sel = np.flatnonzero(geom == gi)
        cg = block.geoms[gi]
        g = arr.groups[cg.group]
        member = prim[sel] // cg.tris_per
        inst = g.first + cg.members[member]
        if cg.level == g.imposter_level:
            imp = g.pack.imposter
            views = cg.card_view[member].astype(np.int64)
            x, y = card_xy(imp, views, prim[sel] % 2, u[sel], v[sel])
            keep[sel] = accept_card_hits(imp, views, x, y, seeds[sel], inst)
        else:
            keep[sel] = accept_mesh_hits(g.pack, cg.level, prim[sel] % cg.tris_per, u[sel], v[sel], seeds[sel], inst)
    return keep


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
        acc = _accept(arr, block, g_, p_, u_, v_, seeds[idx], inst_key[idx])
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


def _concat_states(sts):
    st = _State(0, np.zeros(0))
    for name in _State.FIELDS:
        setattr(st, name, np.concatenate([getattr(x, name) for x in sts]))
    return st




def identify(arr, st: _State) -> RawHits:
    """What each ray of the traversal state ``st`` hit, as :class:`RawHits`."""
    n = st.t.shape[0]
    raw = RawHits.misses(n)
    hit = st.kind != -1
    raw.t = np.where(hit, st.t, np.inf)
    terrain = st.kind == 2
    raw.terrain = terrain
    raw.tri[terrain] = st.prim[terrain]
    raw.ng[hit] = st.ng[hit]
    raw.u[hit] = st.u[hit]
    raw.v[hit] = st.v[hit]
    top = arr.tops[1]
    inst_hit = np.flatnonzero((st.kind == 0) | (st.kind == 1))
    if inst_hit.size == 0:
        return raw
    blocks = st.block[inst_hit]
    refs = st.ref[inst_hit]
    g_of = np.full(inst_hit.size, -1, np.int64)
    i_of = np.full(inst_hit.size, -1, np.int64)
    l_of = np.full(inst_hit.size, -1, np.int64)
    t_of = np.full(inst_hit.size, -1, np.int64)
    view_of = np.full(inst_hit.size, -1, np.int64)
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
    raw.group[inst_hit] = g_of
    raw.inst[inst_hit] = i_of
    raw.level[inst_hit] = l_of
    raw.tri[inst_hit] = t_of
    raw.ng_object[inst_hit] = kinds == 1
    cards = np.flatnonzero(view_of >= 0)
    if cards.size:
        rays = inst_hit[cards]
        for gi in np.unique(g_of[cards]):
            s = cards[g_of[cards] == gi]
            imp = arr.groups[int(gi)].pack.imposter
            x, y = card_xy(imp, view_of[s], t_of[s], st.u[inst_hit[s]], st.v[inst_hit[s]])
            raw.u[inst_hit[s]] = x
            raw.v[inst_hit[s]] = y
        raw.view[rays] = view_of[cards]
        raw.tri[rays] = 0
    return raw
