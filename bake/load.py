"""Read a source mesh (glTF 2.0 .glb/.gltf, OBJ+MTL, PLY, STL) into a cleaned :class:`SourceMesh`.

Stages, in order (each a small function): check the file and what it references
(:func:`source_dependencies`), parse it with trimesh (:func:`_parse`), flatten the scene graph with node
transforms applied (:func:`_flatten`), convert materials (:func:`_material`), check the numbers
(:func:`_check_geometry`), then clean it (:func:`instlod.bake.clean.clean_group`: merge duplicate vertices, drop degenerate
and duplicate faces and unreferenced vertices) and split vertices where attributes differ
(:func:`to_level`).  trimesh is imported here only: this is the bake side.

Every failure is an :class:`InputError` whose message is one line naming the file and the problem.  A
missing material library or texture image is not a failure: the geometry loads without it and the
loader adds one warning line (:func:`missing_dependencies`).
"""
from __future__ import annotations

import io
import json
import math
import struct
import warnings as _warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from instlod.bake import sources
from instlod.bake.clean import Group, _Piece, clean_group, groups_to_level  # noqa: F401 (re-exported)
from instlod.bake.mesh import MaterialData, SourceMesh
from instlod.bake.sources import SUPPORTED, source_problem  # noqa: F401 (the loader's words, re-exported)
from instlod.runtime import limits as _limits
from instlod.runtime.errors import InputError, printable
from instlod.runtime.limits import Limits


def _err(path: Path, problem: str) -> InputError:
    return InputError(printable(f"{path}: {problem}"))


# ----------------------------------------------------------------------------------------------
# What a source file references (the one resolver: instlod.bake.sources)
# ----------------------------------------------------------------------------------------------

def dependencies(src: str | Path, limits: Limits = _limits.DEFAULT) -> list[tuple[Path, str]]:
    """(path, kind) of every file a source uses besides itself, in file order (:func:`sources.resolve`:
    "buffer", "image", "mtl", "map", "texture").  Missing files are listed too; an MTL that is missing
    names no maps.

    Raises :class:`InputError` for a reference that leaves the source's folder (``../``, an absolute
    path, a URI with a scheme other than ``data:``) or that is no regular file.
    """
    return [(r.path, r.kind) for r in sources.resolve(src, limits).refs]


def source_dependencies(src: str | Path, limits: Limits = _limits.DEFAULT) -> list[Path]:
    """The files a source uses besides itself (glTF buffers and images, OBJ's MTLs and their
    ``map_Kd`` images, a PLY's ``TextureFile``): exactly what the loader reads, sorted, free of
    duplicates, missing ones too (the loader reports them).  Raises :class:`InputError` as
    :func:`dependencies` does."""
    return sources.resolve(src, limits).files()


def missing_dependencies(res: sources.Resolved, warnings: list[str] | None) -> bool:
    """Check what the source references: a missing glTF buffer is an :class:`InputError`; a missing
    material library or texture is one warning line each (appended to ``warnings``), and the geometry
    loads without it, as Blender, MeshLab and trimesh do.  Returns True when the source is an OBJ whose
    every material library is missing (its materials are then the default one)."""
    src = res.src
    seen = set()
    for ref in res.refs:
        if ref.exists or ref.path in seen:
            continue
        seen.add(ref.path)
        name = ref.relative(src)
        if ref.kind == "buffer":
            raise _err(src, f"references missing file {name!r}")
        if warnings is not None:
            if ref.kind == "mtl":
                warnings.append(f"{src}: material library {name!r} is missing: default material used")
            else:
                warnings.append(f"{src}: texture {name!r} is missing: loaded without it")
    return bool(res.mtls) and not any(lib.readable for lib in res.mtls)


# ----------------------------------------------------------------------------------------------
# Parsing and flattening
# ----------------------------------------------------------------------------------------------

def _check_stl(src: Path, data: bytes) -> None:
    """A binary STL states its triangle count: a file of the wrong size is truncated (or padded)."""
    size = len(data)
    if data[:5].lower() == b"solid" and b"facet" in data[:4096]:
        return  # ASCII STL; trimesh reports its own errors
    if size < 84:
        raise _err(src, f"truncated STL: {size} bytes, a binary STL header alone is 84")
    (count,) = struct.unpack_from("<I", data, 80)
    if 84 + 50 * count != size:
        raise _err(src, f"truncated or malformed binary STL: header says {count} triangles "
                        f"({84 + 50 * count} bytes), file has {size} bytes")


_PLY_SIZES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2,
              "uint16": 2, "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4,
              "double": 8, "float64": 8}


def _check_ply(src: Path, data: bytes, limits: Limits) -> None:
    """The element counts a PLY header declares must fit the file (at least 1 byte per ASCII value,
    the property sizes in binary), and its faces the triangle limit: checked before trimesh allocates."""
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        return  # trimesh reports its own errors
    binary, need, elements = False, 0, []
    for raw in data[:end].splitlines():
        words = sources.decode_text(raw).split()
        if not words:
            continue
        if words[0] == "format" and len(words) > 1:
            binary = words[1].startswith("binary")
        elif words[0] == "element" and len(words) >= 3:
            try:
                count = int(words[2])
            except ValueError:
                raise _err(src, f"malformed PLY header: element {words[1]!r} has count {words[2]!r}") from None
            if count < 0:
                raise _err(src, f"malformed PLY header: element {words[1]!r} has count {count}")
            elements.append([words[1], count, 0])
        elif words[0] == "property" and elements:
            if len(words) >= 5 and words[1] == "list":  # a count and at least one item each
                elements[-1][2] += _PLY_SIZES.get(words[2], 1) + _PLY_SIZES.get(words[3], 1)
            elif len(words) >= 3:
                elements[-1][2] += _PLY_SIZES.get(words[1], 1)
    for name, count, size in elements:
        need += count * (size if binary else max(1, size // 4) * 2)
        if name == "face" and count > limits.triangles:
            raise _err(src, f"declares {_limits.over('triangles', count, limits.triangles, 'faces')}")
    body = len(data) - data.find(b"\n", end) - 1
    if need > body:
        declared = ", ".join(f"{c:,} {n!r}" for n, c, _ in elements)
        raise _err(src, f"truncated PLY: its header declares {declared} elements (at least {need:,} bytes), "
                        f"the file has {body:,} after the header")


class _Served:
    """What trimesh may read besides the source: exactly the files :func:`sources.resolve` found, by
    the names trimesh asks for (size-capped, regular files only); any other name is not found.  Images
    are checked on the way: one that cannot be identified is a warning (and is not handed on), one over
    ``limits.pixels`` an error raised when the parse returns (trimesh swallows what its resolver
    raises)."""

    def __init__(self, res: sources.Resolved, served: dict, limits: Limits, warnings: list[str] | None):
        self.res, self.served, self.limits = res, served, limits
        self.warnings = warnings if warnings is not None else []
        self.file_name = res.src.name
        self.errors: list[InputError] = []
        self.unreadable: set[str] = set()  # material names whose texture could not be read

    def get(self, name):
        item = self.served.get(name)
        if item is None:
            raise FileNotFoundError(name)
        if isinstance(item, bytes):
            return item
        ref, materials = item
        if not ref.exists:  # warned as missing (missing_dependencies)
            self.unreadable.update(materials)
            raise FileNotFoundError(name)
        src = self.res.src
        try:
            data = sources.read_file(ref.path, self.res.budget, owner=src, what=ref.what(src))
        except InputError as err:
            self.errors.append(err)
            raise FileNotFoundError(name) from None
        if ref.kind in ("image", "map", "texture"):
            problem = _image_problem(data)
            if problem is not None:
                if problem.startswith("has "):
                    self.errors.append(_err(src, f"texture {ref.relative(src)!r} {problem}"))
                else:
                    self.warnings.append(f"{src}: texture {ref.relative(src)!r} cannot be read ({problem}): "
                                         f"loaded without it")
                    self.unreadable.update(materials)
                raise FileNotFoundError(name)
            size = _image_size(data)
            if size is not None and size[0] * size[1] > self.limits.pixels:
                self.errors.append(_err(src, f"texture {ref.relative(src)!r} has {size[0]} x {size[1]} = "
                                             f"{_limits.over('pixels', size[0] * size[1], self.limits.pixels, 'pixels')}"))
                raise FileNotFoundError(name)
        return data

    def __getitem__(self, name):
        return self.get(name)

    def __contains__(self, name):
        return name in self.served

    def keys(self):
        return iter(self.served)

    def namespaced(self, namespace):
        return self

    def write(self, name, data):
        raise OSError("the loader writes nothing")


def _image_size(data: bytes) -> tuple[int, int] | None:
    from PIL import Image  # noqa: PLC0415

    try:
        with Image.open(io.BytesIO(data)) as im:
            return im.size
    except Exception:  # noqa: BLE001 (_image_problem says why)
        return None


def _image_problem(data: bytes) -> str | None:
    """Why PIL cannot even identify ``data`` as an image (header only: nothing is decoded), or None."""
    from PIL import Image, UnidentifiedImageError  # noqa: PLC0415

    try:
        with Image.open(io.BytesIO(data)):
            return None
    except UnidentifiedImageError:
        return "not an image format the loader knows"
    except Exception as err:  # noqa: BLE001 (PIL raises many kinds for malformed files)
        return sources._first_line(err)


def _trimesh_input(res: sources.Resolved, limits: Limits) -> tuple[bytes, dict]:
    """(the bytes trimesh parses, {name trimesh asks for: bytes, or (Reference, material names)})."""
    src = res.src
    ext = src.suffix.lower()
    data = sources.read_file(src, res.budget)
    served: dict = {}
    if ext in (".gltf", ".glb"):
        if res.gltf_changed:  # hand trimesh the JSON made valid Unicode
            text = json.dumps(res.gltf, ensure_ascii=False).encode("utf-8")
            if ext == ".glb":
                _, past = sources.glb_chunks(src, data)
                text += b" " * ((-len(text)) % 4)
                rest = data[past:]
                body = struct.pack("<II", len(text), 0x4E4F534A) + text + rest
                data = struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body
            else:
                data = text
        by_image = _gltf_image_materials(res.gltf)
        for ref in res.refs:
            served[ref.name] = (ref, by_image.get(ref.name, set()))
    elif ext == ".obj":
        data, served = obj_for_trimesh(res, data)
    elif ext == ".ply":
        _check_ply(src, data, limits)
        for ref in res.refs:
            served[ref.name] = (ref, set())
    elif ext == ".stl":
        _check_stl(src, data)
    return data, served


def _gltf_image_materials(doc: dict) -> dict[str, set[str]]:
    """{image URI: names of the materials whose base colour uses it} (checked JSON)."""
    images, textures = doc.get("images", []), doc.get("textures", [])
    out: dict[str, set[str]] = {}
    for m in doc.get("materials", []):
        tex = (m.get("pbrMetallicRoughness") or {}).get("baseColorTexture")
        if not tex:
            continue
        source = textures[tex["index"]].get("source")
        if source is not None and "uri" in images[source]:
            out.setdefault(images[source]["uri"], set()).add(m.get("name") or "")
    return out


#: The names the loader hands trimesh for an OBJ's merged material library and its images.
MERGED_MTL = "instlod-materials.mtl"


def obj_for_trimesh(res: sources.Resolved, data: bytes) -> tuple[bytes, dict]:
    """The OBJ as trimesh reads it: one ``mtllib`` line first naming every library merged
    (:data:`MERGED_MTL`; trimesh takes the first ``mtllib`` text anywhere, comments included, and one
    library only), each ``map_Kd`` renamed to the image :func:`sources.resolve` found; UTF-8 (a line
    that is not UTF-8 read as Latin-1)."""
    text = sources.decode_text(data)
    lines, served = [], {}
    for lib in res.mtls:
        if not lib.readable:
            continue
        material = None
        for i, line in enumerate(lib.lines):
            words = line.split()
            if words and words[0].lower() == "newmtl":
                material = " ".join(words[1:])
            if i in lib.maps:
                k = lib.maps[i]
                token = f"instlod-map-{k}"
                served[token] = (res.refs[k], {material} if material is not None else set())
                lines.append(f"map_Kd {token}")
            else:
                lines.append(line)
    if lines:
        served[MERGED_MTL] = "\n".join(lines).encode("utf-8") + b"\n"
    # Always first: with no library, trimesh finds this one, is told it does not exist, and reads none.
    return (f"mtllib {MERGED_MTL}\n" + text).encode("utf-8"), served


def _quiet_trimesh() -> None:
    """trimesh logs what it works around (a texture it could not open, with a traceback) through
    ``logging``; with no handler configured Python prints that on stderr.  The loader says what
    matters in one line of its own: trimesh's log goes to a null handler."""
    import logging  # noqa: PLC0415

    log = logging.getLogger("trimesh")
    if not any(isinstance(h, logging.NullHandler) for h in log.handlers):
        log.addHandler(logging.NullHandler())
    log.propagate = False


def _parse(src: Path, res: sources.Resolved, limits: Limits, warnings: list[str] | None):
    import trimesh  # noqa: PLC0415 (bake-side, heavy)
    from PIL import Image  # noqa: PLC0415

    _quiet_trimesh()

    data, served = _trimesh_input(res, limits)
    resolver = _Served(res, served, limits, warnings)
    ext = src.suffix.lower()[1:]
    old_max = Image.MAX_IMAGE_PIXELS
    Image.MAX_IMAGE_PIXELS = None  # the pixel limit is ours (limits.pixels), checked before decoding
    try:
        # file_type as the whole path: trimesh names geometry after the file, and opens nothing itself.
        # Hostile numbers make numpy warn inside trimesh: what matters is checked after, in one line.
        with _warnings.catch_warnings(), np.errstate(all="ignore"):
            _warnings.simplefilter("ignore")
            scene = trimesh.load(io.BytesIO(data), file_type=str(src.absolute()), force="scene", process=False,
                                 resolver=resolver)
    except InputError:
        raise
    except MemoryError:
        raise
    except Exception as err:  # trimesh raises many kinds for malformed files
        if resolver.errors:  # what the resolver refused (a limit, a FIFO) made trimesh fail: say that
            raise resolver.errors[0] from None
        if isinstance(err, IndexError):
            raise _err(src, f"face index out of range ({err})") from None
        if isinstance(err, RecursionError):
            raise _err(src, f"cannot read {ext.upper()} file (nested too deeply)") from None
        raise _err(src, f"cannot read {ext.upper()} file ({sources._first_line(err)})") from None
    finally:
        Image.MAX_IMAGE_PIXELS = old_max
    if resolver.errors:
        raise resolver.errors[0]
    return scene, resolver


#: Largest coordinate a source may have, after its node transforms (object units).  Positions are
#: stored as float32 (3.4e38) and squared on the way (areas, distances); the runtime places a pack
#: whose radius plus centre stays below 1e30 (``instlod.runtime.scene.MAX_COORDINATE``).
MAX_COORDINATE = 1e29


@dataclass
class _Context:
    """What the stages after the parse need to know about the load."""

    src: Path
    limits: Limits
    warnings: list[str]
    no_mtl: bool
    resolver: _Served | None = None
    textured: set[str] | None = None  # material names whose source names a texture

    def warn(self, line: str) -> None:
        if line not in self.warnings:
            self.warnings.append(line)


def _texture_array(image, ctx: _Context, material: str) -> np.ndarray | None:
    """(H, W, 4) uint8 RGBA of a trimesh texture image, or None.  Its size is checked against
    ``limits.pixels`` before it is decoded; an image that fails to decode is a warning (untextured)."""
    if image is None:
        if ctx.textured and material in ctx.textured and ctx.resolver is not None \
                and material not in ctx.resolver.unreadable:  # (a missing or unreadable file: warned)
            ctx.warn(f"{ctx.src}: the texture of material {material!r} cannot be read: loaded without it")
        return None
    try:
        w, h = (int(x) for x in image.size)
    except (AttributeError, TypeError, ValueError):
        return None
    if w * h > ctx.limits.pixels:
        raise _err(ctx.src, f"the texture of material {material!r} has {w} x {h} = "
                            f"{_limits.over('pixels', w * h, ctx.limits.pixels, 'pixels')}")
    if w < 1 or h < 1:
        ctx.warn(f"{ctx.src}: the texture of material {material!r} is empty ({w} x {h}): loaded without it")
        return None
    try:
        arr = np.asarray(image.convert("RGBA"), dtype=np.uint8)
    except MemoryError:
        raise
    except Exception as err:  # noqa: BLE001 (PIL: truncated data, bad compression, ...)
        ctx.warn(f"{ctx.src}: the texture of material {material!r} cannot be decoded "
                 f"({sources._first_line(err)}): loaded without it")
        return None
    return np.ascontiguousarray(arr)


def _material(visual, ctx: _Context) -> MaterialData:
    """Convert a trimesh visual's material to MaterialData (glTF PBR subset).  ``ctx.no_mtl``: an OBJ
    without a readable material library (trimesh then invents one)."""
    src = ctx.src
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
        if src.suffix.lower() == ".obj" and ctx.no_mtl:
            return MaterialData(name="default")  # trimesh invents a 2x2 image for OBJ UVs without MTL
        image = getattr(mat, "image", None)
        diffuse = np.asarray(getattr(mat, "diffuse", [255, 255, 255, 255]), dtype=np.float64).reshape(-1)
        factor = (diffuse[:4] / 255.0) if diffuse.size >= 4 else np.ones(4)
        if not np.isfinite(factor).all():
            factor = np.ones(4)
        factor = np.clip(factor, 0.0, 1.0)
        if image is not None:
            factor = np.ones(4)  # OBJ: Kd multiplies map_Kd in some tools, not in others; texture wins
        alpha_mode = "BLEND" if factor[3] < 1.0 else "OPAQUE"
        tex = _texture_array(image, ctx, str(name))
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
    if factor.size < 4 or not np.isfinite(factor).all():
        factor = np.ones(4)
    alpha_mode = (getattr(mat, "alphaMode", None) or "OPAQUE")
    alpha_mode = alpha_mode.upper() if isinstance(alpha_mode, str) else "OPAQUE"
    if alpha_mode not in ("OPAQUE", "MASK", "BLEND"):
        alpha_mode = "OPAQUE"
    cutoff = getattr(mat, "alphaCutoff", None)
    try:
        cutoff = 0.5 if cutoff is None or not math.isfinite(float(cutoff)) else float(cutoff)
    except (TypeError, ValueError, OverflowError):
        cutoff = 0.5
    return MaterialData(name=str(name), base_color_factor=tuple(float(x) for x in np.clip(factor[:4], 0, 1)),
                        alpha_mode=alpha_mode, alpha_cutoff=cutoff,
                        double_sided=bool(getattr(mat, "doubleSided", False)),
                        texture=_texture_array(getattr(mat, "baseColorTexture", None), ctx, str(name)))


def _material_key(m: MaterialData) -> tuple:
    tex = None if m.texture is None else (m.texture.shape, hash(m.texture.tobytes()))
    return (m.name, m.base_color_factor, m.alpha_mode, m.alpha_cutoff, m.double_sided, tex)


def _placements(scene, src: Path, limits: Limits) -> list[tuple]:
    """(transform, geometry name, geometry) of every placement of a triangle mesh, after checking
    their shapes and that their triangles together stay within ``limits.triangles`` (before any is
    transformed or copied)."""
    import trimesh  # noqa: PLC0415

    out, total = [], 0
    for node in scene.graph.nodes_geometry:
        transform, geom_name = scene.graph[node]
        geom = scene.geometry.get(geom_name)
        if not isinstance(geom, trimesh.Trimesh) or len(geom.faces) == 0:
            continue
        verts, faces = np.asarray(geom.vertices), np.asarray(geom.faces)
        if verts.ndim != 2 or verts.shape[1] != 3:
            raise _err(src, f"mesh {str(geom_name)[:80]!r}: vertex positions must be 3D, found shape {verts.shape}")
        if faces.ndim != 2 or faces.shape[1] != 3:
            raise _err(src, f"mesh {str(geom_name)[:80]!r}: faces must be triangles, found shape {faces.shape}")
        total += len(faces)
        if total > limits.triangles:
            raise _err(src, f"places at least {_limits.over('triangles', total, limits.triangles, 'triangles')}")
        out.append((transform, geom_name, geom))
    return out


def _flatten(scene, ctx: _Context) -> tuple[list[_Piece], list[MaterialData]]:
    """Every (node, geometry) placement of the scene, transformed to the scene's root frame."""
    src = ctx.src
    pieces: list[_Piece] = []
    materials: list[MaterialData] = []
    keys: dict[tuple, int] = {}
    mat_cache: dict[int, int] = {}
    for transform, geom_name, geom in _placements(scene, src, ctx.limits):
        vid = id(geom.visual)
        if vid not in mat_cache:
            mat = _material(geom.visual, ctx)
            k = _material_key(mat)
            if k not in keys:
                keys[k] = len(materials)
                materials.append(mat)
            mat_cache[vid] = keys[k]
        faces = np.asarray(geom.faces, dtype=np.int64)
        verts = np.asarray(geom.vertices, dtype=np.float64)
        if faces.size and (faces.min() < 0 or faces.max() >= len(verts)):
            raise _err(src, f"face index out of range (mesh {str(geom_name)[:80]!r} has {len(verts)} vertices, "
                            f"a face refers to {int(faces.max() if faces.max() >= len(verts) else faces.min())})")
        if not np.isfinite(verts).all():
            bad = int((~np.isfinite(verts)).any(axis=1).sum())
            raise _err(src, f"{bad} vertex positions are NaN or infinite")
        T = np.asarray(transform, dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all() or np.abs(T).max() > MAX_COORDINATE:
            big = float(np.abs(T).max()) if T.size and np.isfinite(T).all() else math.inf
            raise _err(src, f"a node transform (of mesh {str(geom_name)[:80]!r}) has entries up to {big:.3g}; "
                            f"at most {MAX_COORDINATE:g} is supported")
        with np.errstate(over="ignore", invalid="ignore"):
            pos = verts @ T[:3, :3].T + T[:3, 3]
        reach = float(np.abs(pos).max(initial=0.0)) if np.isfinite(pos).all() else math.inf
        if not reach <= MAX_COORDINATE:
            raise _err(src, f"vertex coordinates reach {reach:.3g} (after node transforms); at most "
                            f"{MAX_COORDINATE:g} is supported (positions are stored as float32)")
        normals = geom._cache.cache.get("vertex_normals")
        linear = T[:3, :3]
        det = float(np.linalg.det(linear))
        if normals is not None and len(normals) == len(verts) and det != 0.0 and math.isfinite(det):
            with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
                n = np.asarray(normals, dtype=np.float64) @ np.linalg.inv(linear)  # inverse transpose
                ln = np.linalg.norm(n, axis=1, keepdims=True)
                normals = np.divide(n, ln, out=np.zeros_like(n), where=(ln > 0) & np.isfinite(ln))
            if not np.isfinite(normals).all():
                normals = None
        else:
            normals = None
        uv = getattr(geom.visual, "uv", None)
        uv = None if uv is None or len(uv) != len(verts) else np.asarray(uv, dtype=np.float64)
        if uv is not None and (uv.ndim != 2 or uv.shape[1] != 2):
            uv = None
        if det < 0:  # a mirroring node flips winding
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
# The driver
# ----------------------------------------------------------------------------------------------

def load_groups(src: str | Path, warnings: list[str] | None = None, *, limits: Limits | None = None
                ) -> tuple[list[Group], list[MaterialData], dict]:
    """Read ``src`` and return its cleaned material groups, materials and hygiene counts.

    ``warnings`` receives one line (naming the file) per problem the load works around: a missing
    material library (default material), a texture image missing or unreadable (untextured).
    ``limits`` (default :data:`instlod.runtime.limits.DEFAULT`) bound what the file may declare: its
    bytes, its triangles after flattening, its textures' pixels; each is checked before it is expanded.
    """
    src = Path(src)
    limits = limits or _limits.DEFAULT
    warnings = warnings if warnings is not None else []
    problem = source_problem(src)
    if problem:
        raise _err(src, problem)
    if src.stat().st_size == 0:
        raise _err(src, "is empty (0 bytes)")
    res = sources.resolve(src, limits)
    missing_dependencies(res, warnings)
    no_mtl = src.suffix.lower() == ".obj" and not any(lib.readable for lib in res.mtls)
    ctx = _Context(src, limits, warnings, no_mtl, textured=res.textured_materials)
    scene, ctx.resolver = _parse(src, res, limits, warnings)
    pieces, materials = _flatten(scene, ctx)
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
    _check_float32(src, groups)
    # drop materials no group uses, renumber
    used = sorted({g.material for g in groups})
    renum = {m: i for i, m in enumerate(used)}
    for g in groups:
        g.material = renum[g.material]
    materials = [materials[m] for m in used]
    return groups, materials, stats


def _check_float32(src: Path, groups: list[Group]) -> None:
    """LOD0 as the pack stores it (float32 positions) must keep some area: a 1e-6 triangle 1e7 from the
    origin collapses to a point (float32 resolves ~1 unit there), and every ratio of areas after it
    would divide by zero."""
    for g in groups:
        p = g.positions.astype(np.float32).astype(np.float64)
        a, b, c = p[g.faces[:, 0]], p[g.faces[:, 1]], p[g.faces[:, 2]]
        if (np.linalg.norm(np.cross(b - a, c - a), axis=1) > 0).any():
            return
    pos = np.concatenate([g.positions for g in groups])
    lo, hi = pos.min(axis=0), pos.max(axis=0)
    size = float(np.linalg.norm(hi - lo))
    far = float(np.abs((lo + hi) / 2).max())
    raise _err(src, f"the mesh is {size:.3g} units across at {far:.3g} units from the origin: its "
                    f"triangles have no area once stored as float32 (move it nearer the origin)")


def load_mesh(src: str | Path, warnings: list[str] | None = None, *, limits: Limits | None = None) -> SourceMesh:
    """Read, flatten and clean a source file into LOD0 (see the module docstring and
    :func:`load_groups` for ``warnings`` and ``limits``)."""
    groups, materials, stats = load_groups(src, warnings, limits=limits)
    lod0 = groups_to_level(groups, "source")
    return SourceMesh(lod0=lod0, materials=materials, source_name=Path(src).name, hygiene=stats)
