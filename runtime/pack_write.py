"""Writing .lodpack files: canonical JSON, the blob encodings, the lowest version that describes a
pack, the atomic and deterministic writer (``docs/pack-format.md``; re-exported by
:mod:`instlod.runtime.pack`)."""
from __future__ import annotations

import errno
import hashlib
import json
import os
import tempfile
import zlib
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from instlod.runtime.errors import OutputError
from instlod.runtime.pack_format import (ALPHA_VERSION, FORMAT_NAME, LEVEL_AREA_VERSION, PARTIAL_VERSION, MESHOPT_VERSION, SLAB_VERSION,
                                         BASE_VERSION, LEVEL_AREA_KEYS, MAGIC, HEADER, ALIGN, _NAME_RE,
                                         _DTYPES)  # noqa: F401


# ----------------------------------------------------------------------------------------------
# Writing
# ----------------------------------------------------------------------------------------------

def canonical_json(obj: Any) -> bytes:
    """Sorted keys, no whitespace, ASCII, no NaN: the same value always gives the same bytes (the pack
    manifest, the batch's cache keys and records)."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True,
                      allow_nan=False).encode("utf-8")


def _dtype_code(arr: np.ndarray) -> str:
    code = arr.dtype.newbyteorder("<").str if arr.dtype.byteorder not in "<=|" else arr.dtype.str
    code = code.replace("|", "<")
    if code not in _DTYPES:
        raise TypeError(f"unsupported array dtype {arr.dtype} for a pack blob")
    return code


def atomic_write(path: Path, chunks) -> None:
    """Write ``chunks`` (bytes) to a temporary file in ``path``'s folder, fsync, rename over ``path``:
    readers see the old file or the new one, never a partial one; a failure leaves no temporary file."""
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".tmp-", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            for chunk in chunks:
                f.write(chunk)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def check_writable(path: str | os.PathLike, what: str = "pack") -> None:
    """Raise :class:`OutputError` now, before any work, if ``path`` (a file to write, or with ``what``
    "folder" a folder to create) could not be written: its nearest existing ancestor is not a folder
    in which a file can be created (read-only, a file in the way, no permission).  Leaves nothing
    behind."""
    p = Path(path)
    if p.is_dir() and what != "folder":
        raise OutputError(f"{p}: cannot write the {what} (it is a folder)")
    parent = p if what == "folder" else p.parent
    anc = parent if str(parent) else Path(".")
    while not anc.exists():
        if anc.parent == anc:
            break
        anc = anc.parent
    if not anc.is_dir():
        raise OutputError(f"{p}: cannot write the {what} ({anc} is not a folder)")
    if not os.access(anc, os.W_OK | os.X_OK):
        try:
            read_only = bool(os.statvfs(anc).f_flag & os.ST_RDONLY)
        except (OSError, AttributeError):
            read_only = False
        raise OutputError(f"{p}: cannot write the {what} ({anc} is "
                          f"{'on a read-only file system' if read_only else 'not writable'})")
    try:  # access() says yes to root everywhere: try it (an unnamed file, gone when closed)
        tempfile.TemporaryFile(dir=anc).close()
    except OSError as err:
        why = ("the disk is full" if err.errno in (errno.ENOSPC, errno.EDQUOT) else
               f"{anc} is on a read-only file system" if err.errno == errno.EROFS else f"{anc} is not writable")
        raise OutputError(f"{p}: cannot write the {what} ({why})") from err


#: ``write_pack``'s ``compress`` values: how a blob is stored.
COMPRESSIONS = ("zlib", "meshopt", "meshopt_triangles")


def _encode(name: str, arr: np.ndarray, how: Any) -> tuple[str, bytes, dict | None]:
    """(encoding, stored bytes, meshopt entry or None) of one blob."""
    if how is True:
        how = "zlib"
    if how in (None, False):
        return "raw", arr.tobytes(), None
    if how not in COMPRESSIONS:
        raise ValueError(f"blob {name!r}: compress must be one of {', '.join(COMPRESSIONS)} or a bool, not {how!r}")
    if how == "zlib":
        return "zlib", zlib.compress(arr.tobytes(), 6), None
    if arr.size == 0:  # nothing to encode: an empty array is stored as it is
        return "raw", b"", None
    from instlod.runtime import codec  # noqa: PLC0415 (meshoptimizer, only where streams are written)

    data, entry = codec.encode_triangles(arr) if how == "meshopt_triangles" else codec.encode_vertices(arr)
    return "meshopt", data, entry


def lowest_version(manifest: Mapping[str, Any], blobs: Mapping[str, Mapping[str, Any]]) -> tuple[tuple[int, int], str]:
    """(the lowest format version that describes a pack, what needs it): 1.6 if the imposter entry
    has an ``alpha_scale``, else 1.5 if it has a ``slab_scale``, else 1.4 if any blob is meshopt-encoded, else 1.3 if the manifest has a
    ``partial`` entry, else 1.2 if any level entry has a ``coverage_loss`` or ``projected_area`` key,
    else 1.1."""
    imp = manifest.get("imposter")
    if isinstance(imp, Mapping) and "alpha_scale" in imp:
        return ALPHA_VERSION, "imposter key 'alpha_scale'"
    if isinstance(imp, Mapping) and "slab_scale" in imp:
        return SLAB_VERSION, "imposter key 'slab_scale'"
    meshopt = sorted(name for name, b in blobs.items() if b.get("encoding") == "meshopt")
    if meshopt:
        return MESHOPT_VERSION, f"the meshopt encoding (blob {meshopt[0]!r})"
    if manifest.get("partial") is not None:
        return PARTIAL_VERSION, "manifest key 'partial'"
    levels = manifest.get("levels")
    for i, lv in enumerate(levels if isinstance(levels, (list, tuple)) else ()):
        keys = [k for k in LEVEL_AREA_KEYS if isinstance(lv, Mapping) and k in lv]
        if keys:
            return LEVEL_AREA_VERSION, f"level {i}'s {keys[0]!r}"
    return BASE_VERSION, "a pack"


def write_pack(path: str | os.PathLike, manifest: Mapping[str, Any],
               arrays: Mapping[str, np.ndarray], *, compress: Mapping[str, Any] | None = None,
               version: tuple[int, int] | None = None) -> None:
    """Write a pack atomically and deterministically.

    Parameters
    ----------
    path : output file; written as ``<path>.tmp-*`` in the same folder, fsynced, then renamed.
    manifest : JSON-serialisable dict (without ``format``, ``version`` and ``blobs``, which this adds).
      Blob names referenced from it must be keys of ``arrays``.
    arrays : blob name -> numpy array (C-contiguous copy made here, little endian).
    compress : blob name -> how to store it: ``True`` or ``"zlib"`` zlib-compressed (level 6,
      deterministic); ``"meshopt"`` a vertex array (n, k) in meshoptimizer's vertex codec, as exact
      integers where its values allow (``docs/pack-format.md``); ``"meshopt_triangles"`` (m, 3) uint32
      triangles in its index codec; absent or ``False``: raw.  Both meshopt encodings are lossless.
    version : the format version written; default: the lowest that describes the file
      (:func:`lowest_version`).  A version below one a feature needs (meshopt, ``partial``, a level's
      ``coverage_loss``/``projected_area``) is a ``ValueError``; 1.0 and 1.1 are the caller's choice.
    """
    compress = compress or {}
    blobs: dict[str, dict[str, Any]] = {}
    payloads: list[bytes] = []
    offset = 0
    for name in sorted(arrays):
        if not _NAME_RE.fullmatch(name):
            raise ValueError(f"bad blob name {name!r}")
        arr = np.ascontiguousarray(arrays[name])
        code = _dtype_code(arr)
        arr = arr.astype(np.dtype(code), copy=False)
        encoding, data, mentry = _encode(name, arr, compress.get(name))
        blobs[name] = {"offset": offset, "nbytes": len(data), "raw_nbytes": arr.nbytes, "dtype": code,
                       "shape": list(arr.shape), "encoding": encoding,
                       "sha256": hashlib.sha256(data).hexdigest()}
        if mentry is not None:
            blobs[name]["meshopt"] = mentry
        pad = (-len(data)) % ALIGN
        payloads.append(data + b"\x00" * pad)
        offset += len(data) + pad
    needed, why = lowest_version(manifest, blobs)
    if version is None:
        version = needed
    elif tuple(version) < needed and needed > BASE_VERSION:  # a version the file's content contradicts
        raise ValueError(f"{why} needs format {needed[0]}.{needed[1]}, not {version[0]}.{version[1]}")
    full = dict(manifest)
    full["format"] = FORMAT_NAME
    full["version"] = f"{version[0]}.{version[1]}"
    full["blobs"] = blobs
    mbytes = canonical_json(full)
    header = HEADER.pack(MAGIC, version[0], version[1], 0, len(mbytes), hashlib.sha256(mbytes).digest())
    head = header + mbytes
    head += b"\x00" * ((-len(head)) % ALIGN)

    atomic_write(Path(path), [head, *payloads])
