"""Cleaning a loaded mesh, one material group at a time (pure numpy): merge duplicate vertices, drop
degenerate and duplicate faces and unreferenced vertices, split vertices where attributes differ
(the loader's last stage, :mod:`instlod.bake.load`)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from instlod.bake.mesh import LevelData


@dataclass
class _Piece:
    """One flattened primitive: positions (n,3) f64, faces (f,3) int64, optional (n,3) normals and
    (n,2) uvs, and its material index."""

    positions: np.ndarray
    faces: np.ndarray
    normals: np.ndarray | None
    uvs: np.ndarray | None
    material: int


# ----------------------------------------------------------------------------------------------
# Cleaning (pure numpy; one material group at a time)
# ----------------------------------------------------------------------------------------------

@dataclass
class Group:
    """A cleaned material group, in the form the decimator wants.

    positions : (k, 3) float64 unique positions (duplicates merged exactly).
    faces : (f, 3) int64 into positions.
    wedge_uvs : (f, 3, 2) float64 or None, per face corner.
    wedge_normals : (f, 3, 3) float64 or None, per face corner.
    """

    material: int
    positions: np.ndarray
    faces: np.ndarray
    wedge_uvs: np.ndarray | None
    wedge_normals: np.ndarray | None


def clean_group(material: int, pieces: list[_Piece], stats: dict) -> Group | None:
    """Merge duplicate vertices; drop degenerate faces, duplicate faces, unreferenced vertices."""
    offs = np.cumsum([0] + [len(p.positions) for p in pieces])
    pos = np.concatenate([p.positions for p in pieces])
    faces = np.concatenate([p.faces + o for p, o in zip(pieces, offs[:-1])])
    has_uv = all(p.uvs is not None for p in pieces)
    has_n = all(p.normals is not None for p in pieces)
    wuv = np.concatenate([p.uvs for p in pieces])[faces] if has_uv else None
    wn = np.concatenate([p.normals for p in pieces])[faces] if has_n else None

    uniq, inverse = np.unique(pos, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    stats["merged_vertices"] = stats.get("merged_vertices", 0) + int(len(pos) - len(uniq))
    f = inverse[faces]

    # degenerate: a repeated corner, or zero area
    rep = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])
    a, b, c = uniq[f[:, 0]], uniq[f[:, 1]], uniq[f[:, 2]]
    area2 = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    scale = max(float(np.ptp(uniq, axis=0).max()) if len(uniq) else 0.0, 1e-300)
    zero = area2 <= (scale * 1e-10) ** 2
    degenerate = rep | zero
    stats["degenerate_faces"] = stats.get("degenerate_faces", 0) + int(degenerate.sum())

    # duplicates: same corners in the same cyclic order (opposite winding is a back face, kept)
    roll = np.argmin(f, axis=1)
    idx = (roll[:, None] + np.arange(3)[None, :]) % 3
    canon = np.take_along_axis(f, idx, axis=1)
    keep = ~degenerate
    order = np.flatnonzero(keep)
    _, first = np.unique(canon[order], axis=0, return_index=True)
    dup_keep = np.zeros(len(f), bool)
    dup_keep[order[np.sort(first)]] = True
    stats["duplicate_faces"] = stats.get("duplicate_faces", 0) + int(keep.sum() - dup_keep.sum())
    keep = dup_keep
    if not keep.any():
        return None
    f = f[keep]
    wuv = None if wuv is None else wuv[keep]
    wn = None if wn is None else wn[keep]

    used = np.zeros(len(uniq), bool)
    used[f.reshape(-1)] = True
    stats["unreferenced_vertices"] = stats.get("unreferenced_vertices", 0) + int((~used).sum())
    remap = np.cumsum(used) - 1
    return Group(material, uniq[used], remap[f], wuv, wn)


def wedges_to_level_arrays(positions: np.ndarray, faces: np.ndarray, wedge_uvs: np.ndarray | None,
                           wedge_normals: np.ndarray | None) -> tuple[np.ndarray, np.ndarray,
                                                                        np.ndarray | None, np.ndarray | None]:
    """Split vertices where wedge attributes differ: returns (positions f32, indices u32, normals, uvs).

    Wedges are equal when their position index and float32 attributes are bit-equal (-0.0 folded onto
    +0.0); they are compared as uint64 words sorted with ``np.lexsort`` (5x faster than
    ``np.unique(axis=0)`` on float rows).  Vertices are ordered by first use in ``faces``.
    """
    nf = len(faces)
    cols = 1 + (2 if wedge_uvs is not None else 0) + (3 if wedge_normals is not None else 0)
    key = np.zeros((nf * 3, cols + (cols % 2)), np.float32)  # whole uint64 words
    key[:, 0] = faces.reshape(-1).astype(np.uint32).view(np.float32)
    c = 1
    if wedge_uvs is not None:
        key[:, c:c + 2] = wedge_uvs.reshape(-1, 2).astype(np.float32) + np.float32(0.0)
        c += 2
    if wedge_normals is not None:
        key[:, c:c + 3] = wedge_normals.reshape(-1, 3).astype(np.float32) + np.float32(0.0)
    words = key.view(np.uint64)
    order = np.lexsort(words.T[::-1])
    ws = words[order]
    new = np.ones(len(order), bool)
    new[1:] = (ws[1:] != ws[:-1]).any(axis=1)
    gid = np.cumsum(new) - 1
    inverse = np.empty_like(gid)
    inverse[order] = gid
    first = order[new]  # lexsort is stable: the first wedge of each class
    o = np.argsort(first, kind="stable")
    rank = np.empty_like(o)
    rank[o] = np.arange(len(o))
    src_wedge = first[o]
    pos = positions[faces.reshape(-1)[src_wedge]].astype(np.float32)
    uvs = None if wedge_uvs is None else wedge_uvs.reshape(-1, 2)[src_wedge].astype(np.float32)
    normals = None if wedge_normals is None else wedge_normals.reshape(-1, 3)[src_wedge].astype(np.float32)
    return pos, rank[inverse].reshape(nf, 3).astype(np.uint32), normals, uvs


def smooth_wedge_normals(positions: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(f, 3, 3) area-weighted vertex normals per face corner (for levels without usable normals)."""
    a, b, c = positions[faces[:, 0]], positions[faces[:, 1]], positions[faces[:, 2]]
    fn = np.cross(b - a, c - a)  # length = 2 * area: area weighting
    idx = faces.reshape(-1)
    w = np.repeat(fn, 3, axis=0)
    vn = np.stack([np.bincount(idx, weights=w[:, k], minlength=len(positions)) for k in range(3)], axis=1)
    ln = np.linalg.norm(vn, axis=1, keepdims=True)
    vn = np.divide(vn, ln, out=np.zeros_like(vn), where=ln > 0)
    # a vertex whose faces cancel out (a double-sided card's two sides) gets its face normal
    wn = vn[faces]
    fnn = fn / np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)
    flat = np.linalg.norm(wn, axis=2) < 0.5
    wn[flat] = np.broadcast_to(fnn[:, None, :], wn.shape)[flat]
    return wn


def groups_to_level(groups: list[Group], uv_source: str) -> LevelData:
    """Concatenate cleaned groups into a LevelData (groups in material order)."""
    pos_l, idx_l, n_l, uv_l, spans = [], [], [], [], []
    any_uv = any(g.wedge_uvs is not None for g in groups)
    offset_v = offset_t = 0
    for g in groups:
        wn = g.wedge_normals if g.wedge_normals is not None else smooth_wedge_normals(g.positions, g.faces)
        wuv = g.wedge_uvs
        if any_uv and wuv is None:
            wuv = np.zeros((len(g.faces), 3, 2))
        p, i, n, uv = wedges_to_level_arrays(g.positions, g.faces, wuv, wn)
        pos_l.append(p)
        idx_l.append(i + np.uint32(offset_v))
        n_l.append(n)
        if any_uv:
            uv_l.append(uv)
        spans.append((g.material, offset_t, len(i)))
        offset_v += len(p)
        offset_t += len(i)
    return LevelData(positions=np.concatenate(pos_l), indices=np.concatenate(idx_l),
                     normals=np.concatenate(n_l), uvs=np.concatenate(uv_l) if any_uv else None,
                     groups=spans, uv_source=uv_source if any_uv else "none")
