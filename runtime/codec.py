"""The ``meshopt`` blob encoding of pack format 1.4: vertex and index buffers in meshoptimizer's codecs.

``docs/pack-format.md`` is the contract; this module is its reference implementation, for the writer
(:func:`encode_vertices`, :func:`encode_triangles`) and the reader (:func:`check_entry` when a pack is
opened, :func:`decode` when a blob is first used).  The codecs are meshoptimizer's
(``meshopt_encodeVertexBuffer`` / ``meshopt_encodeIndexBuffer``, MIT), through the ``meshoptimizer``
package, imported only when a stream is encoded or decoded.

A ``meshopt`` blob's stored bytes are one meshopt stream (its first byte names the codec and its
version) of ``count`` elements of ``stride`` bytes; no second compression layer (a zlib layer made
the real meshes' geometry 5-15 % smaller again but cost more to inflate than reading raw arrays).

* ``"stream": "index"``: the (m, 3) uint32 triangles of a level, ``count = 3 m``, ``stride = 4``.
* ``"stream": "vertex"``: an (n, k) array, ``count = n``.  Without ``quantized`` the stream holds the
  array's own bytes (``stride = k * itemsize``).  With ``quantized`` it holds integers ``q`` of
  ``quantized.dtype``, ``components >= k`` of them a vertex (the ones past ``k`` are zero padding, so
  that ``stride`` is a multiple of 4), and the array is ``float32(q[:, j] * step[j] + offset[j])``: for
  a file the writer made, that value is exactly a float32 (so float32 arithmetic gives it for u1 and u2,
  float64 for u4, :func:`dequantize`).  The writer picks the narrowest integer type that reproduces the
  float32 array *bit for bit* (every ``step`` a power of two, every value a multiple of it) and verifies
  it by decoding; where none does (arbitrary floats, ``-0.0``) it stores the floats themselves.  So the
  encoding is lossless: what a bake snapped to a grid is what makes it small
  (:mod:`instlod.bake.pipeline`, ``BakeSettings.geometry``).

The reader treats the entry as hostile: every count, stride and size is checked against the blob's
declared shape, the limits and meshoptimizer's bounds **before** anything is allocated, the stream's
codec version must be one this reader decodes, and every failure is one
:class:`~instlod.runtime.errors.PackFormatError` line.
"""
from __future__ import annotations

import ctypes
import math
from typing import Any, Callable, Mapping

import numpy as np

from instlod.runtime.pack_format import _finite  # a JSON number, finite as a float (huge integers are not)

#: First byte of a meshopt stream: codec in the high nibble, version in the low one.
VERTEX_CODEC, INDEX_CODEC = 0xA0, 0xE0
#: The stream versions this reader decodes (meshoptimizer 0.22+ decodes vertex 0-1, index 0-1).
VERTEX_VERSIONS, INDEX_VERSIONS = (0, 1), (0, 1)
#: The versions the writer produces: vertex 1 (a few per cent smaller than 0; meshoptimizer 0.22+
#: decodes it), index 1.  glTF's EXT_meshopt_compression specifies vertex version 0: the glTF
#: export (``instlod.export.gltf``) writes that.
WRITE_VERTEX_VERSION, WRITE_INDEX_VERSION = 1, 1
#: Decoded bytes of one stream at most (the meshoptimizer package refuses larger allocations).
MAX_DECODED_BYTES = 1 << 30
#: Integer types a quantized vertex stream may hold.
QUANTIZED_DTYPES = {"<u1": np.uint8, "<u2": np.uint16, "<u4": np.uint32}
_ITEMSIZE = {"<f4": 4, "<u4": 4, "<u1": 1, "<f2": 2, "<i4": 4, "<f8": 8, "<u2": 2}
#: The largest finite float32: a quantized column must stay below it whatever its integers.
FLOAT32_MAX = float(np.finfo(np.float32).max)

Fail = Callable[[str], Exception]
#: The range of a quantized step: the powers of two a float32 holds.
_STEP_MIN, _STEP_MAX = 2.0 ** -149, 2.0 ** 127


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

_C_DECODERS: list = []


def _c_decoders():
    """(meshopt_decodeVertexBuffer, meshopt_decodeIndexBuffer) of the library the meshoptimizer package
    loaded, with prototypes of our own, or None when that package keeps it elsewhere (then its public
    ``decode_*`` functions are used).  Every argument is checked before they are called."""
    if not _C_DECODERS:
        fns = None
        try:
            from meshoptimizer._loader import lib  # noqa: PLC0415 (the package's handle on its own library)

            proto = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, ctypes.c_size_t, ctypes.c_size_t,
                                     ctypes.c_void_p, ctypes.c_size_t)
            fns = (proto(("meshopt_decodeVertexBuffer", lib)), proto(("meshopt_decodeIndexBuffer", lib)))
        except (ImportError, AttributeError, OSError):
            fns = None
        _C_DECODERS.append(fns)
    return _C_DECODERS[0]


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
    """(n, k) float32 ``q[:, j] * step[j] + offset[j]``.  For the writer's files the value is exactly a
    float32; u1 and u2 integers (< 2^24) get it in float32 arithmetic, u4 ones in float64, rounded.
    With a padding component (positions: 3 values in 4 u2), one float32 matrix product; otherwise
    column by column (numpy is several times faster along a column than across a row of 3).  No column
    can overflow: :func:`check_entry` keeps ``|offset| + step * max(q)`` within float32."""
    steps, offsets = meta["step"], meta["offset"]
    if q.dtype.itemsize < 4 and q.shape[1] > k and min(steps) >= 2.0 ** -100 and all(
            o == 0 or abs(o) >= 2.0 ** -100 for o in offsets):
        # One matrix product over the padded integers, the padding column set to 1:
        # x_j = q_j * step_j + 1 * offset_j.  Every product and partial sum is a float32 exactly (no
        # subnormals: steps and offsets >= 2^-100), so any summation order or FMA gives the exact value.
        f = q.astype(np.float32)
        f[:, k] = 1.0
        m = np.zeros((q.shape[1], k), np.float32)
        m[np.arange(k), np.arange(k)] = steps
        m[k] = offsets
        return f @ m
    out = np.empty((q.shape[0], k), np.float32)
    wide = q.dtype.itemsize >= 4
    for j in range(k):
        col = out[:, j]
        if wide:
            col[...] = q[:, j].astype(np.float64) * float(meta["step"][j]) + float(meta["offset"][j])
        else:
            np.multiply(q[:, j], np.float32(meta["step"][j]), out=col, dtype=np.float32)
            col += np.float32(meta["offset"][j])
    return out


def encode_vertices(arr: np.ndarray, *, version: int = WRITE_VERTEX_VERSION) -> tuple[bytes, dict]:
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
    mo.encode_vertex_version(version)
    stream = mo.encode_vertex_buffer(np.ascontiguousarray(data), data.shape[0], stride)
    return stream, {"stream": "vertex", "count": int(data.shape[0]), "stride": stride, "quantized": quant}


def encode_triangles(arr: np.ndarray) -> tuple[bytes, dict]:
    """(stored bytes, ``meshopt`` entry) of (m, 3) uint32 triangles (m >= 1)."""
    mo = _meshoptimizer()
    arr = np.ascontiguousarray(arr)
    if arr.dtype != np.uint32 or arr.ndim != 2 or arr.shape[1] != 3 or arr.shape[0] == 0:
        raise ValueError(f"a meshopt index stream needs (m, 3) uint32 triangles, not {arr.shape} {arr.dtype}")
    flat = arr.reshape(-1)
    mo.encode_index_version(WRITE_INDEX_VERSION)
    stream = mo.encode_index_buffer(flat, flat.size, int(flat.max()) + 1)
    return stream, {"stream": "index", "count": int(flat.size), "stride": 4, "quantized": None}


# ----------------------------------------------------------------------------------------------
# Reading
# ----------------------------------------------------------------------------------------------

def _is_power_of_two(x: Any) -> bool:
    if not _finite(x) or x <= 0:
        return False
    m, _ = math.frexp(float(x))
    return m == 0.5


def check_entry(name: str, blob: Mapping[str, Any], fail: Fail, blob_bytes: int | None = None) -> None:
    """Check a ``meshopt`` blob's table entry when the pack is opened (``blob`` already passed the
    generic checks: dtype, shape, ``raw_nbytes`` within the limits).  The buffer a stream decodes into
    (``count * stride`` bytes, more than ``raw_nbytes`` for a padded quantized stream) is bounded by
    :data:`MAX_DECODED_BYTES` and by ``blob_bytes`` (the ``blob-bytes`` limit,
    :class:`instlod.runtime.limits.Limits`).  Nothing is read or allocated."""
    m = blob.get("meshopt")
    where = f"blob {name!r}: meshopt"
    if not isinstance(m, dict):
        raise fail(f"{where} entry is missing or not an object")
    stream, count, stride, quant = m.get("stream"), m.get("count"), m.get("stride"), m.get("quantized")
    snbytes = blob["nbytes"]
    if type(count) is not int or count < 0:
        raise fail(f"{where} count must be a non-negative integer, not {count!r}")
    if type(stride) is not int or stride < 0:
        raise fail(f"{where} stride must be a non-negative integer, not {stride!r}")
    shape, dtype = blob["shape"], blob["dtype"]
    if count * stride > MAX_DECODED_BYTES:
        raise fail(f"{where} stream decodes to {count * stride} bytes (limit {MAX_DECODED_BYTES})")
    if blob_bytes is not None and count * stride > blob_bytes:
        from instlod.runtime.limits import over  # noqa: PLC0415

        raise fail(f"{where} stream exceeds the limit of one blob: it decodes to "
                   f"{over('blob-bytes', count * stride, blob_bytes, 'bytes')}")
    if stream == "index":
        if dtype != "<u4" or stride != 4 or quant is not None:
            raise fail(f"{where} index stream must decode to uint32 (stride 4, not quantized)")
        if count % 3 or count != math.prod(shape):
            raise fail(f"{where} index stream of {count} indices does not fill shape {shape} in triangles")
        least, most = index_stream_bounds(count)
    elif stream == "vertex":
        if count == 0 or len(shape) != 2 or shape[0] != count:
            raise fail(f"{where} vertex stream of {count} vertices does not match shape {shape}")
        if stride % 4 or not 4 <= stride <= 256:
            raise fail(f"{where} stride must be 4 to 256 bytes in multiples of 4, not {stride}")
        if quant is None:
            if stride != shape[1] * _ITEMSIZE[dtype]:
                raise fail(f"{where} stride {stride} is not {shape[1]} x {_ITEMSIZE[dtype]} bytes")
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
    code, comps, step, offset = q.get("dtype"), q.get("components"), q.get("step"), q.get("offset")
    if dtype != "<f4":
        raise fail(f"{where} quantized stream must decode to float32, not {dtype}")
    if not isinstance(code, str) or code not in QUANTIZED_DTYPES:  # (a JSON object is no key)
        raise fail(f"{where} quantized dtype must be one of {', '.join(QUANTIZED_DTYPES)}, not {code!r}")
    k = shape[1]
    if type(comps) is not int or not k <= comps <= 64 or comps * _ITEMSIZE[code] != stride:
        raise fail(f"{where} quantized: {comps!r} components of {code} are not {stride} bytes for {k} values")
    if not isinstance(step, list) or len(step) != k:
        raise fail(f"{where} quantized step must list {k} numbers")
    if not isinstance(offset, list) or len(offset) != k:
        raise fail(f"{where} quantized offset must list {k} numbers")
    top = float(2 ** (8 * _ITEMSIZE[code]) - 1)
    for st, o in zip(step, offset):
        if not _is_power_of_two(st) or not _STEP_MIN <= st <= _STEP_MAX:
            raise fail(f"{where} quantized steps must be powers of two a float32 holds (2^-149 to 2^127), "
                       f"not {step}")
        if not _finite(o):
            raise fail(f"{where} quantized offsets must be finite numbers")
        if abs(o) + st * top > FLOAT32_MAX:
            raise fail(f"{where} quantized values would exceed float32 (offset {offset}, step {step})")


def decode(name: str, blob: Mapping[str, Any], stream: bytes, fail: Fail) -> np.ndarray:
    """The array of a ``meshopt`` blob from its stored bytes, the stream (checksum already verified):
    check the codec byte, decode, dequantize.  Shaped and typed as the blob declares."""
    m = blob["meshopt"]
    count, stride = m["count"], m["stride"]
    codec, versions = (INDEX_CODEC, INDEX_VERSIONS) if m["stream"] == "index" else (VERTEX_CODEC, VERTEX_VERSIONS)
    head = stream[0]
    if head & 0xF0 != codec:
        raise fail(f"blob {name!r} is not a meshopt {m['stream']} stream (first byte 0x{head:02x})")
    if head & 0x0F not in versions:
        raise fail(f"blob {name!r}: meshopt {m['stream']} stream version {head & 0x0F} is newer than this "
                   f"reader ({max(versions)}); upgrade instlod")
    index = m["stream"] == "index"
    quant = m.get("quantized")
    if quant is not None:
        fused = _fused_decoder()
        if fused is not None:  # decode, padding check and dequantize in one compiled call
            return _decode_fused(fused, name, blob, stream, fail)
    c = _c_decoders()
    if c is not None:  # the library's decoders called directly: the binding's wrappers cost ~50 us a call
        out = np.empty(count if index else count * stride, np.uint32 if index else np.uint8)
        src = np.frombuffer(stream, np.uint8)
        rc = (c[1](out.ctypes.data, count, 4, src.ctypes.data, src.size) if index else
              c[0](out.ctypes.data, count, stride, src.ctypes.data, src.size))
        if rc != 0:
            raise fail(f"blob {name!r}: meshopt stream does not decode (error code {rc})")
        if index:
            return out.reshape(blob["shape"])
        raw = out.reshape(count, stride)
    else:
        mo = _meshoptimizer()
        try:
            if index:
                return mo.decode_index_buffer(count, 4, stream).astype(np.uint32, copy=False).reshape(blob["shape"])
            raw = mo.decode_vertex_buffer(count, stride, stream)
        except (RuntimeError, ValueError) as err:
            raise fail(f"blob {name!r}: meshopt stream does not decode ({err})") from err
        raw = np.ascontiguousarray(raw).view(np.uint8).reshape(count, stride)
    if quant is None:
        return raw.view(np.dtype(blob["dtype"])).reshape(blob["shape"])
    q = raw.view(np.dtype(quant["dtype"])).reshape(count, quant["components"])
    k = blob["shape"][1]
    if k < quant["components"] and q[:, k:].any():
        raise fail(f"blob {name!r}: meshopt padding components are not zero")
    return dequantize(q, quant, k)


_FUSED: list = []


def _fused_decoder():
    """(``inl_decode_quantized`` of the compiled library, the address of meshopt_decodeVertexBuffer),
    or None where either is missing (:func:`instlod.runtime.native.quantized_decoder`): looked up once."""
    if not _FUSED:
        from instlod.runtime import native  # noqa: PLC0415

        fn, c = native.quantized_decoder(), _c_decoders()
        _FUSED.append(None if fn is None or c is None else (fn, ctypes.cast(c[0], ctypes.c_void_p).value))
    return _FUSED[0]


def _decode_fused(fused, name: str, blob: Mapping[str, Any], stream: bytes, fail: Fail) -> np.ndarray:
    """:func:`decode` of a quantized vertex stream in compiled code: the same checks, messages and
    floats as the numpy path (``tests/test_pack_meshopt.py`` compares them)."""
    fn, decoder = fused
    m = blob["meshopt"]
    quant, count, k = m["quantized"], m["count"], blob["shape"][1]
    out = np.empty((count, k), np.float32)
    params = (ctypes.c_double * (2 * k))(*quant["step"], *quant["offset"])
    rc_out = ctypes.c_int(0)
    rc = fn(decoder, stream, len(stream), count, m["stride"], _ITEMSIZE[quant["dtype"]], quant["components"], k,
            params, out.ctypes.data, ctypes.byref(rc_out))
    if rc == 1:
        raise fail(f"blob {name!r}: meshopt stream does not decode (error code {rc_out.value})")
    if rc == 2:
        raise fail(f"blob {name!r}: meshopt padding components are not zero")
    if rc != 0:  # arguments the entry's checks should have refused
        raise fail(f"blob {name!r}: meshopt stream does not decode (bad arguments)")
    return out
