"""Calibrating an imposter's relief slabs against LOD0 (docs/imposters.md, "Slabs"), at bake.

The compiled tracer walks a ray through the view nearest its direction and meets a texel where the ray
lies within the texel's *slab* (``runtime/native/tracer.cpp``: ``inl_pack_imposter``); the ray is then
covered with the largest alpha among the texels it meets.  From a baked view's own direction a ray
crosses one texel column, and the atlas's coverage is LOD0's (measured: within 0.5 % for every view of
the tower and the conifer).  Between views a ray crosses several columns, and how many partly covered
texels it meets depends on how deep their slabs are: a lattice of sub-texel struts meets too many (the
tower covered +7 % from a camera on the ground, +4 % from 25 m up), a volume of alpha cards too few
(the conifer -7 % / -5 %).  One number per pack, the *slab scale*, makes partly covered texels' slabs
deeper or shallower (format 1.5, ``slab_scale`` in the imposter entry; opaque texels keep theirs), and
this module fits it: the scale at which the imposter covers what LOD0 covers, summed over
:data:`ELEVATIONS_DEG` x :data:`AZIMUTHS` directions between the views (orthographic rays over the
imposter's window, the same rays and alpha draws for every scale), by bisection in log scale.
Coverage grows with the scale (deeper slabs meet more texels; the test asserts it), so the bisection
holds; a pack whose imposter is within :data:`TOLERANCE` at scale 1 keeps 1, and so does one whose
difference the whole range of scales does not halve (then the slabs are not what is off: a solid's
silhouette grown by coarse texels, say).

Needs the compiled tracer (``instlod.runtime.native``): without it nothing is fitted (the pack holds
no ``slab_scale``; the stage says so).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

#: Directions the fit measures: elevations (degrees above the horizon, toward the camera: a camera 2 m
#: up sees a taller object from 0 to a few degrees below its centre, one 60 degrees down from 60) ...
ELEVATIONS_DEG = (-3.0, 0.0, 3.0, 15.0, 25.0, 40.0, 60.0)
#: ... and azimuths per elevation, spread by the golden angle (so that they fall between the 8 views
#: at every elevation, never on one).
AZIMUTHS = 8
GOLDEN_DEG = 137.50776405003785
#: Rays a side of each direction's window, and stratified samples a ray position.
RAYS = 48
SAMPLES = 4
#: The scales the bisection may reach, the relative coverage difference a pack keeps scale 1 within
#: (about the fit's own noise: ~10,000 rays of LOD0 hit for a lattice), the one the bisection stops
#: within, and its steps.
SLAB_RANGE = (1.0 / 16.0, 16.0)
TOLERANCE = 0.01
STOP = 0.005
STEPS = 8


@dataclass(frozen=True)
class SlabFit:
    """The fit: ``slab_scale``, the imposter's coverage against LOD0's (relative difference, over the
    fit's directions) at scale 1 (``bias_before``) and at the fitted scale (``bias_after``), and the
    coverages measured (``evaluations``: the scale 1 one included)."""

    slab_scale: float
    bias_before: float
    bias_after: float
    evaluations: int

    def to_json(self) -> dict:
        return {"slab_scale": self.slab_scale, "bias_before": round(self.bias_before, 5),
                "bias_after": round(self.bias_after, 5), "evaluations": self.evaluations}


def directions(elevations_deg=ELEVATIONS_DEG, azimuths: int = AZIMUTHS) -> np.ndarray:
    """(E A, 3) float64 unit object-space directions toward the camera (+Y up), elevation-major."""
    out = []
    for e_i, e in enumerate(elevations_deg):
        for a_i in range(azimuths):
            az = math.radians((GOLDEN_DEG * (e_i * azimuths + a_i) + 11.25) % 360.0)
            el = math.radians(e)
            out.append((math.cos(el) * math.sin(az), math.sin(el), math.cos(el) * math.cos(az)))
    return np.asarray(out, dtype=np.float64)


def _cameras(imp, dirs: np.ndarray, rays: int):
    from instlod.runtime.camera import Camera  # noqa: PLC0415

    cams = []
    for w in dirs:
        up = np.array([0.0, 1.0, 0.0]) if abs(w[1]) < 0.99 else np.array([0.0, 0.0, 1.0])
        pos = np.asarray(imp.center, dtype=np.float64) + w * 4.0 * float(imp.half_extent)
        cams.append(Camera.look_at(pos, imp.center, up=up, width=rays, height=rays, projection="orthographic",
                                   half_height=float(imp.half_extent)))
    return cams


def covered(pack, level: int, cameras, *, slab_scale: float = 1.0, threads: int = 2, seed: int = 0) -> int:
    """Rays (of ``cameras``, :data:`SAMPLES` stratified samples a pixel, alpha draws from ``seed``) that
    hit one instance of ``pack`` at ``level`` (the imposter: ``len(pack.levels)``) whose imposter
    slabs are scaled by ``slab_scale``."""
    from instlod.runtime.sampling import Stratified  # noqa: PLC0415
    from instlod.runtime.scene import Scene  # noqa: PLC0415
    from instlod.runtime.trace import trace_camera  # noqa: PLC0415

    if pack.imposter is not None:
        pack.imposter.slab_scale = float(slab_scale)  # read by the tracer when the imposter is attached
    sc = Scene(up="+Y", arrangement="native", threads=threads)
    sc.add_group(pack, np.zeros((1, 3)))
    sc.set_levels([np.array([level])])
    arr = sc.arrangement_snapshot()
    n = 0
    for i, cam in enumerate(cameras):
        hits = trace_camera(arr, cam, offsets=Stratified(SAMPLES, seed + i), seeds=np.arange(SAMPLES) + 7919 * (seed + i),
                            threads=threads, attributes=False)
        n += int(np.count_nonzero(hits.hits.instance >= 0))
    return n


def fit_slab_scale(pack_path: str | Path, *, threads: int = 2, rays: int = RAYS, seed: int = 0) -> SlabFit | None:
    """The slab scale of the pack at ``pack_path`` (see the module docstring), or None where there is
    nothing to fit (no imposter, no LOD0 arrays, no compiled tracer, LOD0 covering nothing)."""
    from instlod.runtime import native  # noqa: PLC0415
    from instlod.runtime.pack import load_pack  # noqa: PLC0415

    if not native.available()[0]:
        return None
    pack = load_pack(pack_path)
    if pack.imposter is None or not pack.levels or not pack.levels[0].held:
        return None
    cams = _cameras(pack.imposter, directions(), rays)
    mesh = covered(pack, 0, cams, threads=threads, seed=seed)
    if mesh == 0:
        return None
    imp_level = len(pack.levels)
    seen: dict[float, float] = {}

    def bias(s: float) -> float:
        if s not in seen:
            seen[s] = covered(pack, imp_level, cams, slab_scale=s, threads=threads, seed=seed) / mesh - 1.0
        return seen[s]

    b1 = bias(1.0)
    if abs(b1) <= TOLERANCE:
        return SlabFit(1.0, b1, b1, len(seen))
    lo, hi = (SLAB_RANGE[0], 1.0) if b1 > 0 else (1.0, SLAB_RANGE[1])
    end = lo if b1 > 0 else hi
    if (bias(end) > 0) == (b1 > 0):  # the range's end still errs the same way: the scale is not what is
        # off (a solid's silhouette grown by coarse texels); the end only if it halves the difference
        s = end if abs(bias(end)) <= abs(b1) / 2 else 1.0
        return SlabFit(s, b1, bias(s), len(seen))
    for _ in range(STEPS):
        mid = math.sqrt(lo * hi)
        b = bias(mid)
        if abs(b) <= STOP:
            break
        if b > 0:
            hi = mid
        else:
            lo = mid
    best = min(seen, key=lambda s: abs(seen[s]))
    return SlabFit(float(best), b1, seen[best], len(seen))
