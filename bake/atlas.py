"""Bake the imposter atlas: orthographic views of LOD0 (albedo, normal, depth), dilated, packed.

The view convention, encodings and layout are documented in ``docs/imposters.md`` and implemented
for the reader in :mod:`instlod.runtime.imposter` (whose functions this module uses, so that baker and
reader cannot disagree).  Stages, called in order by :func:`bake_imposter`:

1. :func:`frame` -- the orthographic half-extent that holds the bounding sphere plus a margin;
2. :func:`render_views` -- three pyrender passes per view through :mod:`instlod.bake.offscreen`, at
   :data:`SUPERSAMPLE` x the tile's resolution: albedo and normal with 4x MSAA (premultiplied RGBA),
   box-filtered down (alpha = the texel's covered fraction), depth the nearest of the texel's
   sub-texel centres;
3. :func:`straighten` -- premultiplied -> straight colour and unit normals, eye depth -> depth from
   the centre plane (+inf where alpha == 0);
4. :func:`dilate` -- push colour and normals into transparent texels (4 exact rings, then
   pull-push), per tile;
5. :func:`to_atlas` -- the tiles (16, or 64 in the dense layout) -> one image per channel;
   :func:`alpha_bounds` per view.

Runs in the calling thread and process; OSMesa is not thread-safe, so parallel bakes use processes.
Deterministic: the same input gives byte-identical arrays.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from instlod.bake.mesh import LevelData, MaterialData
from instlod.bake.texels import dilate
from instlod.runtime.imposter import IMPOSTER_VERSION, MARGIN_TEXELS, view_directions

#: Elevations of the two view rings, degrees above the horizon: 10 serves ground-level cameras
#: (which see a distant object from -5 to +20 degrees), 45 serves elevated ones (30 to 60+).
ELEVATIONS_DEG = (10.0, 45.0)
#: Eight azimuths every 45 degrees, offset 22.5 so no view looks along a symmetry plane of a
#: four-fold object (a lattice mast's legs would hide each other).
AZIMUTHS_DEG = tuple(22.5 + 45.0 * k for k in range(8))

#: The dense layout (``instlod bake --imposter-layout dense``): 4 elevations x 16 azimuths = 64 views,
#: the compiled tracer's limit.  5 and 20 degrees split the ground-level range (-5 to +20) the default's
#: 10-degree ring serves alone; 40 serves elevated cameras (30 to 55); 70 the steep ones (60 degrees
#: down and more), which the default sees only through its 45-degree ring and its opposite views.
DENSE_ELEVATIONS_DEG = (5.0, 20.0, 40.0, 70.0)
#: Sixteen azimuths every 22.5 degrees, offset 11.25 (half a step, as the default's 22.5 is half of 45):
#: no view on a symmetry plane of a four-fold (or eight-fold) object.
DENSE_AZIMUTHS_DEG = tuple(11.25 + 22.5 * k for k in range(16))

#: Imposter layouts by name: (elevations, azimuths), degrees.  "default" is the design's 8 x 2.
LAYOUTS = {"default": (ELEVATIONS_DEG, AZIMUTHS_DEG), "dense": (DENSE_ELEVATIONS_DEG, DENSE_AZIMUTHS_DEG)}
#: Most bytes of one atlas blob the bake writes: the reader's default ``blob_bytes`` limit
#: (``instlod.runtime.limits``), so every pack the bake writes opens without ``--limit``.
MAX_ATLAS_BYTES = 256 << 20

BLOB_NAMES = {"albedo": "imposter/albedo", "normal": "imposter/normal", "depth": "imposter/depth"}


# ----------------------------------------------------------------------------------------------
# Stages
# ----------------------------------------------------------------------------------------------

def frame(positions: np.ndarray, center: np.ndarray, radius: float, tile: int) -> tuple[float, float]:
    """(sphere radius actually used, orthographic half-extent), object units.

    The sphere is centred on ``center`` with radius ``max(radius, farthest vertex)`` (so a loose
    ``radius`` never clips the silhouette); the half-extent adds :data:`MARGIN_TEXELS` texels.
    """
    d = np.asarray(positions, dtype=np.float64) - center
    far = float(np.sqrt((d * d).sum(axis=1).max())) if len(d) else 0.0
    sphere = max(float(radius), far)
    if not sphere > 0:
        sphere = 1.0  # a single point: any window shows it
    return sphere, sphere * tile / (tile - 2 * MARGIN_TEXELS)


#: Sub-texels a side the colour and normal passes render per texel (then box-filtered): with the
#: renderer's 4x MSAA, 64 samples a texel, so a texel's alpha is the fraction of it the surface covers
#: (struts thinner than a texel included) rather than a 4-sample guess.  The depth pass takes the
#: nearest of the texel's sub-texel centres.
SUPERSAMPLE = 4
#: ... but no render larger than this many pixels a side (big tiles are fine-grained already).
MAX_RENDER_PX = 2048


def supersampling(tile: int) -> int:
    """Sub-texels a side for a tile of ``tile`` texels: :data:`SUPERSAMPLE`, or 1 for big tiles."""
    return SUPERSAMPLE if tile * SUPERSAMPLE <= MAX_RENDER_PX else 1


def _box(a: np.ndarray, s: int) -> np.ndarray:
    """(sT, sT, C) uint8 -> (T, T, C) uint8: the mean of each s x s block, rounded."""
    if s == 1:
        return a
    t = a.shape[0] // s
    m = a.reshape(t, s, t, s, a.shape[-1]).astype(np.float32).mean(axis=(1, 3))
    return np.round(m).astype(np.uint8)


def render_views(lod0: LevelData, materials: Sequence[MaterialData], views: np.ndarray, *,
                 center: np.ndarray, sphere: float, half_extent: float, tile: int,
                 step: Callable[[int, int], None] | None = None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Render every view.  Returns premultiplied albedo (V, T, T, 4) uint8 and premultiplied encoded
    normals (V, T, T, 4) uint8 (rendered :func:`supersampling` x larger with 4x MSAA, box-filtered: the
    alpha is the texel's covered fraction), and the depth from the centre plane along f of the nearest
    surface at the texel's sub-texel centres (V, T, T) float64 (+inf where none sees anything).  ``step(done, total)`` is called
    before each view (for a progress bar)."""
    from instlod.bake import offscreen  # noqa: PLC0415 (pyrender/OpenGL: imported only when baking)

    distance = 3.0 * sphere
    znear, zfar = distance - 2.0 * sphere, distance + 2.0 * sphere
    n = len(views)
    ss = supersampling(tile)
    albedo = np.empty((n, tile, tile, 4), np.uint8)
    normal = np.empty((n, tile, tile, 4), np.uint8)
    depth = np.empty((n, tile, tile), np.float64)
    with offscreen.Renderer(tile * ss, tile * ss) as r:
        scene = offscreen.build_scene(lod0, materials, origin=center)
        for k, v in enumerate(views):
            if step is not None:
                step(k, n)
            pose = offscreen.camera_pose(v, distance)
            kw = dict(half_width=half_extent, half_height=half_extent, znear=znear, zfar=zfar)
            a, _ = r.render_ortho(scene, pose, mode=offscreen.MODE_ALBEDO, **kw)
            albedo[k] = _box(a, ss)
            nm, _ = r.render_ortho(scene, pose, mode=offscreen.MODE_NORMAL, **kw)
            normal[k] = _box(nm, ss)
            _, eye = r.render_ortho(scene, pose, mode=offscreen.MODE_ALBEDO, multisample=False, **kw)
            # The nearest surface anywhere in the texel (its ss x ss sub-texel centres): a strut
            # thinner than a texel has a depth wherever it has alpha (the relief intersection needs it).
            depth[k] = eye.reshape(tile, ss, tile, ss).min(axis=(1, 3)) - distance
    return albedo, normal, depth


def straighten(albedo_pm: np.ndarray, normal_pm: np.ndarray, depth: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Premultiplied passes -> (straight colour (V,T,T,3) float32 in [0,1], alpha (V,T,T) uint8,
    unit normals (V,T,T,3) float32 (0 where alpha == 0), depth (V,T,T) float64).

    Depth is +inf where alpha == 0.  Where alpha > 0 but the texel centre missed the surface (an
    antialiased edge texel), depth takes the smallest (nearest the camera) depth of its 8 neighbours.
    """
    a = albedo_pm[..., 3]
    af = a.astype(np.float32)[..., None]
    has = af > 0
    color = np.divide(albedo_pm[..., :3].astype(np.float32), af, out=np.zeros(af.shape[:-1] + (3,), np.float32),
                      where=has)
    color = np.clip(color, 0.0, 1.0)
    na = normal_pm[..., 3].astype(np.float32)[..., None]
    enc = np.divide(normal_pm[..., :3].astype(np.float32), na, out=np.zeros(na.shape[:-1] + (3,), np.float32),
                    where=na > 0)
    n = enc * np.float32(2.0) - np.float32(1.0)
    ln = np.linalg.norm(n, axis=-1, keepdims=True)
    n = np.divide(n, ln, out=np.zeros_like(n), where=(ln > 1e-6) & has)
    depth = np.where(a > 0, depth, np.inf)
    for _ in range(4):  # MSAA edges: a texel's covered samples are never far from a depth sample
        missing = (a > 0) & ~np.isfinite(depth)
        if not missing.any():
            break
        depth = np.where(missing, _neighbour_min(depth), depth)
    depth = np.where((a > 0) & ~np.isfinite(depth), 0.0, depth)  # isolated specks: the centre plane
    return color, a.copy(), n, depth


def _neighbour_min(d: np.ndarray) -> np.ndarray:
    """Minimum over the 8 neighbours within each tile (V, T, T) (borders padded with +inf)."""
    t = d.shape[1]
    p = np.pad(d, ((0, 0), (1, 1), (1, 1)), constant_values=np.inf)
    out = np.full_like(d, np.inf)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if dy or dx:
                np.minimum(out, p[:, 1 + dy:1 + dy + t, 1 + dx:1 + dx + t], out=out)
    return out


def encode(color: np.ndarray, alpha: np.ndarray, normals: np.ndarray, views: np.ndarray
           ) -> tuple[np.ndarray, np.ndarray]:
    """Dilate and quantise: albedo (V,T,T,4) uint8 straight alpha, normals (V,T,T,3) uint8 n*0.5+0.5.

    A view with nothing in it gets colour 0 and the normal +v (facing its camera)."""
    filled = alpha > 0
    vals, done = dilate(np.concatenate([color, normals], axis=-1), filled)
    rgb = np.where(done[..., None], vals[..., :3], 0.0)
    n = vals[..., 3:]
    ln = np.linalg.norm(n, axis=-1, keepdims=True)
    fallback = np.broadcast_to(views[:, None, None, :], n.shape)
    ok = (ln > 1e-3) & done[..., None]
    n = np.where(ok, np.divide(n, ln, out=np.zeros_like(n), where=ok), fallback)
    albedo = np.empty(alpha.shape + (4,), np.uint8)
    albedo[..., :3] = np.round(rgb * 255.0).astype(np.uint8)
    albedo[..., 3] = alpha
    normal = np.round((n * 0.5 + 0.5) * 255.0).clip(0, 255).astype(np.uint8)
    return albedo, normal


def to_atlas(tiles: np.ndarray, rows: int, cols: int) -> np.ndarray:
    """(rows * cols, T, T, ...) -> (rows T, cols T, ...): tile k at tile row k // cols, column k % cols."""
    t = tiles.shape[1]
    rest = tiles.shape[3:]
    return np.ascontiguousarray(tiles.reshape(rows, cols, t, t, *rest).swapaxes(1, 2)
                                .reshape(rows * t, cols * t, *rest))


def area_weights(n_dst: int, he_dst: float, n_src: int, he_src: float) -> np.ndarray:
    """(n_dst, n_src) float64: the fraction of each destination texel (a tile of ``n_dst`` texels over
    [-he_dst, he_dst]) that each source texel (``n_src`` over [-he_src, he_src], the same centre)
    covers.  Rows and columns share it (both windows are centred; rows run top-down in both)."""
    e_dst = np.linspace(-he_dst, he_dst, n_dst + 1)
    e_src = np.linspace(-he_src, he_src, n_src + 1)
    lo = np.maximum(e_dst[:-1, None], e_src[None, :-1])
    hi = np.minimum(e_dst[1:, None], e_src[None, 1:])
    return np.clip(hi - lo, 0.0, None) / (e_dst[1] - e_dst[0])


def resample(albedo_pm: np.ndarray, normal_pm: np.ndarray, depth: np.ndarray, he_src: float, tile: int,
             he_dst: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Passes rendered as (V, S, S) tiles over [-he_src, he_src] -> (V, tile, tile) over
    [-he_dst, he_dst] (the same centre): premultiplied albedo and normals area-weighted (each
    destination texel is the resolve of every MSAA sample of the source texels it covers, so the
    atlas's total alpha, the object's coverage, is the source's), depth the nearest finite depth of the
    source texels it overlaps (+inf if none)."""
    w = area_weights(tile, he_dst, albedo_pm.shape[1], he_src).astype(np.float32)

    def area(a):
        out = np.einsum("js,vstc,kt->vjkc", w, a.astype(np.float32), w, optimize=True)
        return np.clip(np.round(out), 0, 255).astype(np.uint8)

    d = np.full((depth.shape[0], tile, tile), np.inf)
    rows = [np.flatnonzero(w[j] > 0) for j in range(tile)]
    for j in range(tile):
        band = depth[:, rows[j]].min(axis=1, initial=np.inf)  # (V, S): nearest over the source rows of row j
        for k in range(tile):
            d[:, j, k] = band[:, rows[k]].min(axis=1, initial=np.inf)
    return area(albedo_pm), area(normal_pm), d


def alpha_bounds(alpha: np.ndarray) -> np.ndarray:
    """(V, 4) int32 [row0, col0, row1, col1) tight boxes of alpha > 0 per tile; zeros when empty."""
    out = np.zeros((alpha.shape[0], 4), np.int32)
    for k, a in enumerate(alpha > 0):
        rows, cols = np.flatnonzero(a.any(axis=1)), np.flatnonzero(a.any(axis=0))
        if rows.size:
            out[k] = rows[0], cols[0], rows[-1] + 1, cols[-1] + 1
    return out


# ----------------------------------------------------------------------------------------------
# The driver
# ----------------------------------------------------------------------------------------------

def bake_imposter(lod0: LevelData, materials: list[MaterialData], *, center: np.ndarray, radius: float,
                  tile: int = 128, step: Callable[[int, int], None] | None = None, render_tile: int | None = None,
                  layout: str = "default") -> tuple[dict, dict[str, np.ndarray], dict[str, bool]]:
    """Bake the imposter of ``lod0``: 2 elevations x 8 azimuths (``layout="dense"``: 4 x 16),
    orthographic, three channels.

    Parameters
    ----------
    lod0 : the full-detail level (object space, +Y up, object units).
    materials : its materials (``lod0.groups`` index them); alpha modes are honoured.
    center : (3,) float64 object-space centre of the bounding sphere (the pack's ``bounds.center``).
    radius : bounding-sphere radius, object units; enlarged to the farthest vertex if that is farther.
    tile : texels on a side of each view, 8 to 4096 (default 128).
    step : called as ``step(views done, views)`` while the views render (for a progress bar).
    render_tile : render the views as tiles of this many texels (with that tile's own window) and
        area-resample them to ``tile`` (:func:`resample`): the small atlas then holds the coverage of
        the large one (a lattice's sub-texel struts alias differently at each tile size: at 4 samples a
        texel its total alpha moves by several per cent between sizes).  Scene-aware bakes render at
        the full bake's tile and resample to the plan's (``docs/imposters.md``).  None: ``tile``.
    layout : a key of :data:`LAYOUTS`: ``"default"`` (10 and 45 degrees x 8 azimuths, 16 views) or
        ``"dense"`` (5, 20, 40 and 70 degrees x 16 azimuths, 64 views; tiles of at most 1024 texels, so
        that an atlas stays within :data:`MAX_ATLAS_BYTES`).

    Returns
    -------
    (entry, arrays, compress): ``entry`` is JSON-serialisable and goes verbatim into
    ``manifest["imposter"]``; ``arrays`` maps the blob names in ``entry["blobs"]`` to the atlases;
    ``compress`` marks them all for zlib.  See docs/imposters.md.
    """
    if type(tile) is not int or not 8 <= tile <= 4096:
        raise ValueError(f"tile must be an integer in [8, 4096], not {tile!r}")
    center = np.asarray(center, dtype=np.float64).reshape(-1)
    if center.shape != (3,) or not np.isfinite(center).all():
        raise ValueError(f"center must be 3 finite numbers, not {center!r}")
    if not (np.isfinite(radius) and radius >= 0):
        raise ValueError(f"radius must be a finite number >= 0, not {radius!r}")
    if lod0.triangles == 0:
        raise ValueError("lod0 has no triangles: nothing to bake an imposter of")

    render_tile = tile if render_tile is None else render_tile
    if type(render_tile) is not int or not 8 <= render_tile <= 4096:
        raise ValueError(f"render_tile must be an integer in [8, 4096], not {render_tile!r}")
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {', '.join(LAYOUTS)}, not {layout!r}")
    elevations, azimuths = LAYOUTS[layout]
    if len(elevations) * len(azimuths) * tile * tile * 4 > MAX_ATLAS_BYTES:
        raise ValueError(f"a {layout} atlas of {tile}-texel tiles would exceed {MAX_ATLAS_BYTES >> 20} MiB a blob")
    views = view_directions(elevations, azimuths)
    sphere, half_extent = frame(lod0.positions, center, radius, tile)
    _, he_render = frame(lod0.positions, center, radius, render_tile)
    albedo_pm, normal_pm, eye_depth = render_views(lod0, materials, views, center=center, sphere=sphere,
                                                   half_extent=he_render, tile=render_tile, step=step)
    if render_tile != tile:
        albedo_pm, normal_pm, eye_depth = resample(albedo_pm, normal_pm, eye_depth, he_render, tile, half_extent)
    albedo = np.empty((len(views), tile, tile, 4), np.uint8)
    normal = np.empty((len(views), tile, tile, 3), np.uint8)
    depth = np.empty((len(views), tile, tile), np.float32)
    for k in range(len(views)):  # one view at a time: arrays that fit in cache, small peak memory
        one = slice(k, k + 1)
        color, alpha, normals, depth[one] = straighten(albedo_pm[one], normal_pm[one], eye_depth[one])
        albedo[one], normal[one] = encode(color, alpha, normals, views[one])
    alpha = albedo[..., 3]
    rows, cols = len(elevations), len(azimuths)
    arrays = {BLOB_NAMES["albedo"]: to_atlas(albedo, rows, cols),
              BLOB_NAMES["normal"]: to_atlas(normal, rows, cols),
              BLOB_NAMES["depth"]: to_atlas(depth, rows, cols)}
    entry: dict[str, Any] = {
        "version": IMPOSTER_VERSION,
        "tile": tile,
        "elevations_deg": [float(e) for e in elevations],
        "azimuths_deg": [float(a) for a in azimuths],
        "center": [float(c) for c in center],
        "half_extent": float(half_extent),
        "sphere_radius": float(sphere),
        "margin_texels": MARGIN_TEXELS,
        **({} if render_tile == tile else {"rendered_tile": render_tile}),
        "layout": {"rows": rows, "cols": cols, "order": "view = elevation_index * cols + azimuth_index"},
        "albedo_encoding": "rgba8 srgb straight_alpha",
        "normal_encoding": "rgb8 object_space n*0.5+0.5",
        "depth_reference": "center_plane",
        "alpha_bounds": alpha_bounds(alpha).tolist(),
        "blobs": dict(BLOB_NAMES),
    }
    return entry, arrays, {name: True for name in arrays}


# ----------------------------------------------------------------------------------------------
# What each level covers
# ----------------------------------------------------------------------------------------------

#: Texels a side of the views :func:`projected_areas` renders (an unbiased area estimate: the covered
#: fraction of 4 MSAA samples a texel, summed; thin struts included).
AREA_TILE = 96


def projected_areas(levels: Sequence[tuple[LevelData, Sequence[MaterialData]]], *, center: np.ndarray,
                    radius: float, tile: int = AREA_TILE) -> np.ndarray:
    """(L, V) float64: the area each level covers in each of the 16 imposter views of the default
    layout, object units squared (orthographic: the area of its silhouette, alpha cut-outs and blending
    honoured).  Always the default layout's views, whatever layout the atlas is baked in: a level's
    ``coverage_loss`` (and so LOD selection) does not depend on the imposter layout.

    The difference to LOD0's is what a level loses (or adds) on screen where its Hausdorff error does
    not show it: thin parts collapsed onto a line keep their distance to LOD0 small and lose their area.
    """
    from instlod.bake import offscreen  # noqa: PLC0415 (pyrender/OpenGL)

    views = view_directions(ELEVATIONS_DEG, AZIMUTHS_DEG)
    center = np.asarray(center, dtype=np.float64)
    sphere, half_extent = frame(levels[0][0].positions, center, radius, tile)
    distance = 3.0 * sphere
    kw = dict(half_width=half_extent, half_height=half_extent, znear=distance - 2.0 * sphere,
              zfar=distance + 2.0 * sphere)
    texel_area = (2.0 * half_extent / tile) ** 2
    out = np.zeros((len(levels), len(views)))
    with offscreen.Renderer(tile, tile) as r:
        for li, (data, mats) in enumerate(levels):
            if data.triangles == 0:
                continue
            scene = offscreen.build_scene(data, list(mats), origin=center)
            for k, v in enumerate(views):
                rgba, _ = r.render_ortho(scene, offscreen.camera_pose(v, distance), mode=offscreen.MODE_ALBEDO, **kw)
                out[li, k] = rgba[..., 3].astype(np.float64).sum() / 255.0 * texel_area
    return out


def coverage_losses(areas: np.ndarray) -> np.ndarray:
    """(L,) float64 object units: per level ``sqrt(max over views |A_level - A_LOD0|)``, the side of the
    square of area the level loses (or adds) in its worst view: a length, so that selection can hold it
    to the same pixel budget as the measured error (``docs/runtime.md``).  0 for LOD0."""
    a = np.asarray(areas, dtype=np.float64)
    return np.sqrt(np.abs(a - a[:1]).max(axis=1))


# ----------------------------------------------------------------------------------------------
# Image files
# ----------------------------------------------------------------------------------------------

def write_atlas_images(pack: Any, outdir: str | os.PathLike) -> dict[str, Path]:
    """Write a pack's imposter atlases as image files: ``albedo.png`` (RGBA8, straight alpha),
    ``normal.png`` (RGB8, n * 0.5 + 0.5) and ``depth.exr`` (float32 Z, +inf where empty).

    ``pack``: an opened :class:`instlod.runtime.Pack` with an imposter.  Returns {channel: path}.
    """
    imp = pack.imposter
    if imp is None:
        raise ValueError(f"{pack.path}: the pack has no imposter")
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    paths = {"albedo": outdir / "albedo.png", "normal": outdir / "normal.png", "depth": outdir / "depth.exr"}
    from instlod.runtime.render import write_image  # noqa: PLC0415

    write_image(paths["albedo"], imp.albedo_atlas)
    write_image(paths["normal"], imp.normal_atlas)
    write_image(paths["depth"], imp.depth_atlas)
    return paths
