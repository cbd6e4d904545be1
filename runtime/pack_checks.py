"""The .lodpack reader's checks of a manifest (every key, type and range it reads, before anything is
allocated; ``docs/pack-format.md``, "What the reader checks"), used by :mod:`instlod.runtime.pack`."""
from __future__ import annotations

import re
from pathlib import Path


from instlod.runtime.pack_format import (FORMAT_VERSION, PARTIAL_VERSION, MAX_LEVELS, MAX_DIM,
                                         MAX_PARTIAL_TEXT, MAX_AREA_VIEWS, _fail, _finite)  # noqa: F401



def _check_manifest(path: Path, m: dict, version: tuple[int, int] = FORMAT_VERSION) -> None:
    """Structural checks on the manifest, so that later code can index it without surprises."""
    def need(cond: bool, problem: str) -> None:
        if not cond:
            raise _fail(path, problem)

    blobs = m["blobs"]
    for key in ("generator", "units"):
        need(m.get(key) is None or isinstance(m[key], str), f"manifest {key!r} must be a string")
    src = m.get("source")
    need(src is None or (isinstance(src, dict) and all(isinstance(v, str) for v in src.values())),
         "manifest 'source' must be an object of strings")
    need(m.get("up_axis", "+Y") in ("+X", "+Y", "+Z", "-X", "-Y", "-Z"), "manifest 'up_axis' must be an axis such as '+Y'")
    b = m.get("bounds")
    need(isinstance(b, dict), "manifest has no 'bounds'")
    for key, n in (("center", 3), ("min", 3), ("max", 3)):
        v = b.get(key)
        need(isinstance(v, list) and len(v) == n and all(_finite(x) for x in v),
             f"bounds.{key} must be {n} finite numbers")
    need(_finite(b.get("radius")) and b["radius"] >= 0, "bounds.radius must be a finite number >= 0")
    mats = m.get("materials")
    need(isinstance(mats, list) and len(mats) <= 4096, "manifest 'materials' must be a list")
    for i, mat in enumerate(mats):
        need(isinstance(mat, dict), f"material {i} is not an object")
        for key in ("name", "base_color_factor", "alpha_mode", "alpha_cutoff", "double_sided"):
            need(key in mat, f"material {i} lacks {key!r}")
        need(mat["alpha_mode"] in ("OPAQUE", "MASK", "BLEND"), f"material {i}: bad alpha_mode")
        need(isinstance(mat["base_color_factor"], list) and len(mat["base_color_factor"]) == 4
             and all(_finite(x) for x in mat["base_color_factor"]),
             f"material {i}: base_color_factor must be 4 finite numbers")
        need(_finite(mat["alpha_cutoff"]), f"material {i}: alpha_cutoff must be a finite number")
        need(isinstance(mat["name"], str), f"material {i}: name must be a string")
        need(isinstance(mat["double_sided"], bool), f"material {i}: double_sided must be true or false")
        tex = mat.get("base_color_texture")
        need(tex is None or (isinstance(tex, str) and tex in blobs), f"material {i}: texture blob {tex!r} missing")
        if tex is not None:  # from the blob table: an empty or misshapen texture is refused before use
            t = blobs[tex]
            need(t["dtype"] == "<u1" and len(t["shape"]) == 3 and t["shape"][2] == 4
                 and t["shape"][0] >= 1 and t["shape"][1] >= 1,
                 f"material {i}: texture must be (H, W, 4) uint8 with H, W >= 1, found {t['shape']} {t['dtype']}")
    levels = m.get("levels")
    need(isinstance(levels, list) and 1 <= len(levels) <= MAX_LEVELS,
         f"manifest must list 1 to {MAX_LEVELS} levels")
    held = _check_partial(path, m, len(levels), version)
    for i, e in enumerate(levels):
        need(isinstance(e, dict), f"level {i} is not an object")
        need(type(e.get("index")) is int and e["index"] == i, f"level {i} has index {e.get('index')!r}")
        for key in ("triangles", "vertices"):
            need(type(e.get(key)) is int and 0 <= e[key] < MAX_DIM, f"level {i}: bad {key!r}")
        for key in ("error_max", "error_rms"):
            need(_finite(e.get(key)) and e[key] >= 0, f"level {i}: bad {key!r}")
        need(_finite(e.get("area_ratio", 1.0)) and e.get("area_ratio", 1.0) >= 0, f"level {i}: bad 'area_ratio'")
        need(_finite(e.get("coverage_loss", 0.0)) and e.get("coverage_loss", 0.0) >= 0,
             f"level {i}: bad 'coverage_loss'")  # optional (format 1.2)
        pa = e.get("projected_area")  # optional (format 1.2): one area per imposter view
        need(pa is None or (isinstance(pa, list) and len(pa) <= MAX_AREA_VIEWS
                            and all(type(x) in (int, float) and _finite(x) and x >= 0 for x in pa)),
             f"level {i}: bad 'projected_area'")
        need(e.get("ratio") is None or _finite(e["ratio"]), f"level {i}: bad 'ratio'")
        need(e.get("uv_source", "none") in ("source", "decimated", "xatlas", "none"), f"level {i}: bad 'uv_source'")
        arrays = e.get("arrays")
        if arrays is None and held is not None:  # a level a partial pack does not hold
            need(i not in held, f"level {i}: partial.levels_held lists it but it names no arrays")
            arrays = {}
        else:
            need(isinstance(arrays, dict) and "positions" in arrays and "indices" in arrays,
                 f"level {i}: arrays must name positions and indices")
            need(held is None or i in held, f"level {i}: names arrays but partial.levels_held leaves it out")
        for key, name in arrays.items():
            need(key in ("positions", "indices", "normals", "uvs"), f"level {i}: unknown array {key!r}")
            need(isinstance(name, str) and name in blobs, f"level {i}: blob {name!r} missing")
        groups = e.get("groups")
        need(isinstance(groups, list), f"level {i}: groups must be a list")
        expect = 0
        for g in groups:
            need(isinstance(g, dict) and type(g.get("material")) is int and 0 <= g["material"] < len(mats),
                 f"level {i}: group names a material out of range")
            need(type(g.get("first")) is int and g["first"] == expect and type(g.get("count")) is int
                 and g["count"] >= 0,
                 f"level {i}: groups must tile the triangles in order")
            expect += g["count"]
        need(expect == e["triangles"], f"level {i}: groups cover {expect} of {e['triangles']} triangles")
        if i > 0:
            need(e["triangles"] <= levels[i - 1]["triangles"], f"level {i} has more triangles than level {i - 1}")
    imp = m.get("imposter")
    need(imp is None or isinstance(imp, dict), "manifest 'imposter' must be an object or null")
    need(held is None or held or imp is not None,
         "partial.levels_held is empty and there is no imposter: the pack holds nothing to draw")


_HEX64 = re.compile(r"[0-9a-f]{64}")
_PARTIAL_KEYS = ("scene", "scene_sha256", "pack", "inputs_sha256", "levels_held")


def _check_partial(path: Path, m: dict, n_levels: int, version: tuple[int, int]) -> set[int] | None:
    """The ``partial`` entry (format 1.3): None for a full pack, else the set of held level indices."""
    p = m.get("partial")
    if p is None:
        return None
    if tuple(version) < PARTIAL_VERSION:
        raise _fail(path, f"manifest key 'partial' needs format {PARTIAL_VERSION[0]}.{PARTIAL_VERSION[1]}, "
                          f"the pack says {version[0]}.{version[1]}")
    if not isinstance(p, dict):
        raise _fail(path, "manifest 'partial' must be an object or null")
    for key in _PARTIAL_KEYS:
        if key not in p:
            raise _fail(path, f"partial lacks {key!r}")
    for key in ("scene", "pack"):
        v = p[key]
        if not (isinstance(v, str) and 0 < len(v) <= MAX_PARTIAL_TEXT and v.isprintable()):
            raise _fail(path, f"partial.{key} must be a printable string of 1 to {MAX_PARTIAL_TEXT} characters")
    for key in ("scene_sha256", "inputs_sha256"):
        if not (isinstance(p[key], str) and _HEX64.fullmatch(p[key])):
            raise _fail(path, f"partial.{key} must be 64 lowercase hex digits")
    held = p["levels_held"]
    if (not isinstance(held, list) or not all(type(i) is int and 0 <= i < n_levels for i in held)
            or any(b <= a for a, b in zip(held, held[1:]))):
        raise _fail(path, f"partial.levels_held must be increasing level indices in 0..{n_levels - 1}")
    return set(held)
