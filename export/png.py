"""PNG encoding of pixel arrays in memory (numpy and zlib only): what glTF images are.

OpenImageIO's Python API writes files, not bytes; a glTF binary needs the bytes.  The encoder is the
PNG standard's simplest form (one IDAT, filter 0 = none on every row, zlib level 6): deterministic, so
the same pixels always give the same file.
"""
from __future__ import annotations

import struct
import zlib

import numpy as np

#: PNG colour types by channel count: grey, grey + alpha, RGB, RGBA.
_COLOUR_TYPE = {1: 0, 2: 4, 3: 2, 4: 6}


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def encode_png(pixels: np.ndarray) -> bytes:
    """PNG bytes of ``pixels``: (H, W) or (H, W, C) with C in 1..4, uint8 or uint16 (16 bits a
    channel, big-endian in the file as PNG requires), row 0 the top of the image.  Alpha, if any, is
    written as it is (PNG alpha is straight, not premultiplied)."""
    px = np.asarray(pixels)
    if px.ndim == 2:
        px = px[:, :, None]
    if px.ndim != 3 or px.shape[2] not in _COLOUR_TYPE or px.shape[0] < 1 or px.shape[1] < 1:
        raise ValueError(f"a PNG needs (H, W[, 1-4]) pixels with H, W >= 1, not shape {np.shape(pixels)}")
    if px.dtype == np.uint8:
        depth, rows = 8, np.ascontiguousarray(px)
    elif px.dtype == np.uint16:
        depth, rows = 16, np.ascontiguousarray(px.astype(">u2"))
    else:
        raise ValueError(f"a PNG needs uint8 or uint16 pixels, not {px.dtype}")
    h, w, c = px.shape
    raw = np.empty((h, 1 + rows[0].nbytes), np.uint8)
    raw[:, 0] = 0  # filter type 0 (none) on every row
    raw[:, 1:] = rows.reshape(h, -1).view(np.uint8)
    header = struct.pack(">IIBBBBB", w, h, depth, _COLOUR_TYPE[c], 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", header) + _chunk(b"IDAT", zlib.compress(raw.tobytes(), 6))
            + _chunk(b"IEND", b""))
