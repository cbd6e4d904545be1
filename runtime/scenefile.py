"""Scene files (JSON): packs, instance groups, camera, LOD rules, optional terrain.

The format is documented in ``docs/scene-file.md``.  Paths are relative to the scene file.  Every
problem is one :class:`~instlod.runtime.errors.InputError` line naming the file and the problem.

Scene files are untrusted input: the file and its ``.npy`` arrays must be regular files (a FIFO would
block), the JSON at most :data:`MAX_SCENE_BYTES`, numbers finite (``10**400`` is refused, not
converted), and an ``.npy`` array's header must agree with the file's size and stay within the limits
(``instlod.runtime.limits``: instances, terrain samples) before its data is read.  The instances of a
scene are also checked against the memory they would need (:data:`BYTES_PER_INSTANCE`) and the memory
available.
"""
from __future__ import annotations

import json
import math
import os
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from instlod.runtime import limits as _limits
from instlod.runtime.camera import Camera
from instlod.runtime.errors import InputError, PackFormatError, printable
from instlod.runtime.limits import Limits
from instlod.runtime.lod import LodSettings, parse_up, up_vector
from instlod.runtime.pack import load_pack
from instlod.runtime.scene import ARRANGEMENTS, Scene
from instlod.runtime.terrain import Terrain

#: Largest scene file read (JSON; instances in bulk belong in ``positions_file`` arrays).
MAX_SCENE_BYTES = 64 << 20
#: Largest world coordinate or length a scene file may give: distances are squared in float32 by the
#: level selection (3.4e38), so coordinates stay within 1e18 (the runtime's own bound, for Python
#: callers, is ``instlod.runtime.scene.MAX_COORDINATE``).
MAX_WORLD = 1e18
#: Range of an instance's scale in a scene file (distances are divided by it in float32).
MIN_SCALE, MAX_SCALE = 1e-12, 1e12
#: Ranges of the LOD numbers a scene file may give (pixels, world units, degrees).
_LOD_RANGES = {"error_px": (1e-6, 1e9), "imposter_px": (0, 1e9), "move_threshold_world": (0, MAX_WORLD),
               "turn_threshold_deg": (0, 360), "card_turn_deg": (0, 360)}
#: Peak memory of a frame per instance, bytes, measured with the compiled tracer: 1e7 instances took
#: 4.5 GB, 2e7 took 8.9 GB (``instlod render``, 320 x 180, most of them imposters).  A scene file whose
#: instances would need more than the memory available is refused before anything is built.
BYTES_PER_INSTANCE = 450


def _short(v: Any, n: int = 60) -> str:
    """``repr(v)`` cut to ``n`` characters (a JSON integer can have 4,000 digits)."""
    text = repr(v)
    return text if len(text) <= n else text[:n - 3] + "..."


def available_memory() -> int | None:
    """Bytes of memory available to a new allocation (``MemAvailable`` of ``/proc/meminfo``), or None
    where that is not known."""
    try:
        with open("/proc/meminfo", "rb") as f:
            for line in f.read(1 << 16).decode("ascii", "replace").splitlines():
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def _read_regular(path: Path, cap: int) -> bytes:
    """The bytes of ``path`` if it is a regular file of at most ``cap`` bytes (never blocking)."""
    st = os.stat(path)  # FileNotFoundError, OSError (a symbolic link loop) for the caller
    if not stat.S_ISREG(st.st_mode):
        raise InputError(f"{path}: is not a regular file")
    if st.st_size > cap:
        raise InputError(f"{path}: is {st.st_size:,} bytes, over the {cap:,} a scene file may have "
                         f"(put instances in positions_file arrays)")
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    try:
        chunks, left = [], st.st_size
        while left > 0:
            chunk = os.read(fd, min(left, 1 << 20))
            if not chunk:
                break
            chunks.append(chunk)
            left -= len(chunk)
        return b"".join(chunks)
    finally:
        os.close(fd)

_TOP_KEYS = {"up", "packs", "instances", "camera", "camera_path", "camera_region", "lod", "terrain", "arrangement",
             "render", "comment"}
_GROUP_KEYS = {"pack", "positions", "positions_file", "yaw_deg", "yaw_deg_file", "scale", "scale_file",
               "on_terrain", "terrain_offset", "name", "comment"}
_CAMERA_KEYS = {"position", "look_at", "up", "fov_y_deg", "width", "height", "projection", "half_height"}
_LOD_KEYS = {"mode", "error_px", "imposter_px", "hysteresis", "distances", "move_threshold_world",
             "turn_threshold_deg", "frustum_cull", "card_turn_deg"}
_TERRAIN_KEYS = {"heights", "heights_file", "origin", "spacing", "stride", "color"}
_RENDER_KEYS = {"samples", "ambient", "sun_elevation_deg", "sun_azimuth_deg"}
_PATH_KEYS = {"positions", "positions_file", "comment"}
_REGION_KEYS = {"min", "max", "comment"}


@dataclass
class GroupSpec:
    """One instance group as the file describes it (positions before any terrain snapping)."""

    pack: str
    positions: np.ndarray              # (N, 3) float64 world
    yaw_deg: Any                       # None, a number or (N,) float64 degrees
    scale: Any                         # a number or (N,) float64
    on_terrain: bool
    terrain_offset: float
    name: str


@dataclass
class SceneSpec:
    """A scene file read and checked, nothing built: what :func:`load_scene_file` builds a
    :class:`Scene` from, and what ``instlod plan`` and ``instlod bake --for-scene`` plan from.

    ``pack_paths``: {name: path} (resolved against the file's folder); ``packs``: the opened packs
    (manifests only), or None when read with ``open_packs=False``.  ``camera_path``: (K, 3) float64
    world points of the camera path (K >= 2) or None; ``camera_region``: (min (3,), max (3,)) float64
    world corners of the box the camera may be anywhere in, or None (``docs/scene-file.md``).
    """

    path: Path
    up: str
    arrangement: str | None
    pack_paths: dict
    packs: dict | None
    groups: list
    terrain: Terrain | None
    camera: Camera
    lod: LodSettings
    render: dict
    camera_path: np.ndarray | None
    camera_region: tuple | None
    sha256: str


@dataclass
class SceneFile:
    """A loaded scene file: the scene, its camera, its LOD rules and render options, and the places
    the camera may be (``camera_path``, ``camera_region``: see :class:`SceneSpec`)."""

    path: Path
    scene: Scene
    camera: Camera
    lod: LodSettings
    render: dict
    camera_path: np.ndarray | None = None
    camera_region: tuple | None = None


class _Reader:
    def __init__(self, path: Path, limits: Limits):
        self.path = path
        self.base = path.parent
        self.limits = limits

    def fail(self, problem: str) -> InputError:
        return InputError(printable(f"{self.path}: {problem}"))

    def obj(self, v: Any, where: str, keys: set) -> dict:
        if not isinstance(v, dict):
            raise self.fail(f"{where} must be an object, not {type(v).__name__}")
        extra = sorted(set(v) - keys)
        if extra:
            raise self.fail(f"{where}: unknown key {extra[0]!r} (expected one of {', '.join(sorted(keys))})")
        return v

    def number(self, v: Any, where: str, *, lo=None, hi=None, lo_open=False, integer=False) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not _finite(v):
            raise self.fail(f"{where} must be a finite number, not {_short(v)}")
        if integer and (not isinstance(v, int)):
            raise self.fail(f"{where} must be an integer, not {_short(v)}")
        if lo is not None and (v < lo or (lo_open and v == lo)):
            raise self.fail(f"{where} must be {'>' if lo_open else '>='} {lo}, not {_short(v)}")
        if hi is not None and v > hi:
            raise self.fail(f"{where} must be <= {hi}, not {_short(v)}")
        return v

    def vec(self, v: Any, where: str, n: int = 3, *, world: bool = True) -> np.ndarray:
        """``n`` finite numbers; ``world``: each within +-:data:`MAX_WORLD` (world coordinates)."""
        if not isinstance(v, list) or len(v) != n:
            raise self.fail(f"{where} must be a list of {n} numbers, not {_short(v)}")
        bound = MAX_WORLD if world else None
        return np.array([self.number(x, where, lo=None if bound is None else -bound, hi=bound) for x in v],
                        dtype=np.float64)

    def world_array(self, a: np.ndarray, where: str) -> np.ndarray:
        if not np.isfinite(a).all():
            raise self.fail(f"{where}: values must be finite")
        if a.size and np.abs(a).max() > MAX_WORLD:
            raise self.fail(f"{where}: values must be within +-{MAX_WORLD:g} world units, not {np.abs(a).max():.3g}")
        return a

    def resolve(self, rel: Any, where: str) -> Path:
        if not isinstance(rel, str) or not rel or "\x00" in rel or len(rel) > 4096:
            raise self.fail(f"{where} must be a path string, not {_short(rel)}")
        try:
            os.fsencode(rel)
        except UnicodeError:  # a lone surrogate ("\ud800" is valid JSON): no file can have that name
            raise self.fail(f"{where} must be a path string, not {_short(rel)}") from None
        p = Path(rel)
        return p if p.is_absolute() else self.base / p

    def exists(self, p: Path) -> bool:
        try:
            os.stat(p)
        except OSError:  # missing, a name too long, a symbolic link loop, ...
            return False
        return True

    def npy_shape(self, rel: Any, where: str) -> tuple[Path, tuple[int, ...], np.dtype, int]:
        """(path, shape, dtype, data offset) of an ``.npy`` file from its header alone, after checking
        that it is a regular file, of a numeric dtype, whose data is exactly as long as the header
        says (a 1 KB file claiming 2 TiB is refused here, before anything is allocated)."""
        p = self.resolve(rel, where)
        try:
            st = os.stat(p)
        except FileNotFoundError:
            raise self.fail(f"{where}: {p} does not exist") from None
        except OSError as err:
            raise self.fail(f"{where}: {p} cannot be read ({err.strerror or err})") from None
        except ValueError as err:  # an embedded NUL
            raise self.fail(f"{where}: {p} cannot be read ({err})") from None
        if not stat.S_ISREG(st.st_mode):
            raise self.fail(f"{where}: {p} is not a regular file")
        try:
            fd = os.open(p, os.O_RDONLY | os.O_NONBLOCK)
            with os.fdopen(fd, "rb") as f:
                version = np.lib.format.read_magic(f)
                read = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}
                if version not in read:
                    raise ValueError(f"unsupported .npy format version {version}")
                shape, _, dtype = read[version](f)
                offset = f.tell()
        except Exception as err:  # noqa: BLE001 (numpy's header parser raises many kinds: SyntaxError, TokenError...)
            raise self.fail(f"{where}: {p} is not a readable .npy array ({str(err).strip()[:200]})") from None
        if dtype.hasobject or dtype.kind not in "fiu" or dtype.subdtype is not None:
            raise self.fail(f"{where}: {p} must hold a numeric array, not {dtype}")
        count = 1
        for d in shape:
            count *= int(d)
        if offset + count * dtype.itemsize != st.st_size:
            raise self.fail(f"{where}: {p} is not a whole .npy array: its header says {tuple(shape)} {dtype} "
                            f"({count * dtype.itemsize:,} bytes of data), the file holds {st.st_size - offset:,}")
        return p, tuple(int(d) for d in shape), dtype, offset

    def npy(self, rel: Any, where: str, *, max_elements: int | None = None) -> np.ndarray:
        """The array of an ``.npy`` file (float64 copy), checked first by :meth:`npy_shape`; at most
        ``max_elements`` values."""
        p, shape, dtype, offset = self.npy_shape(rel, where)
        count = math.prod(shape)
        if max_elements is not None and count > max_elements:
            raise self.fail(f"{where}: {p} holds {count:,} values, more than the {max_elements:,} expected")
        try:
            a = np.load(p, mmap_mode="r", allow_pickle=False) if count else np.load(p, allow_pickle=False)
            return np.array(a, dtype=np.float64)
        except (OSError, ValueError) as err:
            raise self.fail(f"{where}: {p} is not a readable .npy array ({str(err).strip()[:200]})") from err

    def per_instance(self, group: dict, key: str, n: int, where: str, *, positive: bool = False):
        """A number for the whole group or (n,) numbers, from ``key`` or ``key_file``; None if absent."""
        fkey = key + "_file"
        if key in group and fkey in group:
            raise self.fail(f"{where}: give {key!r} or {fkey!r}, not both")
        if fkey in group:
            _, shape, _, _ = self.npy_shape(group[fkey], f"{where}.{fkey}")
            if math.prod(shape) != n:
                raise self.fail(f"{where}.{fkey}: {math.prod(shape)} values for {n} instances")
            a = self.npy(group[fkey], f"{where}.{fkey}").reshape(-1)
        elif key in group:
            v = group[key]
            if isinstance(v, list):
                if len(v) != n:
                    raise self.fail(f"{where}.{key}: {len(v)} values for {n} instances")
                a = np.array([self.number(x, f"{where}.{key}") for x in v], dtype=np.float64)
                if a.shape != (n,):
                    raise self.fail(f"{where}.{key}: {a.size} values for {n} instances")
            else:
                x = self.number(v, f"{where}.{key}", lo=0 if positive else None, lo_open=positive)
                if positive and not MIN_SCALE <= x <= MAX_SCALE:
                    raise self.fail(f"{where}.{key} must be within [{MIN_SCALE:g}, {MAX_SCALE:g}], not {x!r}")
                return x
        else:
            return None
        if not np.isfinite(a).all():
            raise self.fail(f"{where}: {key} values must be finite")
        if positive and not (a > 0).all():
            raise self.fail(f"{where}: {key} values must be > 0")
        if positive and a.size and not (MIN_SCALE <= a.min() and a.max() <= MAX_SCALE):
            raise self.fail(f"{where}: {key} values must be within [{MIN_SCALE:g}, {MAX_SCALE:g}]")
        return a


def _check_instance_count(rd: _Reader, groups: list[dict]) -> None:
    """The instances of all groups, counted from the lists and the arrays' headers before any array is
    read, within ``limits.instances`` and the memory available (:data:`BYTES_PER_INSTANCE` each)."""
    total = 0
    for i, g in enumerate(groups):
        if isinstance(g.get("positions"), list):
            total += len(g["positions"])
        elif "positions_file" in g and "positions" not in g:
            _, shape, _, _ = rd.npy_shape(g["positions_file"], f"instances[{i}].positions_file")
            total += shape[0] if shape else 0
    if total > rd.limits.instances:
        raise rd.fail(f"instances: {_limits.over('instances', total, rd.limits.instances, 'instances')}")
    need, avail = total * BYTES_PER_INSTANCE, available_memory()
    if avail is not None and need > avail:
        raise rd.fail(f"instances: {total:,} instances need about {need / 1e9:.1f} GB to render "
                      f"(~{BYTES_PER_INSTANCE} bytes each), and {avail / 1e9:.1f} GB is available")


def _finite(v: Any) -> bool:
    """A JSON number that is finite as a float (a 400-digit integer is not: float() would overflow)."""
    try:
        return math.isfinite(v)
    except OverflowError:
        return False


def load_scene_file(path, *, arrangement: str | None = None, threads: int | None = None,
                    limits: Limits | None = None) -> SceneFile:
    """Read a scene file: open its packs (manifests only), build the :class:`Scene` (not yet traced),
    its :class:`Camera` and :class:`LodSettings`.  ``limits`` (default
    :data:`instlod.runtime.limits.DEFAULT`) bound the instances and terrain samples, and the packs
    (``load_pack``'s).  Raises :class:`InputError` for any problem."""
    spec = read_scene_file(path, arrangement=arrangement, limits=limits)
    scene = Scene(up=spec.up, arrangement=spec.arrangement, threads=threads)
    for i, g in enumerate(spec.groups):
        try:
            scene.add_group(spec.packs[g.pack], g.positions, yaw_deg=g.yaw_deg, scale=g.scale,
                            on_terrain=g.on_terrain, terrain_offset=g.terrain_offset, name=g.name)
        except ValueError as err:  # positions or scale x pack size past float32, too many instances
            raise InputError(printable(f"{spec.path}: instances[{i}]: {err}")) from None
    if spec.terrain is not None:
        scene.set_terrain(spec.terrain)
    return SceneFile(spec.path, scene, spec.camera, spec.lod, spec.render, spec.camera_path, spec.camera_region)


def read_scene_file(path, *, arrangement: str | None = None, open_packs: bool = True,
                    limits: Limits | None = None) -> SceneSpec:
    """Read and check a scene file without building anything (see :class:`SceneSpec`).  With
    ``open_packs`` (the default) every pack must exist and open (manifest only); without, the pack
    paths are only resolved (``instlod bake --for-scene`` bakes them).  ``limits``: as
    :func:`load_scene_file`'s.  Raises :class:`InputError` (one line naming the file and the key) for
    any problem."""
    import hashlib  # noqa: PLC0415

    path = Path(path)
    limits = limits or _limits.DEFAULT
    rd = _Reader(path, limits)
    try:
        data = _read_regular(path, MAX_SCENE_BYTES)
    except FileNotFoundError:
        raise InputError(f"{path}: no such scene file") from None
    except OSError as err:
        raise InputError(f"{path}: cannot read ({err.strerror or err})") from err
    try:
        doc = json.loads(data.decode("utf-8"))
    except UnicodeDecodeError as err:
        raise rd.fail(f"not UTF-8 text ({err.reason} at byte {err.start})") from None
    except json.JSONDecodeError as err:
        raise rd.fail(f"not valid JSON (line {err.lineno}, column {err.colno}: {err.msg})") from err
    except RecursionError:
        raise rd.fail("not valid JSON (nested too deeply)") from None
    except ValueError as err:  # a >4300-digit integer
        raise rd.fail(f"not valid JSON ({str(err)[:200]})") from None
    doc = rd.obj(doc, "the scene", _TOP_KEYS)

    up = doc.get("up", "+Z")
    try:
        parse_up(up)
    except ValueError as err:
        raise rd.fail(str(err)) from None
    arr = arrangement or doc.get("arrangement")
    if arr is not None and (not isinstance(arr, str) or arr not in ARRANGEMENTS):
        raise rd.fail(f"arrangement must be one of {', '.join(ARRANGEMENTS)}, not {_short(arr)}")

    packs_doc = doc.get("packs")
    if not isinstance(packs_doc, dict) or not packs_doc:
        raise rd.fail("'packs' must be a non-empty object {name: path}")
    pack_paths, packs = {}, {} if open_packs else None
    for name, rel in packs_doc.items():
        p = rd.resolve(rel, f"packs.{name}")
        pack_paths[name] = p
        if not open_packs:
            continue
        if not rd.exists(p):
            raise rd.fail(f"packs.{name}: {p} does not exist")
        try:
            packs[name] = load_pack(p, limits=limits)
        except PackFormatError as err:
            raise rd.fail(f"packs.{name}: {err}") from err

    group_specs = []

    groups = doc.get("instances")
    if not isinstance(groups, list) or not groups:
        raise rd.fail("'instances' must be a non-empty list of groups")
    groups = [rd.obj(g, f"instances[{i}]", _GROUP_KEYS) for i, g in enumerate(groups)]
    _check_instance_count(rd, groups)

    for i, g in enumerate(groups):
        where = f"instances[{i}]"
        pname = g.get("pack")
        if not isinstance(pname, str) or pname not in pack_paths:
            raise rd.fail(f"{where}.pack: {_short(pname)} is not one of the packs ({', '.join(sorted(pack_paths))})")
        if ("positions" in g) == ("positions_file" in g):
            raise rd.fail(f"{where}: give exactly one of 'positions' and 'positions_file'")
        if "positions" in g:
            pos = g["positions"]
            if not isinstance(pos, list) or not pos:
                raise rd.fail(f"{where}.positions must be a non-empty list of [x, y, z]")
            positions = np.array([rd.vec(p, f"{where}.positions[{k}]") for k, p in enumerate(pos)])
        else:
            _, shape, _, _ = rd.npy_shape(g["positions_file"], f"{where}.positions_file")
            if len(shape) != 2 or shape[1] != 3 or shape[0] == 0:
                raise rd.fail(f"{where}.positions_file must hold an (N, 3) array, not shape {shape}")
            positions = rd.world_array(rd.npy(g["positions_file"], f"{where}.positions_file"),
                                       f"{where}.positions_file")
        n = positions.shape[0]
        yaw = rd.per_instance(g, "yaw_deg", n, where)
        scale = rd.per_instance(g, "scale", n, where, positive=True)
        on_terrain = g.get("on_terrain", False)
        if not isinstance(on_terrain, bool):
            raise rd.fail(f"{where}.on_terrain must be true or false")
        if on_terrain and "terrain" not in doc:
            raise rd.fail(f"{where}.on_terrain needs a 'terrain'")
        offset = rd.number(g.get("terrain_offset", 0.0), f"{where}.terrain_offset", lo=-MAX_WORLD, hi=MAX_WORLD)
        name = g.get("name", pname)
        if not isinstance(name, str):
            raise rd.fail(f"{where}.name must be a string")
        group_specs.append(GroupSpec(pname, positions, yaw, 1.0 if scale is None else scale, on_terrain,
                                     float(offset), name))

    terrain = None
    if "terrain" in doc:
        t = rd.obj(doc["terrain"], "terrain", _TERRAIN_KEYS)
        if ("heights" in t) == ("heights_file" in t):
            raise rd.fail("terrain: give exactly one of 'heights' and 'heights_file'")
        if "heights" in t:
            hv = t["heights"]
            if not isinstance(hv, list) or not all(isinstance(r, list) for r in hv):
                raise rd.fail("terrain.heights must be a list of rows of numbers")
            samples = sum(len(r) for r in hv)
            if samples > limits.terrain_samples:
                raise rd.fail(f"terrain.heights: {_limits.over('terrain-samples', samples, limits.terrain_samples, 'samples')}")
            heights = np.array([[rd.number(x, "terrain.heights", lo=-MAX_WORLD, hi=MAX_WORLD) for x in r]
                                for r in hv], dtype=np.float64) \
                if len({len(r) for r in hv}) == 1 else None
            if heights is None:
                raise rd.fail("terrain.heights rows must all have the same length")
        else:
            p, shape, _, _ = rd.npy_shape(t["heights_file"], "terrain.heights_file")
            if len(shape) != 2:
                raise rd.fail(f"terrain.heights_file must hold a (rows, cols) array, not shape {shape}")
            if math.prod(shape) > limits.terrain_samples:
                raise rd.fail(f"terrain.heights_file: {p} holds {shape[0]:,} x {shape[1]:,} = "
                              f"{_limits.over('terrain-samples', math.prod(shape), limits.terrain_samples, 'samples')}")
            heights = rd.world_array(rd.npy(t["heights_file"], "terrain.heights_file"), "terrain.heights_file")
        sp = t.get("spacing", 1.0)
        spacing = rd.vec(sp, "terrain.spacing", 2) if isinstance(sp, list) else rd.number(
            sp, "terrain.spacing", lo=0, lo_open=True, hi=MAX_WORLD)
        stride = t.get("stride", 1)
        rd.number(stride, "terrain.stride", lo=1, integer=True)
        origin = rd.vec(t.get("origin", [0.0, 0.0]), "terrain.origin", 2)
        steps = np.broadcast_to(np.asarray(spacing, dtype=np.float64), (2,))
        for axis, count in ((0, heights.shape[1] if heights.ndim == 2 else 0), (1, heights.shape[0] if heights.ndim == 2 else 0)):
            coords = origin[axis] + np.arange(count, dtype=np.float64) * steps[axis]
            if count > 1 and not (np.diff(coords) > 0).all():  # samples that coincide in float64
                raise rd.fail(f"terrain.spacing {steps[axis]:g} is too fine for an origin at {origin[axis]:g}: "
                              f"its samples coincide")
        color = {"color": rd.vec(t["color"], "terrain.color")} if "color" in t else {}
        try:  # (the file's own values are read above: their errors name the file once)
            terrain = Terrain(heights, origin=origin, spacing=spacing, up=up, stride=int(stride), **color)
        except (ValueError, TypeError) as err:
            raise rd.fail(f"terrain: {err}") from None

    c = rd.obj(doc.get("camera"), "camera", _CAMERA_KEYS)
    for key in ("position", "look_at"):
        if key not in c:
            raise rd.fail(f"camera.{key} is missing")
    width = rd.number(c.get("width", 640), "camera.width", lo=1, hi=1 << 15, integer=True)
    height = rd.number(c.get("height", 360), "camera.height", lo=1, hi=1 << 15, integer=True)
    projection = c.get("projection", "perspective")
    if not isinstance(projection, str) or projection not in ("perspective", "orthographic"):
        raise rd.fail(f"camera.projection must be 'perspective' or 'orthographic', not {_short(projection)}")
    fov = rd.number(c.get("fov_y_deg", 60.0), "camera.fov_y_deg", lo=1e-3, hi=179.9)
    half_height = rd.number(c.get("half_height", 1.0), "camera.half_height", lo=0, lo_open=True, hi=MAX_WORLD)
    if projection == "orthographic" and "half_height" not in c:
        raise rd.fail("camera.half_height is needed for an orthographic camera")
    cam_up = rd.vec(c["up"], "camera.up") if "up" in c else up_vector(up)
    position, look_at = rd.vec(c["position"], "camera.position"), rd.vec(c["look_at"], "camera.look_at")
    try:  # (as for the terrain: only the camera's own checks are wrapped)
        camera = Camera.look_at(position, look_at,
                                cam_up, width=int(width), height=int(height), fov_y_deg=float(fov),
                                projection=projection, half_height=float(half_height))
    except ValueError as err:
        raise rd.fail(f"camera: {err}") from None
    camera_path = _camera_path(rd, doc["camera_path"]) if "camera_path" in doc else None
    camera_region = _camera_region(rd, doc["camera_region"]) if "camera_region" in doc else None

    lod_doc = rd.obj(doc.get("lod", {}), "lod", _LOD_KEYS)
    kw = {}
    for key in ("error_px", "imposter_px", "hysteresis", "move_threshold_world", "turn_threshold_deg", "card_turn_deg"):
        if key in lod_doc:  # (bounded: the selection compares them in float32)
            lo, hi = _LOD_RANGES.get(key, (None, None))
            kw[key] = float(rd.number(lod_doc[key], f"lod.{key}", lo=lo, hi=hi))
    if 0 < kw.get("imposter_px", 16) < 1e-3:
        raise rd.fail(f"lod.imposter_px must be 0 (no imposters) or >= 0.001, not {kw['imposter_px']!r}")
    if "mode" in lod_doc:
        if not isinstance(lod_doc["mode"], str):
            raise rd.fail(f"lod.mode must be 'error', 'distance' or 'full', not {_short(lod_doc['mode'])}")
        kw["mode"] = lod_doc["mode"]
    if "distances" in lod_doc:
        dv = lod_doc["distances"]
        if not isinstance(dv, list):
            raise rd.fail("lod.distances must be a list of numbers")
        kw["distances"] = tuple(float(rd.number(x, "lod.distances", lo=0, hi=MAX_WORLD)) for x in dv)
    if "frustum_cull" in lod_doc:
        if not isinstance(lod_doc["frustum_cull"], bool):
            raise rd.fail("lod.frustum_cull must be true or false")
        kw["frustum_cull"] = lod_doc["frustum_cull"]
    try:
        lod = LodSettings(**kw)
    except (ValueError, TypeError) as err:
        raise rd.fail(f"lod: {err}") from None

    render = rd.obj(doc.get("render", {}), "render", _RENDER_KEYS)
    opts = {}
    if "samples" in render:
        opts["samples"] = int(rd.number(render["samples"], "render.samples", lo=1, hi=1024, integer=True))
    if "ambient" in render:
        opts["ambient"] = float(rd.number(render["ambient"], "render.ambient", lo=0, hi=1))
    for key in ("sun_elevation_deg", "sun_azimuth_deg"):
        if key in render:
            opts[key] = float(rd.number(render[key], f"render.{key}"))
    spp = opts.get("samples", 1)
    rays = int(width) * int(height) * spp
    if rays > limits.frame_rays:  # time and memory of the frame: a 32768 x 32768 camera at 1024 samples
        raise rd.fail(f"camera: {int(width)} x {int(height)} pixels x {spp} sample{'s' if spp != 1 else ''} = "
                      f"{_limits.over('frame-rays', rays, limits.frame_rays, 'rays')}")
    return SceneSpec(path, up, arr, pack_paths, packs, group_specs, terrain, camera, lod, opts, camera_path,
                     camera_region, hashlib.sha256(data).hexdigest())


def _camera_path(rd: _Reader, v: Any) -> np.ndarray:
    """``camera_path``: {"positions": [[x, y, z], ...]} or {"positions_file": "path.npy"}, >= 2 points."""
    c = rd.obj(v, "camera_path", _PATH_KEYS)
    if ("positions" in c) == ("positions_file" in c):
        raise rd.fail("camera_path: give exactly one of 'positions' and 'positions_file'")
    if "positions" in c:
        pos = c["positions"]
        if not isinstance(pos, list) or len(pos) < 2:
            raise rd.fail("camera_path.positions must be a list of at least 2 points [x, y, z]")
        pts = np.array([rd.vec(p, f"camera_path.positions[{k}]") for k, p in enumerate(pos)])
    else:
        pts = rd.npy(c["positions_file"], "camera_path.positions_file").astype(np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] < 2:
            raise rd.fail(f"camera_path.positions_file must hold a (K, 3) array with K >= 2, not shape {pts.shape}")
        bad = np.flatnonzero(~np.isfinite(pts).all(axis=1))
        if bad.size:
            raise rd.fail(f"camera_path.positions_file: point {int(bad[0])} is not finite ({pts[bad[0]].tolist()})")
    return pts


def _camera_region(rd: _Reader, v: Any) -> tuple[np.ndarray, np.ndarray]:
    """``camera_region``: {"min": [x, y, z], "max": [x, y, z]}, max > min on every axis."""
    c = rd.obj(v, "camera_region", _REGION_KEYS)
    for key in ("min", "max"):
        if key not in c:
            raise rd.fail(f"camera_region.{key} is missing")
    lo = rd.vec(c["min"], "camera_region.min")
    hi = rd.vec(c["max"], "camera_region.max")
    bad = np.flatnonzero(~(hi > lo))
    if bad.size:
        a = int(bad[0])
        raise rd.fail(f"camera_region: a region of zero or negative size (max {hi[a]:g} <= min {lo[a]:g} "
                      f"on axis {'xyz'[a]}); max must exceed min on every axis")
    return lo, hi
