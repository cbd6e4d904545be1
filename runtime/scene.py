"""The scene: instance groups, per-instance level selection, and the embree arrangement.

World space is float64, world units, with a configurable up axis (default +Z).  Everything handed to
embree is rebased in float64 to a local origin first (the scene's :attr:`Scene.origin`, then each
chunk's or object's own frame), so a scene placed 1e7 units from the world origin traces as well as
one at the origin.

How instances become traceable geometry is :mod:`instlod.runtime.arrangement`'s business.
"""
from __future__ import annotations

import math
import time
import warnings

import numpy as np

from instlod.runtime import native
from instlod.runtime.arrangement import CARD_REACH, Arrangement, PeeledArrangement
from instlod.runtime.embree import default_threads
from instlod.runtime.errors import PlanMissWarning
from instlod.runtime.lod import (LodSettings, PackLevels, apply_rotations, check_rotations, frustum_visible,
                                 held_level_map, level_rule, select_levels, traceable_box, up_rotation, up_vector, yaw_up_rotations)
from instlod.runtime.pack import Pack, held_text
from instlod.runtime.render import render
from instlod.runtime.trace import occluded, trace

#: Arrangements: the compiled tracer, then the embreex ones (:mod:`instlod.runtime.arrangement`).
ARRANGEMENTS = ("native", "combined", "flat", "instanced")

#: Largest world coordinate or instance size accepted (float32 holds 3.4e38; products must not overflow).
MAX_COORDINATE = 1e30
#: Most instances one scene holds (a ValueError beyond, not a crash).  "native": the compiled tracer's
#: instance arrays take 32-bit ids (memory comes first: ~450 bytes an instance, 2e7 measured at 8.9 GB
#: and 86 s for the first frame on 2 cores).  "embreex_chunks": the embreex arrangements hold one embree
#: scene per chunk of ``chunk_instances``, and embreex crashes (SIGSEGV in rtcNewGeometry) past ~1,000
#: embree scenes alive in a process: at most 512 chunks, 1,048,576 instances in the default chunks of 2,048.
MAX_INSTANCES = {"native": (1 << 31) - 1, "embreex_chunks": 512}
#: float32 unit roundoff.
_F32_EPS = 2.0 ** -23
#: Instances a block when a scene is finalised (rotations, centres, boxes, transforms).
FINALIZE_BLOCK = 1 << 16


def object_rotations(yaw_rad: np.ndarray | None, rotation: np.ndarray | None, n: int, up: str) -> np.ndarray:
    """(n, 3, 3) float64 object -> world rotations ``R @ U`` (no scale): ``U`` the up mapping
    (:func:`~instlod.runtime.lod.up_rotation`), ``R`` the rotation about the world up axis by
    ``yaw_rad`` (n,) radians, or the (n, 3, 3) ``rotation`` matrices, or the identity (both None)."""
    u = up_rotation(up)
    if rotation is not None:
        return np.einsum("nij,jk->nik", rotation, u)
    if yaw_rad is not None:
        return yaw_up_rotations(yaw_rad, up)
    return np.broadcast_to(u, (n, 3, 3)).copy()


def centre_distances(centres: np.ndarray, cam: np.ndarray) -> np.ndarray:
    """(N,) float32 distances from ``cam`` (3,) float32 to ``centres`` (3, N) float32 (SoA, the scene's
    frame): ``(x - cx)^2 + (y - cy)^2 + (z - cz)^2`` summed in that order in float32, square-rooted
    (the compiled selection, ``inl_select_levels``, computes the same values)."""
    dx = centres[0] - cam[0]
    d2 = dx * dx
    np.subtract(centres[1], cam[1], out=dx)
    d2 += dx * dx
    np.subtract(centres[2], cam[2], out=dx)
    dx *= dx
    d2 += dx
    return np.sqrt(d2, out=d2)


def sphere_centres(positions: np.ndarray, rotations: np.ndarray, scales: np.ndarray,
                   center_obj: np.ndarray) -> np.ndarray:
    """(N, 3) float64 world bounding-sphere centres ``p + s R U c`` of instances at ``positions`` (N, 3)
    with object -> world ``rotations`` (N, 3, 3), ``scales`` (N,) and the pack's object-space centre
    ``center_obj`` (3,): the points level selection measures distances to."""
    return positions + np.asarray(scales, dtype=np.float64)[:, None] * apply_rotations(rotations, center_obj)


class InstanceGroup:
    """One pack placed many times.

    Parameters
    ----------
    pack : the opened pack (its arrays are read only when an instance first uses a level).
    positions : (N, 3) float64 world positions of each instance's object origin, world units.
    yaw_deg : (N,) or a number: rotation about the world up axis, degrees, counter-clockwise seen from
        above; or None.  Exclusive with ``rotation``.
    rotation : (N, 3, 3) world-space rotation matrices applied after the up mapping, or None.
    scale : (N,) or a number: uniform scale (> 0).
    on_terrain : snap each instance's up coordinate onto the scene's terrain (plus ``terrain_offset``).
    name : label for stats.
    """

    def __init__(self, pack: Pack, positions, *, yaw_deg=None, rotation=None, scale=1.0,
                 on_terrain: bool = False, terrain_offset: float = 0.0, name: str | None = None):
        if not isinstance(pack, Pack):
            raise TypeError(f"pack must be an instlod Pack, not {pack!r}")
        p = np.array(positions, dtype=np.float64)
        if p.ndim == 1 and p.size == 3:
            p = p[None, :]
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"positions must be (N, 3), not shape {p.shape}")
        if not np.isfinite(p).all():
            raise ValueError("positions must all be finite")
        n = p.shape[0]
        self.pack = pack
        self.name = name or pack.source.get("name") or pack.path.name
        self.positions = p
        self.n = n
        if yaw_deg is not None and rotation is not None:
            raise ValueError("give yaw_deg or rotation, not both")
        self.yaw = None
        self.rotation = None
        if yaw_deg is not None:
            y = np.broadcast_to(np.asarray(yaw_deg, dtype=np.float64), (n,))
            if not np.isfinite(y).all():
                raise ValueError("yaw_deg must be finite")
            self.yaw = np.radians(y)
        if rotation is not None:
            r = np.array(rotation, dtype=np.float64)
            if r.shape == (3, 3):
                r = np.broadcast_to(r, (n, 3, 3)).copy()
            if r.shape != (n, 3, 3) or not check_rotations(r):
                raise ValueError(f"rotation must be (N, 3, 3) proper rotation matrices (N = {n})")
            self.rotation = r
        s = np.asarray(scale, dtype=np.float64)
        if s.ndim == 0:
            if not (s > 0 and np.isfinite(s)):
                raise ValueError(f"scale must be a finite number > 0, not {float(s)!r}")
            self.scale = float(s)
        else:
            if s.shape != (n,) or not (np.isfinite(s).all() and (s > 0).all()):
                raise ValueError(f"scale must be a number or (N,) finite numbers > 0 (N = {n})")
            self.scale = s.copy()
        size = float(pack.radius + np.abs(pack.center).max()) * float(np.max(self.scale))
        if not size < MAX_COORDINATE or not np.abs(p).max(initial=0.0) < MAX_COORDINATE:
            raise ValueError(f"group {pack.path.name}: positions and scale x pack size must stay below "
                             f"{MAX_COORDINATE:g} world units (float32 tracing), not {max(size, np.abs(p).max(initial=0.0)):.3g}")
        self.on_terrain = bool(on_terrain)
        self.terrain_offset = float(terrain_offset)
        lv = pack.levels
        self.levels = PackLevels.measured([x.error_max for x in lv], [x.coverage_loss for x in lv], pack.radius,
                                          pack.manifest.get("imposter") is not None, [x.triangles for x in lv])
        self.n_levels = len(lv)
        self.imposter_level = self.n_levels
        #: What is drawn for each selected level (+1): the level itself, or for a partial pack that
        #: does not hold it the nearest finer level held (else the nearest coarser; lod.held_level_map).
        self.level_map = held_level_map(self.n_levels, pack.held_levels, self.levels.has_imposter)
        self.partial = pack.partial is not None
        # State, filled by the scene.
        self.first = 0          # global id of instance 0
        self.selected = np.full(n, -1, np.int16)  # the level selection chose (hysteresis runs on it)
        self.level = np.full(n, -1, np.int16)     # the level drawn (= selected, but for plan misses)
        self.deep = np.zeros(n, bool)
        self.card_view = np.full(n, -1, np.int16)
        self.card_azimuth = np.zeros(n, np.float32)
        self.chunk = np.zeros(n, np.int32)

    # -- transforms ------------------------------------------------------------------------

    def scales(self, idx: np.ndarray) -> np.ndarray:
        """(k,) float64 scales of instances ``idx``."""
        if np.ndim(self.scale) == 0:
            return np.full(len(idx), self.scale)
        return self.scale[idx]

    def rotations(self, idx: np.ndarray, up: str) -> np.ndarray:
        """(k, 3, 3) float64 ``R @ U`` (object -> world rotation, no scale) of instances ``idx``."""
        return object_rotations(None if self.yaw is None else self.yaw[idx],
                                None if self.rotation is None else self.rotation[idx], len(idx), up)

    def __repr__(self) -> str:
        return f"InstanceGroup({self.name!r}, n={self.n}, levels={self.n_levels})"


class Scene:
    """Instances of packs in a world, with per-instance LOD, traced with embree.

    Parameters
    ----------
    up : world up axis, ``"+Z"`` (default), ``"+Y"``, ``"+X"`` or negated.
    arrangement : ``"native"``: the compiled two-level tracer (:mod:`instlod.runtime.native`), the
        default wherever it is built; ``"combined"``, ``"flat"`` or ``"instanced"``: the embreex
        arrangements (:mod:`instlod.runtime.arrangement`; ``"combined"`` is the default where the
        compiled tracer is not available, which is said once on stderr).  None: the default.
    deep_min_triangles : in ``"combined"``, mesh levels with at least this many triangles are traced
        through shared object-space blocks; lighter ones are flattened into chunks.
    chunk_instances : target number of instances per chunk cell.
    threads : threads for tracing (default: all usable cores).
    origin : (3,) float64 world local origin; default the centre of the instances' box.
    """

    def __init__(self, *, up: str = "+Z", arrangement: str | None = None, deep_min_triangles: int = 1024,
                 chunk_instances: int = 2048, threads: int | None = None, origin=None):
        up_vector(up)  # validates
        if arrangement is None:
            ok, why = native.available()
            arrangement = "native" if ok else "combined"
            if not ok:
                native.warn_once(why)
        if arrangement not in ARRANGEMENTS:
            raise ValueError(f"arrangement must be one of {ARRANGEMENTS}, not {arrangement!r}")
        if arrangement == "native":
            ok, why = native.available()
            if not ok:
                raise native.NativeError(f"arrangement 'native' is not available here: {why}")
        self.up = up
        self.arrangement = arrangement
        self.threads = threads or default_threads()
        self.groups: list[InstanceGroup] = []
        self.terrain = None
        self._origin_given = None if origin is None else np.asarray(origin, dtype=np.float64).reshape(3)
        self._final = False
        self._backend = (native.NativeArrangement(self) if arrangement == "native" else
                         PeeledArrangement(self, arrangement, deep_min_triangles, chunk_instances))
        self._last_view = None           # (position, forward, key, settings) of the last selection
        self._rules: dict = {}           # (id(levels), view, settings) -> lod.LevelRule (compiled selection)
        self.settings: LodSettings | None = None
        self.last_update: dict = {}

    # -- building ----------------------------------------------------------------------------

    def add_group(self, pack: Pack, positions, **kwargs) -> InstanceGroup:
        """Add ``pack`` at ``positions`` (see :class:`InstanceGroup` for the keywords).  Returns the group."""
        if self._final:
            raise RuntimeError("add groups before the first update/trace/render")
        g = InstanceGroup(pack, positions, **kwargs)
        total = self.n_instances + g.n
        cap = (MAX_INSTANCES["native"] if self.arrangement == "native" else
               MAX_INSTANCES["embreex_chunks"] * self._backend.chunk_instances)
        if total > cap:
            raise ValueError(f"a scene holds at most {cap:,} instances with the {self.arrangement!r} arrangement, "
                             f"not {total:,}" + ("" if self.arrangement == "native" else
                                                 " (embreex fails past ~1,000 chunks: use the native tracer)"))
        g.first = sum(x.n for x in self.groups)
        self.groups.append(g)
        return g

    def set_terrain(self, terrain) -> None:
        """Use ``terrain`` (:class:`instlod.runtime.terrain.Terrain`, same up axis) as the ground."""
        if self._final:
            raise RuntimeError("set the terrain before the first update/trace/render")
        if terrain.up != self.up:
            raise ValueError(f"terrain up {terrain.up!r} differs from the scene's {self.up!r}")
        self.terrain = terrain

    @property
    def n_instances(self) -> int:
        return sum(g.n for g in self.groups)

    @property
    def origin(self) -> np.ndarray:
        """(3,) float64 world: the local origin all embree coordinates are relative to."""
        self._finalize()
        return self._origin

    def _finalize(self) -> None:
        if self._final:
            return
        if self.terrain is not None:
            t_lo, t_hi = self.terrain.bounds()
            self._terrain_frame = (t_lo + t_hi) / 2.0
            verts_unused = self.terrain.mesh(self._terrain_frame)  # fixes the traced float32 vertices
            del verts_unused
            for g in self.groups:
                if g.on_terrain:
                    g.positions = self.terrain.snap(g.positions, g.terrain_offset)
        if self._origin_given is not None:
            origin = self._origin_given
        elif self.groups:
            p_lo = np.min([g.positions.min(axis=0) for g in self.groups], axis=0)
            p_hi = np.max([g.positions.max(axis=0) for g in self.groups], axis=0)
            origin = (p_lo + p_hi) / 2.0
        elif self.terrain is not None:
            origin = self._terrain_frame
        else:
            origin = np.zeros(3)
        self._origin = np.asarray(origin, dtype=np.float64)
        # World bounding-sphere centres (SoA float32, scene-relative) and level-independent boxes,
        # computed in blocks of instances: the (k, 3, 3) rotations and every temporary stay a few MB
        # (at 1e6 instances, whole-array temporaries were ~0.7 GB of fresh pages, most of the time).
        lo_all, hi_all = [], []
        cards_reach = getattr(self._backend, "needs_card_reach", False)
        transforms = getattr(self._backend, "needs_transforms", False)
        boxes = getattr(self._backend, "needs_instance_boxes", True)
        for g in self.groups:
            g.centres = np.empty((3, g.n), np.float32)
            # Every instance's box is kept where the arrangement needs it (embreex), else only their union.
            g.box_lo = g.box_hi = None
            if boxes:
                g.box_lo, g.box_hi = np.empty((g.n, 3)), np.empty((g.n, 3))
            lo_g, hi_g = np.full(3, np.inf), np.full(3, -np.inf)
            g.radius_world = g.pack.radius * (g.scale if np.ndim(g.scale) == 0 else g.scale)
            # LOD0 box grown by the largest measured level error: every level's vertices lie inside.
            b_lo, b_hi = traceable_box(g.pack, g.levels)
            bc, bh = (b_lo + b_hi) / 2.0, (b_hi - b_lo) / 2.0
            imp = g.pack.imposter if g.levels.has_imposter and cards_reach else None
            if imp is not None:
                g.reach_lo, g.reach_hi = np.empty((g.n, 3)), np.empty((g.n, 3))
                g.card_lo = np.zeros((g.n, 3), np.float32)
                g.card_hi = np.zeros((g.n, 3), np.float32)
            else:
                g.reach_lo, g.reach_hi = g.box_lo, g.box_hi
            if transforms:
                # Object -> scene frame, column-major 3x4 float32: (s R U) columns x, y, z, then p - origin.
                g.transforms = np.empty((g.n, 12), np.float32)
            for a in range(0, g.n, FINALIZE_BLOCK):
                idx = np.arange(a, min(a + FINALIZE_BLOCK, g.n))
                rot = g.rotations(idx, self.up)
                s = g.scales(idx)
                rel = g.positions[a:a + len(idx)] - self._origin
                g.centres[:, a:a + len(idx)] = sphere_centres(rel, rot, s, g.pack.center).T
                cw = rel + s[:, None] * apply_rotations(rot, bc)
                hw = s[:, None] * apply_rotations(np.abs(rot), bh)
                lo_k, hi_k = cw - hw, cw + hw
                if boxes:
                    g.box_lo[a:a + len(idx)], g.box_hi[a:a + len(idx)] = lo_k, hi_k
                if imp is not None:
                    # Any card of this instance lies within CARD_REACH half-extents of the imposter centre.
                    ic = rel + s[:, None] * apply_rotations(rot, imp.center)
                    reach = (CARD_REACH * imp.half_extent * s)[:, None]
                    lo_k, hi_k = np.minimum(lo_k, ic - reach), np.maximum(hi_k, ic + reach)
                    g.reach_lo[a:a + len(idx)], g.reach_hi[a:a + len(idx)] = lo_k, hi_k
                lo_g, hi_g = np.minimum(lo_g, lo_k.min(axis=0)), np.maximum(hi_g, hi_k.max(axis=0))
                if transforms:
                    x = g.transforms[a:a + len(idx)]
                    for j in range(3):
                        x[:, 3 * j:3 * j + 3] = rot[:, :, j] * s[:, None]
                    x[:, 9:12] = rel
            if g.n:
                lo_all.append(lo_g)
                hi_all.append(hi_g)
        lo = np.array(lo_all).reshape(-1, 3)
        hi = np.array(hi_all).reshape(-1, 3)
        del lo_all, hi_all
        if self.terrain is not None:
            t_lo, t_hi = self.terrain.bounds()
            lo = np.concatenate([lo, (t_lo - self._origin)[None]])
            hi = np.concatenate([hi, (t_hi - self._origin)[None]])
        if len(lo):
            self._box_lo, self._box_hi = lo.min(axis=0), hi.max(axis=0)
        else:
            self._box_lo, self._box_hi = np.zeros(3), np.zeros(3)
        self._extent = float(max(np.abs(self._box_lo).max(), np.abs(self._box_hi).max(), 1e-9))
        # Offsets and margins (scene-relative units): float32 steps at the scene's magnitude.
        self._eps = 8.0 * _F32_EPS * self._extent
        self._margin = 8.0 * self._eps
        self._backend.prepare()
        for g in self.groups:
            del g.reach_lo, g.reach_hi
            g.__dict__.pop("transforms", None)
        if self.terrain is not None:
            self._backend.prepare_terrain(self.terrain, self._terrain_frame)
        self._final = True

    def _horizontal_axes_index(self) -> tuple[int, int]:
        axis = int(np.argmax(np.abs(up_vector(self.up))))
        return tuple(a for a in range(3) if a != axis)

    # -- selection -------------------------------------------------------------------------

    def _needs_update(self, camera, settings: LodSettings) -> bool:
        if self._last_view is None:
            return True
        pos, fwd, key, s = self._last_view
        if key != camera.key() or s != settings:
            return True
        if np.linalg.norm(camera.position - pos) > settings.move_threshold_world:
            return True
        cosang = float(np.clip(camera.forward @ fwd, -1.0, 1.0))
        return math.degrees(math.acos(cosang)) > settings.turn_threshold_deg

    def select(self, camera, settings: LodSettings) -> list[np.ndarray]:
        """Levels each instance would get for ``camera`` (per group, (N,) int16; -1 culled), with
        hysteresis against the current levels.  Pure: changes nothing."""
        self._finalize()
        view = camera.view_params()
        cam = (camera.position - self._origin).astype(np.float32)
        planes = camera.frustum_planes() if settings.frustum_cull else None
        out = []
        fast = getattr(self._backend, "selector", None)
        rules = self._rules
        if len(rules) > 256:
            rules.clear()
        vkey = (view.height_px, view.fov_y_deg, view.orthographic, view.half_height, settings)
        for i, g in enumerate(self.groups):
            c = g.centres
            if fast is not None:  # the compiled tracer's selection: the same levels, bit for bit
                key = (id(g.levels),) + vkey
                if key not in rules:
                    rules[key] = level_rule(g.levels, view, settings)
                rule = rules[key]
                lv = (np.zeros(g.n, np.int16) if rule is None else
                      fast(i, g)(cam, view.orthographic, rule, g.selected))
            else:
                cur = g.selected if (g.selected >= 0).any() else None
                lv = select_levels(centre_distances(c, cam), g.scale, g.levels, view, settings, cur)
            if planes is not None:
                rel = c.T.astype(np.float64) - (camera.position - self._origin)
                vis = frustum_visible(rel, np.broadcast_to(g.radius_world, (g.n,)), planes)
                lv = np.where(vis, lv, np.int16(-1))
            out.append(lv)
        return out

    def update(self, camera, settings: LodSettings | None = None, *, force: bool = False) -> dict:
        """Select levels for ``camera`` and rebuild what changed, in one step.

        Re-selects only if the camera moved more than ``settings.move_threshold_world`` or turned more than
        ``settings.turn_threshold_deg`` since the last selection (or its lens, resolution or the
        settings changed), or ``force``.  Returns this update's figures: ``reselected``, ``update_s``
        (selection), ``build_s`` (embree building, including the one-time preparation of the scene on
        the first call, also given alone as ``finalize_s``), ``changed_instances`` (level, arrangement
        or card changes), ``rebuilt_chunks``, ``top_rebuilt`` (the deep references' top level).
        """
        settings = settings or self.settings or LodSettings()
        t_final = time.perf_counter()
        self._finalize()
        t_final = time.perf_counter() - t_final
        t0 = time.perf_counter()
        if not force and self._backend.snapshot() is not None and not self._needs_update(camera, settings):
            self.last_update = {"reselected": False, "update_s": time.perf_counter() - t0, "build_s": 0.0,
                                "changed_instances": 0, "rebuilt_chunks": 0, "top_rebuilt": False}
            return self.last_update
        new_levels = self.select(camera, settings)
        self.settings = settings
        self._last_view = (camera.position.copy(), camera.forward.copy(), camera.key(), settings)
        t_select = time.perf_counter() - t0
        changed, rebuilt, top_rebuilt, t_build = self._backend.apply(self._drawn(new_levels), camera, settings)
        self.last_update = {"reselected": True, "update_s": t_select, "build_s": t_build + t_final,
                            "finalize_s": t_final, "changed_instances": changed, "rebuilt_chunks": rebuilt,
                            "top_rebuilt": top_rebuilt}
        return self.last_update

    def set_levels(self, levels) -> dict:
        """Impose levels (list of (N,) int arrays per group; -1 = none) and rebuild; no camera needed
        (imposter cards then face the last camera, or +Z of object space if there was none).  A partial
        pack draws the nearest level it holds instead of one it does not (a plan miss, see
        :meth:`stats`)."""
        self._finalize()
        lv = [np.asarray(x, dtype=np.int16) for x in levels]
        for g, x in zip(self.groups, lv):
            if x.shape != (g.n,) or (x < -1).any() or (x > g.imposter_level).any() or (
                    (x == g.imposter_level).any() and not g.levels.has_imposter):
                raise ValueError(f"levels for group {g.name!r} must be (N,) in -1..{g.imposter_level}")
        changed, rebuilt, top_rebuilt, t_build = self._backend.apply(self._drawn(lv), None,
                                                                     self.settings or LodSettings())
        self.last_update = {"reselected": True, "update_s": 0.0, "build_s": t_build,
                            "changed_instances": changed, "rebuilt_chunks": rebuilt, "top_rebuilt": top_rebuilt}
        return self.last_update

    def _drawn(self, selected: list[np.ndarray]) -> list[np.ndarray]:
        """Remember the ``selected`` levels (per group) and return the levels to draw: the same, except
        where a partial pack does not hold the selected level (a plan miss: its nearest finer level
        held is drawn, else the nearest coarser one).  Warns once per pack about misses."""
        out = []
        for g, lv in zip(self.groups, selected):
            lv = np.asarray(lv, dtype=np.int16)
            g.selected = lv.copy()
            if not g.partial:
                out.append(lv)
                continue
            drawn = g.level_map[lv.astype(np.int64) + 1]
            miss = drawn != lv
            if miss.any() and not getattr(g.pack, "_plan_miss_warned", False):
                g.pack._plan_miss_warned = True
                asked = np.unique(lv[miss])
                names = ", ".join("the imposter" if a == g.imposter_level else f"LOD{a}" for a in asked)
                p = g.pack.partial
                warnings.warn(f"{g.pack.path}: a partial pack (baked for {p['scene']}, holding "
                              f"{held_text(p['levels_held'], g.levels.has_imposter)}) was asked for {names} "
                              f"by {int(miss.sum())} instances: drawing the nearest level it holds "
                              f"(counted in plan_misses; the camera is outside the plan)",
                              PlanMissWarning, stacklevel=3)
            out.append(drawn)
        return out

    # -- arrangement -----------------------------------------------------------------------

    def arrangement_snapshot(self) -> Arrangement:
        """The current arrangement; builds one at full detail (LOD0, no imposters) if no update ran."""
        self._finalize()
        if self._backend.snapshot() is None:
            self.set_levels([np.zeros(g.n, np.int16) for g in self.groups])
        return self._backend.snapshot()

    # -- queries -----------------------------------------------------------------------------

    def trace(self, origins, directions, *, t_max=None, seeds=None, threads: int | None = None,
              attributes: bool = True):
        """Trace arbitrary rays (world space, float64) against the current arrangement.

        See :func:`instlod.runtime.trace.trace` for the arguments and the returned
        :class:`~instlod.runtime.trace.Hits`.  Without a prior :meth:`update`, everything is traced at
        LOD0 (no imposters).
        """
        return trace(self.arrangement_snapshot(), origins, directions, t_max=t_max, seeds=seeds,
                     threads=threads or self.threads, attributes=attributes)

    def occluded(self, origins, directions, t_max, *, seeds=None, threads: int | None = None) -> np.ndarray:
        """Line of sight: (n,) bool, True where something lies on the ray within ``t_max`` (world units;
        (n,) or a number).  Rays as :meth:`trace`'s; an occlusion query is cheaper than a trace (it
        stops at the first hit).  A viewshed is ``~occluded(eye, target - eye, |target - eye|)``."""
        return occluded(self.arrangement_snapshot(), origins, directions, t_max, seeds=seeds,
                        threads=threads or self.threads)

    def render(self, camera, **kwargs):
        """Render ``camera`` (updating the selection first); see :func:`instlod.runtime.render.render`."""
        return render(self, camera, **kwargs)

    def stats(self) -> dict:
        """Figures of the current arrangement.

        ``instances`` = ``sum(instances_per_level) + culled``; ``instances_per_level`` lists mesh
        levels 0.. (up to the most any pack has) then the imposter last; ``triangles`` = the triangles
        held by embree (``triangles_top + triangles_blocks + triangles_terrain``); ``instanced_triangles``
        the triangles the instances stand for at their levels; ``scene_bytes`` =
        ``embree_bytes + pack_bytes + instance_bytes``.
        """
        self._finalize()
        max_levels = max((g.n_levels for g in self.groups), default=1)
        per = np.zeros(max_levels + 1, np.int64)
        culled = 0
        inst_tris = 0
        deep = 0
        for g in self.groups:
            lv = g.level
            culled += int((lv < 0).sum())
            counts = np.bincount(lv[lv >= 0], minlength=g.n_levels + 1)
            per[:g.n_levels] += counts[:g.n_levels]
            per[-1] += counts[g.n_levels]
            inst_tris += int((counts[:g.n_levels] * g.levels.triangles).sum()) + 2 * int(counts[g.n_levels])
            deep += int(g.deep.sum())
        arr = self._backend.stats()
        seen, pack_bytes = set(), 0
        for g in self.groups:
            if id(g.pack) not in seen:
                seen.add(id(g.pack))
                pack_bytes += g.pack.loaded_bytes
        inst_bytes = 0
        for g in self.groups:
            for a in (g.positions, g.centres, g.box_lo, g.box_hi, g.level, g.deep, g.card_view,
                      g.card_azimuth, g.chunk, g.yaw, g.rotation, g.scale, getattr(g, "card_lo", None),
                      getattr(g, "card_hi", None), g.selected if g.partial else None):
                inst_bytes += getattr(a, "nbytes", 0)
        inst_bytes += arr.pop("reference_bytes")
        misses = sum(int(np.count_nonzero((g.selected >= 0) & (g.selected != g.level))) for g in self.groups)
        return {
            "instances": self.n_instances,
            "instances_per_level": per.tolist(),
            "culled": culled,
            "deep_instances": deep,
            **arr,
            "instanced_triangles": inst_tris,
            "scene_bytes": arr["embree_bytes"] + pack_bytes + inst_bytes,
            "pack_bytes": pack_bytes,
            "instance_bytes": inst_bytes,
            "arrangement": self.arrangement,
            "plan_misses": misses,
        }


