"""Scene files (JSON): packs, instance groups, camera, LOD rules, optional terrain.

The format is documented in ``docs/scene-file.md``.  Paths are relative to the scene file.  Every
problem is one :class:`~instlod.runtime.errors.InputError` line naming the file and the problem.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from instlod.runtime.camera import Camera
from instlod.runtime.errors import InputError, PackFormatError
from instlod.runtime.lod import LodSettings, parse_up, up_vector
from instlod.runtime.pack import load_pack
from instlod.runtime.scene import ARRANGEMENTS, Scene
from instlod.runtime.terrain import Terrain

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
    def __init__(self, path: Path):
        self.path = path
        self.base = path.parent

    def fail(self, problem: str) -> InputError:
        return InputError(f"{self.path}: {problem}")

    def obj(self, v: Any, where: str, keys: set) -> dict:
        if not isinstance(v, dict):
            raise self.fail(f"{where} must be an object, not {type(v).__name__}")
        extra = sorted(set(v) - keys)
        if extra:
            raise self.fail(f"{where}: unknown key {extra[0]!r} (expected one of {', '.join(sorted(keys))})")
        return v

    def number(self, v: Any, where: str, *, lo=None, hi=None, lo_open=False, integer=False) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise self.fail(f"{where} must be a finite number, not {v!r}")
        if integer and (not isinstance(v, int)):
            raise self.fail(f"{where} must be an integer, not {v!r}")
        if lo is not None and (v < lo or (lo_open and v == lo)):
            raise self.fail(f"{where} must be {'>' if lo_open else '>='} {lo}, not {v!r}")
        if hi is not None and v > hi:
            raise self.fail(f"{where} must be <= {hi}, not {v!r}")
        return v

    def vec(self, v: Any, where: str, n: int = 3) -> np.ndarray:
        if not isinstance(v, list) or len(v) != n:
            raise self.fail(f"{where} must be a list of {n} numbers, not {v!r}")
        return np.array([self.number(x, where) for x in v], dtype=np.float64)

    def resolve(self, rel: Any, where: str) -> Path:
        if not isinstance(rel, str) or not rel:
            raise self.fail(f"{where} must be a path string, not {rel!r}")
        p = Path(rel)
        return p if p.is_absolute() else self.base / p

    def npy(self, rel: Any, where: str) -> np.ndarray:
        p = self.resolve(rel, where)
        try:
            a = np.load(p, allow_pickle=False)
        except FileNotFoundError:
            raise self.fail(f"{where}: {p} does not exist") from None
        except (OSError, ValueError) as err:
            raise self.fail(f"{where}: {p} is not a readable .npy array ({err})") from err
        if not isinstance(a, np.ndarray) or a.dtype.kind not in "fiu":
            raise self.fail(f"{where}: {p} must hold a numeric array, not {getattr(a, 'dtype', type(a))}")
        return a

    def per_instance(self, group: dict, key: str, n: int, where: str, *, positive: bool = False):
        """A number for the whole group or (n,) numbers, from ``key`` or ``key_file``; None if absent."""
        fkey = key + "_file"
        if key in group and fkey in group:
            raise self.fail(f"{where}: give {key!r} or {fkey!r}, not both")
        if fkey in group:
            a = self.npy(group[fkey], f"{where}.{fkey}").astype(np.float64).reshape(-1)
            if a.shape != (n,):
                raise self.fail(f"{where}.{fkey}: {a.size} values for {n} instances")
        elif key in group:
            v = group[key]
            if isinstance(v, list):
                a = np.array([self.number(x, f"{where}.{key}") for x in v], dtype=np.float64)
                if a.shape != (n,):
                    raise self.fail(f"{where}.{key}: {a.size} values for {n} instances")
            else:
                return self.number(v, f"{where}.{key}", lo=0 if positive else None, lo_open=positive)
        else:
            return None
        if not np.isfinite(a).all():
            raise self.fail(f"{where}: {key} values must be finite")
        if positive and not (a > 0).all():
            raise self.fail(f"{where}: {key} values must be > 0")
        return a


def load_scene_file(path, *, arrangement: str | None = None, threads: int | None = None) -> SceneFile:
    """Read a scene file: open its packs (manifests only), build the :class:`Scene` (not yet traced),
    its :class:`Camera` and :class:`LodSettings`.  Raises :class:`InputError` for any problem."""
    spec = read_scene_file(path, arrangement=arrangement)
    scene = Scene(up=spec.up, arrangement=spec.arrangement, threads=threads)
    for g in spec.groups:
        scene.add_group(spec.packs[g.pack], g.positions, yaw_deg=g.yaw_deg, scale=g.scale,
                        on_terrain=g.on_terrain, terrain_offset=g.terrain_offset, name=g.name)
    if spec.terrain is not None:
        scene.set_terrain(spec.terrain)
    return SceneFile(spec.path, scene, spec.camera, spec.lod, spec.render, spec.camera_path, spec.camera_region)


def read_scene_file(path, *, arrangement: str | None = None, open_packs: bool = True) -> SceneSpec:
    """Read and check a scene file without building anything (see :class:`SceneSpec`).  With
    ``open_packs`` (the default) every pack must exist and open (manifest only); without, the pack
    paths are only resolved (``instlod bake --for-scene`` bakes them).  Raises :class:`InputError`
    (one line naming the file and the key) for any problem."""
    import hashlib  # noqa: PLC0415

    path = Path(path)
    rd = _Reader(path)
    try:
        raw = path.read_bytes()
        text = raw.decode("utf-8")
    except FileNotFoundError:
        raise InputError(f"{path}: no such scene file") from None
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(f"{path}: cannot read ({err})") from err
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as err:
        raise rd.fail(f"not valid JSON (line {err.lineno}, column {err.colno}: {err.msg})") from err
    doc = rd.obj(doc, "the scene", _TOP_KEYS)

    up = doc.get("up", "+Z")
    try:
        parse_up(up)
    except ValueError as err:
        raise rd.fail(str(err)) from None
    arr = arrangement or doc.get("arrangement")
    if arr is not None and arr not in ARRANGEMENTS:
        raise rd.fail(f"arrangement must be one of {', '.join(ARRANGEMENTS)}, not {arr!r}")

    packs_doc = doc.get("packs")
    if not isinstance(packs_doc, dict) or not packs_doc:
        raise rd.fail("'packs' must be a non-empty object {name: path}")
    pack_paths, packs = {}, {} if open_packs else None
    for name, rel in packs_doc.items():
        p = rd.resolve(rel, f"packs.{name}")
        pack_paths[name] = p
        if not open_packs:
            continue
        if not p.exists():
            raise rd.fail(f"packs.{name}: {p} does not exist")
        try:
            packs[name] = load_pack(p)
        except PackFormatError as err:
            raise rd.fail(f"packs.{name}: {err}") from err

    group_specs = []

    groups = doc.get("instances")
    if not isinstance(groups, list) or not groups:
        raise rd.fail("'instances' must be a non-empty list of groups")
    for i, g in enumerate(groups):
        where = f"instances[{i}]"
        g = rd.obj(g, where, _GROUP_KEYS)
        pname = g.get("pack")
        if not isinstance(pname, str) or pname not in pack_paths:
            raise rd.fail(f"{where}.pack: {pname!r} is not one of the packs ({', '.join(sorted(pack_paths))})")
        if ("positions" in g) == ("positions_file" in g):
            raise rd.fail(f"{where}: give exactly one of 'positions' and 'positions_file'")
        if "positions" in g:
            pos = g["positions"]
            if not isinstance(pos, list) or not pos:
                raise rd.fail(f"{where}.positions must be a non-empty list of [x, y, z]")
            positions = np.array([rd.vec(p, f"{where}.positions[{k}]") for k, p in enumerate(pos)])
        else:
            positions = rd.npy(g["positions_file"], f"{where}.positions_file").astype(np.float64)
            if positions.ndim != 2 or positions.shape[1] != 3 or positions.shape[0] == 0:
                raise rd.fail(f"{where}.positions_file must hold an (N, 3) array, not shape {positions.shape}")
            if not np.isfinite(positions).all():
                raise rd.fail(f"{where}.positions_file: positions must be finite")
        n = positions.shape[0]
        yaw = rd.per_instance(g, "yaw_deg", n, where)
        scale = rd.per_instance(g, "scale", n, where, positive=True)
        on_terrain = g.get("on_terrain", False)
        if not isinstance(on_terrain, bool):
            raise rd.fail(f"{where}.on_terrain must be true or false")
        if on_terrain and "terrain" not in doc:
            raise rd.fail(f"{where}.on_terrain needs a 'terrain'")
        offset = rd.number(g.get("terrain_offset", 0.0), f"{where}.terrain_offset")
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
            heights = np.array([[rd.number(x, "terrain.heights") for x in r] for r in hv], dtype=np.float64) \
                if len({len(r) for r in hv}) == 1 else None
            if heights is None:
                raise rd.fail("terrain.heights rows must all have the same length")
        else:
            heights = rd.npy(t["heights_file"], "terrain.heights_file").astype(np.float64)
        sp = t.get("spacing", 1.0)
        spacing = rd.vec(sp, "terrain.spacing", 2) if isinstance(sp, list) else rd.number(
            sp, "terrain.spacing", lo=0, lo_open=True)
        stride = t.get("stride", 1)
        rd.number(stride, "terrain.stride", lo=1, integer=True)
        try:
            terrain = Terrain(heights, origin=rd.vec(t.get("origin", [0.0, 0.0]), "terrain.origin", 2),
                              spacing=spacing, up=up, stride=int(stride),
                              **({"color": rd.vec(t["color"], "terrain.color")} if "color" in t else {}))
        except ValueError as err:
            raise rd.fail(f"terrain: {err}") from None

    c = rd.obj(doc.get("camera"), "camera", _CAMERA_KEYS)
    for key in ("position", "look_at"):
        if key not in c:
            raise rd.fail(f"camera.{key} is missing")
    width = rd.number(c.get("width", 640), "camera.width", lo=1, hi=1 << 15, integer=True)
    height = rd.number(c.get("height", 360), "camera.height", lo=1, hi=1 << 15, integer=True)
    projection = c.get("projection", "perspective")
    if projection not in ("perspective", "orthographic"):
        raise rd.fail(f"camera.projection must be 'perspective' or 'orthographic', not {projection!r}")
    fov = rd.number(c.get("fov_y_deg", 60.0), "camera.fov_y_deg", lo=0, lo_open=True, hi=179.9)
    half_height = rd.number(c.get("half_height", 1.0), "camera.half_height", lo=0, lo_open=True)
    if projection == "orthographic" and "half_height" not in c:
        raise rd.fail("camera.half_height is needed for an orthographic camera")
    cam_up = rd.vec(c["up"], "camera.up") if "up" in c else up_vector(up)
    try:
        camera = Camera.look_at(rd.vec(c["position"], "camera.position"), rd.vec(c["look_at"], "camera.look_at"),
                                cam_up, width=int(width), height=int(height), fov_y_deg=float(fov),
                                projection=projection, half_height=float(half_height))
    except ValueError as err:
        raise rd.fail(f"camera: {err}") from None
    camera_path = _camera_path(rd, doc["camera_path"]) if "camera_path" in doc else None
    camera_region = _camera_region(rd, doc["camera_region"]) if "camera_region" in doc else None

    lod_doc = rd.obj(doc.get("lod", {}), "lod", _LOD_KEYS)
    kw = {}
    for key in ("error_px", "imposter_px", "hysteresis", "move_threshold_world", "turn_threshold_deg", "card_turn_deg"):
        if key in lod_doc:
            kw[key] = float(rd.number(lod_doc[key], f"lod.{key}"))
    if "mode" in lod_doc:
        kw["mode"] = lod_doc["mode"]
    if "distances" in lod_doc:
        dv = lod_doc["distances"]
        if not isinstance(dv, list):
            raise rd.fail("lod.distances must be a list of numbers")
        kw["distances"] = tuple(float(rd.number(x, "lod.distances")) for x in dv)
    if "frustum_cull" in lod_doc:
        if not isinstance(lod_doc["frustum_cull"], bool):
            raise rd.fail("lod.frustum_cull must be true or false")
        kw["frustum_cull"] = lod_doc["frustum_cull"]
    try:
        lod = LodSettings(**kw)
    except ValueError as err:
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
    return SceneSpec(path, up, arr, pack_paths, packs, group_specs, terrain, camera, lod, opts, camera_path,
                     camera_region, hashlib.sha256(raw).hexdigest())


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
