"""Read a source mesh (glTF 2.0 .glb/.gltf, OBJ+MTL, PLY, STL) into a cleaned :class:`SourceMesh`.

Stages, in order (each a small function): check the file and what it references
(:func:`source_dependencies`), parse it with trimesh (:func:`_parse`), flatten the scene graph with node
transforms applied (:func:`_flatten`), convert materials (:func:`_material`), check the numbers
(:func:`_check_geometry`), then clean it (:func:`clean_group`: merge duplicate vertices, drop degenerate
and duplicate faces and unreferenced vertices) and split vertices where attributes differ
(:func:`to_level`).  trimesh is imported here only: this is the bake side.

Every failure is an :class:`InputError` whose message is one line naming the file and the problem.  A
missing material library or texture image is not a failure: the geometry loads without it and the
loader adds one warning line (:func:`missing_dependencies`).
"""
from __future__ import annotations

import json
import re
import struct
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import unquote

import numpy as np

from instlod.bake.mesh import LevelData, MaterialData, SourceMesh
from instlod.runtime.errors import InputError

SUPPORTED = (".glb", ".gltf", ".obj", ".ply", ".stl")
_SCHEME = re.compile(r"^[a-zA-Z][a-zA-Z0-9+.-]*:")


def _err(path: Path, problem: str) -> InputError:
    return InputError(f"{path}: {problem}")


# ----------------------------------------------------------------------------------------------
# What a source file references
# ----------------------------------------------------------------------------------------------

def _check_reference(src: Path, ref: str, base: Path | None = None) -> Path | None:
    """Resolve a reference relative to ``base`` (default: ``src``'s folder); refuse anything that
    leaves ``src``'s folder.  Returns None for an embedded ``data:`` URI."""
    if ref.startswith("data:"):
        return None
    if _SCHEME.match(ref) and not re.match(r"^[a-zA-Z]:[\\/]", ref):
        raise _err(src, f"refuses external reference {ref!r} (a URI with a scheme)")
    ref_path = unquote(ref).replace("\\", "/")
    if ref_path.startswith("/") or re.match(r"^[a-zA-Z]:/", ref_path):
        raise _err(src, f"refuses absolute path reference {ref!r}")
    folder = src.parent.resolve()
    target = ((base or folder) / ref_path).resolve()
    if folder != target and folder not in target.parents:
        raise _err(src, f"refuses reference {ref!r} that points outside its folder")
    return target


def _gltf_json(src: Path) -> dict:
    data = src.read_bytes()
    if src.suffix.lower() == ".glb":
        if len(data) < 20 or data[:4] != b"glTF":
            raise _err(src, "not a binary glTF file (bad magic or truncated header)")
        _, _, length = struct.unpack_from("<4sII", data, 0)
        if length > len(data):
            raise _err(src, f"truncated glTF: header says {length} bytes, file has {len(data)}")
        clen, ctype = struct.unpack_from("<II", data, 12)
        if ctype != 0x4E4F534A or 20 + clen > len(data):
            raise _err(src, "truncated or malformed glTF JSON chunk")
        text = data[20:20 + clen]
    else:
        text = data
    try:
        doc = json.loads(text.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise _err(src, f"glTF JSON is malformed ({err.__class__.__name__}: {err})") from None
    if not isinstance(doc, dict):
        raise _err(src, "glTF JSON is not an object")
    return doc


def _obj_mtllibs(src: Path) -> list[str]:
    libs = []
    with open(src, "r", errors="replace") as f:
        for line in f:
            if line.startswith("mtllib"):
                parts = line.split(None, 1)
                if len(parts) > 1:
                    libs.extend(parts[1].strip().split())
    return libs


_MTL_MAPS = ("map_kd", "map_ka", "map_ks", "map_d", "map_bump", "bump", "norm", "map_ns", "disp")


def _mtl_maps(mtl: Path) -> list[str]:
    refs = []
    with open(mtl, "r", errors="replace") as f:
        for line in f:
            parts = line.strip().split()
            if parts and parts[0].lower() in _MTL_MAPS and len(parts) > 1:
                refs.append(parts[-1])  # options (-bm 1 ...) come before the file name
    return refs


def dependencies(src: str | Path) -> list[tuple[Path, str]]:
    """(path, kind) of every file a source uses besides itself, in file order.  ``kind``: "buffer"
    (glTF geometry: required), "image" (glTF image), "mtl" (OBJ material library), "map" (a texture
    an MTL names).  Missing files are listed too; an MTL that is missing names no maps.

    Raises :class:`InputError` for a reference that leaves the source's folder (``../``, an absolute
    path, a URI with a scheme other than ``data:``).
    """
    src = Path(src)
    ext = src.suffix.lower()
    deps: list[tuple[Path, str]] = []
    if ext in (".gltf", ".glb"):
        doc = _gltf_json(src)
        for key, kind in (("buffers", "buffer"), ("images", "image")):
            for item in doc.get(key, []) or []:
                if isinstance(item, dict) and isinstance(item.get("uri"), str):
                    p = _check_reference(src, item["uri"])
                    if p is not None:
                        deps.append((p, kind))
    elif ext == ".obj":
        for lib in _obj_mtllibs(src):
            mtl = _check_reference(src, lib)
            if mtl is None:
                continue
            deps.append((mtl, "mtl"))
            if mtl.is_file():
                for ref in _mtl_maps(mtl):
                    p = _check_reference(src, ref, base=mtl.parent)
                    if p is not None:
                        deps.append((p, "map"))
    return deps


def source_dependencies(src: str | Path) -> list[Path]:
    """The files a source uses besides itself (glTF buffers and images, OBJ's MTL and its maps).

    Raises :class:`InputError` for a reference that leaves the source's folder (``../``, an absolute
    path, a URI with a scheme other than ``data:``).  Missing dependencies are returned too (the loader
    reports them); the result is sorted and free of duplicates.
    """
    return sorted({p for p, _ in dependencies(src)})


def missing_dependencies(src: Path, warnings: list[str] | None) -> bool:
    """Check what ``src`` references: a missing glTF buffer is an :class:`InputError`; a missing
    material library or texture is one warning line each (appended to ``warnings``), and the geometry
    loads without it, as Blender, MeshLab and trimesh do.  Returns True when the source is an OBJ whose
    every material library is missing (its materials are then the default one)."""
    deps = dependencies(src)
    seen = set()
    for path, kind in deps:
        if path.is_file() or path in seen:
            continue
        seen.add(path)
        name = path.relative_to(src.parent.resolve()).as_posix()
        if kind == "buffer":
            raise _err(src, f"references missing file {name!r}")
        if warnings is not None:
            if kind == "mtl":
                warnings.append(f"{src}: material library {name!r} is missing: default material used")
            else:
                warnings.append(f"{src}: texture {name!r} is missing: loaded without it")
    mtls = [p for p, kind in deps if kind == "mtl"]
    return bool(mtls) and not any(p.is_file() for p in mtls)


# ----------------------------------------------------------------------------------------------
# Parsing and flattening
# ----------------------------------------------------------------------------------------------

def _check_stl(src: Path) -> None:
    """A binary STL states its triangle count: a file of the wrong size is truncated (or padded)."""
    size = src.stat().st_size
    with open(src, "rb") as f:
        head = f.read(84)
    if head[:5].lower() == b"solid" and b"facet" in open(src, "rb").read(4096):
        return  # ASCII STL; trimesh reports its own errors
    if size < 84:
        raise _err(src, f"truncated STL: {size} bytes, a binary STL header alone is 84")
    (count,) = struct.unpack_from("<I", head, 80)
    if 84 + 50 * count != size:
        raise _err(src, f"truncated or malformed binary STL: header says {count} triangles "
                        f"({84 + 50 * count} bytes), file has {size} bytes")


def _parse(src: Path):
    import trimesh  # noqa: PLC0415 (bake-side, heavy)

    if src.suffix.lower() == ".stl":
        _check_stl(src)

    class _Resolver(trimesh.resolvers.FilePathResolver):
        """Files beside the source; accepts Windows separators (many MTLs use ``.\\tex.jpg``)."""

        def get(self, name):
            return super().get(name.replace("\\", "/"))

    try:
        return trimesh.load(str(src), force="scene", process=False, resolver=_Resolver(str(src)))
    except InputError:
        raise
    except IndexError as err:
        raise _err(src, f"face index out of range ({err})") from None
    except Exception as err:  # trimesh raises many kinds for malformed files
        msg = str(err).strip().splitlines()[0] if str(err).strip() else err.__class__.__name__
        raise _err(src, f"cannot read {src.suffix.lower()[1:].upper()} file ({msg[:200]})") from None


def _texture_array(image) -> np.ndarray | None:
    if image is None:
        return None
    arr = np.asarray(image.convert("RGBA"), dtype=np.uint8)
    return np.ascontiguousarray(arr)


def _material(visual, src: Path, no_mtl: bool = False) -> MaterialData:
    """Convert a trimesh visual's material to MaterialData (glTF PBR subset).  ``no_mtl``: an OBJ
    without a readable material library (trimesh then invents one)."""
    mat = getattr(visual, "material", None)
    if mat is None:
        if getattr(visual, "kind", None) in ("face", "vertex"):
            colors = np.asarray(visual.face_colors if visual.kind == "face" else visual.vertex_colors)
            c = colors.reshape(-1, 4).mean(axis=0) / 255.0 if len(colors) else np.ones(4)
            return MaterialData(base_color_factor=tuple(float(x) for x in c))
        return MaterialData()
    import trimesh  # noqa: PLC0415

    name = getattr(mat, "name", None) or "material"
    if isinstance(mat, trimesh.visual.material.SimpleMaterial):
        if src.suffix.lower() == ".obj" and (no_mtl or not _obj_mtllibs(src)):
            return MaterialData(name="default")  # trimesh invents a 2x2 image for OBJ UVs without MTL
        image = getattr(mat, "image", None)
        diffuse = np.asarray(getattr(mat, "diffuse", [255, 255, 255, 255]), dtype=np.float64).reshape(-1)
        factor = (diffuse[:4] / 255.0) if diffuse.size >= 4 else np.ones(4)
        if image is not None:
            factor = np.ones(4)  # OBJ: Kd multiplies map_Kd in some tools, not in others; texture wins
        alpha_mode = "BLEND" if factor[3] < 1.0 else "OPAQUE"
        tex = _texture_array(image)
        if tex is not None and (tex[..., 3] < 255).any():
            alpha_mode = "MASK"
        return MaterialData(name=str(name), base_color_factor=tuple(float(x) for x in factor),
                            alpha_mode=alpha_mode, texture=tex)
    # PBRMaterial
    factor = getattr(mat, "baseColorFactor", None)
    factor = np.ones(4) if factor is None else np.asarray(factor, dtype=np.float64).reshape(-1)
    if factor.max(initial=0) > 1.0:  # trimesh sometimes stores uint8
        factor = factor / 255.0
    if factor.size == 3:
        factor = np.append(factor, 1.0)
    alpha_mode = (getattr(mat, "alphaMode", None) or "OPAQUE").upper()
    if alpha_mode not in ("OPAQUE", "MASK", "BLEND"):
        alpha_mode = "OPAQUE"
    cutoff = getattr(mat, "alphaCutoff", None)
    return MaterialData(name=str(name), base_color_factor=tuple(float(x) for x in factor[:4]),
                        alpha_mode=alpha_mode, alpha_cutoff=0.5 if cutoff is None else float(cutoff),
                        double_sided=bool(getattr(mat, "doubleSided", False)),
                        texture=_texture_array(getattr(mat, "baseColorTexture", None)))


def _material_key(m: MaterialData) -> tuple:
    tex = None if m.texture is None else (m.texture.shape, hash(m.texture.tobytes()))
    return (m.name, m.base_color_factor, m.alpha_mode, m.alpha_cutoff, m.double_sided, tex)


@dataclass
class _Piece:
    """One flattened primitive: positions (n,3) f64, faces (f,3) int64, optional (n,3) normals and
    (n,2) uvs, and its material index."""

    positions: np.ndarray
    faces: np.ndarray
    normals: np.ndarray | None
    uvs: np.ndarray | None
    material: int


def _flatten(scene, src: Path, no_mtl: bool = False) -> tuple[list[_Piece], list[MaterialData]]:
    """Every (node, geometry) placement of the scene, transformed to the scene's root frame."""
    import trimesh  # noqa: PLC0415

    pieces: list[_Piece] = []
    materials: list[MaterialData] = []
    keys: dict[tuple, int] = {}
    mat_cache: dict[int, int] = {}
    for node in scene.graph.nodes_geometry:
        transform, geom_name = scene.graph[node]
        geom = scene.geometry.get(geom_name)
        if not isinstance(geom, trimesh.Trimesh) or len(geom.faces) == 0:
            continue
        vid = id(geom.visual)
        if vid not in mat_cache:
            mat = _material(geom.visual, src, no_mtl)
            k = _material_key(mat)
            if k not in keys:
                keys[k] = len(materials)
                materials.append(mat)
            mat_cache[vid] = keys[k]
        faces = np.asarray(geom.faces, dtype=np.int64)
        verts = np.asarray(geom.vertices, dtype=np.float64)
        if faces.size and (faces.min() < 0 or faces.max() >= len(verts)):
            raise _err(src, f"face index out of range (mesh {geom_name!r} has {len(verts)} vertices, "
                            f"a face refers to {int(faces.max() if faces.max() >= len(verts) else faces.min())})")
        if not np.isfinite(verts).all():
            bad = int((~np.isfinite(verts)).any(axis=1).sum())
            raise _err(src, f"{bad} vertex positions are NaN or infinite")
        T = np.asarray(transform, dtype=np.float64)
        pos = verts @ T[:3, :3].T + T[:3, 3]
        normals = geom._cache.cache.get("vertex_normals")
        if normals is not None and len(normals) == len(verts):
            n = np.asarray(normals, dtype=np.float64) @ np.linalg.inv(T[:3, :3])  # inverse transpose
            ln = np.linalg.norm(n, axis=1, keepdims=True)
            normals = np.divide(n, ln, out=np.zeros_like(n), where=ln > 0)
        else:
            normals = None
        uv = getattr(geom.visual, "uv", None)
        uv = None if uv is None or len(uv) != len(verts) else np.asarray(uv, dtype=np.float64)
        if np.linalg.det(T[:3, :3]) < 0:  # a mirroring node flips winding
            faces = faces[:, ::-1]
        pieces.append(_Piece(pos, faces, normals, uv, mat_cache[vid]))
    return pieces, materials


def _check_geometry(src: Path, pieces: list[_Piece]) -> None:
    if not pieces:
        raise _err(src, "contains no triangles (empty mesh)")
    for p in pieces:
        if not np.isfinite(p.positions).all():
            bad = int((~np.isfinite(p.positions)).any(axis=1).sum())
            raise _err(src, f"{bad} vertex positions are NaN or infinite")
        if p.uvs is not None and not np.isfinite(p.uvs).all():
            raise _err(src, "texture coordinates are NaN or infinite")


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


# ----------------------------------------------------------------------------------------------
# The driver
# ----------------------------------------------------------------------------------------------

def source_problem(src: Path) -> str | None:
    """Why ``src`` cannot be a source at all (missing, not a file, an unsupported type), or None.
    The same words alone and in a batch."""
    if not src.exists():
        return "no such file"
    if not src.is_file():
        return "is not a file"
    if src.suffix.lower() not in SUPPORTED:
        return f"unsupported file type {src.suffix or '(none)'!r} (expected one of {', '.join(SUPPORTED)})"
    return None


def load_groups(src: str | Path, warnings: list[str] | None = None
                ) -> tuple[list[Group], list[MaterialData], dict]:
    """Read ``src`` and return its cleaned material groups, materials and hygiene counts.

    ``warnings`` receives one line (naming the file) per problem the load works around: a missing
    material library (default material) or texture image (untextured).
    """
    src = Path(src)
    problem = source_problem(src)
    if problem:
        raise _err(src, problem)
    if src.stat().st_size == 0:
        raise _err(src, "is empty (0 bytes)")
    no_mtl = missing_dependencies(src, warnings)
    scene = _parse(src)
    pieces, materials = _flatten(scene, src, no_mtl)
    _check_geometry(src, pieces)
    stats: dict = {"input_triangles": int(sum(len(p.faces) for p in pieces))}
    groups = []
    for m in range(len(materials)):
        mine = [p for p in pieces if p.material == m]
        if not mine:
            continue
        g = clean_group(m, mine, stats)
        if g is not None:
            groups.append(g)
    if not groups:
        raise _err(src, "contains no usable triangles (all degenerate)")
    # drop materials no group uses, renumber
    used = sorted({g.material for g in groups})
    renum = {m: i for i, m in enumerate(used)}
    for g in groups:
        g.material = renum[g.material]
    materials = [materials[m] for m in used]
    return groups, materials, stats


def load_mesh(src: str | Path, warnings: list[str] | None = None) -> SourceMesh:
    """Read, flatten and clean a source file into LOD0 (see the module docstring and
    :func:`load_groups` for ``warnings``)."""
    groups, materials, stats = load_groups(src, warnings)
    lod0 = groups_to_level(groups, "source")
    return SourceMesh(lod0=lod0, materials=materials, source_name=Path(src).name, hygiene=stats)
