"""Tiny packs written directly with ``write_pack`` (no bake), and scene files around them, for the tests."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from instlod.runtime.imposter import view_directions
from instlod.runtime.pack import load_pack, write_pack


def box_mesh(lo=(-0.5, 0.0, -0.5), hi=(0.5, 1.0, 0.5)):
    """(positions (8, 3) float32, indices (12, 3) uint32) of an axis-aligned box, outward CCW faces."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    v = np.array([[lo[0], lo[1], lo[2]], [hi[0], lo[1], lo[2]], [hi[0], hi[1], lo[2]], [lo[0], hi[1], lo[2]],
                  [lo[0], lo[1], hi[2]], [hi[0], lo[1], hi[2]], [hi[0], hi[1], hi[2]], [lo[0], hi[1], hi[2]]])
    f = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
                  [2, 3, 7], [2, 7, 6], [1, 2, 6], [1, 6, 5], [0, 4, 7], [0, 7, 3]])
    return v.astype(np.float32), f.astype(np.uint32)


#: The bake's view layout (docs/imposters.md): 2 elevations x 8 azimuths.
ELEVATIONS_DEG = (10.0, 45.0)
AZIMUTHS_DEG = tuple(22.5 + 45.0 * k for k in range(8))


def imposter_entry(center, half_extent, alpha: np.ndarray, color=(255, 0, 0), *, depth=None,
                   elevations_deg=ELEVATIONS_DEG, azimuths_deg=AZIMUTHS_DEG):
    """(manifest entry, arrays) of an imposter whose views all show ``alpha`` ((T, T) uint8, or
    (V, T, T) one per view), RGB ``color``, normals toward each view's camera, and ``depth``
    ((V, T, T) float32 from the centre plane along each view's forward; default 0: a flat card through
    the centre in every view) where alpha > 0."""
    t = alpha.shape[-1]
    views = view_directions(list(elevations_deg), list(azimuths_deg))
    n, cols = len(views), len(azimuths_deg)
    rows_ = len(elevations_deg)
    alphas = np.broadcast_to(alpha, (n, t, t))
    albedo = np.zeros((rows_ * t, cols * t, 4), np.uint8)
    normal = np.zeros((rows_ * t, cols * t, 3), np.uint8)
    dep = np.full((rows_ * t, cols * t), np.inf, np.float32)
    bounds = []
    for k in range(n):
        r0, c0 = (k // cols) * t, (k % cols) * t
        a = alphas[k]
        albedo[r0:r0 + t, c0:c0 + t, :3] = color
        albedo[r0:r0 + t, c0:c0 + t, 3] = a
        normal[r0:r0 + t, c0:c0 + t] = np.round(255 * (views[k] * 0.5 + 0.5)).astype(np.uint8)
        dep[r0:r0 + t, c0:c0 + t][a > 0] = 0.0 if depth is None else np.asarray(depth[k], np.float32)[a > 0]
        rows, cs = np.flatnonzero((a > 0).any(axis=1)), np.flatnonzero((a > 0).any(axis=0))
        bounds.append([int(rows[0]), int(cs[0]), int(rows[-1]) + 1, int(cs[-1]) + 1] if rows.size else [0, 0, 0, 0])
    entry = {"version": 1, "tile": t, "elevations_deg": [float(e) for e in elevations_deg],
             "azimuths_deg": [float(a) for a in azimuths_deg], "center": [float(x) for x in center],
             "half_extent": float(half_extent), "sphere_radius": float(half_extent), "margin_texels": 0,
             "depth_reference": "center_plane", "alpha_bounds": bounds,
             "blobs": {"albedo": "imposter/albedo", "normal": "imposter/normal", "depth": "imposter/depth"}}
    return entry, {"imposter/albedo": albedo, "imposter/normal": normal, "imposter/depth": dep}


def box_imposter(lo, hi, center, half_extent, tile: int = 8):
    """(alpha (V, T, T) uint8, depth (V, T, T) float32) of the box [lo, hi] (object space) seen in each
    view of the bake's layout: an orthographic ray along the view's forward through every texel
    centre (slab test, written here independently of the bake); alpha 255 where it meets the box,
    depth = where it does, from the centre plane."""
    from instlod.runtime.imposter import view_basis  # noqa: PLC0415

    views = view_directions(list(ELEVATIONS_DEG), list(AZIMUTHS_DEG))
    f, r, u = view_basis(views)
    lo, hi, c = (np.asarray(x, np.float64) for x in (lo, hi, center))
    x = ((np.arange(tile) + 0.5) / tile) * 2.0 - 1.0  # texel centres, -1..1 left to right
    y = 1.0 - ((np.arange(tile) + 0.5) / tile) * 2.0  # row 0 at the top
    X, Y = np.meshgrid(x, y)  # (T, T): [row, col]
    alpha = np.zeros((len(views), tile, tile), np.uint8)
    depth = np.full((len(views), tile, tile), np.inf, np.float32)
    back = 10.0 * half_extent
    for k in range(len(views)):
        p = c + half_extent * (X[..., None] * r[k] + Y[..., None] * u[k]) - back * f[k]
        with np.errstate(divide="ignore", invalid="ignore"):
            t0 = (lo - p) / f[k]
            t1 = (hi - p) / f[k]
        near = np.nanmax(np.minimum(t0, t1), axis=-1)
        far = np.nanmin(np.maximum(t0, t1), axis=-1)
        hit = near <= far
        alpha[k][hit] = 255
        depth[k][hit] = near[hit] - back
    return alpha, depth


def plane_imposter(front: np.ndarray, center, half_extent, *, elevations_deg=ELEVATIONS_DEG,
                   azimuths_deg=AZIMUTHS_DEG):
    """(alpha (V, T, T) uint8, depth (V, T, T) float32) of a flat sheet through ``center`` facing
    object +Z (the direction of azimuth 0, elevation 0), painted with ``front`` ((T, T) uint8 alpha:
    what the view from +Z shows, row 0 at the top, texel (i, j) spanning the sheet's
    [-h + 2h i/T, -h + 2h (i+1)/T] along x), seen in each view: an orthographic ray along the view's
    forward through every texel centre meets the sheet's plane (both sides), takes the alpha there."""
    from instlod.runtime.imposter import view_basis  # noqa: PLC0415

    views = view_directions(list(elevations_deg), list(azimuths_deg))
    f, r, u = view_basis(views)
    t = front.shape[0]
    c = np.asarray(center, np.float64)
    x = ((np.arange(t) + 0.5) / t) * 2.0 - 1.0
    y = 1.0 - ((np.arange(t) + 0.5) / t) * 2.0
    X, Y = np.meshgrid(x, y)
    alpha = np.zeros((len(views), t, t), np.uint8)
    depth = np.full((len(views), t, t), np.inf, np.float32)
    for k in range(len(views)):
        if abs(f[k][2]) < 1e-9:
            continue  # edge-on: the sheet shows nothing
        p = c + half_extent * (X[..., None] * r[k] + Y[..., None] * u[k])  # on the view's centre plane
        s = (c[2] - p[..., 2]) / f[k][2]  # along f to the sheet (z = c_z); may be negative
        q = p + s[..., None] * f[k]
        col = np.floor((q[..., 0] - c[0] + half_extent) / (2 * half_extent) * t).astype(int)
        row = np.floor((half_extent - (q[..., 1] - c[1])) / (2 * half_extent) * t).astype(int)
        inside = (col >= 0) & (col < t) & (row >= 0) & (row < t)
        a = np.zeros((t, t), np.uint8)
        a[inside] = front[row[inside], col[inside]]
        alpha[k] = a
        depth[k][a > 0] = s[a > 0]
    return alpha, depth


def make_pack(path: Path, levels, *, errors=None, imposter=None, materials=None, bounds=None, textures=None,
              held=None, version=None):
    """Write a pack of ``levels`` [(positions (n, 3), indices (m, 3)[, uvs (n, 2)]), ...] (triangle
    counts must not grow) with measured ``errors`` (object units, default 0.1 * level), optional
    ``imposter`` ((entry, arrays) from :func:`imposter_entry`), ``materials`` (manifest entries; a
    ``base_color_texture`` names a key of ``textures``, (H, W, 4) uint8); open and return it.
    ``held``: a partial pack (format 1.3) holding only these level indices' arrays."""
    arrays, entries = {}, []
    errors = errors if errors is not None else [0.1 * i for i in range(len(levels))]
    for i, lv in enumerate(levels):
        p, idx = lv[0], lv[1]
        names = {"positions": f"levels/{i}/positions", "indices": f"levels/{i}/indices"}
        if held is not None and i not in held:
            entries.append({"index": i, "triangles": len(idx), "vertices": len(p), "error_max": float(errors[i]),
                            "error_rms": float(errors[i]) / 4, "arrays": None,
                            "groups": [{"material": 0, "first": 0, "count": len(idx)}]})
            continue
        arrays[names["positions"]] = np.asarray(p, np.float32)
        arrays[names["indices"]] = np.asarray(idx, np.uint32)
        if len(lv) > 2:
            names["uvs"] = f"levels/{i}/uvs"
            arrays[names["uvs"]] = np.asarray(lv[2], np.float32)
        entries.append({"index": i, "triangles": len(idx), "vertices": len(p), "error_max": float(errors[i]),
                        "error_rms": float(errors[i]) / 4, "arrays": names,
                        "groups": [{"material": 0, "first": 0, "count": len(idx)}]})
    for name, tex in (textures or {}).items():
        arrays[name] = np.asarray(tex, np.uint8)
    p0 = np.asarray(levels[0][0], np.float64)
    if bounds is None:
        lo, hi = p0.min(axis=0), p0.max(axis=0)
        c = (lo + hi) / 2
        bounds = {"center": c.tolist(), "radius": float(np.linalg.norm(p0 - c, axis=1).max()),
                  "min": lo.tolist(), "max": hi.tolist()}
    mats = materials or [{"name": "m", "base_color_factor": [0.8, 0.8, 0.8, 1.0], "alpha_mode": "OPAQUE",
                          "alpha_cutoff": 0.5, "double_sided": False, "base_color_texture": None}]
    manifest = {"bounds": bounds, "materials": mats, "levels": entries, "imposter": None}
    if imposter is not None:
        manifest["imposter"] = imposter[0]
        arrays.update(imposter[1])
    if held is not None:
        manifest["partial"] = {"scene": "scene.json", "scene_sha256": "0" * 64, "pack": path.stem,
                               "inputs_sha256": "1" * 64, "levels_held": sorted(held)}
    write_pack(path, manifest, arrays, version=version)
    return load_pack(path)


def box_pack(path: Path, n_levels: int = 3, errors=None, imposter: bool = False, held=None, bounds=None):
    """A unit box standing on y = 0 (object space, +Y up) at every level; level i is the box shrunk
    by 1 % per level (so levels are told apart by their hit distance).  ``held``: a partial pack
    holding only those levels; ``bounds``: the manifest's bounds instead of the box's own."""
    levels = []
    for i in range(n_levels):
        s = 1.0 - 0.01 * i
        levels.append(box_mesh((-0.5 * s, 0.0, -0.5 * s), (0.5 * s, 1.0 * s, 0.5 * s)))
    imp = None
    if imposter:  # the LOD0 box as its views see it (depth included: what the relief cards trace)
        alpha, depth = box_imposter((-0.5, 0.0, -0.5), (0.5, 1.0, 0.5), (0.0, 0.5, 0.0), 0.9)
        imp = imposter_entry((0.0, 0.5, 0.0), 0.9, alpha, depth=depth)
    return make_pack(path, levels, errors=errors, imposter=imp, held=held, bounds=bounds)


def box_scene_file(folder: Path, *, imposter: bool = True, heights=None) -> Path:
    """``folder/scene.json``: 25 boxes of ``folder/box.lodpack`` (2 levels, errors 0 and 0.05, an
    imposter) on a 5 x 5 grid 3 units apart standing on the terrain (``heights``, (6, 6) samples 5
    units apart from (-10, -10); default flat at 0), two more scaled and turned at z = 0, a 48 x 32
    perspective camera looking across them; the positions and heights as ``.npy`` files beside it."""
    import json  # noqa: PLC0415

    box_pack(folder / "box.lodpack", n_levels=2, errors=[0.0, 0.05], imposter=imposter)
    x, y = np.meshgrid(np.arange(5) * 3.0, np.arange(5) * 3.0)
    np.save(folder / "pos.npy", np.column_stack([x.ravel(), y.ravel(), np.zeros(25)]))
    np.save(folder / "heights.npy", np.zeros((6, 6)) if heights is None else np.asarray(heights, float))
    doc = {"up": "+Z", "packs": {"box": "box.lodpack"},
           "instances": [{"pack": "box", "positions_file": "pos.npy", "yaw_deg": 30.0, "on_terrain": True},
                         {"pack": "box", "positions": [[40.0, 40.0, 0.0], [-30.0, 5.0, 0.0]],
                          "scale": [2.0, 1.0], "yaw_deg": [0.0, 45.0]}],
           "terrain": {"heights_file": "heights.npy", "origin": [-10.0, -10.0], "spacing": 5.0},
           "camera": {"position": [-6.0, -6.0, 4.0], "look_at": [6.0, 6.0, 0.0], "fov_y_deg": 60,
                      "width": 48, "height": 32, "projection": "perspective"},
           "lod": {"mode": "error", "error_px": 1.0, "imposter_px": 16, "hysteresis": 0.1}}
    (folder / "scene.json").write_text(json.dumps(doc))
    return folder / "scene.json"
