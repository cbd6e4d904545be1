"""Calibrating an imposter's relief slabs against LOD0 (docs/imposters.md, "Slabs"), at bake.

The compiled tracer walks a ray through the view nearest its direction and meets a texel where the ray
lies within the texel's *slab* (``runtime/native/tracer.cpp``: ``inl_pack_imposter``); the ray is then
covered with the largest alpha among the texels it meets.  From a baked view's own direction a ray
crosses one texel column, and the atlas's coverage is LOD0's (measured: within 0.5 % for every view of
the tower and the conifer).  Between views a ray crosses several columns, and how many partly covered
texels it meets depends on how deep their slabs are: a lattice of sub-texel struts meets too many (the
tower covered +7 % from a camera on the ground, +4 % from 25 m up), a volume of alpha cards too few
(the conifer -7 % / -5 %), and by how much depends on the elevation (the tower: +13 % at exactly 0
degrees, -3 % at 25).  The *slab scale* makes partly covered texels' slabs deeper or shallower
(format 1.5, ``slab_scale`` in the imposter entry: a number, or a table by the ray's elevation whose
knots a ray between two takes one of with the probability that interpolates them; opaque texels keep
their slabs), and this module fits it per knot of :data:`ELEVATIONS_DEG`: the scale at which the
imposter covers what LOD0 covers from :data:`AZIMUTHS` directions at that elevation, between the views
(orthographic rays over the imposter's window, the same rays and alpha draws for every scale), all
knots bisected together in log scale.  Coverage grows with the scale (deeper slabs meet more texels;
the test asserts it), so the bisection holds; a knot within :data:`TOLERANCE` at scale 1 keeps 1; one
whose difference keeps its sign over the whole range of scales (the slabs are not all that is off: a
solid's silhouette grown by coarse texels, LOD0's horizontal members vanishing edge-on at exactly 0
degrees) takes the range's end where that halves it or brings it closer by more than
:data:`TOLERANCE` (:func:`take_range_end`), else keeps 1.  Equal scales at every knot are recorded as one number, scale 1 everywhere as nothing.

Where the slabs leave a knot more than :data:`ALPHA_TOLERANCE` off, a second bisection (the same rules, over
:data:`ALPHA_RANGE`, the slabs kept, but never the range's end: only where some scale in the range
crosses LOD0's coverage) fits that knot's *alpha scale* (format 1.6, ``alpha_scale``): what
the nearest view's partly covered texels' alpha is multiplied by for a ray of that elevation (a coarse
texel lends a ray the alpha of its whole footprint, which no slab depth takes back: the tower's
40-texel scene-aware atlas at exactly 0 degrees).  Each round measures only the knots still open.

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
#: ... each a knot of the pack's slab table, and azimuths per elevation, spread by the golden angle
#: (evenly, and in no step with the views' 45-degree spacing).
AZIMUTHS = 12
GOLDEN_DEG = 137.50776405003785
#: Rays a side of each direction's window, and stratified samples a ray position.
RAYS = 40
SAMPLES = 4
#: The scales the bisection may reach, the relative coverage difference a knot keeps scale 1 within
#: (about a knot's own noise: ~3,000 of its rays hit LOD0 for the lattice tower, ~2 %), the one the
#: bisection stops within, and its steps.
SLAB_RANGE = (1.0 / 16.0, 16.0)
#: The alpha scales the second bisection may reach (for knots the slabs leave off by more than
#: :data:`ALPHA_TOLERANCE`; within the reader's ``ALPHA_SCALE_RANGE``).  A knot that no scale in it brings
#: to LOD0's coverage keeps 1 (no range's end): what is off there is not partly covered texels'
#: share (a solid's silhouette grown by coarse texels: the box 64-texel atlas +3.3 % at 0 degrees
#: needed x0.25 on its edge texels to come to +0.9 %, which doubled its per-pixel coverage error).
ALPHA_RANGE = (0.5, 2.0)
#: How far off the slabs may leave a knot before its alpha is scaled: :data:`TOLERANCE`, a knot's noise,
#: as for the slabs.  (A 3 % threshold, the bias target, was tried: measured on three random layouts it
#: seemed to spare the tower from 25 m up a miss, -2.6 % against -3.3 %; on ten layouts a row
#: (``bench_accuracy.py --layouts 10``) the 1 % threshold takes that row from -0.7 to -1.3 % and the tower
#: from the ground from +3.3 to +1.7 %, which 3 % left off the target.)
ALPHA_TOLERANCE = 0.01
TOLERANCE = 0.01
STOP = 0.005
STEPS = 8


@dataclass(frozen=True)
class SlabFit:
    """The fit: ``slab_scale`` (what the pack records: a number, or {"elevations_deg", "scale"} where
    the knots differ), per knot of :data:`ELEVATIONS_DEG` the scale (``scales``) and the imposter's
    coverage against LOD0's (relative difference) at scale 1 (``before``), at the fitted slab scales
    (``after_slabs``) and with the fitted alpha scales too (``after``); ``alpha_scale`` what the pack
    records of the alpha scales (None: 1 at every knot, no key), ``alphas`` per knot; ``bias_before`` /
    ``bias_after`` the differences summed over every fitted knot's rays; ``evaluations``: rounds of
    measurement (scale 1 included); ``knots_fitted`` the elevations of the knots measured (all but
    where a scene-aware bake's plan needs fewer; the others' differences read 0)."""

    slab_scale: float | dict
    scales: tuple
    before: tuple
    after: tuple
    bias_before: float
    bias_after: float
    evaluations: int
    alpha_scale: float | dict | None = None
    alphas: tuple = ()
    after_slabs: tuple = ()
    knots_fitted: tuple = tuple(ELEVATIONS_DEG)

    def to_json(self) -> dict:
        return {"slab_scale": self.slab_scale, "elevations_deg": list(ELEVATIONS_DEG), "scales": list(self.scales),
                "alpha_scale": self.alpha_scale, "alphas": list(self.alphas),
                "before": [round(b, 5) for b in self.before],
                "after_slabs": [round(b, 5) for b in self.after_slabs], "after": [round(b, 5) for b in self.after],
                "bias_before": round(self.bias_before, 5), "bias_after": round(self.bias_after, 5),
                "evaluations": self.evaluations, "knots_fitted_deg": list(self.knots_fitted)}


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


def covered_groups(pack, level: int, groups, *, table=None, threads: int = 2, seed: int = 0,
                   alphas=None, ordinals=None) -> list[int]:
    """Per group of cameras, the rays (:data:`SAMPLES` stratified samples a pixel, alpha draws from
    ``seed``) that hit one instance of ``pack`` at ``level`` (the imposter: ``len(pack.levels)``) whose
    imposter has the slab table ``table`` ((elevations_deg, scales); default scale 1) and per knot of it
    the alpha scales ``alphas`` (default 1).  The draws of a group's cameras are those of its place in
    the whole list the caller measures (``ordinals``, a number per group; default: their order here),
    so that a few groups measured alone see the same rays as in the whole."""
    from instlod.runtime.imposter import UNIFORM_SLABS  # noqa: PLC0415
    from instlod.runtime.sampling import Stratified  # noqa: PLC0415
    from instlod.runtime.scene import Scene  # noqa: PLC0415
    from instlod.runtime.trace import trace_camera  # noqa: PLC0415

    if pack.imposter is not None:  # read by the tracer when the imposter is attached
        pack.imposter.slab_table = table if table is not None else UNIFORM_SLABS
        pack.imposter.alpha_scales = alphas
    sc = Scene(up="+Y", arrangement="native", threads=threads)
    sc.add_group(pack, np.zeros((1, 3)))
    sc.set_levels([np.array([level])])
    arr = sc.arrangement_snapshot()
    out = []
    for g, cams in enumerate(groups):
        n = 0
        for j, cam in enumerate(cams):
            i = (g if ordinals is None else ordinals[g]) * len(cams) + j
            hits = trace_camera(arr, cam, offsets=Stratified(SAMPLES, seed + i),
                                seeds=np.arange(SAMPLES) + 7919 * (seed + i), threads=threads, attributes=False)
            n += int(np.count_nonzero(hits.hits.instance >= 0))
        out.append(n)
    return out


def covered(pack, level: int, cameras, *, slab_scale: float = 1.0, threads: int = 2, seed: int = 0) -> int:
    """:func:`covered_groups` of one group, the imposter's slabs scaled by ``slab_scale`` at every
    elevation."""
    return covered_groups(pack, level, [cameras], table=((0.0,), (float(slab_scale),)), threads=threads, seed=seed)[0]


def take_range_end(before: float, at_end: float) -> bool:
    """Whether a knot whose coverage difference (imposter against LOD0, relative) is ``before`` at
    scale 1 and keeps its sign at the range's end (``at_end``) takes the end: where that halves the
    difference or brings it closer by more than :data:`TOLERANCE` (a knot's noise); else it keeps 1."""
    return abs(at_end) <= abs(before) / 2 or abs(at_end) < abs(before) - TOLERANCE


def _bisect_knots(measure, before: list[float], value_range: tuple[float, float], *,
                  range_end: bool = True, tolerance: float = TOLERANCE) -> tuple[list, list]:
    """Per knot, (the value, its coverage difference) closest to LOD0's that ``measure(values, knots)``
    (the differences at the knots listed, one round of measurement of those knots alone) finds in ``value_range`` (coverage grows with the
    value), starting from ``before`` (the differences at value 1): a knot within ``tolerance``
    keeps 1; one whose difference keeps its sign at the range's end takes the end where
    :func:`take_range_end` says so (and ``range_end``), else keeps 1; the others are bisected in log scale, all together,
    until within :data:`STOP` or :data:`STEPS` rounds."""
    K = len(before)
    best = {q: (1.0, before[q]) for q in range(K)}  # knot -> (value, its difference), the closest seen
    lo, hi, ends, active = [1.0] * K, [1.0] * K, [1.0] * K, []
    for q in range(K):
        if abs(before[q]) > tolerance:
            lo[q], hi[q] = (value_range[0], 1.0) if before[q] > 0 else (1.0, value_range[1])
            ends[q] = lo[q] if before[q] > 0 else hi[q]
            active.append(q)
    if active:
        b_end = measure([ends[q] if q in active else 1.0 for q in range(K)], active)
        still = []
        for q in active:
            if (b_end[q] > 0) == (before[q] > 0):  # the range's end still errs the same way: the end where
                # it is much or measurably closer
                if range_end and take_range_end(before[q], b_end[q]):
                    best[q] = (ends[q], b_end[q])
            else:
                if abs(b_end[q]) < abs(best[q][1]):
                    best[q] = (ends[q], b_end[q])
                still.append(q)
        for _ in range(STEPS):
            if not still:
                break
            mids = [math.sqrt(lo[q] * hi[q]) if q in still else best[q][0] for q in range(K)]
            b = measure(mids, still)
            nxt = []
            for q in still:
                if abs(b[q]) < abs(best[q][1]):
                    best[q] = (mids[q], b[q])
                if abs(b[q]) <= STOP:
                    continue
                if b[q] > 0:
                    hi[q] = mids[q]
                else:
                    lo[q] = mids[q]
                nxt.append(q)
            still = nxt
    return [float(best[q][0]) for q in range(K)], [float(best[q][1]) for q in range(K)]


def _record(knots: tuple, values) -> float | dict:
    """What the pack records of per-knot values: one number where they are equal, else a table."""
    values = list(values)
    return values[0] if len(set(values)) == 1 else {"elevations_deg": list(knots), "scale": values}


def knots_used(elevation_range_deg) -> list[int]:
    """The knots of :data:`ELEVATIONS_DEG` that rays of elevations within ``elevation_range_deg``
    ((lowest, highest) degrees; None: any) take (``docs/imposters.md``, "Slabs": a ray at or beyond an
    end knot takes it, a ray between two knots one of them): from the last knot at or below the lowest
    to the first at or above the highest."""
    K = len(ELEVATIONS_DEG)
    if elevation_range_deg is None:
        return list(range(K))
    lo, hi = (float(x) for x in elevation_range_deg)
    first = max([q for q in range(K) if ELEVATIONS_DEG[q] <= lo], default=0)
    last = min([q for q in range(K) if ELEVATIONS_DEG[q] >= hi], default=K - 1)
    return list(range(first, max(first, last) + 1))


def fit_slab_scale(pack_path: str | Path, *, threads: int = 2, rays: int = RAYS, seed: int = 0,
                   elevation_range_deg=None) -> SlabFit | None:
    """The slab table and the alpha scales of the pack at ``pack_path`` (see the module docstring): per
    knot of :data:`ELEVATIONS_DEG`, the slab scale at which the imposter covers what LOD0 covers from
    that elevation, and where the slabs alone cannot bring it within :data:`ALPHA_TOLERANCE`, the alpha
    scale (over :data:`ALPHA_RANGE`) that does, the slabs kept; all knots bisected together; None
    where there is nothing to fit (no imposter, no LOD0 arrays, no compiled tracer, LOD0 covering
    nothing from some knot).  ``elevation_range_deg`` (a scene-aware bake's plan: the elevations from
    which its scene's rays can meet the imposter): only the knots such rays use
    (:func:`knots_used`) are measured and fitted; the others keep 1 (no ray of the scene takes them)."""
    from instlod.runtime import native  # noqa: PLC0415
    from instlod.runtime.pack import load_pack  # noqa: PLC0415

    if not native.available()[0]:
        return None
    pack = load_pack(pack_path)
    if pack.imposter is None or not pack.levels or not pack.levels[0].held:
        return None
    knots = tuple(float(e) for e in ELEVATIONS_DEG)
    K = len(knots)
    used = knots_used(elevation_range_deg)
    dirs = directions(knots)  # elevation-major: AZIMUTHS directions a knot
    groups = {q: _cameras(pack.imposter, dirs[q * AZIMUTHS:(q + 1) * AZIMUTHS], rays) for q in used}
    mesh = dict(zip(used, covered_groups(pack, 0, [groups[q] for q in used], threads=threads, seed=seed,
                                         ordinals=used)))
    if min(mesh.values()) == 0:
        return None
    imp_level = len(pack.levels)
    rounds = [0]

    def biases(scales, at, alphas=None) -> dict:
        """{knot: coverage difference} at the knots ``at`` (each knot's rays see only its own value)."""
        rounds[0] += 1
        at = sorted(at)
        got = covered_groups(pack, imp_level, [groups[q] for q in at], table=(knots, tuple(scales)),
                             threads=threads, seed=seed, alphas=None if alphas is None else tuple(alphas),
                             ordinals=at)
        return {q: g / mesh[q] - 1.0 for q, g in zip(at, got)}

    b1 = biases([1.0] * K, used)
    b1 = [b1.get(q, 0.0) for q in range(K)]  # a knot no ray of the scene takes: as if it agreed (kept at 1)
    scales, b_slab = _bisect_knots(biases, b1, SLAB_RANGE)
    alphas, after = _bisect_knots(lambda a, at: biases(scales, at, a), b_slab, ALPHA_RANGE, range_end=False,
                                  tolerance=ALPHA_TOLERANCE)
    total = float(sum(mesh.values()))

    def summed(b):
        return sum((1.0 + b[q]) * m for q, m in mesh.items()) / total - 1.0

    return SlabFit(_record(knots, scales), tuple(scales), tuple(b1), tuple(after), summed(b1), summed(after),
                   rounds[0], None if all(a == 1.0 for a in alphas) else _record(knots, alphas), tuple(alphas),
                   tuple(b_slab), tuple(knots[q] for q in used))
