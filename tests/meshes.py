"""Tiny meshes with known answers, written to real files (OBJ, PLY, STL, glTF) for the tests."""
from __future__ import annotations

import base64
import json
import struct
from pathlib import Path

import numpy as np

REALASSETS = Path(__file__).resolve().parents[2] / "shared" / "realassets"


def uv_sphere(n_lat: int = 16, n_lon: int = 32, radius: float = 1.0, center=(0.0, 0.0, 0.0), *,
              bumps: float = 0.0, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The one test sphere: a closed UV sphere about +Y, ``n_lat`` bands of ``n_lon`` quads (poles:
    fans), every face counter-clockwise seen from outside.

    ``bumps``: each ring vertex's radius is ``radius * (1 + bumps * N(0, 1))`` with normal draws from
    ``numpy.random.default_rng(seed)`` (real work for a decimator).  Returns (positions (V, 3) float64,
    faces (F, 3) int64) with V = n_lon (n_lat - 1) + 2 and F = 2 n_lon (n_lat - 1).
    """
    th = np.pi * np.arange(1, n_lat) / n_lat
    ph = 2 * np.pi * np.arange(n_lon) / n_lon
    r = np.full((n_lat - 1, n_lon), float(radius))
    if bumps:
        r = r * (1.0 + bumps * np.random.default_rng(seed).standard_normal((n_lat - 1, n_lon)))
    ring = np.stack([r * np.sin(th)[:, None] * np.cos(ph), r * np.cos(th)[:, None] * np.ones_like(ph),
                     r * np.sin(th)[:, None] * np.sin(ph)], axis=-1).reshape(-1, 3)
    v = np.concatenate([[[0.0, radius, 0.0]], ring, [[0.0, -radius, 0.0]]]) + np.asarray(center, float)
    faces = []
    for j in range(n_lon):
        faces.append((0, 1 + (j + 1) % n_lon, 1 + j))
    for i in range(n_lat - 2):
        r0, r1 = 1 + i * n_lon, 1 + (i + 1) * n_lon
        for j in range(n_lon):
            a, b = r0 + j, r0 + (j + 1) % n_lon
            c, d = r1 + j, r1 + (j + 1) % n_lon
            faces += [(a, b, d), (a, d, c)]
    last = len(v) - 1
    r0 = 1 + (n_lat - 2) * n_lon
    for j in range(n_lon):
        faces.append((last, r0 + j, r0 + (j + 1) % n_lon))
    return v, np.array(faces, dtype=np.int64)


def icosphere(radius: float = 1.0, center=(0.0, 0.0, 0.0), subdivisions: int = 4
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An icosphere with vertex normals (trimesh's): (positions (V, 3) float32, indices (F, 3) uint32,
    normals (V, 3) float32), counter-clockwise outward."""
    import trimesh  # noqa: PLC0415

    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return ((s.vertices + np.asarray(center)).astype(np.float32), s.faces.astype(np.uint32),
            s.vertex_normals.astype(np.float32))


def box(lo=(-1, -1, -1), hi=(1, 1, 1)) -> tuple[np.ndarray, np.ndarray]:
    """An axis-aligned box, 8 vertices, 12 CCW (outward) triangles."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    v = np.array([[lo[0], lo[1], lo[2]], [hi[0], lo[1], lo[2]], [hi[0], hi[1], lo[2]], [lo[0], hi[1], lo[2]],
                  [lo[0], lo[1], hi[2]], [hi[0], lo[1], hi[2]], [hi[0], hi[1], hi[2]], [lo[0], hi[1], hi[2]]])
    f = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
                  [2, 3, 7], [2, 7, 6], [1, 2, 6], [1, 6, 5], [0, 4, 7], [0, 7, 3]], dtype=np.int64)
    return v, f


def write_obj(path: Path, v: np.ndarray, f, vt: np.ndarray | None = None, mtl: str | None = None,
              material: str | None = None) -> Path:
    lines = []
    if mtl:
        lines.append(f"mtllib {mtl}")
    lines += [f"v {x!r} {y!r} {z!r}" for x, y, z in np.asarray(v, float).tolist()]
    if vt is not None:
        lines += [f"vt {a!r} {b!r}" for a, b in np.asarray(vt, float).tolist()]
    if material:
        lines.append(f"usemtl {material}")
    for face in f:
        face = [int(i) + 1 for i in face]
        lines.append("f " + " ".join(f"{i}/{i}" if vt is not None else str(i) for i in face))
    Path(path).write_text("\n".join(lines) + "\n")
    return Path(path)


def write_ply(path: Path, v: np.ndarray, f: np.ndarray) -> Path:
    head = ["ply", "format ascii 1.0", f"element vertex {len(v)}", "property float x", "property float y",
            "property float z", f"element face {len(f)}", "property list uchar int vertex_indices", "end_header"]
    body = [" ".join(repr(float(c)) for c in p) for p in v] + [f"{len(t)} " + " ".join(str(int(i)) for i in t) for t in f]
    Path(path).write_text("\n".join(head + body) + "\n")
    return Path(path)


def write_stl(path: Path, v: np.ndarray, f: np.ndarray) -> Path:
    tri = np.asarray(v, np.float32)[np.asarray(f)]
    out = bytearray(b"\0" * 80 + struct.pack("<I", len(tri)))
    for t in tri:
        n = np.cross(t[1] - t[0], t[2] - t[0])
        n = n / (np.linalg.norm(n) or 1)
        out += struct.pack("<12fH", *n, *t.reshape(-1), 0)
    Path(path).write_bytes(bytes(out))
    return Path(path)


def write_gltf(path: Path, meshes: list[tuple[np.ndarray, np.ndarray, int]], nodes: list[dict],
               colors: list[tuple[float, float, float, float]]) -> Path:
    """A glTF (.gltf with an embedded data-URI buffer, or .glb) from (positions, faces, material) meshes.

    nodes: glTF node dicts, e.g. {"mesh": 0, "translation": [1, 0, 0]} or {"children": [1, 2], "scale": ...}.
    All nodes without a parent are put in the scene.
    """
    bin_ = bytearray()
    accessors, views, gmeshes = [], [], []
    for pos, faces, mat in meshes:
        pos = np.asarray(pos, np.float32)
        idx = np.asarray(faces, np.uint32).reshape(-1)
        for arr, target, kind in ((pos, 34962, "VEC3"), (idx, 34963, "SCALAR")):
            while len(bin_) % 4:
                bin_ += b"\0"
            views.append({"buffer": 0, "byteOffset": len(bin_), "byteLength": arr.nbytes, "target": target})
            bin_ += arr.tobytes()
            acc = {"bufferView": len(views) - 1, "componentType": 5126 if kind == "VEC3" else 5125,
                   "count": len(arr), "type": kind}
            if kind == "VEC3":
                acc["min"] = pos.min(axis=0).tolist()
                acc["max"] = pos.max(axis=0).tolist()
            accessors.append(acc)
        gmeshes.append({"primitives": [{"attributes": {"POSITION": len(accessors) - 2},
                                        "indices": len(accessors) - 1, "material": mat}]})
    children = {c for n in nodes for c in n.get("children", [])}
    doc = {"asset": {"version": "2.0"}, "scene": 0,
           "scenes": [{"nodes": [i for i in range(len(nodes)) if i not in children]}],
           "nodes": nodes, "meshes": gmeshes, "accessors": accessors, "bufferViews": views,
           "materials": [{"name": f"m{i}", "pbrMetallicRoughness": {"baseColorFactor": list(c)}}
                         for i, c in enumerate(colors)]}
    path = Path(path)
    if path.suffix == ".glb":
        doc["buffers"] = [{"byteLength": len(bin_)}]
        js = json.dumps(doc).encode()
        js += b" " * ((-len(js)) % 4)
        while len(bin_) % 4:
            bin_ += b"\0"
        body = struct.pack("<II", len(js), 0x4E4F534A) + js + struct.pack("<II", len(bin_), 0x004E4942) + bytes(bin_)
        path.write_bytes(struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body)
    else:
        doc["buffers"] = [{"byteLength": len(bin_),
                           "uri": "data:application/octet-stream;base64," + base64.b64encode(bytes(bin_)).decode()}]
        path.write_text(json.dumps(doc))
    return path
