"""The plan of a scene: which levels of each pack the scene's camera can select, and what a pack baked
for the scene (a *partial* pack, ``docs/pack-format.md``) has to hold.

Where the camera can be: the scene's camera, plus the optional ``camera_path`` (a polyline, flown in
any order) and ``camera_region`` (a box, anywhere inside) of the scene file (``docs/scene-file.md``).
Selection is :func:`instlod.runtime.lod.select_levels` itself, used as a black box, so the plan is
exactly as conservative as the selection it predicts:

1. **Distances.**  For each instance (its world bounding-sphere centre, as the scene computes it) the
   nearest and farthest distance from each part of the camera set, analytically: the camera point;
   each path segment (nearest: the clamped projection onto the segment; farthest: an end point);
   the region box (nearest: the clamped point; farthest: the farthest corner).  Each interval is
   widened by :data:`MARGIN_REL` of the distances involved, which covers the runtime's float32
   distances (centres and camera are rounded to float32 relative to the scene origin).
2. **Reachable levels.**  For a fixed current level ``c`` (the hysteresis state; -1 = none, which is
   also what a culled instance returns with), ``select_levels`` is a non-decreasing step function of
   the distance.  The levels it takes on an interval are its values at the two ends and every value in
   between that some distance attains: for each, the smallest distance reaching it is found by
   bisection over the float64 numbers of the interval (exact: no threshold is recomputed here).
   Starting from "no level" (-1), the levels reachable from every reachable current level are added
   until nothing changes: the hysteresis band is included, and only levels an instance can really
   come to hold count as current levels.  ``frustum_cull`` only ever adds "no level" (-1), whose
   selection is already in the set: ignoring it is exact, not merely conservative.
3. **The imposter's largest size.**  For instances that can be imposters, the nearest distance at which
   ``select_levels`` returns the imposter (bisection again), and there the sphere's projected diameter
   (:func:`instlod.runtime.lod.sphere_diameter_px`).  The atlas tile a scene-aware pack needs shows that
   many pixels, and never fewer than ``imposter_px``, at two texels per pixel (:func:`atlas_tile_px`).

Outside the plan (levels imposed with ``Scene.set_levels``, a ``trace`` before the first ``update``,
which imposes LOD0, another camera or other ``lod`` settings) a partial pack draws the nearest level it
holds and counts a plan miss (``docs/runtime.md``).

numpy and the runtime only: ``instlod plan`` runs on a runtime-only install; the bake side
(``instlod bake --for-scene``) calls :func:`plan_pack` with the levels it has just measured.
"""
from __future__ import annotations

import hashlib
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from instlod.runtime.imposter import MARGIN_TEXELS
from instlod.runtime.lod import LodSettings, PackLevels, ViewParams, parse_up, select_levels, sphere_diameter_px
from instlod.runtime.pack import canonical_json

#: Relative widening of every distance interval (and of the distances from the scene origin that the
#: runtime's float32 rounding is proportional to): 2^-16, ~128 float32 roundings.
MARGIN_REL = 2.0 ** -16
#: The tile of a full bake (``BakeSettings.imposter_tile_px``); a plan asks for more only if it needs it.
DEFAULT_TILE_PX = 128
#: Tiles are a multiple of this many texels.
TILE_STEP_PX = 8
#: Texels per pixel of the largest on-screen imposter: a margin over one texel a pixel (24 px tiles for
#: 16 px imposters) for the detail a pixel's samples see inside a texel.  A chosen margin, not a
#: measured optimum: with the atlas resampled from a full-size render (bake/atlas.py) the 40 px tile
#: kept the far-tower frame of benchmarks/bench_plan.py at the noise floor while slabs had one scale
#: a pack; against a default pack calibrated by elevation it covers +6.7 % more, and 3 or 4 texels a
#: pixel (56, 72 px) only +5.7 / +5.6 % (README, "Scene-aware packs").
TEXELS_PER_PX = 2


# ----------------------------------------------------------------------------------------------
# What a plan is computed from
# ----------------------------------------------------------------------------------------------

@dataclass
class PlanRequest:
    """Everything the plan of one pack of a scene depends on, except the pack's own numbers (its
    measured errors, bounding sphere and whether it has an imposter), which the bake learns only
    after decimating: so a bake can carry this to its process and plan there.

    ``positions`` (N, 3) float64 world (after terrain snapping), ``yaw_rad`` (N,) or None, ``scales``
    (N,) float64: the pack's instances, all its groups together.  ``view``: the scene camera's
    :class:`~instlod.runtime.lod.ViewParams`; ``camera_path`` (K, 3) or None, ``camera_region``
    (min, max) or None.  ``extent_world``: the largest distance of any instance position (any pack) from
    the scene origin the runtime will use (for the float32 margin).  ``scene``: the scene file as the
    pack records it (relative to the pack's folder; set by the caller), ``scene_sha256`` its bytes'
    hash, ``pack``: the pack's name in the scene.
    """

    scene: str
    scene_sha256: str
    pack: str
    up: str
    positions: np.ndarray
    yaw_rad: np.ndarray | None
    scales: np.ndarray
    view: ViewParams
    camera_path: np.ndarray | None
    camera_region: tuple | None
    lod: LodSettings
    extent_world: float

    @property
    def n(self) -> int:
        return int(self.positions.shape[0])

    def inputs_sha256(self) -> str:
        """SHA-256 of the canonical JSON of every input (arrays by the SHA-256 of their float64 bytes)."""
        def arr(a):
            return None if a is None else hashlib.sha256(np.ascontiguousarray(a, dtype="<f8").tobytes()).hexdigest()
        v = self.view
        body = {"plan_inputs": 1, "up": self.up, "pack": self.pack, "n": self.n,
                "positions": arr(self.positions), "yaw_rad": arr(self.yaw_rad), "scales": arr(self.scales),
                "view": {"position": [float(x) for x in v.position], "height_px": int(v.height_px),
                         "fov_y_deg": float(v.fov_y_deg), "orthographic": bool(v.orthographic),
                         "half_height": float(v.half_height)},
                "camera_path": arr(self.camera_path),
                "camera_region": None if self.camera_region is None else [arr(self.camera_region[0]),
                                                                          arr(self.camera_region[1])],
                "lod": {k: (list(x) if isinstance(x, tuple) else x) for k, x in asdict(self.lod).items()},
                "extent_world": float(self.extent_world)}
        return hashlib.sha256(canonical_json(body)).hexdigest()

    def key_fields(self) -> dict:
        """What the batch's cache key adds for a scene-aware bake (``docs/pipeline.md``)."""
        return {"scene": self.scene, "scene_sha256": self.scene_sha256, "pack": self.pack,
                "inputs_sha256": self.inputs_sha256()}


def match_pack(spec, source, output=None) -> str | None:
    """The name of the scene's pack that a bake of ``source`` (into ``output``, if given) makes: the
    pack whose path is ``output``; else the only pack whose file stem (or name) is the source's stem;
    else None."""
    if output is not None:
        out = Path(output).resolve()
        for name, p in spec.pack_paths.items():
            if Path(p).resolve() == out:
                return name
    stem = Path(source).stem
    found = [name for name, p in spec.pack_paths.items() if Path(p).stem == stem or name == stem]
    return found[0] if len(found) == 1 else None


def scene_reference(scene_path, pack_path) -> str:
    """How a pack at ``pack_path`` names the scene file ``scene_path``: relative to the pack's folder
    (POSIX separators), as paths inside scene files are relative to the scene file."""
    import os  # noqa: PLC0415

    rel = os.path.relpath(Path(scene_path).resolve(), Path(pack_path).resolve().parent)
    return Path(rel).as_posix()


def plan_requests(spec, *, names=None) -> dict:
    """{pack name: :class:`PlanRequest`} for the packs of a :class:`~instlod.runtime.scenefile.SceneSpec`
    (``names``: only these), in the order of the scene's ``packs``.  A pack no instance uses gets a
    request of 0 instances.  ``scene`` is the scene file's path as read."""
    from instlod.runtime.lod import up_vector  # noqa: PLC0415

    up = spec.up
    placed = []
    for g in spec.groups:
        p = np.asarray(g.positions, dtype=np.float64)
        if g.on_terrain and spec.terrain is not None:
            p = spec.terrain.snap(p, g.terrain_offset)
        placed.append(p)
    up_vector(up)
    if placed:
        allp = np.concatenate(placed)
        origin = (allp.min(axis=0) + allp.max(axis=0)) / 2.0
        extent = float(np.abs(allp - origin).max())
    else:
        extent = 0.0
    out = {}
    for name in spec.pack_paths:
        if names is not None and name not in names:
            continue
        pos, yaw, scl = [], [], []
        any_yaw = False
        for g, p in zip(spec.groups, placed):
            if g.pack != name:
                continue
            n = p.shape[0]
            pos.append(p)
            if g.yaw_deg is not None:
                any_yaw = True
            yaw.append(np.radians(np.broadcast_to(np.asarray(0.0 if g.yaw_deg is None else g.yaw_deg,
                                                             dtype=np.float64), (n,))))
            scl.append(np.broadcast_to(np.asarray(g.scale, dtype=np.float64), (n,)))
        positions = np.concatenate(pos) if pos else np.zeros((0, 3))
        out[name] = PlanRequest(
            scene=str(spec.path), scene_sha256=spec.sha256, pack=name, up=up, positions=positions,
            yaw_rad=np.concatenate(yaw) if any_yaw else None,
            scales=np.concatenate(scl) if scl else np.zeros(0), view=spec.camera.view_params(),
            camera_path=spec.camera_path, camera_region=spec.camera_region, lod=spec.lod, extent_world=extent)
    return out


# ----------------------------------------------------------------------------------------------
# Distances (analytic)
# ----------------------------------------------------------------------------------------------

def _norm(v: np.ndarray) -> np.ndarray:
    return np.sqrt(np.einsum("ij,ij->i", v, v))


def segment_distances(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(nearest, farthest) distance (N,) from each of ``points`` (N, 3) to the segment ``a``-``b``
    ((3,) each): the clamped projection, and the farther end point (distance to a point is convex
    along the segment, so its maximum is at an end)."""
    ab = np.asarray(b, dtype=np.float64) - a
    den = float(ab @ ab)
    ap = points - a
    t = np.zeros(len(points)) if den == 0.0 else np.clip(ap @ ab / den, 0.0, 1.0)
    near = _norm(ap - t[:, None] * ab)
    far = np.maximum(_norm(ap), _norm(points - b))
    return near, far


def box_distances(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(nearest, farthest) distance (N,) from ``points`` (N, 3) to the box ``lo``-``hi``: to the clamped
    point (0 inside) and to the farthest corner."""
    near = _norm(points - np.clip(points, lo, hi))
    far = _norm(np.maximum(np.abs(points - lo), np.abs(points - hi)))
    return near, far


def distance_intervals(centres: np.ndarray, camera_position: np.ndarray, camera_path, camera_region,
                       margin_world: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """[(lo (N,), hi (N,))]: for each part of the camera set (the camera point; the whole path, one
    connected interval; the region), the range of distances from it to each centre, widened by
    ``margin_world`` (N,) plus :data:`MARGIN_REL` of the distance (lo clamped at 0)."""
    parts = []
    d0 = _norm(centres - np.asarray(camera_position, dtype=np.float64))
    parts.append((d0, d0.copy()))
    if camera_path is not None:
        pts = np.asarray(camera_path, dtype=np.float64)
        lo = np.full(len(centres), np.inf)
        hi = np.zeros(len(centres))
        for a, b in zip(pts[:-1], pts[1:]):
            near, far = segment_distances(centres, a, b)
            np.minimum(lo, near, out=lo)
            np.maximum(hi, far, out=hi)
        parts.append((lo, hi))
    if camera_region is not None:
        parts.append(box_distances(centres, np.asarray(camera_region[0]), np.asarray(camera_region[1])))
    out = []
    for lo, hi in parts:
        out.append((np.maximum(0.0, lo - margin_world - MARGIN_REL * lo), hi + margin_world + MARGIN_REL * hi))
    return out


#: Degrees the elevation range of a plan's imposters is widened by (float32 rounding of positions
#: and rays moves a direction by far less; this keeps the range conservative without argument).
ELEVATION_MARGIN_DEG = 0.5


def box_elevations_deg(points: np.ndarray, lo: np.ndarray, hi: np.ndarray, up: str) -> tuple[np.ndarray, np.ndarray]:
    """(lowest, highest) elevation (N,), degrees above the ground plane, of the direction from each of
    ``points`` (N, 3) toward any point of the box ``lo``-``hi`` (world, ``up`` up).  With the height
    difference dz and the horizontal distance h, the elevation atan2(dz, h) falls with h where dz > 0
    and rises with it where dz < 0, so its extremes are at the box's lowest / highest height and its
    nearest / farthest horizontal distance."""
    axis, sign = parse_up(up)
    other = [a for a in range(3) if a != axis]
    pts = np.asarray(points, dtype=np.float64)
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    z_lo, z_hi = sorted((sign * lo[axis], sign * hi[axis]))
    pz = sign * pts[:, axis]
    ph = pts[:, other]
    h_near = _norm(ph - np.clip(ph, lo[other], hi[other]))
    h_far = _norm(np.maximum(np.abs(ph - lo[other]), np.abs(ph - hi[other])))
    dz_lo, dz_hi = z_lo - pz, z_hi - pz
    e_lo = np.degrees(np.arctan2(dz_lo, np.where(dz_lo >= 0.0, h_far, h_near)))
    e_hi = np.degrees(np.arctan2(dz_hi, np.where(dz_hi >= 0.0, h_near, h_far)))
    return e_lo, e_hi


def elevation_range_deg(centres: np.ndarray, radii_world: np.ndarray, up: str, camera_position, camera_path,
                        camera_region) -> tuple[float, float]:
    """(lowest, highest) elevation, degrees, of any ray from the camera set (the camera point, every
    segment of the path, the region) through any of the spheres ``centres`` (N, 3) / ``radii_world``
    (N,), as the object sees it (the direction toward the camera; instances turn only about the up
    axis, so this is the object-space elevation a ray's imposter views and calibration knots are
    chosen by): each centre's range over each part's box (a path segment's bounding box), widened by
    the sphere's angular radius from its nearest camera point and :data:`ELEVATION_MARGIN_DEG`."""
    cam = np.asarray(camera_position, dtype=np.float64)
    boxes = [(cam, cam)]
    if camera_path is not None:
        pts = np.asarray(camera_path, dtype=np.float64)
        boxes += [(np.minimum(a, b), np.maximum(a, b)) for a, b in zip(pts[:-1], pts[1:])]
    if camera_region is not None:
        boxes.append((np.asarray(camera_region[0], dtype=np.float64), np.asarray(camera_region[1], dtype=np.float64)))
    lo, hi = np.full(len(centres), np.inf), np.full(len(centres), -np.inf)
    near = np.full(len(centres), np.inf)
    for b0, b1 in boxes:
        e0, e1 = box_elevations_deg(centres, b0, b1, up)
        np.minimum(lo, e0, out=lo)
        np.maximum(hi, e1, out=hi)
        np.minimum(near, box_distances(centres, b0, b1)[0], out=near)
    r = np.asarray(radii_world, dtype=np.float64)
    spread = np.degrees(np.arcsin(np.clip(np.divide(r, near, out=np.ones_like(r), where=near > 0), 0.0, 1.0)))
    spread = np.where(near > r, spread, 180.0)  # a camera inside a sphere: every direction
    return (float(max(-90.0, (lo - spread).min() - ELEVATION_MARGIN_DEG)),
            float(min(90.0, (hi + spread).max() + ELEVATION_MARGIN_DEG)))


# ----------------------------------------------------------------------------------------------
# Reachable levels (select_levels as the oracle)
# ----------------------------------------------------------------------------------------------

def _select(d, scales, idx, pack: PackLevels, view, lod, current: int) -> np.ndarray:
    cur = np.full(len(idx), current, np.int16)
    return select_levels(d, scales[idx], pack, view, lod, cur).astype(np.int64)


def _first_reaching(f, lo: np.ndarray, hi: np.ndarray, v: int) -> np.ndarray:
    """Smallest float64 ``d`` in [lo, hi] (per element, both >= 0) with ``f(d) >= v``, for ``f``
    non-decreasing with ``f(hi) >= v``: bisection over the floats' bit patterns (non-negative doubles
    order like their int64 bits), so every float64 in between is considered."""
    a = np.ascontiguousarray(lo, dtype=np.float64).view(np.int64).copy()
    b = np.ascontiguousarray(hi, dtype=np.float64).view(np.int64).copy()
    b = np.where(f(a.view(np.float64)) >= v, a, b)  # reached at lo already: a == b, settled
    for _ in range(66):
        gap = (b - a) > 1
        if not gap.any():
            break
        m = np.where(gap, a + (b - a) // 2, a)
        up = f(m.view(np.float64)) >= v
        b = np.where(gap & up, m, b)
        a = np.where(gap & ~up, m, a)
    return b.view(np.float64)


def reachable_levels(distance_lo: list, distance_hi: list, scales: np.ndarray, pack: PackLevels,
                     view: ViewParams, lod: LodSettings) -> tuple[np.ndarray, np.ndarray]:
    """(reachable (N, L + 1) bool: instance i can be drawn at level l (L = the imposter);
    imposter_near (N,) float64: the smallest distance at which it can be the imposter, inf if never).

    ``distance_lo``, ``distance_hi``: lists of (N,) arrays, one pair per part of the camera set.
    See the module docstring for the method."""
    L = pack.n_levels
    n = len(scales)
    reach = np.zeros((n, L + 2), bool)  # column c + 1: current level c in -1 .. L is reachable
    reach[:, 0] = True
    done = np.zeros((n, L + 2), bool)
    imp_near = np.full(n, np.inf)
    while True:
        todo = reach & ~done
        if not todo.any():
            break
        for c in range(-1, L + 1):
            idx = np.flatnonzero(todo[:, c + 1])
            if idx.size == 0:
                continue
            done[idx, c + 1] = True
            for lo_all, hi_all in zip(distance_lo, distance_hi):
                lo, hi = lo_all[idx], hi_all[idx]
                fa = _select(lo, scales, idx, pack, view, lod, c)
                fb = _select(hi, scales, idx, pack, view, lod, c)
                reach[idx, fa + 1] = True
                reach[idx, fb + 1] = True
                at_imp = fa == L
                np.minimum.at(imp_near, idx[at_imp], lo[at_imp])
                for v in range(1, L + 1):
                    sub = np.flatnonzero((fa < v) & (fb >= v))
                    if sub.size == 0:
                        continue
                    isub = idx[sub]
                    d = _first_reaching(lambda dd, isub=isub, c=c: _select(dd, scales, isub, pack, view, lod, c),
                                        lo[sub], hi[sub], v)
                    got = _select(d, scales, isub, pack, view, lod, c)
                    reach[isub, got + 1] = True  # the first value at or above v, attained there
                    if v == L:
                        np.minimum.at(imp_near, isub, np.where(got == L, d, np.inf))
    return reach[:, 1:], imp_near


# ----------------------------------------------------------------------------------------------
# The plan of one pack
# ----------------------------------------------------------------------------------------------

def atlas_tile_px(size_px: float, imposter_px: float) -> int:
    """The imposter tile (texels a side) that shows a sphere of ``size_px`` pixels across at
    :data:`TEXELS_PER_PX` texels per pixel, never below what ``imposter_px`` itself needs: the sphere
    spans the tile minus :data:`~instlod.runtime.imposter.MARGIN_TEXELS` on each side; a multiple of
    :data:`TILE_STEP_PX`, at least 8.  More than :data:`DEFAULT_TILE_PX` only when the need is larger
    (``imposter_px`` above 62)."""
    need = TEXELS_PER_PX * max(float(size_px), float(imposter_px)) + 2 * MARGIN_TEXELS
    return int(max(TILE_STEP_PX, math.ceil(need / TILE_STEP_PX - 1e-9) * TILE_STEP_PX))


@dataclass
class PackPlan:
    """The plan of one pack (``instlod plan --json``'s per-pack record, ``docs/cli.md``)."""

    name: str
    instances: int
    n_levels: int
    distance_min_world: float | None
    distance_max_world: float | None
    levels_selectable: list = field(default_factory=list)    # mesh levels some instance can be drawn at
    instances_per_level: list = field(default_factory=list)  # per mesh level (then the imposter): how many can
    imposter_selectable: bool = False
    imposter_px_max: float | None = None   # the largest on-screen diameter of an imposter, pixels
    atlas_tile_px: int | None = None       # the tile a scene-aware pack bakes (None: no atlas)
    #: [lowest, highest] elevation (degrees) from which a ray can meet an instance that can be the
    #: imposter (:func:`elevation_range_deg`); None when none can: a scene-aware bake calibrates the
    #: imposter only at the knots such rays use (``bake/calibrate.py``)
    imposter_elevation_deg: list | None = None
    levels_held: list = field(default_factory=list)          # what a scene-aware pack stores
    #: False where every instance is the imposter from every camera, whatever the levels cover: a
    #: scene-aware bake then does not measure the levels' coverage (:func:`imposter_whatever_the_coverage`)
    coverage_measured: bool = True

    def to_json(self) -> dict:
        return asdict(self)


def _sphere_centres(req: PlanRequest, center_obj) -> np.ndarray:
    """(N, 3) float64 world bounding-sphere centres of the instances ``req`` places."""
    from instlod.runtime.scene import object_rotations, sphere_centres  # noqa: PLC0415

    rot = object_rotations(req.yaw_rad, None, req.n, req.up)
    return sphere_centres(req.positions, rot, req.scales, np.asarray(center_obj, dtype=np.float64))


def _instance_distances(req: PlanRequest, center_obj, centres: np.ndarray | None = None) -> tuple[list, list]:
    """([lo (N,)], [hi (N,)]): per part of the camera set, the distances from it to every instance's
    bounding-sphere centre (``centres``, default :func:`_sphere_centres`; :func:`distance_intervals`,
    widened by the float32 margin)."""
    if centres is None:
        centres = _sphere_centres(req, center_obj)
    # The runtime's float32 distances: centres and camera rounded relative to the scene origin.
    reach_world = req.extent_world + float(np.max(req.scales)) * float(np.linalg.norm(center_obj))
    margin = MARGIN_REL * (2.0 * reach_world + 1e-300)
    parts = distance_intervals(centres, req.view.position, req.camera_path, req.camera_region,
                               np.full(req.n, margin))
    return [p[0] for p in parts], [p[1] for p in parts]


def imposter_whatever_the_coverage(req: PlanRequest, error_max, center_obj, radius: float,
                                   has_imposter: bool) -> bool:
    """True when every instance ``req`` places is the imposter from every camera position the scene
    allows, whatever the levels' coverage losses (a bake for the scene then need not measure them:
    ``bake/pipeline.py``).  ``error_max`` (L,): the levels' measured errors, object units.

    Checked with :func:`~instlod.runtime.lod.select_levels` itself, at each instance's nearest
    distance, from every current level (none, each mesh level, the imposter), with coverage losses of
    0 and of a million radii: the imposter rule grows with distance, so an instance that is the
    imposter at its nearest distance is the imposter at every distance the camera set allows."""
    if req.n == 0 or not has_imposter or np.size(error_max) == 0:
        return False
    return _imposter_from_nearest(req, _instance_distances(req, center_obj)[0], error_max, radius)


def _imposter_from_nearest(req: PlanRequest, lo: list, error_max, radius: float) -> bool:
    """:func:`imposter_whatever_the_coverage` from the distances' lower ends ``lo`` (a list of (N,),
    one per part of the camera set, as :func:`_instance_distances` gives them), for a pack with an
    imposter and at least one level."""
    em = np.asarray(error_max, dtype=np.float64)
    L = int(em.size)
    near = np.min(lo, axis=0)
    idx = np.arange(req.n)
    for loss in (0.0, 1e6 * max(float(radius), 1e-300)):
        pack = PackLevels.measured(em, np.where(np.arange(L) > 0, loss, 0.0), radius, True)
        for current in range(-1, L + 1):
            if not (_select(near, req.scales, idx, pack, req.view, req.lod, current) == L).all():
                return False
    return True


def plan_pack(req: PlanRequest, pack: PackLevels, center_obj, radius: float) -> PackPlan:
    """The plan of the pack ``req`` names, for a pack with measured errors and imposter ``pack``,
    bounding sphere ``center_obj`` (3,) / ``radius`` (object units).

    ``levels_held``: the selectable mesh levels; a pack no instance can draw at any level (no instance
    at all) holds its coarsest mesh level.  ``atlas_tile_px``: :func:`atlas_tile_px` of the largest
    imposter, or None when no instance can be an imposter."""
    L = pack.n_levels
    plan = PackPlan(req.pack, req.n, L, None, None, instances_per_level=[0] * (L + 1))
    if req.n == 0:
        plan.levels_held = [L - 1]
        return plan
    centres = _sphere_centres(req, center_obj)
    lo, hi = _instance_distances(req, center_obj, centres)
    plan.distance_min_world = float(min(x.min() for x in lo))
    plan.distance_max_world = float(max(x.max() for x in hi))
    reach, imp_near = reachable_levels(lo, hi, req.scales, pack, req.view, req.lod)
    counts = reach.sum(axis=0)
    plan.instances_per_level = [int(c) for c in counts]
    plan.levels_selectable = [int(i) for i in np.flatnonzero(counts[:L])]
    plan.imposter_selectable = bool(counts[L] > 0)
    if plan.imposter_selectable:
        can = np.isfinite(imp_near)
        size = sphere_diameter_px(radius, req.scales[can], imp_near[can], req.view)
        plan.imposter_px_max = float(size.max())
        plan.atlas_tile_px = atlas_tile_px(plan.imposter_px_max, req.lod.imposter_px)
        plan.imposter_elevation_deg = list(elevation_range_deg(
            centres[can], float(radius) * np.abs(req.scales[can]), req.up, req.view.position, req.camera_path,
            req.camera_region))
    plan.levels_held = list(plan.levels_selectable)
    if not plan.levels_held and not plan.imposter_selectable:
        plan.levels_held = [L - 1]
    geometric = pack.errors if pack.geometric is None else pack.geometric
    plan.coverage_measured = L < 2 or not pack.has_imposter or not _imposter_from_nearest(req, lo, geometric,
                                                                                          radius)
    return plan


def pack_levels_of(pack) -> PackLevels:
    """The :class:`~instlod.runtime.lod.PackLevels` of an opened pack (as :class:`InstanceGroup` makes them)."""
    return PackLevels.measured([lv.error_max for lv in pack.levels], [lv.coverage_loss for lv in pack.levels],
                               pack.radius, pack.has_imposter, [lv.triangles for lv in pack.levels])


# ----------------------------------------------------------------------------------------------
# What a scene-aware pack saves (from an existing full pack)
# ----------------------------------------------------------------------------------------------

#: The levels' coverage measurement (16 views of every level at 96 px, ``bake/atlas.py:
#: projected_areas``), seconds: a fixed part and per triangle of all levels (the bundled tower's three
#: levels, 80k triangles: ~1.0 s on the 2-core reference machine).  An estimate, like the next.
COVERAGE_S, COVERAGE_S_PER_TRIANGLE = 0.1, 1.1e-5
#: xatlas re-unwrap and colour bake of a level, seconds per triangle (ENVIRONMENT.md: ~2.6 s for 20k
#: triangles on the 2-core reference machine).  An estimate: say so wherever it is shown.
REUNWRAP_S_PER_TRIANGLE = 1.3e-4


def savings(pack, plan: PackPlan) -> dict:
    """Bytes and bake seconds a scene-aware bake of ``pack`` (an opened pack, full or partial) saves
    under ``plan``: ``bytes_now`` (the file), ``bytes_scene_aware`` (an estimate: the manifest, the held
    levels' blobs, the textures their materials use, the atlas scaled by the tile's area),
    ``bytes_saved``, ``bake_seconds_saved_estimate``: the re-unwrap (xatlas and colour bake) of every
    re-unwrapped level not held, at :data:`REUNWRAP_S_PER_TRIANGLE`, and where the plan needs no
    coverage (``coverage_measured`` False) its measurement (:data:`COVERAGE_S_PER_TRIANGLE`).  Nothing
    else: a scene-aware bake still decimates and measures every level (selection needs every error) and
    renders the atlas at the full bake's tile before resampling it (its coverage must be the full
    atlas's), which is most of a bake (``docs/cli.md``)."""
    m = pack.manifest
    blobs = m["blobs"]
    file_bytes = pack.info()["file_bytes"]
    data = sum(b["nbytes"] for b in blobs.values())
    overhead = max(0, file_bytes - data)
    keep = 0
    used_mats = set()
    for i in plan.levels_held:
        e = m["levels"][i]
        for name in (e.get("arrays") or {}).values():
            keep += blobs[name]["nbytes"]
        used_mats.update(g["material"] for g in e["groups"])
    for k, mat in enumerate(m["materials"]):
        tex = mat.get("base_color_texture")
        if tex and k in used_mats:
            keep += blobs[tex]["nbytes"]
    imp = m.get("imposter")
    atlas_now = 0 if imp is None else sum(blobs[b]["nbytes"] for b in imp["blobs"].values())
    if imp is not None and plan.atlas_tile_px is not None:
        keep += int(round(atlas_now * (plan.atlas_tile_px / imp["tile"]) ** 2))
    scene_aware = overhead + keep
    secs = 0.0
    for lv in pack.levels:
        if lv.uv_source == "xatlas" and lv.index not in plan.levels_held:
            secs += REUNWRAP_S_PER_TRIANGLE * lv.triangles
    if not plan.coverage_measured:
        secs += COVERAGE_S + COVERAGE_S_PER_TRIANGLE * sum(lv.triangles for lv in pack.levels)
    return {"bytes_now": int(file_bytes), "bytes_scene_aware": int(scene_aware),
            "bytes_saved": int(file_bytes - scene_aware), "bake_seconds_saved_estimate": round(secs, 3)}


@dataclass
class ScenePlan:
    """``instlod plan``'s result: the scene, where its camera can be, and one :class:`PackPlan` each."""

    scene: str
    cameras: dict
    lod: dict
    packs: list

    def to_json(self) -> dict:
        return {"scene": self.scene, "cameras": self.cameras, "lod": self.lod, "packs": self.packs}


def plan_scene(spec, step=None) -> ScenePlan:
    """The plan of every pack of a scene read with its packs opened
    (:func:`~instlod.runtime.scenefile.read_scene_file`).  ``step(label, done, total)`` is called before
    each pack (for a progress bar)."""
    reqs = plan_requests(spec)
    out = []
    for i, (name, req) in enumerate(reqs.items()):
        if step is not None:
            step(f"plan {name}: {req.n} instances", i, len(reqs))
        pack = spec.packs[name]
        p = plan_pack(req, pack_levels_of(pack), pack.center, pack.radius)
        import os  # noqa: PLC0415

        rec = {"path": os.path.normpath(spec.pack_paths[name]), **p.to_json(),
               "levels": pack.level_summaries(),
               "partial": pack.partial, "imposter_tile_px_now": None if not pack.has_imposter
               else int(pack.manifest["imposter"]["tile"]),
               **savings(pack, p)}
        for lv, held in zip(rec["levels"], [lv.held for lv in pack.levels]):
            lv["held"] = held
            lv["selectable"] = lv["index"] in p.levels_selectable
        out.append(rec)
    cams = {"camera": [float(x) for x in spec.camera.position],
            "camera_path_points": None if spec.camera_path is None else int(len(spec.camera_path)),
            "camera_region": None if spec.camera_region is None else
            {"min": [float(x) for x in spec.camera_region[0]], "max": [float(x) for x in spec.camera_region[1]]}}
    lod = {k: (list(x) if isinstance(x, tuple) else x) for k, x in asdict(spec.lod).items()}
    return ScenePlan(str(spec.path), cams, lod, out)


__all__ = ["PlanRequest", "PackPlan", "ScenePlan", "plan_requests", "plan_pack", "plan_scene", "atlas_tile_px",
           "reachable_levels", "distance_intervals", "segment_distances", "box_distances", "savings",
           "pack_levels_of", "Path"]
