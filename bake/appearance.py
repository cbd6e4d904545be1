"""Appearance on reduced levels: re-unwrap a level with xatlas and bake LOD0's base colour onto it.

Used where decimation cannot keep usable UVs (``uv_problem`` says when) and for the optional
convex-hull far level.  Stages, in order: :func:`unwrap` (xatlas) -> :func:`rasterize_uv` (texel
centres to triangle + barycentrics, numpy) -> :func:`lookup_lod0` (embreex rays along the level's
normal onto LOD0) -> :func:`sample_materials` (LOD0's UVs, textures and factors) -> :func:`dilate`.
The baked texture follows docs/conventions.md: (H, W, 4) uint8 straight alpha, row 0 = top, UV origin
bottom-left.
"""
from __future__ import annotations

import numpy as np

from instlod.bake.mesh import LevelData, MaterialData
from instlod.bake.texels import dilate

#: A level's UVs are unusable when more than this fraction of its surface area lies on triangles whose
#: UV triangle is flipped against LOD0's majority orientation or collapsed to (near) zero area.
UV_BAD_AREA_FRACTION = 0.02


def _area3(positions: np.ndarray, indices: np.ndarray) -> np.ndarray:
    a, b, c = (positions[indices[:, k]].astype(np.float64) for k in range(3))
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def _uv_signed_area(uvs: np.ndarray, indices: np.ndarray) -> np.ndarray:
    a, b, c = (uvs[indices[:, k]].astype(np.float64) for k in range(3))
    return 0.5 * ((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]))


def _uv_orientation_stats(level: LevelData, s0: float, ratio0: float) -> tuple[float, float]:
    """(area fraction with UVs flipped against ``s0``, area fraction with collapsed UVs)."""
    area = _area3(level.positions, level.indices)
    uva = _uv_signed_area(level.uvs, level.indices)
    total = max(area.sum(), 1e-300)
    collapsed = np.abs(uva) < 1e-4 * ratio0 * area  # under 1e-4 of the UV area the chart scale gives
    flipped = ~collapsed & (np.sign(uva) != s0)
    return float(area[flipped].sum() / total), float(area[collapsed].sum() / total)


def uv_problem(level: LevelData, lod0: LevelData) -> float:
    """How much of ``level``'s area has UVs that decimation broke (0 = fine, 1 = all).

    Counts the change in the area fraction whose UV triangles are mirrored (sources mirror charts on
    purpose, so only a change counts) plus the growth of the area whose UV triangles collapsed to nearly
    zero area.  LOD0 against itself scores exactly 0.
    A level without UVs whose LOD0 has them scores 1.
    """
    if lod0.uvs is None:
        return 0.0
    if level.uvs is None:
        return 1.0
    a0 = _area3(lod0.positions, lod0.indices)
    uva0 = _uv_signed_area(lod0.uvs, lod0.indices)
    s0 = 1.0 if np.sum(np.sign(uva0) * a0) >= 0 else -1.0
    ratio0 = np.abs(uva0).sum() / max(a0.sum(), 1e-300)
    f0, c0 = _uv_orientation_stats(lod0, s0, ratio0)
    f1, c1 = _uv_orientation_stats(level, s0, ratio0)
    return min(1.0, abs(f1 - f0) + max(0.0, c1 - c0))


def unwrap(positions: np.ndarray, indices: np.ndarray, *, resolution: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """xatlas charts and packing.  Returns (vertex mapping (k,) uint32 into ``positions``,
    indices (m, 3) uint32, uvs (k, 2) float32 in [0, 1], origin bottom-left)."""
    import xatlas  # noqa: PLC0415

    atlas = xatlas.Atlas()
    atlas.add_mesh(np.ascontiguousarray(positions, np.float32), np.ascontiguousarray(indices, np.uint32))
    pack = xatlas.PackOptions()
    pack.resolution = int(resolution)
    pack.padding = 2
    pack.bilinear = True
    atlas.generate(pack_options=pack)
    vmap, idx, uvs = atlas[0]
    return vmap.astype(np.uint32), idx.reshape(-1, 3).astype(np.uint32), uvs.astype(np.float32)


def rasterize_uv(uvs: np.ndarray, indices: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Which triangle covers each texel centre of a ``size`` x ``size`` texture.

    Texel (row r, col c) has its centre at uv = ((c + 0.5) / size, 1 - (r + 0.5) / size).
    Returns (texel flat index (k,) int64 = r * size + c, triangle (k,) int64, barycentrics (k, 3) f64);
    a texel covered by two triangles (shared edges) appears once.
    """
    tri_uv = uvs[indices].astype(np.float64) * size  # (m, 3, 2) in texel units, x = column, y from bottom
    x = tri_uv[..., 0]
    y = size - tri_uv[..., 1]  # rows from the top
    c0 = np.clip(np.floor(x.min(axis=1) - 0.5), 0, size - 1).astype(np.int64)
    c1 = np.clip(np.ceil(x.max(axis=1) - 0.5), 0, size - 1).astype(np.int64)
    r0 = np.clip(np.floor(y.min(axis=1) - 0.5), 0, size - 1).astype(np.int64)
    r1 = np.clip(np.ceil(y.max(axis=1) - 0.5), 0, size - 1).astype(np.int64)
    w, h = c1 - c0 + 1, r1 - r0 + 1
    counts = w * h
    tri = np.repeat(np.arange(len(indices)), counts)
    start = np.repeat(np.cumsum(counts) - counts, counts)
    local = np.arange(counts.sum()) - start
    col = c0[tri] + local % w[tri]
    row = r0[tri] + local // w[tri]
    px, py = col + 0.5, row + 0.5
    ax, ay = x[tri, 0], y[tri, 0]
    bx, by = x[tri, 1], y[tri, 1]
    cx, cy = x[tri, 2], y[tri, 2]
    det = (by - cy) * (ax - cx) + (cx - bx) * (ay - cy)
    ok = np.abs(det) > 1e-12
    det = np.where(ok, det, 1.0)
    l0 = ((by - cy) * (px - cx) + (cx - bx) * (py - cy)) / det
    l1 = ((cy - ay) * (px - cx) + (ax - cx) * (py - cy)) / det
    l2 = 1 - l0 - l1
    eps = -1e-9
    inside = ok & (l0 >= eps) & (l1 >= eps) & (l2 >= eps)
    flat = (row * size + col)[inside]
    bary = np.stack([l0, l1, l2], axis=1)[inside]
    tri = tri[inside]
    flat, first = np.unique(flat, return_index=True)
    return flat, tri[first], bary[first]


def lookup_lod0(points: np.ndarray, normals: np.ndarray, lod0: LevelData, *, offset: float
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For each point of a reduced level, the LOD0 surface seen along its normal.

    Rays start ``offset`` outside the point and go inward (what a viewer from outside sees); a point with
    no hit within 4 * offset tries the other way.  Returns (hit mask (k,), LOD0 triangle (k,), barycentrics
    (k, 3)).  embreex is float32: positions are rebased on LOD0's centre first.
    """
    from embreex import rtcore_scene as rtcs  # noqa: PLC0415
    from embreex.mesh_construction import TriangleMesh  # noqa: PLC0415

    center = (lod0.positions.min(axis=0).astype(np.float64) + lod0.positions.max(axis=0)) / 2
    scene = rtcs.EmbreeScene()
    TriangleMesh(scene, (lod0.positions - center).astype(np.float32), lod0.indices.astype(np.int32))
    n = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-30)
    hit = np.zeros(len(points), bool)
    prim = np.zeros(len(points), np.int64)
    bary = np.zeros((len(points), 3))
    best = np.full(len(points), np.inf)
    for sign in (1.0, -1.0):
        todo = np.flatnonzero(~hit)
        if not len(todo):
            break
        org = (points[todo] - center + sign * offset * n[todo]).astype(np.float32)
        d = (-sign * n[todo]).astype(np.float32)
        res = scene.run(org, d, output=1)
        t = res["tfar"]
        good = (res["geomID"] >= 0) & (t < 4 * offset) & (t < best[todo])
        k = todo[good]
        hit[k] = True
        best[k] = t[good]
        prim[k] = res["primID"][good]
        u, v = res["u"][good], res["v"][good]
        bary[k] = np.stack([1 - u - v, u, v], axis=1)
    return hit, prim, bary


def sample_materials(lod0: LevelData, materials: list[MaterialData], prim: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """(k, 4) float RGBA in [0, 1] of LOD0 at (triangle, barycentrics): factor x nearest texel."""
    face_mat = lod0.face_materials()[prim]
    out = np.ones((len(prim), 4))
    uv = None
    if lod0.uvs is not None:
        tri_uv = lod0.uvs[lod0.indices[prim]].astype(np.float64)  # (k, 3, 2)
        uv = (tri_uv * bary[:, :, None]).sum(axis=1)
    for m, mat in enumerate(materials):
        sel = face_mat == m
        if not sel.any():
            continue
        col = np.broadcast_to(np.asarray(mat.base_color_factor, np.float64), (int(sel.sum()), 4)).copy()
        if mat.texture is not None and uv is not None:
            h, w = mat.texture.shape[:2]
            u = uv[sel, 0] - np.floor(uv[sel, 0])  # REPEAT wrapping
            v = uv[sel, 1] - np.floor(uv[sel, 1])
            c = np.clip((u * w).astype(np.int64), 0, w - 1)
            r = np.clip(((1 - v) * h).astype(np.int64), 0, h - 1)
            col *= mat.texture[r, c].astype(np.float64) / 255.0
        out[sel] = col
    return out


def bake_level_appearance(level: LevelData, lod0: LevelData, materials: list[MaterialData], *,
                          size: int, offset: float) -> tuple[LevelData, MaterialData]:
    """Re-unwrap ``level`` with xatlas and bake LOD0's base colour into one texture.

    Returns the new level (one group, material index to be set by the caller, ``uv_source`` "xatlas")
    and the baked material.  Positions are those of ``level``; normals are carried through the mapping.
    """
    vmap, idx, uvs = unwrap(level.positions, level.indices, resolution=size)
    pos = level.positions[vmap]
    nrm = level.normals[vmap] if level.normals is not None else None
    flat, tri, bary = rasterize_uv(uvs, idx, size)
    corners = pos[idx[tri]].astype(np.float64)  # (k, 3, 3)
    points = (corners * bary[:, :, None]).sum(axis=1)
    if nrm is not None:
        normals = (nrm[idx[tri]].astype(np.float64) * bary[:, :, None]).sum(axis=1)
    else:
        a, b, c = corners[:, 0], corners[:, 1], corners[:, 2]
        normals = np.cross(b - a, c - a)
    hit, prim, b0 = lookup_lod0(points, normals, lod0, offset=offset)
    rgba = np.zeros((size * size, 4))
    filled = np.zeros(size * size, bool)
    rgba[flat[hit]] = sample_materials(lod0, materials, prim[hit], b0[hit])
    filled[flat[hit]] = True
    vals, _ = dilate(rgba[:, :3].reshape(1, size, size, 3), filled.reshape(1, size, size))
    img = np.concatenate([vals[0], rgba[:, 3].reshape(size, size, 1)], axis=-1)  # alpha stays 0 where unfilled
    tex = np.clip(np.round(img * 255), 0, 255).astype(np.uint8)
    any_alpha = any(m.alpha_mode != "OPAQUE" for m in materials)
    mat = MaterialData(name="baked", base_color_factor=(1.0, 1.0, 1.0, 1.0),
                       alpha_mode="MASK" if any_alpha else "OPAQUE", alpha_cutoff=0.5,
                       double_sided=any(m.double_sided for m in materials), texture=tex)
    new = LevelData(positions=pos.astype(np.float32), indices=idx, normals=nrm, uvs=uvs,
                    groups=[(0, 0, len(idx))], uv_source="xatlas")
    return new, mat


def convex_hull(positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Convex hull of the points: (k, 3) float64 positions, (m, 3) int64 outward CCW faces."""
    from scipy.spatial import ConvexHull  # noqa: PLC0415 (scipy comes with trimesh's bake extra)

    pts = np.asarray(positions, np.float64)
    hull = ConvexHull(pts)
    faces = hull.simplices.astype(np.int64)
    # orient outward: the face normal must point away from the centroid
    centroid = pts[hull.vertices].mean(axis=0)
    a, b, c = pts[faces[:, 0]], pts[faces[:, 1]], pts[faces[:, 2]]
    inward = (np.cross(b - a, c - a) * (a - centroid)).sum(axis=1) < 0
    faces[inward] = faces[inward][:, ::-1]
    used = np.unique(faces)
    remap = np.full(len(pts), -1, np.int64)
    remap[used] = np.arange(len(used))
    return pts[used], remap[faces]
