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


def imposter_entry(center, half_extent, alpha: np.ndarray, color=(255, 0, 0)):
    """(manifest entry, arrays) of an imposter whose 16 views all show ``alpha`` (T, T) uint8, RGB
    ``color``, normals toward each view's camera, depth 0 where alpha > 0."""
    t = alpha.shape[0]
    views = view_directions([10.0, 45.0], [22.5 + 45.0 * k for k in range(8)])
    albedo = np.zeros((2 * t, 8 * t, 4), np.uint8)
    normal = np.zeros((2 * t, 8 * t, 3), np.uint8)
    depth = np.full((2 * t, 8 * t), np.inf, np.float32)
    bounds = []
    for k in range(16):
        r0, c0 = (k // 8) * t, (k % 8) * t
        albedo[r0:r0 + t, c0:c0 + t, :3] = color
        albedo[r0:r0 + t, c0:c0 + t, 3] = alpha
        normal[r0:r0 + t, c0:c0 + t] = np.round(255 * (views[k] * 0.5 + 0.5)).astype(np.uint8)
        depth[r0:r0 + t, c0:c0 + t][alpha > 0] = 0.0
        rows, cols = np.flatnonzero((alpha > 0).any(axis=1)), np.flatnonzero((alpha > 0).any(axis=0))
        bounds.append([int(rows[0]), int(cols[0]), int(rows[-1]) + 1, int(cols[-1]) + 1] if rows.size else [0, 0, 0, 0])
    entry = {"version": 1, "tile": t, "elevations_deg": [10.0, 45.0],
             "azimuths_deg": [22.5 + 45.0 * k for k in range(8)], "center": [float(x) for x in center],
             "half_extent": float(half_extent), "sphere_radius": float(half_extent), "margin_texels": 0,
             "depth_reference": "center_plane", "alpha_bounds": bounds,
             "blobs": {"albedo": "imposter/albedo", "normal": "imposter/normal", "depth": "imposter/depth"}}
    return entry, {"imposter/albedo": albedo, "imposter/normal": normal, "imposter/depth": depth}


def make_pack(path: Path, levels, *, errors=None, imposter=None, materials=None, bounds=None, textures=None,
              held=None):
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
    write_pack(path, manifest, arrays)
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
    if imposter:
        alpha = np.full((8, 8), 255, np.uint8)
        imp = imposter_entry((0.0, 0.5, 0.0), 0.9, alpha)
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
