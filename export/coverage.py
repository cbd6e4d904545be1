"""``MSFT_screencoverage`` from a pack's measured errors, by the runtime's own selection rule.

The runtime (:func:`instlod.runtime.lod.select_levels`, ``docs/runtime.md``) gives an instance of scale 1
the coarsest level ``l`` whose measured error ``e_l`` (object units) projects to at most ``error_px``
pixels, seen from the bounding sphere's nearest point: level ``l`` is allowed from the distance
``d_l = r + k b_l`` on (``d``: camera to the sphere's centre; ``r`` the pack's radius; ``k = H / (2
tan(fov_y / 2))`` the focal length in pixels; ``b_l`` the level's boundary, ``e_l / error_px`` made
non-decreasing by :func:`~instlod.runtime.lod.monotone_boundaries`), and the imposter once the sphere's
projected diameter ``2 r k / d`` falls below ``imposter_px``: from ``d_imp = 2 r k / imposter_px`` on.

Screen coverage is what Babylon.js (the engine that implements ``MSFT_lod`` with
``MSFT_screencoverage``) compares: the bounding sphere's projected disc over the screen's area,
``c(d) = pi (r k / d)^2 / (W H)``.  Level ``i`` is drawn while the coverage is at least
``MSFT_screencoverage[i]``, so entry ``i`` is the coverage at which level ``i + 1`` takes over:
``c(min(d_{i+1}, d_imp))`` for the mesh levels, ``c(d_imp)`` for the last mesh level when an imposter
follows (then ``0`` for the imposter, drawn at any distance), ``0`` for the last level otherwise.  A
level whose error is 0 takes over at the sphere's surface (``d = r``).  Hysteresis is not part of it:
an engine switches at the boundaries themselves.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from instlod.runtime.lod import focal_px, monotone_boundaries


@dataclass(frozen=True)
class Reference:
    """The view the coverage values are derived for: ``width_px`` x ``height_px`` pixels, a vertical
    field of view of ``fov_y_deg`` degrees, the runtime's budgets ``error_px`` (> 0) and
    ``imposter_px`` (>= 0; 0: the imposter is never chosen)."""

    width_px: int = 1920
    height_px: int = 1080
    fov_y_deg: float = 60.0
    error_px: float = 1.0
    imposter_px: float = 16.0

    def __post_init__(self):
        if not (type(self.width_px) is int and type(self.height_px) is int and self.width_px >= 1
                and self.height_px >= 1):
            raise ValueError(f"the reference resolution must be whole pixels >= 1, not "
                             f"{self.width_px!r} x {self.height_px!r}")
        if not 0 < self.fov_y_deg < 180:
            raise ValueError(f"the reference field of view must be in (0, 180) degrees, not {self.fov_y_deg!r}")
        if not (self.error_px > 0 and math.isfinite(self.error_px)):
            raise ValueError(f"error_px must be a finite number > 0, not {self.error_px!r}")
        if not (self.imposter_px >= 0 and math.isfinite(self.imposter_px)):
            raise ValueError(f"imposter_px must be a finite number >= 0, not {self.imposter_px!r}")

    def to_json(self) -> dict:
        return asdict(self)


def coverage_at(distance: float, radius: float, ref: Reference) -> float:
    """``pi (r k / d)^2 / (W H)``: the projected disc of a sphere of ``radius`` at ``distance`` (object
    units) over the reference screen's area."""
    k = focal_px(ref.height_px, ref.fov_y_deg)
    return math.pi * (radius * k / distance) ** 2 / (ref.width_px * ref.height_px)


def switch_distances(errors, radius: float, has_imposter: bool, ref: Reference) -> tuple[list[float], float | None]:
    """(``d_1 .. d_{L-1}``: the distance from which each mesh level after LOD0 is chosen, ``d_imp`` or
    None): object units, camera to the bounding sphere's centre, for an instance of scale 1."""
    k = focal_px(ref.height_px, ref.fov_y_deg)
    b = monotone_boundaries(np.asarray(errors, dtype=np.float64), ref.error_px)
    dist = [float(radius + k * x) if x > 0 else float(radius) for x in b]
    d_imp = None
    if has_imposter and ref.imposter_px > 0 and radius > 0:
        d_imp = 2.0 * radius * k / ref.imposter_px
    return dist, d_imp


def screen_coverage(errors, radius: float, has_imposter: bool, ref: Reference) -> list[float]:
    """The ``MSFT_screencoverage`` list of a pack: one value per level in the order ``MSFT_lod`` lists
    them (LOD0, LOD1, ..., the imposter quad last when ``has_imposter``); non-increasing, the last 0."""
    dist, d_imp = switch_distances(errors, radius, has_imposter, ref)
    if radius <= 0:
        return [0.0] * (len(dist) + 1 + int(has_imposter))
    cap = d_imp if d_imp is not None else math.inf
    out = [coverage_at(min(d, cap), radius, ref) for d in dist]
    if has_imposter:
        out.append(coverage_at(d_imp, radius, ref) if d_imp is not None else 0.0)
    out.append(0.0)
    return out


def takeover_px(distance: float, radius: float, ref: Reference) -> float:
    """The bounding sphere's projected diameter at ``distance``, pixels of the reference view."""
    return 2.0 * radius * focal_px(ref.height_px, ref.fov_y_deg) / distance
