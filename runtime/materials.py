"""Materials at a hit: base colour and alpha lookups (cached per pack), imposter texels, and the one
alpha rule every tracer applies (the peeled traversal, the compiled tracer, the peers).

The alpha rule (:func:`accept`), for a hit of ray seed ``s`` on triangle ``p`` of instance ``i``:

* OPAQUE materials keep every hit (their alpha is ignored, as glTF says);
* MASK keeps a hit whose alpha (base-colour factor x texture, nearest texel) is ``>= alpha_cutoff``
  (glTF: "rendered fully opaque ... if the alpha value is greater than or equal to the cutoff");
* BLEND and imposter cards keep a hit when ``hash_uniform(s, i, p) < alpha``: stochastic coverage, so
  ``k`` samples of a texel of alpha ``a`` see it about ``a k`` times.  A card's ``p`` is
  :data:`CARD_KEY`.

A rejected hit lets the ray continue behind it.
"""
from __future__ import annotations

import weakref

import numpy as np

from instlod.runtime.hashes import hash_uniform

#: The coverage hash's triangle key of an imposter card hit.
CARD_KEY = 0x5EED
#: Alpha modes as stored per material in the lookups (and handed to the compiled tracer).
ALPHA_CODES = {"OPAQUE": 0, "MASK": 1, "BLEND": 2}

SRGB_TO_LINEAR = np.where(np.arange(256) / 255.0 <= 0.04045, np.arange(256) / 255.0 / 12.92,
                           ((np.arange(256) / 255.0 + 0.055) / 1.055) ** 2.4).astype(np.float32)


class PackLook:
    """Per-pack lookups for shading: material tables, per-level face materials."""

    def __init__(self, pack):
        self.pack = pack
        mats = pack.materials
        self.factor = np.array([m.base_color_factor for m in mats], dtype=np.float32).reshape(-1, 4)
        self.mode = np.array([ALPHA_CODES[m.alpha_mode] for m in mats], dtype=np.int8)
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
            rgb = SRGB_TO_LINEAR[t[:, :3]]
            a = t[:, 3].astype(np.float32) / 255.0
            out[sel, :3] *= rgb
            out[sel, 3] *= a
        return out


_LOOKS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def pack_look(pack) -> PackLook:
    lk = _LOOKS.get(pack)
    if lk is None:
        lk = PackLook(pack)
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
    return SRGB_TO_LINEAR[alb[:, :3]], alpha, imp.normal[views, row, col]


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
# The alpha rule
# ----------------------------------------------------------------------------------------------

def accept(mode: np.ndarray, alpha: np.ndarray, cutoff: np.ndarray, seeds: np.ndarray, instance: np.ndarray,
           prim: np.ndarray) -> np.ndarray:
    """(k,) bool: keep these hits?  ``mode`` (k,) alpha codes (:data:`ALPHA_CODES`), ``alpha`` (k,)
    float32 in [0, 1], ``cutoff`` (k,) MASK cutoffs, ``seeds`` (k,) the rays' seeds, ``instance`` (k,)
    global instance ids, ``prim`` (k,) triangle indices (or :data:`CARD_KEY`)."""
    mode = np.asarray(mode)
    keep = np.ones(mode.shape, bool)
    mask = mode == 1
    keep[mask] = np.asarray(alpha)[mask] >= np.asarray(cutoff)[mask]
    blend = mode == 2
    if blend.any():
        u = hash_uniform(np.asarray(seeds)[blend], np.asarray(instance)[blend], np.asarray(prim)[blend])
        keep[blend] = u < np.asarray(alpha)[blend]
    return keep


def accept_mesh_hits(pack, level: int, tri: np.ndarray, u: np.ndarray, v: np.ndarray, seeds: np.ndarray,
                     instance: np.ndarray) -> np.ndarray:
    """(k,) bool: the alpha rule for hits on triangles ``tri`` (k,) of ``pack``'s mesh ``level`` at
    barycentrics ``u``, ``v`` (k,) (of vertices 1 and 2), rays ``seeds`` (k,), instances ``instance``
    (k,) global ids."""
    keep = np.ones(np.shape(tri), bool)
    look = pack_look(pack)
    if not look.alpha_test.any() or keep.size == 0:
        return keep
    mat = look.face_materials(level)[tri]
    sel = np.flatnonzero(look.alpha_test[mat])
    if sel.size == 0:
        return keep
    uv = look.uvs_at(level, tri[sel], u[sel], v[sel])
    alpha = look.texel(mat[sel], uv)[:, 3]
    keep[sel] = accept(look.mode[mat[sel]], alpha, look.cutoff[mat[sel]], np.asarray(seeds)[sel],
                       np.asarray(instance)[sel], np.asarray(tri)[sel])
    return keep


def accept_card_hits(imp, views: np.ndarray, x: np.ndarray, y: np.ndarray, seeds: np.ndarray,
                     instance: np.ndarray) -> np.ndarray:
    """(k,) bool: the alpha rule for hits on imposter cards of views ``views`` (k,) at tile
    coordinates ``x``, ``y`` (k,) (in [-1, 1]; alpha 0 outside the tile)."""
    _, alpha, _ = card_texels_xy(imp, views, x, y)
    k = np.shape(alpha)[0]
    return accept(np.full(k, 2, np.int8), alpha, np.zeros(k, np.float32), seeds, instance,
                  np.full(k, CARD_KEY, np.int64))
