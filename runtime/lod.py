"""Level-of-detail selection and instance transforms: small pure functions over numpy arrays.

Conventions (see ``docs/runtime.md``):

* A pack's object space is +Y up (glTF).  The world up axis is configurable (default +Z); the fixed
  rotation :func:`up_rotation` maps object +Y onto it, so a model stands upright.
* An instance maps an object point ``x`` to the world point ``p + s * R @ U @ x``: ``U`` the up
  rotation, ``R`` the instance's rotation (about the world up axis by ``yaw``, or a full rotation),
  ``s`` a uniform scale, ``p`` the world position (float64, world units).
* Level indices: ``0 .. L-1`` the pack's mesh levels, ``L`` (= the pack's level count) the imposter,
  ``-1`` an instance with no level (culled, or not yet selected).

Level selection compares one quantity per instance with a rising sequence of boundaries; a coarser
level is chosen as the quantity grows.  The quantities, all in *object units per pixel* for the two
screen-space rules and in world units for the distance rule:

* screen-space error: ``m_err = (d / s - r) / k`` (perspective, ``d`` the distance from the camera to
  the world bounding-sphere centre, ``r`` the object-space radius, so ``d / s - r`` is the distance to
  the sphere's nearest point in object units; ``k = H / (2 tan(fov_y / 2))``) or
  ``m_err = 2 half_height / (H s)`` (orthographic).  Level ``l`` with measured error ``e_l`` (object
  units) projects to ``e_l / m_err`` pixels, and is allowed when that is ``<= error_px``: the level is
  the coarsest allowed one, i.e. the boundaries are ``e_l / error_px``.
* imposter: ``m_size = (d / s) / k`` (or the orthographic figure); the bounding sphere's projected
  diameter is ``2 r / m_size`` pixels, and the imposter is used when that falls below
  ``imposter_px`` (strictly).
* distance: the distance ``d`` itself against the user's thresholds (rtxpy's ``compute_lod_level``:
  the first ``i`` with ``d < thresholds[i]``, else ``len(thresholds)``), clamped to the pack's levels.

Hysteresis: an instance at level ``c`` keeps it while its quantity stays inside level ``c``'s interval
widened by ``hysteresis`` (a fraction of each boundary) on both sides.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

#: Named world up axes.
_AXES = {"x": 0, "y": 1, "z": 2}


def parse_up(up: str) -> tuple[int, float]:
    """``"+Z"``, ``"z"``, ``"-Y"`` ... -> (axis index 0..2, sign +-1.0).  Raises ValueError."""
    if not isinstance(up, str):
        raise ValueError(f"up must be one of +X, +Y, +Z, -X, -Y, -Z, not {up!r}")
    s = up.strip().lower()
    sign = -1.0 if s.startswith("-") else 1.0
    s = s.lstrip("+-")
    if s not in _AXES:
        raise ValueError(f"up must be one of +X, +Y, +Z, -X, -Y, -Z, not {up!r}")
    return _AXES[s], sign


def up_vector(up: str) -> np.ndarray:
    """(3,) float64 unit world up vector for ``up`` (see :func:`parse_up`)."""
    axis, sign = parse_up(up)
    v = np.zeros(3)
    v[axis] = sign
    return v


def up_rotation(up: str) -> np.ndarray:
    """(3, 3) float64 rotation ``U`` taking object space (+Y up) to world space with ``up`` up.

    Columns are the world images of object X, Y, Z: ``U @ (0, 1, 0) == up_vector(up)``; object X maps
    to world +X unless up is +-X (then to -Y for +X, +Y for -X); object Z completes a right-handed
    frame (``cross(U X, U Y)``).  For the default +Z: X -> X, Y -> Z, Z -> -Y (Blender's convention).
    """
    w = up_vector(up)
    axis, sign = parse_up(up)
    if axis == 0:
        xw = np.array([0.0, -sign, 0.0])
    else:
        xw = np.array([1.0, 0.0, 0.0])
    zw = np.cross(xw, w)
    return np.column_stack([xw, w, zw])


def horizontal_axes(up: str) -> tuple[np.ndarray, np.ndarray]:
    """(h1, h2): (3,) float64 unit world vectors spanning the ground plane, ``(h1, h2, up)``
    right-handed; ``h1 = U @ X``.  For +Z up: (+X, +Y).  Used by terrains and chunk grids."""
    u = up_rotation(up)
    h1 = u[:, 0]
    h2 = np.cross(up_vector(up), h1)
    return h1, h2


def _rodrigues_terms(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(K, w w^T) (3, 3) float64 of the unit ``axis`` w: a rotation by t about it is
    ``cos t (I - w w^T) + sin t K + w w^T`` (Rodrigues)."""
    w = np.asarray(axis, dtype=np.float64)
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]]), np.outer(w, w)


def yaw_matrices(yaw_rad: np.ndarray, up: np.ndarray) -> np.ndarray:
    """(N, 3, 3) float64 rotations by ``yaw_rad`` (N,) radians about the unit world axis ``up`` (3,),
    counter-clockwise seen from +up (right-hand rule)."""
    c = np.cos(yaw_rad)
    s = np.sin(yaw_rad)
    k, ww = _rodrigues_terms(up)
    out = np.empty((c.shape[0], 3, 3))
    for i in range(3):  # element by element: no (N, 3, 3) temporaries (1e6 instances: ~30 ms)
        for j in range(3):
            out[:, i, j] = c * ((i == j) - ww[i, j]) + s * k[i, j] + ww[i, j]
    return out


def yaw_up_rotations(yaw_rad: np.ndarray, up: str) -> np.ndarray:
    """(N, 3, 3) float64 ``yaw_matrices(yaw_rad, up_vector(up)) @ up_rotation(up)``, built directly:
    ``U`` is a signed permutation, so each column of the product is one column of the yaw matrix, maybe
    negated (the same values as the product, without its (N, 3, 3) temporary and matrix pass; elements
    that do not depend on the yaw are filled, not computed)."""
    c = np.cos(yaw_rad)
    s = np.sin(yaw_rad)
    u = up_rotation(up)
    k, ww = _rodrigues_terms(up_vector(up))
    out = np.empty((c.shape[0], 3, 3))
    for j in range(3):
        src = int(np.flatnonzero(u[:, j])[0])  # the yaw matrix's column that U's column j picks
        sign = u[src, j]
        for i in range(3):
            a, b, d = (i == src) - ww[i, src], k[i, src], ww[i, src]
            if a == 0.0 and b == 0.0:
                out[:, i, j] = sign * d
            else:  # as yaw_matrices computes it
                out[:, i, j] = (c * a + s * b + d) * sign
    return out


def apply_rotations(rot: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(N, 3) ``rot[n] @ v`` for (N, 3, 3) matrices and one (3,) vector (einsum: ~4x numpy's stacked
    matmul on small matrices)."""
    return np.einsum("nij,j->ni", rot, np.asarray(v, dtype=np.float64))


def rotate_about(vectors: np.ndarray, yaw_rad: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Rotate (N, 3) ``vectors`` each by its own ``yaw_rad`` (N,) about the unit axis ``up`` (3,)
    (Rodrigues, without building matrices).  Returns (N, 3) float64."""
    v = np.asarray(vectors, dtype=np.float64)
    w = np.asarray(up, dtype=np.float64)
    c = np.cos(yaw_rad)[:, None]
    s = np.sin(yaw_rad)[:, None]
    return v * c + np.cross(w, v) * s + w * (v @ w)[:, None] * (1.0 - c)


def check_rotations(rot: np.ndarray, tol: float = 1e-4) -> bool:
    """True if every (3, 3) of ``rot`` (N, 3, 3) is a proper rotation (orthonormal, det +1) within ``tol``."""
    r = np.asarray(rot, dtype=np.float64)
    eye = np.einsum("nij,nkj->nik", r, r)
    return bool(np.all(np.abs(eye - np.eye(3)) < tol) and np.all(np.abs(np.linalg.det(r) - 1.0) < tol))


# ----------------------------------------------------------------------------------------------
# Camera-relative quantities
# ----------------------------------------------------------------------------------------------

def focal_px(height_px: int, fov_y_deg: float) -> float:
    """``k = H / (2 tan(fov_y / 2))``: pixels per world unit at unit distance (perspective)."""
    return float(height_px) / (2.0 * math.tan(math.radians(fov_y_deg) / 2.0))


def screen_error_px(error: np.ndarray, distance: np.ndarray, height_px: int, fov_y_deg: float) -> np.ndarray:
    """Pixels that a world-space length ``error`` at ``distance`` (world units) covers, perspective:
    ``error * H / (2 d tan(fov_y / 2))``.  Arrays broadcast; ``distance`` 0 gives inf."""
    d = np.asarray(distance, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.asarray(error, dtype=np.float64) * focal_px(height_px, fov_y_deg) / d


def screen_error_px_ortho(error: np.ndarray, height_px: int, half_height: float) -> np.ndarray:
    """Pixels that a world-space length ``error`` covers in an orthographic view of half-height
    ``half_height`` (world units): ``error * H / (2 half_height)``."""
    return np.asarray(error, dtype=np.float64) * float(height_px) / (2.0 * float(half_height))


def distance_levels(distance: np.ndarray, thresholds) -> np.ndarray:
    """rtxpy's ``compute_lod_level``, vectorised: for each distance the first ``i`` with
    ``distance < thresholds[i]``, or ``len(thresholds)`` beyond the last.  ``thresholds`` ascending.

    Returns an int64 array shaped like ``distance``.
    """
    t = np.asarray(thresholds, dtype=np.float64)
    return np.searchsorted(t, np.asarray(distance, dtype=np.float64), side="right")


def monotone_boundaries(errors: np.ndarray, error_px: float) -> np.ndarray:
    """(L - 1,) float64 boundaries (object units per pixel) between mesh levels for errors ``errors``
    (L,) (object units): level ``l`` is allowed when ``m_err >= errors[l] / error_px``, and the chosen
    level is the coarsest allowed one.  Made non-decreasing with a suffix minimum, so that the
    coarsest allowed level is ``searchsorted(boundaries, m_err, 'right')`` even when a coarser level
    happens to have a smaller error."""
    e = np.asarray(errors, dtype=np.float64)[1:] / float(error_px)
    if e.size == 0:
        return e
    return np.minimum.accumulate(e[::-1])[::-1]


def count_at_or_above(metric: np.ndarray, boundaries) -> np.ndarray:
    """(N,) int16: how many of the (few) ``boundaries`` each ``metric`` (N,) is ``>=``; for
    non-decreasing boundaries this is ``searchsorted(boundaries, metric, 'right')`` without the sort
    machinery (a handful of vectorised comparisons)."""
    out = np.zeros(np.shape(metric), np.int16)
    for b in np.asarray(boundaries, dtype=np.float64).ravel():
        out += metric >= b
    return out


def hysteresis_levels(metric: np.ndarray, boundaries: np.ndarray, current: np.ndarray | None,
                      hysteresis: float) -> np.ndarray:
    """Levels with a hysteresis band around each boundary (a Schmitt trigger per boundary).

    Level ``c`` spans ``[boundaries[c-1], boundaries[c])`` (``-inf`` below the first boundary, ``inf``
    above the last; levels ``0 .. K``).  An instance at level ``c`` keeps it while ``metric`` stays
    inside that interval widened by ``hysteresis`` times each boundary; once it leaves, it moves to
    the nearest level whose widened interval holds it.  That is ``clip(c, lo, hi)`` with
    ``lo = count(metric >= b (1 + h))`` and ``hi = count(metric >= b (1 - h))``.

    Parameters
    ----------
    metric : (N,) float, the quantity compared with the boundaries (coarser as it grows).
    boundaries : (K,) float64, non-decreasing, >= 0.
    current : (N,) int levels now, or None; values outside ``0 .. K`` mean "none" (take the level
        without hysteresis, ``count(metric >= b)``).
    hysteresis : fraction in [0, 1).

    Returns (N,) int16.
    """
    b = np.asarray(boundaries, dtype=np.float64)
    raw = count_at_or_above(metric, b)
    if current is None or b.size == 0:
        return raw
    cur = np.asarray(current)
    lo = count_at_or_above(metric, b * (1.0 + hysteresis))
    hi = count_at_or_above(metric, b * (1.0 - hysteresis))
    known = (cur >= 0) & (cur <= b.size)
    return np.where(known, np.clip(cur, lo, hi), raw).astype(np.int16)


@dataclass(frozen=True)
class LodSettings:
    """How levels are chosen (see the module docstring and ``docs/runtime.md``).

    Attributes
    ----------
    mode : ``"error"`` (screen-space error), ``"distance"`` (thresholds) or ``"full"`` (LOD0 everywhere,
        no imposters).
    error_px : pixel budget for the projected measured error (error mode), > 0.
    imposter_px : use the imposter when the projected bounding-sphere diameter falls below this
        many pixels (both modes); 0 disables imposters.
    hysteresis : band around every boundary, as a fraction of it (0.1 = 10 %), inside which an instance
        keeps its level.
    distances : ascending world-unit thresholds (distance mode).
    move_threshold_world : re-select only after the camera moved this far (world units) since the last
        selection...
    turn_threshold_deg : ...or turned by this many degrees (or changed resolution, field of view or
        projection).
    frustum_cull : give instances outside the camera's view no level at all (camera renders only;
        arbitrary rays then miss them).
    card_turn_deg : rebuild an imposter card once the direction toward the camera has turned this
        far from the one it was built facing.
    """

    mode: str = "error"
    error_px: float = 1.0
    imposter_px: float = 16.0
    hysteresis: float = 0.1
    distances: tuple = ()
    move_threshold_world: float = 1.0
    turn_threshold_deg: float = 2.0
    frustum_cull: bool = False
    card_turn_deg: float = 5.0

    def __post_init__(self):
        object.__setattr__(self, "distances", tuple(float(x) for x in self.distances))
        if self.mode not in ("error", "distance", "full"):
            raise ValueError(f"lod mode must be 'error', 'distance' or 'full', not {self.mode!r}")
        if not (self.error_px > 0 and math.isfinite(self.error_px)):
            raise ValueError(f"error_px must be a finite number > 0, not {self.error_px!r}")
        if not (self.imposter_px >= 0 and math.isfinite(self.imposter_px)):
            raise ValueError(f"imposter_px must be a finite number >= 0, not {self.imposter_px!r}")
        if not (0 <= self.hysteresis < 1):
            raise ValueError(f"hysteresis must be in [0, 1), not {self.hysteresis!r}")
        d = self.distances
        if self.mode == "distance" and not d:
            raise ValueError("lod mode 'distance' needs a non-empty list of distances")
        if any(not (math.isfinite(x) and x >= 0) for x in d) or any(b <= a for a, b in zip(d, d[1:])):
            raise ValueError(f"distances must be strictly increasing finite numbers >= 0, not {list(d)}")
        if not (self.move_threshold_world >= 0 and self.turn_threshold_deg >= 0 and self.card_turn_deg >= 0):
            raise ValueError("move_threshold_world, turn_threshold_deg and card_turn_deg must be >= 0")


@dataclass(frozen=True)
class ViewParams:
    """What selection needs to know of a camera (plain numbers; see :class:`instlod.runtime.camera.Camera`).

    position : (3,) float64 world; height_px : image height; fov_y_deg : perspective field of view;
    orthographic : bool; half_height : orthographic half view height, world units.
    """

    position: np.ndarray
    height_px: int
    fov_y_deg: float = 60.0
    orthographic: bool = False
    half_height: float = 1.0

    def units_per_px(self, distance: np.ndarray) -> np.ndarray:
        """World units per pixel at ``distance`` (N,) world units (ortho: constant).  (N,) float64."""
        if self.orthographic:
            return np.full(np.shape(distance), 2.0 * self.half_height / self.height_px)
        return np.asarray(distance, dtype=np.float64) / focal_px(self.height_px, self.fov_y_deg)


@dataclass
class PackLevels:
    """What selection needs to know of a pack: the errors it holds each level to, and its radius
    (object units).

    ``errors`` (L,) float64: per level the larger of its measured geometric error (``error_max``) and
    its coverage loss (``coverage_loss``: the side of the square of on-screen area it loses or adds in
    its worst view; 0 where the pack does not record it): a level is chosen only where both project
    within the pixel budget.  ``geometric`` (L,): ``error_max`` alone (how far its surface can lie from
    LOD0's; what bounding boxes grow by).  0 for LOD0.
    """

    errors: np.ndarray
    radius: float
    has_imposter: bool
    triangles: np.ndarray = field(default=None)  # (L,) int64
    geometric: np.ndarray = field(default=None)

    def __post_init__(self):
        if self.geometric is None:
            self.geometric = np.asarray(self.errors, dtype=np.float64)

    @classmethod
    def measured(cls, error_max, coverage_loss, radius: float, has_imposter: bool, triangles=None) -> "PackLevels":
        """The selection's view of a pack from what its bake measured per level: ``error_max`` (L,) and
        ``coverage_loss`` (L,) (zeros where not recorded), object units.  The one place the rule
        "both must fit the budget" is made (the scene, the plan and the bake's plan all use it)."""
        em = np.asarray(error_max, dtype=np.float64)
        cl = np.asarray(coverage_loss, dtype=np.float64)
        return cls(np.maximum(em, cl), float(radius), bool(has_imposter),
                   None if triangles is None else np.asarray(triangles, dtype=np.int64), em)

    @property
    def n_levels(self) -> int:
        return int(self.errors.size)


def traceable_box(pack, levels: PackLevels) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) (3,) float64, object units: a box every level of ``pack`` and its imposter lie in.
    LOD0's box grown by the largest measured level error (every level's vertices lie inside), and
    for a pack with an imposter two of its texels more (a baked view's partly covered edge texels and
    its depth, the nearest of a texel's samples, may lie that far out).  The proxies of the compiled
    tracer and the scene's box (which far rays are clipped to) are this box."""
    grow = float(levels.geometric.max()) + 1e-6 * max(float(pack.radius), 1e-12)
    if levels.has_imposter:
        grow += 2.0 * (2.0 * float(pack.imposter.half_extent) / int(pack.imposter.tile))
    return (np.asarray(pack.bbox_min, dtype=np.float64) - grow, np.asarray(pack.bbox_max, dtype=np.float64) + grow)


@dataclass(frozen=True)
class LevelRule:
    """What :func:`select_levels` compares, for one pack, camera and settings: a handful of boundaries,
    so that the per-instance work is the metric and comparisons alone (:func:`apply_level_rule`, or
    the compiled tracer's ``inl_select_levels``, which gives the same levels bit for bit).

    The metric ``x`` (:func:`level_metric`): object units along the view, ``d / s`` (perspective,
    float32 for float32 distances) or ``1 / s`` (orthographic).  Mesh levels count the boundaries
    of ``raw`` (float64 (K,), non-decreasing) at or below ``x`` (or the distance ``d`` itself where
    ``on_distance``: the distance rule), compared in float64; with a current level ``c`` in
    ``0 .. L`` an instance keeps ``clip(c, count(lo), count(hi))`` (the hysteresis band's edges).  The
    imposter, where ``imposter`` is given, is ``x > threshold`` (compared in ``x``'s own type) with
    the threshold ``imposter[0]`` for an instance with no level, ``[1]`` for one that is the imposter
    now (leaving it) and ``[2]`` for one at a mesh level (entering it).
    """

    n_levels: int
    on_distance: bool
    raw: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    imposter: tuple | None
    #: (3 K + 3,) float64: raw, lo, hi and the imposter's thresholds (zeros without one), one array
    #: for compiled code
    table: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        imp = self.imposter if self.imposter is not None else (0.0, 0.0, 0.0)
        object.__setattr__(self, "table", np.ascontiguousarray(
            np.concatenate([self.raw, self.lo, self.hi, np.asarray(imp, dtype=np.float64)]), dtype=np.float64))


def level_rule(pack: PackLevels, view: ViewParams, settings: LodSettings) -> LevelRule | None:
    """The boundaries of :func:`select_levels` for ``pack``, ``view`` and ``settings`` (None for mode
    ``"full"``: LOD0 everywhere)."""
    if settings.mode == "full":
        return None
    L = pack.n_levels
    h = settings.hysteresis
    # The metric compared with the boundaries, rescaled so that only comparisons remain:
    # perspective: x = d / s (object units), boundary of error e: r + k e / error_px;
    # orthographic: x = 1 / s, boundary: e / (error_px c) with c = 2 half_height / H.
    if view.orthographic:
        c = 2.0 * view.half_height / view.height_px
        to_x = lambda m: m / c  # noqa: E731  object units per pixel -> metric
        offset = 0.0
    else:
        k = focal_px(view.height_px, view.fov_y_deg)
        to_x = lambda m: m * k  # noqa: E731
        offset = pack.radius
    if settings.mode == "error":
        b = monotone_boundaries(pack.errors, settings.error_px)
        # A level whose error is 0 is always allowed (boundary at -inf).
        raw = np.where(b > 0, offset + to_x(b), -np.inf)
        lo = np.where(b > 0, offset + to_x(b * (1 + h)), -np.inf)
        hi = np.where(b > 0, offset + to_x(b * (1 - h)), -np.inf)
    else:
        # Levels past the pack's last merge into it: min(searchsorted(t, d), L - 1) is
        # searchsorted(t[:L - 1], d), and the hysteresis bands follow the same boundaries.
        raw = np.asarray(settings.distances, dtype=np.float64)[:max(L - 1, 0)]
        lo, hi = raw * (1 + h), raw * (1 - h)
    imposter = None
    if pack.has_imposter and settings.imposter_px > 0 and pack.radius > 0:
        b_imp = to_x(2.0 * pack.radius / settings.imposter_px)
        imposter = (b_imp, b_imp * (1 - h), b_imp * (1 + h))
    return LevelRule(L, settings.mode == "distance", raw, lo, hi, imposter)


def level_metric(distance: np.ndarray, scale, view: ViewParams) -> np.ndarray:
    """(N,) the metric ``x`` of :class:`LevelRule`: ``distance / scale`` (perspective; float32 for
    float32 distances, else float64) or ``1 / scale`` (orthographic)."""
    d = distance
    if np.ndim(scale) == 0:
        inv_s = 1.0 / float(scale)
        return np.full(d.shape[0], inv_s, dtype=np.float64) if view.orthographic else d * inv_s
    inv_s = 1.0 / np.asarray(scale, dtype=d.dtype)
    return inv_s if view.orthographic else d * inv_s


def apply_level_rule(rule: LevelRule, distance: np.ndarray, x: np.ndarray, current: np.ndarray | None) -> np.ndarray:
    """(N,) int16 levels of :class:`LevelRule` ``rule`` for ``distance`` (N,) world units, metric ``x``
    (N,) (:func:`level_metric`) and the ``current`` levels (N,) (None: no hysteresis)."""
    L = rule.n_levels
    cur = None if current is None else np.asarray(current)
    m = distance if rule.on_distance else x
    if cur is None or rule.raw.size == 0:
        mesh = count_at_or_above(m, rule.raw)
    else:
        mesh = _clip_known(cur, count_at_or_above(m, rule.lo), count_at_or_above(m, rule.hi),
                           count_at_or_above(m, rule.raw), L)
    if rule.imposter is not None:
        fresh, leave, enter = rule.imposter
        if cur is None:
            imp = x > fresh
        else:
            imp = np.where(cur == L, x > leave, np.where(cur >= 0, x > enter, x > fresh))
        mesh = np.where(imp, np.int16(L), mesh)
    return mesh.astype(np.int16, copy=False)


def select_levels(distance: np.ndarray, scale, pack: PackLevels, view: ViewParams,
                  settings: LodSettings, current: np.ndarray | None = None) -> np.ndarray:
    """Choose each instance's level (vectorised; the module docstring gives the rules).

    Parameters
    ----------
    distance : (N,) float32 or float64, world units: camera to each instance's world bounding-sphere
        centre.
    scale : (N,) float or a single float: uniform instance scales (> 0).
    pack : the pack's levels (errors, radius, imposter).
    view : the camera.
    settings : the rules.
    current : (N,) int levels the instances have now (for hysteresis); None, or -1 for "none".

    Returns
    -------
    (N,) int16: ``0 .. L-1`` mesh levels, ``L`` the imposter.
    """
    d = np.asarray(distance)
    if d.dtype != np.float32:
        d = d.astype(np.float64, copy=False)
    rule = level_rule(pack, view, settings)
    if rule is None:
        return np.zeros(d.shape[0], np.int16)
    return apply_level_rule(rule, d, level_metric(d, scale, view), current)


def _clip_known(cur, lo, hi, raw, n_levels):
    # The imposter (``n_levels``) is the level beyond the last mesh level: an instance leaving it
    # clips down to ``hi``, the coarsest mesh level whose widened interval holds it.
    known = (cur >= 0) & (cur <= n_levels)
    return np.where(known, np.clip(cur, lo, hi), raw).astype(np.int16, copy=False)


def sphere_diameter_px(radius: float, scale, distance, view: "ViewParams") -> np.ndarray:
    """Projected diameter in pixels of a bounding sphere of ``radius`` (object units) scaled by
    ``scale`` at ``distance`` (world units, camera to its centre): ``2 r s k / d`` (perspective, ``k`` of
    :func:`focal_px`), ``2 r s H / (2 half_height)`` (orthographic).  The quantity the imposter rule
    compares with ``imposter_px``; arrays broadcast (float64)."""
    rs = 2.0 * float(radius) * np.asarray(scale, dtype=np.float64)
    if view.orthographic:
        return np.broadcast_to(rs * view.height_px / (2.0 * view.half_height), np.shape(distance)).astype(np.float64)
    with np.errstate(divide="ignore"):
        return rs * focal_px(view.height_px, view.fov_y_deg) / np.asarray(distance, dtype=np.float64)


def held_level_map(n_levels: int, held, has_imposter: bool) -> np.ndarray:
    """(n_levels + 2,) int16 lookup: entry ``l + 1`` is the level drawn when level ``l`` is selected,
    for a pack holding the mesh levels ``held`` (and the imposter if ``has_imposter``).

    A held level (or the imposter, or -1: none) maps to itself; a level not held to the nearest finer
    level held, or, with none finer, the nearest coarser one (the imposter, level ``n_levels``, being
    the coarsest).  Index with ``table[levels + 1]``.
    """
    held = sorted(int(i) for i in held)
    avail = held + ([n_levels] if has_imposter else [])
    if not avail:
        raise ValueError("a pack must hold at least one mesh level or an imposter")
    out = np.empty(n_levels + 2, np.int16)
    out[0] = -1
    for lv in range(n_levels + 1):
        finer = [h for h in avail if h <= lv]
        out[lv + 1] = finer[-1] if finer else min(avail)
    if not has_imposter:
        out[n_levels + 1] = n_levels  # no imposter is ever selected then; keep the table total
    return out


def frustum_visible(centers: np.ndarray, radii: np.ndarray, planes: np.ndarray) -> np.ndarray:
    """(N,) bool: the spheres (``centers`` (N, 3) camera-relative world units, ``radii`` (N,)) that are
    not entirely outside any of ``planes`` (P, 4): plane ``(n, c)`` keeps points with ``n . x + c >= 0``
    (``n`` unit, camera-relative)."""
    dist = centers @ planes[:, :3].T + planes[:, 3]
    return np.all(dist >= -np.asarray(radii)[:, None], axis=1)


def card_facing(to_camera_obj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Facing of upright imposter cards: object-space directions (N, 3) from the imposter centre toward
    the camera -> (normal (N, 3) float64 unit: the direction projected onto the object's horizontal
    plane, or the direction itself when nearly vertical; azimuth (N,) float64 radians about +Y)."""
    v = np.asarray(to_camera_obj, dtype=np.float64)
    horiz = v * np.array([1.0, 0.0, 1.0])
    hl = np.linalg.norm(horiz, axis=1)
    vl = np.linalg.norm(v, axis=1)
    steep = hl < 0.05 * np.maximum(vl, 1e-300)
    n = np.where(steep[:, None], v / np.maximum(vl, 1e-300)[:, None], horiz / np.maximum(hl, 1e-300)[:, None])
    n[vl == 0] = (0.0, 0.0, 1.0)
    return n, np.arctan2(n[:, 0], n[:, 2])
