"""The .lodpack format: the reader, and the one import for the writer and the format's constants
(:mod:`instlod.runtime.pack_write`, :mod:`instlod.runtime.pack_checks`, :mod:`instlod.runtime.pack_format`;
numpy only).

The byte layout and the manifest are documented in ``docs/pack-format.md``; this module is its
reference implementation.  Summary::

    offset  size  field
    0       8     magic  b"LODPACK\\0"
    8       2     major version (uint16 little endian)
    10      2     minor version (uint16 little endian)
    12      4     flags (uint32, 0)
    16      8     manifest length in bytes (uint64)
    24      32    SHA-256 of the manifest bytes
    56      n     manifest: UTF-8 JSON, keys sorted, no whitespace
    ...           blobs, each starting on a 64-byte boundary, in manifest order

The reader never unpickles.  Opening a pack reads the header and the manifest only; a blob (a level's
array, a texture) is read, checksummed and validated the first time it is used.  The writer is atomic
(temporary file in the same folder, fsync, rename) and deterministic (no time stamps; the manifest is
canonical JSON), so the same content gives byte-identical files.
"""
from __future__ import annotations

import hashlib
import json
import os
import re
import stat
import threading
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from instlod.runtime import limits as _limits
from instlod.runtime.errors import LevelNotHeldError, PackFormatError, PackNotFoundError
from instlod.runtime.limits import Limits
from instlod.runtime.pack_format import (FORMAT_NAME, FORMAT_VERSION, LEVEL_AREA_VERSION, PARTIAL_VERSION,
                                         MESHOPT_VERSION, BASE_VERSION, LEVEL_AREA_KEYS, MAGIC, HEADER,
                                         ALIGN, MAX_MANIFEST_BYTES, MAX_BLOBS, MAX_LEVELS, MAX_DIM,
                                         MAX_PARTIAL_TEXT, MAX_AREA_VIEWS, _NAME_RE, _DTYPES, _ENCODINGS,
                                         _fail, _finite, _refuse_constant, _count, json_safe)  # noqa: F401  (re-exported)
from instlod.runtime.pack_write import (COMPRESSIONS, atomic_write, canonical_json, check_writable,  # noqa: F401
                                        lowest_version, write_pack)
from instlod.runtime.pack_checks import _PARTIAL_KEYS, _check_manifest, _check_partial  # noqa: F401


# ----------------------------------------------------------------------------------------------
# Reading
# ----------------------------------------------------------------------------------------------

def _open_regular(path: Path):
    """``path`` opened for reading without blocking, refused unless what was opened is a regular file
    (a file swapped for a FIFO after the ``stat`` that checked it is caught here)."""
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise _fail(path, "not a regular file")
    return os.fdopen(fd, "rb")


class _BlobReader:
    """Reads, checks and caches named blobs of one pack file.  Thread-safe."""

    def __init__(self, path: Path, data_start: int, file_size: int, blobs: Mapping[str, Any]):
        self.path = path
        self.data_start = data_start
        self.file_size = file_size
        self.meta = blobs
        self._cache: dict[str, np.ndarray] = {}
        self._fail = lambda problem: _fail(path, problem)
        self._lock = threading.Lock()
        self.bytes_read = 0

    def loaded_bytes(self) -> int:
        return sum(a.nbytes for a in self._cache.values())

    def is_loaded(self, name: str) -> bool:
        return name in self._cache

    def check_declared(self, name: str, shape: tuple, dtype: str, what: str) -> None:
        """Refuse blob ``name`` if the table declares another shape or dtype than ``what`` needs,
        before anything is read or allocated."""
        meta = self.meta.get(name)
        if meta is None:
            raise _fail(self.path, f"manifest refers to a missing blob {name!r}")
        if tuple(meta["shape"]) != tuple(shape) or meta["dtype"] != dtype:
            raise _fail(self.path, f"{what} must be {tuple(shape)} {np.dtype(dtype).name}, found "
                                   f"{tuple(meta['shape'])} {np.dtype(meta['dtype']).name}")

    def get(self, name: str) -> np.ndarray:
        arr = self._cache.get(name)
        if arr is not None:
            return arr
        with self._lock:
            arr = self._cache.get(name)
            if arr is None:
                arr = self._read(name)
                self._cache[name] = arr
        return arr

    def get_many(self, names: list[str]) -> None:
        """Read, check and cache every blob of ``names`` not yet cached, with one read of the file
        where they lie together (a level's arrays do: the writer stores them side by side)."""
        if all(n in self._cache for n in names):
            return
        with self._lock:
            todo = sorted({n for n in names if n not in self._cache}, key=lambda n: self._meta(n)["offset"])
            if not todo:
                return
            first = self.meta[todo[0]]
            span = max(self.meta[n]["offset"] + self.meta[n]["nbytes"] for n in todo) - first["offset"]
            if len(todo) == 1 or span > sum(self.meta[n]["nbytes"] for n in todo) + ALIGN * len(todo):
                for n in todo:  # apart in the file: each its own read
                    self._cache[n] = self._read(n)
                return
            base = first["offset"]
            data = self._bytes(todo[0], span=span, names=todo)
            view = memoryview(data)
            for n in todo:
                m = self.meta[n]
                self._cache[n] = self._decode(n, view[m["offset"] - base:m["offset"] - base + m["nbytes"]])

    def finite_by_construction(self, name: str) -> bool:
        """Whether blob ``name`` decodes to finite numbers whatever its stream holds: a quantized meshopt
        vertex stream (integers times a power-of-two step plus a finite offset, the entry checked so
        that no value can exceed float32: ``codec._check_quantized``), which needs no finite check."""
        m = self.meta[name].get("meshopt")
        return isinstance(m, Mapping) and m.get("quantized") is not None

    def _meta(self, name: str) -> Mapping[str, Any]:
        meta = self.meta.get(name)
        if meta is None:
            raise _fail(self.path, f"manifest refers to a missing blob {name!r}")
        return meta

    def _read(self, name: str) -> np.ndarray:
        return self._decode(name, self._bytes(name))

    def _bytes(self, name: str, span: int | None = None, names: list[str] = ()) -> bytes:
        """The stored bytes of blob ``name``, or ``span`` bytes from its start: those of ``names``
        (in file order, ``name`` the first); a short read names the first blob it cuts."""
        meta = self._meta(name)
        start = self.data_start + meta["offset"]
        size = meta["nbytes"] if span is None else span
        try:
            with _open_regular(self.path) as f:
                f.seek(start)
                data = f.read(size)
        except OSError as err:  # removed or replaced since it was opened
            raise _fail(self.path, f"cannot read blob {name!r} ({err.strerror or err})") from err
        if len(data) != size:
            base = meta["offset"]
            cut = next((n for n in names if self.meta[n]["offset"] - base + self.meta[n]["nbytes"] > len(data)), name)
            raise _fail(self.path, f"blob {cut!r} is truncated")
        return data

    def _decode(self, name: str, data) -> np.ndarray:
        """Blob ``name``'s array from its stored bytes (``data``: bytes or a memoryview of them, the
        length already checked): checksum, then the encoding's decoding and checks."""
        meta = self.meta[name]
        self.bytes_read += len(data)
        if hashlib.sha256(data).hexdigest() != meta["sha256"]:
            raise _fail(self.path, f"blob {name!r} fails its checksum (corrupt file)")
        if meta["encoding"] == "meshopt":
            from instlod.runtime import codec  # noqa: PLC0415 (meshoptimizer, only for meshopt blobs)

            arr = codec.decode(name, meta, bytes(data) if isinstance(data, memoryview) else data, self._fail)
            arr.flags.writeable = False
            return arr
        if meta["encoding"] == "zlib":
            try:
                d = zlib.decompressobj()
                raw = d.decompress(data, meta["raw_nbytes"])
                if d.unconsumed_tail or not d.eof:
                    raise zlib.error("length mismatch")
            except zlib.error as err:
                raise _fail(self.path, f"blob {name!r} does not decompress ({err})") from err
        else:
            raw = data
        if len(raw) != meta["raw_nbytes"]:
            raise _fail(self.path, f"blob {name!r} has {len(raw)} bytes, manifest says {meta['raw_nbytes']}")
        arr = np.frombuffer(raw, dtype=np.dtype(meta["dtype"])).reshape(meta["shape"])
        arr.flags.writeable = False
        return arr


def _check_blob_table(path: Path, blobs: Any, data_start: int, file_size: int, limits: Limits,
                      version: tuple[int, int] = FORMAT_VERSION) -> None:
    """Every blob entry well-formed, inside the file, and within ``limits`` once inflated (from the
    declared sizes: nothing is read or inflated here); a meshopt entry's counts, strides and stream
    lengths checked against its shape (:func:`instlod.runtime.codec.check_entry`), and only in a pack
    of format 1.4 or later."""
    if not isinstance(blobs, dict):
        raise _fail(path, "manifest 'blobs' is not an object")
    if len(blobs) > MAX_BLOBS:
        raise _fail(path, f"manifest lists {len(blobs)} blobs (limit {MAX_BLOBS})")
    for name, m in blobs.items():
        if not isinstance(name, str) or not _NAME_RE.fullmatch(name):
            raise _fail(path, f"bad blob name {name!r}")
        if not isinstance(m, dict):
            raise _fail(path, f"blob {name!r}: entry is not an object")
        try:
            offset, nbytes, raw_nbytes = m["offset"], m["nbytes"], m["raw_nbytes"]
            dtype, shape, encoding, digest = m["dtype"], m["shape"], m["encoding"], m["sha256"]
        except KeyError as err:
            raise _fail(path, f"blob {name!r}: missing field {err.args[0]!r}") from None
        for key, v in (("offset", offset), ("nbytes", nbytes), ("raw_nbytes", raw_nbytes)):
            if type(v) is not int or v < 0:
                raise _fail(path, f"blob {name!r}: {key} must be a non-negative integer, not {v!r}")
        if not isinstance(dtype, str) or dtype not in _DTYPES:
            raise _fail(path, f"blob {name!r}: unsupported dtype {dtype!r}")
        if not isinstance(encoding, str) or encoding not in _ENCODINGS:
            raise _fail(path, f"blob {name!r}: unknown encoding {encoding!r}")
        if not isinstance(digest, str) or not re.fullmatch(r"[0-9a-f]{64}", digest):
            raise _fail(path, f"blob {name!r}: bad sha256")
        if (not isinstance(shape, list) or len(shape) > 4
                or not all(type(s) is int and 0 <= s < MAX_DIM for s in shape)):
            raise _fail(path, f"blob {name!r}: bad shape {shape!r}")
        count = 1
        for s in shape:
            count *= s
        if count * np.dtype(dtype).itemsize != raw_nbytes:
            raise _fail(path, f"blob {name!r}: shape {shape} and dtype {dtype} need "
                              f"{count * np.dtype(dtype).itemsize} bytes, manifest says {raw_nbytes}")
        if max(raw_nbytes, nbytes) > limits.blob_bytes:
            raise _fail(path, f"blob {name!r} exceeds the limit of one blob: it inflates to "
                              f"{_limits.over('blob-bytes', max(raw_nbytes, nbytes), limits.blob_bytes, 'bytes')}")
        if encoding == "raw" and nbytes != raw_nbytes:
            raise _fail(path, f"blob {name!r}: raw blob with nbytes != raw_nbytes")
        if data_start + offset + nbytes > file_size:
            raise _fail(path, f"blob {name!r} lies beyond the end of the file (truncated?)")
        if encoding == "meshopt":
            if tuple(version) < MESHOPT_VERSION:
                raise _fail(path, f"blob {name!r}: the meshopt encoding needs format "
                                  f"{MESHOPT_VERSION[0]}.{MESHOPT_VERSION[1]}, the pack says "
                                  f"{version[0]}.{version[1]}")
            from instlod.runtime import codec  # noqa: PLC0415 (numpy only until a stream is decoded)

            codec.check_entry(name, m, lambda problem: _fail(path, problem), limits.blob_bytes)
    total = sum(m["raw_nbytes"] for m in blobs.values())
    if total > limits.pack_bytes:
        raise _fail(path, f"its blobs exceed the limit of one pack: they inflate to "
                          f"{_limits.over('pack-bytes', total, limits.pack_bytes, 'bytes')}")


def _read_manifest(path: Path) -> tuple[dict, int, int, tuple[int, int]]:
    try:
        st = path.stat()
    except FileNotFoundError as err:
        raise PackNotFoundError(f"{path}: cannot read ({err.strerror or err})") from err
    except OSError as err:
        raise PackFormatError(f"{path}: cannot read ({err.strerror or err})") from err
    try:
        if not stat.S_ISREG(st.st_mode):
            raise _fail(path, "not a regular file")
        size = st.st_size
        with _open_regular(path) as f:
            head = f.read(HEADER.size)
            if head[:len(MAGIC)] != MAGIC:
                raise _fail(path, "not a .lodpack file (bad magic bytes)")
            if len(head) < HEADER.size:
                raise _fail(path, f"truncated .lodpack file ({len(head)} bytes, the header alone is {HEADER.size})")
            magic, major, minor, flags, mlen, mdigest = HEADER.unpack(head)
            if major > FORMAT_VERSION[0]:
                raise _fail(path, f"pack format version {major}.{minor} is newer than this reader "
                                  f"({FORMAT_VERSION[0]}.{FORMAT_VERSION[1]}); upgrade instlod")
            if major < 1:
                raise _fail(path, f"unknown pack format version {major}.{minor}")
            if mlen > MAX_MANIFEST_BYTES or HEADER.size + mlen > size:
                raise _fail(path, f"manifest length {mlen} does not fit the file of {size} bytes")
            mbytes = f.read(mlen)
    except OSError as err:
        raise PackFormatError(f"{path}: cannot read ({err.strerror or err})") from err
    if len(mbytes) != mlen:
        raise _fail(path, "manifest is truncated")
    if hashlib.sha256(mbytes).digest() != mdigest:
        raise _fail(path, "manifest fails its checksum (corrupt file)")
    try:
        manifest = json.loads(mbytes.decode("utf-8"), parse_constant=_refuse_constant)
    except (UnicodeDecodeError, ValueError, RecursionError) as err:  # ValueError: also >4300-digit ints
        raise _fail(path, f"manifest is not valid JSON ({err})") from err
    if not isinstance(manifest, dict):
        raise _fail(path, "manifest is not a JSON object")
    if manifest.get("format") != FORMAT_NAME:
        raise _fail(path, f"format is {manifest.get('format')!r}, expected {FORMAT_NAME!r}")
    if manifest.get("version") != f"{major}.{minor}":
        raise _fail(path, f"manifest version {manifest.get('version')!r} disagrees with header {major}.{minor}")
    data_start = HEADER.size + mlen
    data_start += (-data_start) % ALIGN
    return manifest, data_start, size, (major, minor)


@dataclass(frozen=True)
class Material:
    """A material of the pack (glTF metallic-roughness subset, unlit use).

    ``base_color_factor``: (4,) float RGBA in [0, 1], linear.  ``alpha_mode``: "OPAQUE", "MASK" or
    "BLEND"; ``alpha_cutoff`` applies to MASK.  ``base_color_texture`` is read lazily: (H, W, 4) uint8
    RGBA, row 0 the top of the image (see docs/conventions.md for the UV origin), or None.
    """

    name: str
    base_color_factor: tuple[float, float, float, float]
    alpha_mode: str
    alpha_cutoff: float
    double_sided: bool
    texture_blob: str | None
    _reader: Any = None

    @property
    def base_color_texture(self) -> np.ndarray | None:
        if self.texture_blob is None:
            return None
        tex = self._reader.get(self.texture_blob)
        if tex.dtype != np.uint8 or tex.ndim != 3 or tex.shape[2] != 4 or tex.shape[0] < 1 or tex.shape[1] < 1:
            raise _fail(self._reader.path, f"material {self.name!r}: texture must be (H, W, 4) uint8 with "
                                           f"H, W >= 1, found {tex.shape} {tex.dtype}")
        return tex


class Level:
    """One level of detail.  Arrays are read from the file the first time they are used.

    Attributes
    ----------
    index : int, 0 = the original mesh.
    triangles, vertices : counts (from the manifest, without reading arrays).
    error_max, error_rms : float, symmetric Hausdorff distance to LOD0 in object units (0 for LOD0).
    groups : list of (material index, first triangle, triangle count); the groups tile ``indices``.
    positions : (n, 3) float32, object space, object units.
    indices : (m, 3) uint32 into positions, counter-clockwise front faces, all groups together.
    normals : (n, 3) float32 unit vectors, object space, or None.
    uvs : (n, 2) float32 texture coordinates (origin bottom-left), or None.
    """

    def __init__(self, pack: "Pack", entry: Mapping[str, Any]):
        self._pack = pack
        self._entry = entry
        self.index: int = entry["index"]
        #: False for a level a partial pack does not hold (its counts and measured error are known,
        #: its arrays are not in the file; reading them raises :class:`LevelNotHeldError`).
        self.held: bool = entry.get("arrays") is not None
        self.triangles: int = entry["triangles"]
        self.vertices: int = entry["vertices"]
        self.error_max: float = float(entry["error_max"])
        self.error_rms: float = float(entry["error_rms"])
        self.uv_source: str = entry.get("uv_source", "none")
        #: surface area / LOD0's surface area (thin parts that collapse lower it); 1.0 if not recorded
        self.area_ratio: float = float(entry.get("area_ratio", 1.0))
        #: (format 1.2) the side of the square of area the level loses or adds, against LOD0, in its
        #: worst imposter view, object units; 0 where not recorded (older packs)
        self.coverage_loss: float = float(entry.get("coverage_loss", 0.0))
        #: False where the pack records no coverage for the level (packs before 1.2; a scene-aware bake
        #: whose scene draws only the imposter does not measure it): ``coverage_loss`` is then 0
        self.coverage_recorded: bool = "coverage_loss" in entry or self.index == 0
        self.groups: list[tuple[int, int, int]] = [(g["material"], g["first"], g["count"])
                                                  for g in entry["groups"]]
        self._checked = False

    def _get(self, key: str) -> np.ndarray | None:
        if not self.held:
            raise LevelNotHeldError(f"{self._pack.path}: level {self.index} is not held by this partial pack "
                                    f"(baked for {self._pack.partial['scene']}, holds "
                                    f"{held_text(self._pack.partial['levels_held'], self._pack.has_imposter)})")
        name = self._entry["arrays"].get(key)
        if name is None:
            return None
        if not self._checked:
            self._validate()
        return self._pack._reader.get(name)

    def _validate(self) -> None:
        """Check shapes, dtypes and index ranges once, when the level is first used."""
        r = self._pack._reader
        path = self._pack.path
        arrays = self._entry["arrays"]
        # the declared shapes first: nothing is read or decoded for a level whose table disagrees
        r.check_declared(arrays["positions"], (self.vertices, 3), "<f4", f"level {self.index}: positions")
        r.check_declared(arrays["indices"], (self.triangles, 3), "<u4", f"level {self.index}: indices")
        for role, columns in (("normals", 3), ("uvs", 2)):
            if arrays.get(role) is not None:
                r.check_declared(arrays[role], (self.vertices, columns), "<f4", f"level {self.index}: {role}")
        r.get_many([arrays[role] for role in ("positions", "indices", "normals", "uvs") if arrays.get(role)])
        pos = r.get(arrays["positions"])
        idx = r.get(arrays["indices"])
        if pos.dtype != np.float32 or pos.ndim != 2 or pos.shape[1] != 3:  # (the count: check_declared)
            raise _fail(path, f"level {self.index}: positions must be ({self.vertices}, 3) float32, "
                              f"found {pos.shape} {pos.dtype}")
        if idx.dtype != np.uint32 or idx.ndim != 2 or idx.shape[1] != 3 or idx.shape[0] != self.triangles:
            raise _fail(path, f"level {self.index}: indices must be ({self.triangles}, 3) uint32, "
                              f"found {idx.shape} {idx.dtype}")
        if idx.size and int(idx.max()) >= pos.shape[0]:
            raise _fail(path, f"level {self.index}: index {int(idx.max())} out of range for "
                              f"{pos.shape[0]} vertices")
        if not r.finite_by_construction(arrays["positions"]) and not np.isfinite(pos).all():
            raise _fail(path, f"level {self.index}: positions are not all finite")
        for key, width in (("normals", 3), ("uvs", 2)):
            name = arrays.get(key)
            if name is not None:
                a = r.get(name)
                if a.dtype != np.float32 or a.shape != (self.vertices, width):
                    raise _fail(path, f"level {self.index}: {key} must be ({self.vertices}, {width}) "
                                      f"float32, found {a.shape} {a.dtype}")
                if not r.finite_by_construction(name) and not np.isfinite(a).all():  # texture lookups index with them
                    raise _fail(path, f"level {self.index}: {key} are not all finite")
        self._checked = True

    @property
    def positions(self) -> np.ndarray:
        return self._get("positions")

    @property
    def indices(self) -> np.ndarray:
        return self._get("indices")

    @property
    def normals(self) -> np.ndarray | None:
        return self._get("normals")

    @property
    def uvs(self) -> np.ndarray | None:
        return self._get("uvs")

    @property
    def loaded(self) -> bool:
        """True once this level's arrays have been read from the file (never for a level not held)."""
        return self.held and self._pack._reader.is_loaded(self._entry["arrays"]["positions"])

    def group_indices(self, group: int) -> np.ndarray:
        """(k, 3) uint32 triangles of group number ``group`` (a view into ``indices``)."""
        _, first, count = self.groups[group]
        return self.indices[first:first + count]

    def face_materials(self) -> np.ndarray:
        """(m,) int32: the material index of every triangle."""
        out = np.empty(self.triangles, np.int32)
        for mat, first, count in self.groups:
            out[first:first + count] = mat
        return out

    def __repr__(self) -> str:
        return (f"Level({self.index}, triangles={self.triangles}, vertices={self.vertices}, "
                f"error_max={self.error_max:.4g}, error_rms={self.error_rms:.4g})")


class Pack:
    """An opened .lodpack.  Only the manifest is read at open; see :class:`Level`."""

    def __init__(self, path: Path, manifest: dict, data_start: int, file_size: int,
                 version: tuple[int, int]):
        self.path = path
        self.manifest = manifest
        self.version = version
        self._reader = _BlobReader(path, data_start, file_size, manifest["blobs"])
        b = manifest["bounds"]
        self.center = np.asarray(b["center"], dtype=np.float64)
        self.radius = float(b["radius"])
        self.bbox_min = np.asarray(b["min"], dtype=np.float64)
        self.bbox_max = np.asarray(b["max"], dtype=np.float64)
        self.up_axis: str = manifest.get("up_axis", "+Y")
        self.source: dict = manifest.get("source") or {}
        self.materials = [Material(m["name"], tuple(float(x) for x in m["base_color_factor"]),
                                   m["alpha_mode"], float(m["alpha_cutoff"]), bool(m["double_sided"]),
                                   m.get("base_color_texture"), self._reader)
                          for m in manifest["materials"]]
        self.levels = [Level(self, e) for e in manifest["levels"]]
        #: None for a full pack; for a partial one (format 1.3) the manifest's ``partial`` entry:
        #: ``scene`` (the scene file it was baked for, relative to the pack's folder),
        #: ``scene_sha256``, ``pack`` (its name in the scene), ``inputs_sha256`` (what the plan was
        #: computed from) and ``levels_held`` (the mesh levels whose arrays the file holds).
        self.partial: dict | None = manifest.get("partial")
        self._imposter = None
        if manifest.get("imposter") is not None:  # its entry is checked now, once; pixels on first use
            from instlod.runtime.imposter import Imposter  # noqa: PLC0415 (optional part of the format)
            self._imposter = Imposter(self, manifest["imposter"])

    @property
    def has_imposter(self) -> bool:
        return self.manifest.get("imposter") is not None

    @property
    def held_levels(self) -> list[int]:
        """Indices of the mesh levels whose arrays this file holds (every level for a full pack)."""
        return [lv.index for lv in self.levels if lv.held]

    @property
    def imposter(self):
        """The imposter atlas (see ``instlod.runtime.imposter``), or None if the pack has none."""
        return self._imposter

    def blob(self, name: str) -> np.ndarray:
        """Read (and cache) a named blob; for modules that extend the format."""
        return self._reader.get(name)

    @property
    def loaded_bytes(self) -> int:
        """Bytes of arrays read from this pack and held in memory so far."""
        return self._reader.loaded_bytes()

    def level_summaries(self) -> list[dict]:
        """One dict per level, from the manifest alone: the per-level shape of every JSON document
        the command prints (``instlod info``, ``bake`` and batch ``--json``; ``docs/cli.md``).

        Keys: ``index``, ``triangles``, ``vertices``, ``error_max``, ``error_rms`` (object units),
        ``error_max_rel`` (error_max / bounding-sphere radius), ``coverage_loss`` (object units: the
        side of the square of on-screen area it loses or adds in its worst imposter view, 0 where not
        recorded) and ``coverage_loss_rel`` (/ radius), ``coverage_recorded`` (False where the pack
        records no coverage: before format 1.2, or not measured by a scene-aware bake whose scene draws
        only the imposter), ``area_ratio`` (surface area / LOD0's),
        ``uv_source``, ``ratio`` (the requested fraction of LOD0's triangles; None where nothing was
        requested, e.g. the convex-hull level) and ``ratio_achieved`` (triangles / LOD0's triangles).
        """
        n0 = self.levels[0].triangles if self.levels else 0
        out = []
        for i, lv in enumerate(self.levels):
            ratio = self.manifest["levels"][i].get("ratio")
            out.append({"index": lv.index, "triangles": lv.triangles, "vertices": lv.vertices,
                        "error_max": lv.error_max, "error_rms": lv.error_rms,
                        "error_max_rel": lv.error_max / self.radius if self.radius > 0 else 0.0,
                        "coverage_loss": lv.coverage_loss,
                        "coverage_loss_rel": lv.coverage_loss / self.radius if self.radius > 0 else 0.0,
                        "coverage_recorded": lv.coverage_recorded,
                        "area_ratio": lv.area_ratio, "uv_source": lv.uv_source,
                        "ratio": float(ratio) if _finite(ratio) else None,
                        "ratio_achieved": lv.triangles / n0 if n0 > 0 else 0.0})
        return out

    #: The parts of a pack :meth:`parts` counts, by blob name prefix.
    PARTS = (("levels", "levels/"), ("textures", "textures/"), ("atlas", "imposter/"))

    def parts(self) -> dict:
        """Bytes per part of the file, from the blob table (nothing read): ``manifest`` (the header, the
        manifest and its padding), ``levels`` (every level's arrays), ``textures`` (material textures),
        ``atlas`` (the imposter's), ``other`` (blobs of no known part), ``padding`` (the zero bytes that
        align blobs).  Each is ``{"bytes": stored, "decoded_bytes": the arrays it decodes to,
        "encodings": sorted list}``; the ``bytes`` add up to the file size."""
        out = {"manifest": {"bytes": self._reader.data_start, "decoded_bytes": self._reader.data_start,
                            "encodings": []}}
        for part, _ in self.PARTS + (("other", None),):
            out[part] = {"bytes": 0, "decoded_bytes": 0, "encodings": set()}
        used = 0
        for name, b in self.manifest["blobs"].items():
            part = next((p for p, prefix in self.PARTS if name.startswith(prefix)), "other")
            out[part]["bytes"] += b["nbytes"]
            out[part]["decoded_bytes"] += b["raw_nbytes"]
            out[part]["encodings"].add(b["encoding"])
            used += b["nbytes"]
        for part in out.values():
            part["encodings"] = sorted(part["encodings"])
        pad = self._reader.file_size - self._reader.data_start - used
        out["padding"] = {"bytes": pad, "decoded_bytes": 0, "encodings": []}
        return out

    def info(self) -> dict:
        """The summary that ``instlod info --json`` prints: valid JSON whatever the manifest holds
        (a non-finite number in a key nothing checks is None)."""
        imp = self.manifest.get("imposter")
        return json_safe({
            "path": str(self.path),
            "format": self.manifest["format"],
            "version": self.manifest["version"],
            "generator": self.manifest.get("generator"),
            "source": self.source,
            "up_axis": self.up_axis,
            "bounds": {"center": self.center.tolist(), "radius": self.radius,
                       "min": self.bbox_min.tolist(), "max": self.bbox_max.tolist()},
            "materials": [{"name": m.name, "alpha_mode": m.alpha_mode, "textured": m.texture_blob is not None}
                          for m in self.materials],
            "levels": self.level_summaries(),
            "imposter": None if imp is None else {k: v for k, v in imp.items() if k != "blobs"},
            "partial": None if self.partial is None else dict(self.partial),
            "file_bytes": self._reader.file_size,
            "parts": self.parts(),
        })

    def __repr__(self) -> str:
        return f"Pack({str(self.path)!r}, levels={len(self.levels)}, version={self.manifest['version']})"


def held_text(levels_held, imposter: bool) -> str:
    """``"LOD1, LOD2 and the imposter"``, ``"the imposter only"``: what a partial pack holds, in words."""
    parts = [f"LOD{i}" for i in levels_held]
    if imposter:
        parts.append("the imposter")
    if not parts:
        return "nothing"
    if len(parts) == 1:
        return parts[0] + (" only" if imposter else "")
    return ", ".join(parts[:-1]) + " and " + parts[-1]


def load_pack(path: str | os.PathLike, *, limits: Limits | None = None) -> Pack:
    """Open a .lodpack: read and check its header and manifest; arrays are read when first used.

    Everything later code relies on is checked here, once: the manifest's structure and numbers, the
    blob table (and the sizes its blobs would inflate to, against ``limits``: default
    :data:`instlod.runtime.limits.DEFAULT`), texture shapes, the imposter entry.  What needs the
    arrays themselves (checksums, index ranges, finite positions, normals and UVs) is checked when a
    level or texture is first used.

    Raises :class:`PackFormatError` (one line naming the file) for anything that is not a valid pack
    of a known major version; :class:`PackNotFoundError` (a ``PackFormatError`` that is also a
    ``FileNotFoundError``) when ``path`` does not exist.
    """
    path = Path(path)
    manifest, data_start, size, version = _read_manifest(path)
    _check_blob_table(path, manifest.get("blobs"), data_start, size, limits or _limits.DEFAULT, version)
    try:
        _check_manifest(path, manifest, version)
        return Pack(path, manifest, data_start, size, version)
    except PackFormatError:
        raise
    except (KeyError, TypeError, ValueError, AttributeError, IndexError, OverflowError) as err:
        raise _fail(path, f"malformed manifest ({type(err).__name__}: {err})") from err
