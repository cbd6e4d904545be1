"""A small glTF 2.0 writer: buffers, accessors, images, materials, meshes, nodes; ``.glb`` or ``.gltf``.

Only what instlod exports, built in memory and written at the end (nothing half-written: every file is
written to a temporary name in its folder and renamed, the ``.gltf`` last, after its ``.bin`` and
images).  With ``compress=True``, vertex, index and instance data go through ``EXT_meshopt_compression``
(meshoptimizer's vertex codec version 0 in ``ATTRIBUTES`` mode, its index codec in ``TRIANGLES`` mode;
the uncompressed layout lives in a fallback buffer with no data, so the extension is required).

Conventions are glTF's: +Y up, metres (a pack's object space is already that), UV origin top-left,
counter-clockwise front faces, sRGB base-colour textures with straight alpha.
"""
from __future__ import annotations

import json
import os
import struct
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

#: glTF component types and the numpy dtypes that carry them.
FLOAT, UNSIGNED_SHORT, UNSIGNED_INT = 5126, 5123, 5125
ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER = 34962, 34963
_TYPES = {1: "SCALAR", 2: "VEC2", 3: "VEC3", 4: "VEC4"}
#: Samplers: linear with mipmaps; repeating (mesh textures) or clamped (imposter views).
REPEAT, CLAMP_TO_EDGE = 10497, 33071
LINEAR, LINEAR_MIPMAP_LINEAR = 9729, 9987

MESHOPT = "EXT_meshopt_compression"
#: EXT_meshopt_compression specifies version 0 of the vertex codec (header byte 0xa0).
GLTF_VERTEX_VERSION = 0


def _align(n: int, to: int = 4) -> int:
    return n + (-n) % to


class Document:
    """A glTF document being built.

    Parameters
    ----------
    binary : True for ``.glb`` (one file: JSON and binary chunks, images inside), False for ``.gltf``
        (JSON, ``<stem>.bin`` and one PNG a image beside it).
    stem : the file stem the companion files of a ``.gltf`` are named after.
    compress : encode vertex, index and instance buffers with ``EXT_meshopt_compression``.
    generator : ``asset.generator``.
    """

    def __init__(self, *, binary: bool = True, stem: str = "scene", compress: bool = False,
                 generator: str = "instlod"):
        self.binary = binary
        self.stem = stem
        self.compress = compress
        self.json: dict[str, Any] = {"asset": {"version": "2.0", "generator": generator},
                                     "scene": 0, "scenes": [{"nodes": []}]}
        self._bin = bytearray()          # buffer 0: the data (compressed streams where compress)
        self._fallback = 0               # buffer 1 (compress): the uncompressed layout, no data
        self._used: set[str] = set()
        self._required: set[str] = set()
        self.files: dict[str, bytes] = {}  # companion files of a .gltf: name -> bytes
        self._samplers: dict[int, int] = {}

    # -- generic -------------------------------------------------------------------------------

    def _add(self, key: str, obj: dict) -> int:
        self.json.setdefault(key, []).append(obj)
        return len(self.json[key]) - 1

    def use_extension(self, name: str, *, required: bool = False) -> None:
        self._used.add(name)
        if required:
            self._required.add(name)

    def _append(self, data: bytes) -> int:
        """Append ``data`` to buffer 0 on a 4-byte boundary; returns its offset."""
        self._bin.extend(b"\x00" * ((-len(self._bin)) % 4))
        offset = len(self._bin)
        self._bin.extend(data)
        return offset

    def buffer_view(self, data: bytes, *, target: int | None = None, stride: int | None = None) -> int:
        view = {"buffer": 0, "byteOffset": self._append(data), "byteLength": len(data)}
        if stride is not None:
            view["byteStride"] = stride
        if target is not None:
            view["target"] = target
        return self._add("bufferViews", view)

    def _meshopt_view(self, stream: bytes, nbytes: int, *, mode: str, count: int, stride: int,
                      target: int | None, view_stride: bool) -> int:
        self.use_extension(MESHOPT, required=True)
        offset = self._append(stream)
        view = {"buffer": 1, "byteOffset": self._fallback, "byteLength": nbytes,
                "extensions": {MESHOPT: {"buffer": 0, "byteOffset": offset, "byteLength": len(stream),
                                         "byteStride": stride, "mode": mode, "count": count}}}
        self._fallback = _align(self._fallback + nbytes)
        if view_stride:
            view["byteStride"] = stride
        if target is not None:
            view["target"] = target
        return self._add("bufferViews", view)

    # -- accessors -------------------------------------------------------------------------------

    def attribute(self, values: np.ndarray, *, minmax: bool = False, target: int | None = ARRAY_BUFFER) -> int:
        """An accessor for (n, k) float32 ``values`` (k in 1..4) in a bufferView of its own (vertex
        attributes: ``target`` ARRAY_BUFFER; instance attributes: ``target=None``).  ``minmax``: write
        the accessor's ``min`` and ``max`` (POSITION needs them)."""
        a = np.ascontiguousarray(values, dtype=np.float32)
        if a.ndim == 1:
            a = a[:, None]
        n, k = a.shape
        if n == 0 or k not in _TYPES:
            raise ValueError(f"an attribute needs (n >= 1, 1..4) values, not shape {a.shape}")
        stride = 4 * k
        vertex = target is not None
        if self.compress:
            mo = _meshoptimizer()
            mo.encode_vertex_version(GLTF_VERTEX_VERSION)
            stream = mo.encode_vertex_buffer(a, n, stride)
            view = self._meshopt_view(stream, a.nbytes, mode="ATTRIBUTES", count=n, stride=stride,
                                      target=target, view_stride=vertex)
        else:
            view = self.buffer_view(a.tobytes(), target=target, stride=stride if vertex else None)
        acc = {"bufferView": view, "componentType": FLOAT, "count": n, "type": _TYPES[k]}
        if minmax:
            acc["min"] = [float(x) for x in a.min(axis=0)]
            acc["max"] = [float(x) for x in a.max(axis=0)]
        return self._add("accessors", acc)

    def indices(self, triangles: np.ndarray, vertex_count: int) -> int:
        """An accessor for (m, 3) triangles into ``vertex_count`` vertices: unsigned short where every
        index fits below 65535 (the primitive-restart value), else unsigned int."""
        t = np.ascontiguousarray(triangles, dtype=np.uint32).reshape(-1)
        if t.size == 0 or t.size % 3:
            raise ValueError(f"indices must be a non-empty triangle list, not {t.size} indices")
        short = vertex_count <= 65535
        data = t.astype(np.uint16) if short else t
        size = 2 if short else 4
        if self.compress:
            mo = _meshoptimizer()
            mo.encode_index_version(1)
            stream = mo.encode_index_buffer(t, t.size, vertex_count)
            view = self._meshopt_view(stream, data.nbytes, mode="TRIANGLES", count=t.size, stride=size,
                                      target=ELEMENT_ARRAY_BUFFER, view_stride=False)
        else:
            view = self.buffer_view(data.tobytes(), target=ELEMENT_ARRAY_BUFFER)
        return self._add("accessors", {"bufferView": view, "componentType": UNSIGNED_SHORT if short else UNSIGNED_INT,
                                       "count": int(t.size), "type": "SCALAR"})

    # -- images, textures, materials -------------------------------------------------------------

    def image(self, png: bytes, name: str) -> int:
        """A PNG image: inside the ``.glb``, or ``<stem>_<name>.png`` beside the ``.gltf`` (``<name>.png``
        when the name already starts with the stem)."""
        if self.binary:
            return self._add("images", {"name": name, "mimeType": "image/png", "bufferView": self.buffer_view(png)})
        uri = f"{name}.png" if name.startswith(f"{self.stem}_") else f"{self.stem}_{name}.png"
        if uri in self.files:
            raise ValueError(f"two images named {uri!r}")
        self.files[uri] = png
        return self._add("images", {"name": name, "uri": uri})

    def sampler(self, wrap: int = REPEAT) -> int:
        if wrap not in self._samplers:
            self._samplers[wrap] = self._add("samplers", {"magFilter": LINEAR, "minFilter": LINEAR_MIPMAP_LINEAR,
                                                          "wrapS": wrap, "wrapT": wrap})
        return self._samplers[wrap]

    def texture(self, image: int, wrap: int = REPEAT) -> int:
        return self._add("textures", {"source": image, "sampler": self.sampler(wrap)})

    def material(self, material: dict) -> int:
        return self._add("materials", material)

    # -- meshes and nodes -------------------------------------------------------------------------

    def mesh(self, name: str, primitives: list[dict]) -> int:
        if not primitives:
            raise ValueError(f"mesh {name!r} has no primitive")
        return self._add("meshes", {"name": name, "primitives": primitives})

    def node(self, node: dict, *, root: bool = False) -> int:
        i = self._add("nodes", node)
        if root:
            self.json["scenes"][0]["nodes"].append(i)
        return i

    # -- output ------------------------------------------------------------------------------------

    def finish(self) -> dict:
        """The glTF JSON, with the buffers and extension lists filled in."""
        doc = dict(self.json)
        buffers = []
        if self._bin or self.compress:
            buf = {"byteLength": len(self._bin)}
            if not self.binary:
                buf["uri"] = f"{self.stem}.bin"
            buffers.append(buf)
        if self.compress and self._fallback:
            buffers.append({"byteLength": self._fallback, "extensions": {MESHOPT: {"fallback": True}}})
        if buffers:
            doc["buffers"] = buffers
        if self._used:
            doc["extensionsUsed"] = sorted(self._used)
        if self._required:
            doc["extensionsRequired"] = sorted(self._required)
        return doc

    def encode(self) -> dict[str, bytes]:
        """File name (relative to the output's folder; the main file under ``""``) -> bytes."""
        doc = self.finish()
        text = json.dumps(doc, separators=(",", ":"), ensure_ascii=True, allow_nan=False).encode("utf-8")
        if not self.binary:
            files = dict(self.files)
            if self._bin:
                files[f"{self.stem}.bin"] = bytes(self._bin)
            files[""] = text
            return files
        text += b" " * ((-len(text)) % 4)
        binary = bytes(self._bin) + b"\x00" * ((-len(self._bin)) % 4)
        chunks = struct.pack("<II", len(text), 0x4E4F534A) + text
        if binary:
            chunks += struct.pack("<II", len(binary), 0x004E4942) + binary
        return {"": struct.pack("<III", 0x46546C67, 2, 12 + len(chunks)) + chunks}

    def write(self, path: str | os.PathLike) -> list[Path]:
        """Write the document to ``path`` (``.glb`` or ``.gltf``; its folder is created).  Every file
        goes to a temporary name first and is renamed once all are written, the main file last, so a
        reader never sees a partial file or a ``.gltf`` whose companions are missing.  Returns the files."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        files = self.encode()
        order = [name for name in files if name] + [""]
        temps: list[tuple[str, Path]] = []
        try:
            for name in order:
                target = path if name == "" else path.parent / name
                fd, tmp = tempfile.mkstemp(prefix=target.name + ".tmp-", dir=target.parent)
                temps.append((name, Path(tmp)))
                with os.fdopen(fd, "wb") as f:
                    f.write(files[name])
                    f.flush()
                    os.fsync(f.fileno())
                os.chmod(tmp, 0o644)
            written = []
            for name, tmp in temps:
                target = path if name == "" else path.parent / name
                os.replace(tmp, target)
                written.append(target)
            return written
        except BaseException:
            for _, tmp in temps:
                try:
                    tmp.unlink()
                except FileNotFoundError:
                    pass
            raise


def _meshoptimizer():
    import meshoptimizer  # noqa: PLC0415 (a runtime dependency; only for --compress)

    return meshoptimizer
