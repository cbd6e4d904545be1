"""What untrusted input may cost: sizes that are checked before anything is allocated.

A hostile file is small and claims to be huge: a 493 KB PNG of 13,000 x 13,000 pixels, a 1 MB glTF that
places one mesh at 20,000 nodes, a 2 MB pack whose texture inflates to 1 GiB, an ``.npy`` header that
claims 2 TiB.  Each limit below is checked from what the file *declares* (image header, node tree,
manifest, array header), before the work or the allocation it would cause; going over is one line
naming the file, the size, the limit and the flag that raises it::

    instlod: error: big.png: texture 'big.png' has 13000 x 13000 = 169,000,000 pixels, over the limit
    of 16,777,216 (--limit pixels=N raises it)

``--limit NAME=VALUE`` (repeatable) on ``instlod bake``, ``info``, ``preview`` and ``render`` sets them;
in Python, pass a :class:`Limits` (``Limits().replace(pixels=...)``) to ``bake_file``, ``run_batch``,
``load_pack`` and ``load_scene_file``.  The table of names and defaults is in ``docs/pipeline.md``.

numpy-free: the runtime and the bake share it.
"""
from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass
from typing import Iterable


@dataclass(frozen=True)
class Limits:
    """Limits on sizes declared by untrusted files (see the module doc).  All are inclusive maxima.

    pixels : pixels of one source texture (width x height), checked from the image header before it is
        decoded [16,777,216 = 4096 x 4096: 64 MiB as RGBA].
    triangles : triangles of a source after its scene graph is flattened (every node placement of a
        mesh counts), checked from the glTF node tree or the file's header before anything is expanded
        [10,000,000].
    source_bytes : bytes of a source file and every file it references, together (symbolic links count
        the size of their target) [2 GiB].
    blob_bytes : bytes of one pack blob once inflated, checked from the manifest [256 MiB: a 2048 px
        imposter's 16-view albedo atlas].
    pack_bytes : bytes of all of a pack's blobs once inflated, checked from the manifest [1 GiB].
    instances : instances in one scene file, checked from the arrays' headers before they are read
        [20,000,000; see also ``instlod.runtime.scene.MAX_INSTANCES``].
    terrain_samples : height samples of a scene file's terrain [16,777,216 = 4096 x 4096].
    frame_rays : rays of one frame a scene file asks for, ``camera.width x camera.height x
        render.samples`` [67,108,864: 8192 x 8192 at 1 sample, 1920 x 1080 at 32].
    """

    pixels: int = 1 << 24
    triangles: int = 10_000_000
    source_bytes: int = 2 << 30
    blob_bytes: int = 256 << 20
    pack_bytes: int = 1 << 30
    instances: int = 20_000_000
    terrain_samples: int = 1 << 24
    frame_rays: int = 1 << 26

    def replace(self, **changes) -> "Limits":
        """A copy with ``changes`` (field names, e.g. ``source_bytes=4 << 30``)."""
        return dataclasses.replace(self, **changes)

    def to_json(self) -> dict:
        """{flag name: value}, e.g. ``{"pixels": 16777216, "source-bytes": 2147483648, ...}``."""
        return {flag(f.name): getattr(self, f.name) for f in dataclasses.fields(self)}


#: The limits used when none are given.
DEFAULT = Limits()


def flag(field_name: str) -> str:
    """The ``--limit`` name of a :class:`Limits` field: ``source_bytes`` -> ``source-bytes``."""
    return field_name.replace("_", "-")


def names() -> list[str]:
    """Every ``--limit`` name, in the order of :class:`Limits`."""
    return [flag(f.name) for f in dataclasses.fields(Limits)]


def over(limit: str, value: int, maximum: int, unit: str = "") -> str:
    """The end of the message for ``value`` over the limit named ``limit`` (its ``--limit`` name)::

        '169,000,000 pixels, over the limit of 16,777,216 (--limit pixels=N raises it)'
    """
    u = f" {unit}" if unit else ""
    return f"{value:,}{u}, over the limit of {maximum:,} (--limit {limit}=N raises it)"


_SUFFIX = {"": 1, "kib": 1 << 10, "mib": 1 << 20, "gib": 1 << 30, "tib": 1 << 40}
_VALUE_RE = re.compile(r"^\s*([0-9][0-9_]*(?:\.[0-9]*)?(?:[eE][+]?[0-9]+)?)\s*([a-zA-Z]*)\s*$")


def parse_size(text: str) -> int:
    """A count or a byte size: ``1000000``, ``1_000_000``, ``2e7``, ``512MiB``, ``4GiB``, ``1TiB``.
    Raises ValueError for anything else (negative, fractional, zero, an unknown suffix)."""
    m = _VALUE_RE.match(str(text))
    if not m or m.group(2).lower() not in _SUFFIX:
        raise ValueError(f"expected a whole number such as 1000000, 2e7 or 4GiB, not {text!r}")
    number, suffix = m.group(1).replace("_", ""), _SUFFIX[m.group(2).lower()]
    try:
        value = int(number) * suffix if re.fullmatch(r"[0-9]+", number) else float(number) * suffix
    except OverflowError:
        raise ValueError(f"{text!r} is too large") from None
    if isinstance(value, float):
        if not value.is_integer() or value > 2.0 ** 63:
            raise ValueError(f"expected a whole number, not {text!r}")
        value = int(value)
    if value < 1 or value > (1 << 63) - 1:
        raise ValueError(f"expected a number from 1 to 2**63 - 1, not {text!r}")
    return value


def parse(items: Iterable[str], base: Limits = DEFAULT) -> Limits:
    """``base`` with the ``NAME=VALUE`` items applied (``pixels=1e8``, ``source-bytes=4GiB``).
    Raises ValueError naming the item for an unknown name or a bad value."""
    known = {flag(f.name): f.name for f in dataclasses.fields(Limits)}
    changes = {}
    for item in items:
        name, sep, value = str(item).partition("=")
        name = name.strip().lower()
        if not sep or name not in known:
            raise ValueError(f"expected NAME=VALUE with NAME one of {', '.join(known)}, not {item!r}")
        try:
            changes[known[name]] = parse_size(value)
        except ValueError as err:
            raise ValueError(f"{name}: {err}") from None
    return base.replace(**changes)
