"""The ``meshopt`` blob encoding of pack format 1.3: vertex and index buffers in meshoptimizer's codecs.

``docs/pack-format.md`` is the contract; this module is its reference implementation, for the writer
(:func:`encode_vertices`, :func:`encode_triangles`) and the reader (:func:`check_entry` when a pack is
opened, :func:`decode` when a blob is first used).  The codecs are meshoptimizer's
(``meshopt_encodeVertexBuffer`` / ``meshopt_encodeIndexBuffer``, MIT), through the ``meshoptimizer``
package, imported only when a stream is encoded or decoded.

A ``meshopt`` blob stores ``zlib(stream)``: ``stream`` is one meshopt stream (its first byte names the
codec and its version) of ``count`` elements of ``stride`` bytes.

* ``"stream": "index"``: the (m, 3) uint32 triangles of a level, ``count = 3 m``, ``stride = 4``.
* ``"stream": "vertex"``: an (n, k) array, ``count = n``.  Without ``quantized`` the stream holds the
  array's own bytes (``stride = k * itemsize``).  With ``quantized`` it holds integers ``q`` of
  ``quantized.dtype``, ``components >= k`` of them a vertex (the ones past ``k`` are zero padding, so
  that ``stride`` is a multiple of 4), and the array is ``float32(q[:, j] * step[j] + offset[j])``,
  computed in float64.  The writer picks the narrowest integer type that reproduces the float32 array
  *bit for bit* (every ``step`` a power of two, every value a multiple of it) and verifies it by
  decoding; where none does (arbitrary floats, ``-0.0``) it stores the floats themselves.  So the
  encoding is lossless: what a bake snapped to a grid is what makes it small
  (:mod:`instlod.bake.pipeline`, ``BakeSettings.geometry``).

The reader treats the entry as hostile: every count, stride and size is checked against the blob's
declared shape, the limits and meshoptimizer's bounds **before** anything is allocated, the zlib layer
inflates at most the declared stream length, the stream's codec version must be one this reader
decodes, and every failure is one :class:`~instlod.runtime.errors.PackFormatError` line.
"""
from __future__ import annotations

import math
import zlib
from typing import Any, Callable, Mapping

import numpy as np

#: First byte of a meshopt stream: codec in the high nibble, version in the low one.
VERTEX_CODEC, INDEX_CODEC = 0xA0, 0xE0
#: The stream versions this reader decodes (meshoptimizer 0.22+ decodes vertex 0-1, index 0-1).
VERTEX_VERSIONS, INDEX_VERSIONS = (0, 1), (0, 1)
#: The versions the writer produces: vertex 0 (what glTF's EXT_meshopt_compression specifies and every
#: decoder reads), index 1.
WRITE_VERTEX_VERSION, WRITE_INDEX_VERSION = 0, 1
#: Decoded bytes of one stream at most (the meshoptimizer package refuses larger allocations).
MAX_DECODED_BYTES = 1 << 30
#: Integer types a quantized vertex stream may hold.
QUANTIZED_DTYPES = {"<u1": np.uint8, "<u2": np.uint16, "<u4": np.uint32}
#: zlib level of the stored stream (deterministic).
ZLIB_LEVEL = 6

Fail = Callable[[str], Exception]


# ----------------------------------------------------------------------------------------------
# Sizes (meshoptimizer's own formulas, so that nothing is decoded before the sizes are plausible)
# ----------------------------------------------------------------------------------------------

def vertex_block_size(stride: int) -> int:
    """Vertices per block of the vertex codec for ``stride``-byte vertices (8 KiB blocks, at most 256
    vertices, a multiple of 16)."""
    return min((8192 // stride) & ~15, 256)


def vertex_stream_bounds(count: int, stride: int) -> tuple[int, int]:
    """(least, most) bytes a valid vertex stream of ``count`` ``stride``-byte vertices can have: the
    most is ``meshopt_encodeVertexBufferBound``; the least is the header byte, the one control byte per
    4 byte lanes a block (version 1 spends no less on a block; version 0 spends more) and the smallest
    tail (24 bytes)."""
    blocks = -(-count // vertex_block_size(stride))
    header = (vertex_block_size(stride) // 16 + 3) // 4
    tail = max(stride + stride // 4, 32)
    most = 1 + blocks * stride * (stride // 4 + header + vertex_block_size(stride)) + tail
    least = 1 + blocks * (stride // 4) + 24
    return least, most


def index_stream_bounds(count: int) -> tuple[int, int]:
    """(least, most) bytes of a valid index stream of ``count`` indices (``count / 3`` triangles): the
    decoder's minimum (header, one code byte a triangle, the 16-byte table) and
    ``meshopt_encodeIndexBufferBound`` for 32-bit indices."""
    tris = count // 3
    return 1 + tris + 16, 1 + tris * (2 + 3 * 5) + 16


# ----------------------------------------------------------------------------------------------
# Writing
# ----------------------------------------------------------------------------------------------

def _meshoptimizer():
    try:
        import meshoptimizer  # noqa: PLC0415 (a runtime dependency, imported only where streams are used)
    except ImportError as err:  # pragma: no cover - it is a declared dependency
        raise ImportError("meshopt-encoded packs need the meshoptimizer package (pip install meshoptimizer)") from err
    return meshoptimizer


def _lsb_exponents(x: np.ndarray) -> np.ndarray:
    """(n,) int: for each finite nonzero float32 ``x``, the exponent of its lowest set bit (x is an odd
    multiple of 2**e); a large number for 0."""
    bits = x.astype(np.float32).view(np.uint32).astype(np.int64)
    exp = (bits >> 23) & 0xFF
    mant = bits & 0x7FFFFF
    full = np.where(exp > 0, mant | 0x800000, mant)  # subnormals have no implicit bit
    e0 = np.where(exp > 0, exp, 1) - 127 - 23        # value = full * 2**e0
    tz = np.zeros_like(full)
    rest = full.copy()
    nz = rest != 0
    for shift in (16, 8, 4, 2, 1):  # count trailing zeros, vectorised
        low = nz & ((rest & ((1 << shift) - 1)) == 0)
        tz += np.where(low, shift, 0)
        rest = np.where(low, rest >> shift, rest)
    return np.where(nz, e0 + tz, 1 << 20)


def _quantize(arr: np.ndarray) -> tuple[np.ndarray, dict] | None:
    """The exact integer form of a float32 (n, k) array, or None if it has none (see the module doc)."""
    if arr.dtype != np.float32 or arr.ndim != 2 or arr.shape[0] == 0 or not 1 <= arr.shape[1] <= 64:
        return None
    if not np.isfinite(arr).all() or np.signbit(arr[arr == 0]).any():  # -0.0 cannot be reproduced
        return None
    n, k = arr.shape
    steps, offsets, qs = [], [], []
    for j in range(k):
        col = arr[:, j]
        e = int(_lsb_exponents(col).min())
        e = min(e, 127) if e < (1 << 20) else 0  # all zero: step 1
        step = math.ldexp(1.0, e)
        lo = float(col.min())
        q = (col.astype(np.float64) - lo) / step
        if float(q.max()) >= 2.0 ** 32:
            return None
        steps.append(step)
        offsets.append(lo)
        qs.append(q)
    top = max(float(q.max()) for q in qs)
    code = "<u1" if top < 256 else "<u2" if top < 65536 else "<u4"
    dtype = np.dtype(code)
    components = k + (-(k * dtype.itemsize) % 4) // dtype.itemsize
    q = np.zeros((n, components), dtype)
    for j in range(k):
        q[:, j] = qs[j].astype(dtype)
    meta = {"dtype": code, "components": components, "step": steps, "offset": offsets}
    if not np.array_equal(dequantize(q, meta, k).view(np.uint32), arr.view(np.uint32)):
        return None
    return q, meta


def dequantize(q: np.ndarray, meta: Mapping[str, Any], k: int) -> np.ndarray:
    """(n, k) float32 ``q[:, j] * step[j] + offset[j]``, computed in float64 (exact for the writer's
    values) and rounded to float32."""
    out = np.empty((q.shape[0], k), np.float32)
    with np.errstate(over="ignore"):  # a hostile step overflows to inf: the level's finiteness check refuses it
        for j in range(k):
            out[:, j] = q[:, j].astype(np.float64) * float(meta["step"][j]) + float(meta["offset"][j])
    return out


def encode_vertices(arr: np.ndarray) -> tuple[bytes, dict]:
    """(stored bytes, ``meshopt`` entry) of a vertex array (n, k): exact integers where the values
    allow it, else its own bytes (``k * itemsize`` must then be a multiple of 4, at most 256)."""
    mo = _meshoptimizer()
    arr = np.ascontiguousarray(arr)
    if arr.ndim != 2 or arr.shape[0] == 0:
        raise ValueError(f"a meshopt vertex stream needs an (n, k) array with n >= 1, not shape {arr.shape}")
    found = _quantize(arr)
    if found is not None:
        data, quant = found
    else:
        data, quant = arr, None
    stride = data.shape[1] * data.dtype.itemsize
    if stride % 4 or stride > 256:
        raise ValueError(f"a meshopt vertex stream needs 4 to 256 bytes a vertex in multiples of 4, not {stride}")
    mo.encode_vertex_version(WRITE_VERTEX_VERSION)
    stream = mo.encode_vertex_buffer(np.ascontiguousarray(data), data.shape[0], stride)
    entry = {"stream": "vertex", "count": int(data.shape[0]), "stride": stride, "stream_nbytes": len(stream),
             "quantized": quant}
    return zlib.compress(stream, ZLIB_LEVEL), entry


def encode_triangles(arr: np.ndarray) -> tuple[bytes, dict]:
    """(stored bytes, ``meshopt`` entry) of (m, 3) uint32 triangles (m >= 1)."""
    mo = _meshoptimizer()
    arr = np.ascontiguousarray(arr)
    if arr.dtype != np.uint32 or arr.ndim != 2 or arr.shape[1] != 3 or arr.shape[0] == 0:
        raise ValueError(f"a meshopt index stream needs (m, 3) uint32 triangles, not {arr.shape} {arr.dtype}")
    flat = arr.reshape(-1)
    mo.encode_index_version(WRITE_INDEX_VERSION)
    stream = mo.encode_index_buffer(flat, flat.size, int(flat.max()) + 1)
    entry = {"stream": "index", "count": int(flat.size), "stride": 4, "stream_nbytes": len(stream),
             "quantized": None}
    return zlib.compress(stream, ZLIB_LEVEL), entry


# ----------------------------------------------------------------------------------------------
# Reading
# ----------------------------------------------------------------------------------------------

def _is_power_of_two(x: Any) -> bool:
    if type(x) not in (int, float) or not math.isfinite(x) or x <= 0:
        return False
    m, _ = math.frexp(float(x))
    return m == 0.5


def check_entry(name: str, blob: Mapping[str, Any], fail: Fail) -> None:
    """Check a ``meshopt`` blob's table entry when the pack is opened (``blob`` already passed the
    generic checks: dtype, shape, ``raw_nbytes``).  Nothing is read or allocated."""
    m = blob.get("meshopt")
    where = f"blob {name!r}: meshopt"
    if not isinstance(m, dict):
        raise fail(f"{where} entry is missing or not an object")
    stream, count, stride, snbytes = (m.get(k) for k in ("stream", "count", "stride", "stream_nbytes"))
    quant = m.get("quantized")
    for key, v in (("count", count), ("stride", stride), ("stream_nbytes", snbytes)):
        if type(v) is not int or v < 0:
            raise fail(f"{where} {key} must be a non-negative integer, not {v!r}")
    shape, dtype = blob["shape"], blob["dtype"]
    if count * stride > MAX_DECODED_BYTES:
        raise fail(f"{where} stream decodes to {count * stride} bytes (limit {MAX_DECODED_BYTES})")
    if stream == "index":
        if dtype != "<u4" or stride != 4 or quant is not None:
            raise fail(f"{where} index stream must decode to uint32 (stride 4, not quantized)")
        if count % 3 or count != int(np.prod(shape, dtype=np.int64)):
            raise fail(f"{where} index stream of {count} indices does not fill shape {shape} in triangles")
        least, most = index_stream_bounds(count)
    elif stream == "vertex":
        if count == 0 or len(shape) != 2 or shape[0] != count:
            raise fail(f"{where} vertex stream of {count} vertices does not match shape {shape}")
        if stride % 4 or not 4 <= stride <= 256:
            raise fail(f"{where} stride must be 4 to 256 bytes in multiples of 4, not {stride}")
        if quant is None:
            if stride != shape[1] * np.dtype(dtype).itemsize:
                raise fail(f"{where} stride {stride} is not {shape[1]} x {np.dtype(dtype).itemsize} bytes")
        else:
            _check_quantized(where, quant, shape, dtype, stride, fail)
        least, most = vertex_stream_bounds(count, stride)
    else:
        raise fail(f"{where} stream must be 'vertex' or 'index', not {stream!r}")
    if not least <= snbytes <= most:
        raise fail(f"{where} stream of {snbytes} bytes cannot hold {count} elements of {stride} bytes "
                   f"(a valid one has {least} to {most})")


def _check_quantized(where: str, q: Any, shape, dtype: str, stride: int, fail: Fail) -> None:
    if not isinstance(q, dict):
        raise fail(f"{where} quantized must be an object or null")
    code, comps, step, offset = (q.get(k) for k in ("dtype", "components", "step", "offset"))
    if dtype != "<f4":
        raise fail(f"{where} quantized stream must decode to float32, not {dtype}")
    if code not in QUANTIZED_DTYPES:
        raise fail(f"{where} quantized dtype must be one of {', '.join(QUANTIZED_DTYPES)}, not {code!r}")
    k = shape[1]
    if type(comps) is not int or not k <= comps <= 64 or comps * np.dtype(code).itemsize != stride:
        raise fail(f"{where} quantized: {comps!r} components of {code} are not {stride} bytes for {k} values")
    for key, v in (("step", step), ("offset", offset)):
        if not isinstance(v, list) or len(v) != k:
            raise fail(f"{where} quantized {key} must list {k} numbers")
    if not all(_is_power_of_two(s) for s in step):
        raise fail(f"{where} quantized steps must be positive powers of two, not {step}")
    if not all(type(o) in (int, float) and math.isfinite(o) for o in offset):
        raise fail(f"{where} quantized offsets must be finite numbers")


def decode(name: str, blob: Mapping[str, Any], stored: bytes, fail: Fail) -> np.ndarray:
    """The array of a ``meshopt`` blob from its stored bytes (checksum already verified): inflate at
    most ``stream_nbytes``, check the codec byte, decode, dequantize.  Shaped and typed as the blob
    declares."""
    m = blob["meshopt"]
    count, stride, snbytes = m["count"], m["stride"], m["stream_nbytes"]
    try:
        d = zlib.decompressobj()
        stream = d.decompress(stored, snbytes)
        if d.unconsumed_tail or not d.eof or len(stream) != snbytes:
            raise zlib.error(f"inflates to other than the declared {snbytes} bytes")
    except zlib.error as err:
        raise fail(f"blob {name!r} does not decompress ({err})") from err
    codec, versions = (INDEX_CODEC, INDEX_VERSIONS) if m["stream"] == "index" else (VERTEX_CODEC, VERTEX_VERSIONS)
    head = stream[0]
    if head & 0xF0 != codec:
        raise fail(f"blob {name!r} is not a meshopt {m['stream']} stream (first byte 0x{head:02x})")
    if head & 0x0F not in versions:
        raise fail(f"blob {name!r}: meshopt {m['stream']} stream version {head & 0x0F} is newer than this "
                   f"reader ({max(versions)}); upgrade instlod")
    mo = _meshoptimizer()
    try:
        if m["stream"] == "index":
            out = mo.decode_index_buffer(count, 4, stream).astype(np.uint32, copy=False)
            return out.reshape(blob["shape"])
        raw = mo.decode_vertex_buffer(count, stride, stream)
    except (RuntimeError, ValueError) as err:
        raise fail(f"blob {name!r}: meshopt stream does not decode ({err})") from err
    raw = np.ascontiguousarray(raw).view(np.uint8).reshape(count, stride)
    quant = m.get("quantized")
    if quant is None:
        return raw.view(np.dtype(blob["dtype"])).reshape(blob["shape"])
    q = raw.view(np.dtype(quant["dtype"])).reshape(count, quant["components"])
    k = blob["shape"][1]
    if k < quant["components"] and q[:, k:].any():
        raise fail(f"blob {name!r}: meshopt padding components are not zero")
    return dequantize(q, quant, k)
