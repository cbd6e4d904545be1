"""The pack a bake writes: its quantization grids, bounds, the vertex and index order of its level
streams, and the manifest (:func:`write_source_pack`, atomic and deterministic through
:func:`instlod.runtime.pack.write_pack`).  The driver is :mod:`instlod.bake.pipeline`."""
from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from instlod.bake.mesh import LevelData, MaterialData
from instlod.runtime import __version__
from instlod.runtime.pack import write_pack

if TYPE_CHECKING:
    from instlod.bake.pipeline import BakeSettings, BuiltLevel

#: Positions are snapped to multiples of a power of two such that the largest extent of LOD0's box
#: spans at most this many steps (16 bits; 2^16 - 2, so that the offset's rounding still fits).
POSITION_STEPS = 65534
#: Normal components are snapped to multiples of this (components in [-1, 1]: 10 bits; a normal turns by
#: less than 0.12 degrees).
NORMAL_STEP = 2.0 ** -9
#: Texture coordinates are snapped to multiples of this (1/8 texel of a 4096 texture).
UV_STEP = 2.0 ** -15


def position_step(bounds: dict) -> float:
    """The position grid of a ``quantized`` bake: the smallest power of two with which the largest
    extent of ``bounds`` (object units) spans at most :data:`POSITION_STEPS` steps."""
    extent = max(hi - lo for lo, hi in zip(bounds["min"], bounds["max"]))
    return math.ldexp(1.0, math.ceil(math.log2(extent / POSITION_STEPS))) if extent > 0 else 1.0


def snap(values: np.ndarray, step: float) -> np.ndarray:
    """``values`` rounded to the nearest multiples of ``step`` (a power of two), float64, with -0.0 made
    +0.0 (the pack's exact-integer encoding cannot reproduce a negative zero)."""
    return np.round(np.asarray(values, dtype=np.float64) / step) * step + 0.0


def bounds_of(positions: np.ndarray) -> dict:
    """Axis-aligned box and bounding sphere (box centre, farthest vertex), object units."""
    lo, hi = positions.min(axis=0), positions.max(axis=0)
    center = (lo + hi) / 2.0
    radius = float(np.sqrt(((positions - center) ** 2).sum(axis=1).max()))
    return {"center": [float(x) for x in center], "radius": radius,
            "min": [float(x) for x in lo], "max": [float(x) for x in hi]}


def stream_order(lv: LevelData) -> tuple[np.ndarray, np.ndarray]:
    """The order a meshopt-encoded level is stored in: (``new_index`` (n,) uint32, the position of each
    vertex in the stored arrays; ``indices`` (m, 3) uint32, the level's triangles in meshoptimizer's
    vertex-cache order within each material group, in the new vertex numbering).  Same triangles, same
    groups, same winding; what changes is the order, which the vertex and index codecs compress far
    better (the vertex-fetch order puts vertices in first-use order; vertices no triangle uses last)."""
    import meshoptimizer as mo  # noqa: PLC0415 (a runtime dependency; the codecs' companion optimizers)

    idx = lv.indices.astype(np.uint32)
    cache = np.empty_like(idx)
    for _, first, count in lv.groups:
        if count:
            dest = np.zeros(3 * count, np.uint32)
            mo.optimize_vertex_cache(dest, np.ascontiguousarray(idx[first:first + count]).reshape(-1),
                                     3 * count, lv.vertices)
            cache[first:first + count] = dest.reshape(-1, 3)
    new = np.arange(lv.vertices, dtype=np.uint32)
    if cache.size:
        mo.optimize_vertex_fetch_remap(new, np.ascontiguousarray(cache).reshape(-1), cache.size, lv.vertices)
        unused = new == np.uint32(0xFFFFFFFF)
        first_unused = lv.vertices - int(unused.sum())
        new[unused] = np.arange(first_unused, lv.vertices, dtype=np.uint32)
    return new, new[cache]


def _level_arrays(i: int, lv: LevelData, geometry: str = "raw", grid: float | None = None
                  ) -> tuple[dict, dict, dict, np.ndarray]:
    """(array names, arrays, how each is stored, ``order``: the index in ``lv`` of each stored vertex)
    of level ``i``; ``geometry`` as in BakeSettings, ``grid`` the position step of a quantized bake.
    meshopt-encoded levels are stored in :func:`stream_order`."""
    quantized = geometry == "quantized"
    order = np.arange(lv.vertices)
    indices = lv.indices.astype(np.uint32)
    if geometry != "raw":
        new, indices = stream_order(lv)
        order = np.empty_like(new)
        order[new] = np.arange(lv.vertices, dtype=np.uint32)
    names = {"positions": f"levels/{i}/positions", "indices": f"levels/{i}/indices"}
    pos = lv.positions[order]
    arrays = {names["positions"]: (snap(pos, grid) if quantized else pos).astype(np.float32),
              names["indices"]: indices}
    if lv.normals is not None:
        names["normals"] = f"levels/{i}/normals"
        n = lv.normals[order]
        arrays[names["normals"]] = (snap(n, NORMAL_STEP) if quantized else n).astype(np.float32)
    if lv.uvs is not None:
        names["uvs"] = f"levels/{i}/uvs"
        uv = lv.uvs[order]
        arrays[names["uvs"]] = (snap(uv, UV_STEP) if quantized else uv).astype(np.float32)
    how = {} if geometry == "raw" else {
        name: "meshopt_triangles" if key == "indices" else "meshopt" for key, name in names.items()}
    return names, arrays, how, order


def write_source_pack(out: Path, *, source: dict, settings: BakeSettings, bounds: dict,
                      materials: list[MaterialData], levels: list[BuiltLevel], hygiene: dict,
                      imposter: tuple[dict, dict, dict] | None, partial: dict | None = None,
                      quantization: dict | None = None) -> int:
    """Assemble the manifest and write the pack (atomic, deterministic).  Returns the file size.

    ``partial`` (a scene-aware bake): the manifest's ``partial`` entry; only the levels its
    ``levels_held`` lists get arrays, and only the textures of materials those levels use are stored.
    ``quantization``: the grids of a ``quantized`` bake (``position_step``, ``normal_step``,
    ``uv_step``, object units or unitless), recorded in the manifest with ``max_displacement``, the
    farthest any stored level's vertex moved when snapped (object units)."""
    arrays: dict[str, np.ndarray] = {}
    compress: dict[str, bool] = {}
    held = None if partial is None else set(partial["levels_held"])
    used = None if held is None else {m for i, lv in enumerate(levels) if i in held for m, _, _ in lv.data.groups}
    mats = []
    for k, m in enumerate(materials):
        tex = None
        if m.texture is not None and (used is None or k in used):
            tex = f"textures/{k}"
            arrays[tex] = np.ascontiguousarray(m.texture, dtype=np.uint8)
            compress[tex] = True
        mats.append({"name": m.name, "base_color_factor": [float(x) for x in m.base_color_factor],
                     "alpha_mode": m.alpha_mode, "alpha_cutoff": float(m.alpha_cutoff),
                     "double_sided": bool(m.double_sided), "base_color_texture": tex})
    entries = []
    grid = quantization["position_step"] if quantization is not None else None
    moved = 0.0
    for i, lv in enumerate(levels):
        if held is None or i in held:
            names, arr, how, order = _level_arrays(i, lv.data, settings.geometry, grid)
            arrays.update(arr)
            compress.update(how)
            if grid is not None:
                moved = max(moved, float(np.linalg.norm(arr[names["positions"]].astype(np.float64)
                                                        - lv.data.positions[order], axis=1).max(initial=0.0)))
        else:
            names = None  # not held: counts, groups and measured error only
        entries.append({"index": i, "triangles": lv.data.triangles, "vertices": lv.data.vertices,
                        "error_max": lv.error.max, "error_rms": lv.error.rms,
                        "error_samples": lv.error.samples, "ratio": lv.ratio,
                        "area_ratio": lv.area_ratio,
                        # (no coverage key where it was not measured: the reader then takes 0)
                        **({} if lv.coverage_loss is None else {"coverage_loss": lv.coverage_loss}),
                        "projected_area": lv.projected_area,
                        "uv_source": lv.data.uv_source, "arrays": names,
                        "groups": [{"material": m, "first": f, "count": c} for m, f, c in lv.data.groups]})
    manifest = {"generator": f"instlod {__version__}", "source": source, "settings": settings.to_json(),
                "units": "source units (glTF: metres)", "up_axis": "+Y", "bounds": bounds,
                "materials": mats, "levels": entries, "hygiene": hygiene, "imposter": None}
    if quantization is not None:
        manifest["quantization"] = dict(quantization, max_displacement=moved)
    if imposter is not None:
        entry, imp_arrays, imp_compress = imposter
        manifest["imposter"] = entry
        arrays.update(imp_arrays)
        compress.update(imp_compress)
    if partial is not None:
        manifest["partial"] = partial
    write_pack(out, manifest, arrays, compress=compress)
    return out.stat().st_size


def surface_area(level: LevelData) -> float:
    """Total triangle area, object units squared."""
    p = level.positions.astype(np.float64)
    i = level.indices
    return float(0.5 * np.linalg.norm(np.cross(p[i[:, 1]] - p[i[:, 0]], p[i[:, 2]] - p[i[:, 0]]), axis=1).sum())
