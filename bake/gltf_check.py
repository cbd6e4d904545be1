"""The checks of a glTF document before trimesh sees it: types, indices in range, counts within the
limits, what its accessors and images declare (:func:`check_gltf`); used by
:func:`instlod.bake.sources.resolve`, whose constants and helpers it shares."""
from __future__ import annotations

from pathlib import Path
from typing import Any

from instlod.runtime import limits as _limits
from instlod.runtime.errors import InputError
from instlod.runtime.limits import Limits
from instlod.bake.sources import (MAX_TRANSFORM, _ARRAYS, _COMPONENTS, _TYPES, _err, _short)


def _finite_number(x: Any) -> bool:
    if type(x) not in (int, float):
        return False
    try:
        return abs(float(x)) < float("inf")
    except OverflowError:
        return False


def check_gltf(src: Path, doc: dict, limits: Limits = _limits.DEFAULT) -> int:
    """Check what the loader and trimesh index in a glTF's JSON, and count the triangles its default
    scene places (each node placement of a mesh counts) before anything is expanded.  Returns that
    count.  Raises one-line :class:`InputError`: a wrong type, an index out of range, a POSITION that
    is not VEC3, a transform that is not finite, a node with two parents or in a cycle (glTF node
    hierarchies are trees), more than ``limits.triangles``."""
    def fail(problem: str) -> InputError:
        return _err(src, f"glTF {problem}")

    def index(v: Any, array: str, where: str) -> int:
        if type(v) is not int or not 0 <= v < len(doc.get(array, [])):
            raise fail(f"{where} must be an index into {array} (0 to {len(doc.get(array, [])) - 1}), not {_short(v)}")
        return v

    def numbers(v: Any, n: int, where: str) -> None:
        if not (isinstance(v, list) and len(v) == n and all(_finite_number(x) for x in v)):
            raise fail(f"{where} must be {n} finite numbers, not {_short(v)}")

    for key in _ARRAYS:
        if key in doc:
            v = doc[key]
            if not isinstance(v, list) or not all(isinstance(x, dict) for x in v):
                raise fail(f"'{key}' must be a list of objects, not {_short(v, 40)}")
    for i, b in enumerate(doc.get("buffers", [])):
        if "uri" in b and not isinstance(b["uri"], str):
            raise fail(f"buffers[{i}].uri must be a string, not {_short(b['uri'])}")
    for i, v in enumerate(doc.get("bufferViews", [])):
        index(v.get("buffer"), "buffers", f"bufferViews[{i}].buffer")
    accessors = doc.get("accessors", [])
    for i, a in enumerate(accessors):
        if "bufferView" in a:
            index(a["bufferView"], "bufferViews", f"accessors[{i}].bufferView")
        if type(a.get("componentType")) is not int or a["componentType"] not in _COMPONENTS:
            raise fail(f"accessors[{i}].componentType must be one of {sorted(_COMPONENTS)}, not {_short(a.get('componentType'))}")
        if not isinstance(a.get("type"), str) or a["type"] not in _TYPES:
            raise fail(f"accessors[{i}].type must be one of {', '.join(_TYPES)}, not {_short(a.get('type'))}")
        if type(a.get("count")) is not int or not 0 <= a["count"] < 1 << 32:
            raise fail(f"accessors[{i}].count must be an integer in [0, 2**32), not {_short(a.get('count'))}")
    for i, img in enumerate(doc.get("images", [])):
        if "uri" in img and not isinstance(img["uri"], str):
            raise fail(f"images[{i}].uri must be a string, not {_short(img['uri'])}")
        if "bufferView" in img:
            index(img["bufferView"], "bufferViews", f"images[{i}].bufferView")
    for i, t in enumerate(doc.get("textures", [])):
        if "source" in t:
            index(t["source"], "images", f"textures[{i}].source")
    for i, m in enumerate(doc.get("materials", [])):
        pbr = m.get("pbrMetallicRoughness", {})
        if not isinstance(pbr, dict):
            raise fail(f"materials[{i}].pbrMetallicRoughness must be an object")
        if "baseColorFactor" in pbr:
            numbers(pbr["baseColorFactor"], 4, f"materials[{i}].pbrMetallicRoughness.baseColorFactor")
        tex = pbr.get("baseColorTexture")
        if tex is not None:
            if not isinstance(tex, dict):
                raise fail(f"materials[{i}].pbrMetallicRoughness.baseColorTexture must be an object")
            index(tex.get("index"), "textures", f"materials[{i}].pbrMetallicRoughness.baseColorTexture.index")
        if "alphaCutoff" in m and not _finite_number(m["alphaCutoff"]):
            raise fail(f"materials[{i}].alphaCutoff must be a finite number, not {_short(m['alphaCutoff'])}")
        if "name" in m and not isinstance(m["name"], str):
            raise fail(f"materials[{i}].name must be a string")
    mesh_triangles = []
    for i, mesh in enumerate(doc.get("meshes", [])):
        prims = mesh.get("primitives")
        if not isinstance(prims, list) or not all(isinstance(p, dict) for p in prims):
            raise fail(f"meshes[{i}].primitives must be a list of objects")
        tris = 0
        for j, p in enumerate(prims):
            where = f"meshes[{i}].primitives[{j}]"
            attrs = p.get("attributes")
            if not isinstance(attrs, dict):
                raise fail(f"{where}.attributes must be an object")
            for name, k in attrs.items():
                index(k, "accessors", f"{where}.attributes.{name}")
            if "POSITION" in attrs:
                pos = accessors[attrs["POSITION"]]
                if pos["type"] != "VEC3":
                    raise fail(f"{where}: POSITION must be a VEC3 accessor, not {pos['type']}")
            if "indices" in p:
                ia = accessors[index(p["indices"], "accessors", f"{where}.indices")]
                if ia["type"] != "SCALAR" or ia["componentType"] not in (5121, 5123, 5125):
                    raise fail(f"{where}.indices must be an unsigned integer SCALAR accessor")
            mode = p.get("mode", 4)
            if type(mode) is not int or not 0 <= mode <= 6:
                raise fail(f"{where}.mode must be an integer from 0 to 6, not {_short(mode)}")
            n = accessors[p["indices"]]["count"] if "indices" in p else (
                accessors[attrs["POSITION"]]["count"] if "POSITION" in attrs else 0)
            tris += n // 3 if mode == 4 else max(n - 2, 0) if mode in (5, 6) else 0
        mesh_triangles.append(tris)
    nodes = doc.get("nodes", [])
    parent: dict[int, int] = {}
    for i, nd in enumerate(nodes):
        kids = nd.get("children", [])
        if not isinstance(kids, list):
            raise fail(f"nodes[{i}].children must be a list of node indices")
        for k in kids:
            index(k, "nodes", f"nodes[{i}].children")
            if k in parent or k == i:
                other = parent.get(k, i)
                raise fail(f"node {k} has two parents (nodes {other} and {i}): node hierarchies must be trees")
            parent[k] = i
        if "mesh" in nd:
            index(nd["mesh"], "meshes", f"nodes[{i}].mesh")
        for key, n in (("matrix", 16), ("translation", 3), ("rotation", 4), ("scale", 3)):
            if key in nd:
                numbers(nd[key], n, f"nodes[{i}].{key}")
                big = max(abs(float(x)) for x in nd[key])
                if big > MAX_TRANSFORM:
                    raise fail(f"nodes[{i}].{key} has entries up to {big:.3g}; at most {MAX_TRANSFORM:g} is supported")
        if "name" in nd and not isinstance(nd["name"], str):
            raise fail(f"nodes[{i}].name must be a string")
    scenes = doc.get("scenes", [])
    for i, sc in enumerate(scenes):
        roots = sc.get("nodes", [])
        if not isinstance(roots, list):
            raise fail(f"scenes[{i}].nodes must be a list of node indices")
        for r in roots:
            index(r, "nodes", f"scenes[{i}].nodes")
    if "scene" in doc:
        index(doc["scene"], "scenes", "'scene'")
    # The triangles the default scene places (trimesh loads that one), each node once: a tree.
    if scenes:
        roots = scenes[doc.get("scene", 0)].get("nodes", [])
        for r in roots:
            if r in parent:
                raise fail(f"scene root node {r} is also a child of node {parent[r]}: node hierarchies must be trees")
        total, seen, stack = 0, set(), list(roots)
        while stack:
            k = stack.pop()
            if k in seen:
                raise fail(f"node {k} is reached twice from the scene's roots: node hierarchies must be trees")
            seen.add(k)
            if "mesh" in nodes[k]:
                total += mesh_triangles[nodes[k]["mesh"]]
            stack.extend(nodes[k].get("children", []))
    else:
        total = sum(mesh_triangles)
    if total > limits.triangles:
        raise _err(src, f"its {len(nodes):,} nodes place {_limits.over('triangles', total, limits.triangles, 'triangles')}"
                   if nodes else f"holds {_limits.over('triangles', total, limits.triangles, 'triangles')}")
    return total


def _gltf_textured_materials(doc: dict) -> set[str]:
    """Names of the materials whose base colour names a texture (to warn when it did not load)."""
    out = set()
    for m in doc.get("materials", []):
        if isinstance(m.get("pbrMetallicRoughness"), dict) and m["pbrMetallicRoughness"].get("baseColorTexture"):
            out.add(m.get("name") or "")
    return out
