"""The .lodpack format's constants and the small JSON helpers its reader and writer share
(``docs/pack-format.md``; the reader and writer: :mod:`instlod.runtime.pack`)."""
from __future__ import annotations

import math
import re
import struct
from pathlib import Path
from typing import Any

import numpy as np

from instlod.runtime.errors import PackFormatError, printable

FORMAT_NAME = "instlod-pack"
#: (major, minor) this module reads and writes.  1.0: levels and materials.  1.1: adds the optional
#: imposter atlas.  1.2: optional per-level ``coverage_loss`` and ``projected_area``.  1.3: adds the
#: optional ``partial`` key: a pack baked for one scene, holding only the levels that scene's camera can
#: select.  1.4: the ``meshopt`` blob encoding (:mod:`instlod.runtime.codec`).  1.5: the imposter's
#: optional ``slab_scale`` (its relief slabs calibrated at bake, ``docs/imposters.md``).  1.6: the
#: imposter's optional ``alpha_scale`` (partly covered texels' alpha calibrated at bake).  Every 1.x
#: file up to this one is read; the writer labels a file with the lowest version that describes it
#: (:func:`lowest_version`; ``docs/pack-format.md``).
FORMAT_VERSION = (1, 6)
#: The first version with per-level ``coverage_loss`` / ``projected_area`` keys.
LEVEL_AREA_VERSION = (1, 2)
#: The first version whose packs may be partial.
PARTIAL_VERSION = (1, 3)
#: The first minor version with the ``meshopt`` encoding.
MESHOPT_VERSION = (1, 4)
#: The first minor version whose imposter entry may hold ``slab_scale``.
SLAB_VERSION = (1, 5)
#: The range of ``slab_scale`` a reader accepts (the bake's calibration stays inside it).
SLAB_SCALE_RANGE = (1.0 / 64.0, 64.0)
#: The most knots a ``slab_scale`` table may have (the compiled tracer holds 64).
MAX_SLAB_KNOTS = 16
#: The first minor version whose imposter entry may hold ``alpha_scale``.
ALPHA_VERSION = (1, 6)
#: The range of ``alpha_scale`` a reader accepts (the bake's calibration stays inside it).
ALPHA_SCALE_RANGE = (1.0 / 16.0, 16.0)
#: The version of a pack that uses none of the above (the optional imposter atlas is 1.1's).
BASE_VERSION = (1, 1)
#: The per-level keys that make a pack 1.2.
LEVEL_AREA_KEYS = ("coverage_loss", "projected_area")
MAGIC = b"LODPACK\x00"
HEADER = struct.Struct("<8sHHIQ32s")  # magic, major, minor, flags, manifest length, manifest sha256
ALIGN = 64

#: Fixed limits that keep a hostile file from costing unbounded memory or time (the inflated size of
#: blobs is bounded by ``Limits.blob_bytes`` and ``Limits.pack_bytes``: ``instlod.runtime.limits``).
MAX_MANIFEST_BYTES = 16 << 20
MAX_BLOBS = 100_000
MAX_LEVELS = 64
MAX_DIM = 1 << 31
#: Longest ``partial.scene`` path and ``partial.pack`` name a reader accepts, characters.
MAX_PARTIAL_TEXT = 4096
#: Most views a level's ``projected_area`` may list.
MAX_AREA_VIEWS = 1024

_NAME_RE = re.compile(r"^[a-z0-9_]{1,64}(/[a-z0-9_]{1,64}){0,7}$")
_DTYPES = {"<f4": np.float32, "<u4": np.uint32, "<u1": np.uint8, "<f2": np.float16, "<i4": np.int32,
           "<f8": np.float64, "<u2": np.uint16}
_ENCODINGS = ("raw", "zlib", "meshopt")


def _finite(x: Any) -> bool:
    """A JSON number (not a bool) that is finite as a float (huge integers are not)."""
    if type(x) is float:  # (most numbers of a manifest)
        return math.isfinite(x)
    if type(x) is not int:
        return False
    try:
        return math.isfinite(float(x))
    except OverflowError:
        return False


def _refuse_constant(name: str) -> None:
    raise ValueError(f"{name} is not a JSON number")


def _count(x: Any, lo: int = 0, hi: int = MAX_DIM) -> bool:
    """An integer (not a bool) in [lo, hi)."""
    return type(x) is int and lo <= x < hi


def json_safe(value: Any) -> Any:
    """``value`` (parsed JSON) with every non-finite float made None, so that it prints as valid JSON
    (a manifest may hold ``1e999``, which parses as inf, in a key nothing checks)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, list):
        return [json_safe(v) for v in value]
    return value


def _fail(path: Path, problem: str) -> PackFormatError:
    """The reader's error: one line naming the file and the problem."""
    return PackFormatError(printable(f"{path}: {problem}"))
