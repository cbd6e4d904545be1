"""The single-asset bake: source file -> .lodpack.

One driver (:func:`bake_file`) calls the stages in order and states each exit condition:
load (:mod:`instlod.bake.load`) -> levels (:func:`build_levels`: decimate + measure, stopping when a
level would not reduce or would exceed ``error_max_rel``) -> imposter (:mod:`instlod.bake.atlas`) ->
write (:func:`instlod.bake.packing.write_source_pack`, atomic and deterministic).
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from instlod.bake.cache import file_sha256
from instlod.bake.decimate import LevelError, Reference, decimate_group
from instlod.bake.install import OutputLock, remove_own_temps
from instlod.bake.load import Group, groups_to_level, load_groups
from instlod.bake.mesh import LevelData, MaterialData
from instlod.bake.packing import (NORMAL_STEP, POSITION_STEPS, UV_STEP, bounds_of, position_step,  # noqa: F401
                                  snap, stream_order, surface_area, write_source_pack)
from instlod.runtime import limits as _limits
from instlod.runtime.errors import InputError, OutputError, UsageError, os_reason
from instlod.runtime.limits import Limits
from instlod.runtime.pack import check_writable, load_pack

#: A level must have at most this fraction of the previous level's triangles, or the chain stops:
#: a mesh too small to reduce gets fewer levels, never copies.
MIN_REDUCTION = 0.9
#: No level is planned below this many triangles (a box): smaller targets end the chain.
MIN_TRIANGLES = 12


#: The levels planned when neither ``ratios`` nor ``error_max_rel`` is given: ~50 % and ~10 % of LOD0.
DEFAULT_RATIOS = (0.5, 0.1)

#: How level geometry is stored (``BakeSettings.geometry``): "quantized" snaps it to grids and stores it
#: in meshoptimizer's codecs (format 1.4), "lossless" stores the decimator's floats in the same codecs,
#: "raw" stores plain arrays (format 1.1 as instlod 0.2 did, 1.3 for a partial pack).
GEOMETRY = ("quantized", "lossless", "raw")
#: The imposter layouts a bake offers (``instlod.bake.atlas.LAYOUTS``, named here without importing it).
IMPOSTER_LAYOUTS = ("default", "dense")
#: The largest imposter tile of the dense layout (64 views: a larger atlas exceeds the reader's 256 MiB a blob).
DENSE_MAX_TILE_PX = 1024
@dataclass(frozen=True)
class BakeSettings:
    """Everything that changes a pack's bytes (and so the cache key).

    ratios : triangle fractions of LOD0 for LOD1, LOD2, ... (strictly decreasing, in (0, 1)).  None (the
        default) means :data:`DEFAULT_RATIOS`, or, with ``error_max_rel``, a ladder that halves the
        triangle count level after level.
    error_max_rel : if set, the measured error_max of every level stays <= error_max_rel *
        bounding-sphere radius (a relative, unitless number): the chain stops before the first level
        that would exceed it.  Alone, levels halve the triangle count until then; with ``ratios``, the
        levels are those ratios, cut short at the limit (gltfpack's ``-si`` with ``-se``).
    imposter, imposter_tile_px : bake the 8x2-view atlas, tiles of ``imposter_tile_px`` texels a side.
    imposter_calibrate : fit the imposter's slab scale against LOD0 (:mod:`instlod.bake.calibrate`;
        needs the compiled tracer, else skipped with a note in the stage line).
    imposter_layout : "default" (2 elevations x 8 azimuths) or "dense" (4 x 16 = 64 views, tiles of at
        most 1024 texels; ``instlod.bake.atlas.LAYOUTS``).  Recorded in the settings (and so the cache
        key) only when not "default", so a default bake's pack and key are what they were before it.
    hausdorff_samples : face samples each way for the measured error (vertices and edges are added).
    reunwrap : for textured sources, "auto": each reduced level is decimated twice, keeping UVs and on
        positions alone; the positions-only level (re-unwrapped with xatlas, LOD0's colour baked onto it)
        replaces the UV-keeping one when its measured error is under PLAIN_ADVANTAGE of the other's, or
        when the UV-keeping level's UVs are unusable (``appearance.uv_problem``).  "always": every reduced
        level is decimated on positions and re-baked.  "never": UVs are kept as decimated.
    hull : add a convex-hull far level (re-unwrapped, colour baked from LOD0) when it has fewer
        triangles than the last level.
    baked_texture_px : side of the texture baked for a re-unwrapped level, texels.
    geometry : how level geometry is stored (:data:`GEOMETRY`).  "quantized" (the default): when the
        pack is written, each level is put in :func:`stream_order` (same triangles and groups, the
        order the codecs compress best), positions are snapped to a grid of at most 1/65534 of LOD0's largest extent (a
        power of two; :func:`position_step`), normals to multiples of :data:`NORMAL_STEP`, UVs of
        :data:`UV_STEP`, then stored in meshoptimizer's vertex and index codecs (as exact integers).
        Decimation and the measured errors use the unsnapped geometry (snapping first would merge
        sub-grid detail into degenerate faces the decimator cannot take); no stored vertex moved more
        than the manifest's ``quantization.max_displacement`` (object units, <= sqrt(3)/2 step), so a
        stored level is within ``error_max + 2 max_displacement`` of the stored LOD0.  The bounds are
        those of the stored (snapped) LOD0.  "lossless": the same codecs on the unsnapped floats
        (about half the size of "raw"), also in :func:`stream_order`.  "raw": uncompressed float32 arrays (no format 1.4 encoding).

    Raises :class:`~instlod.runtime.errors.UsageError` for a value out of range.
    """

    ratios: tuple[float, ...] | None = None
    error_max_rel: float | None = None
    imposter: bool = True
    imposter_tile_px: int = 128
    imposter_layout: str = "default"
    imposter_calibrate: bool = True
    hausdorff_samples: int = 30_000
    reunwrap: str = "auto"
    hull: bool = False
    baked_texture_px: int = 512
    geometry: str = "quantized"

    def __post_init__(self):
        if self.ratios is None:
            r = None if self.error_max_rel is not None else DEFAULT_RATIOS
        else:
            r = tuple(float(x) for x in self.ratios)
        object.__setattr__(self, "ratios", r)
        if r is not None and (any(not (0.0 < x < 1.0) for x in r) or any(b >= a for a, b in zip(r, r[1:]))):
            raise UsageError(f"--ratios must be strictly decreasing numbers in (0, 1), not {list(r)}")
        if self.error_max_rel is not None and not (0.0 < self.error_max_rel < 10.0 and math.isfinite(self.error_max_rel)):
            raise UsageError(f"--error-max-rel must be a number in (0, 10) (relative to the bounding-sphere "
                             f"radius), not {self.error_max_rel}")
        if self.geometry not in GEOMETRY:
            raise UsageError(f"--geometry must be one of {', '.join(GEOMETRY)}, not {self.geometry!r}")
        if self.reunwrap not in ("auto", "always", "never"):
            raise UsageError(f"--reunwrap must be auto, always or never, not {self.reunwrap!r}")
        if not (16 <= self.baked_texture_px <= 8192):
            raise UsageError(f"--baked-texture-px must be between 16 and 8192, not {self.baked_texture_px}")
        if not (8 <= self.imposter_tile_px <= 2048):
            raise UsageError(f"--imposter-tile-px must be between 8 and 2048 texels, not {self.imposter_tile_px}")
        if self.imposter_layout not in IMPOSTER_LAYOUTS:
            raise UsageError(f"--imposter-layout must be one of {', '.join(IMPOSTER_LAYOUTS)}, "
                             f"not {self.imposter_layout!r}")
        if self.imposter_layout == "dense" and self.imposter_tile_px > DENSE_MAX_TILE_PX:
            raise UsageError(f"--imposter-tile-px must be at most 1024 texels with --imposter-layout dense "
                             f"(64 views: a larger atlas exceeds 256 MiB a blob), not {self.imposter_tile_px}")
        if not (type(self.hausdorff_samples) is int and self.hausdorff_samples >= 1):
            raise UsageError(f"--error-samples must be an integer >= 1, not {self.hausdorff_samples!r}")

    def to_json(self) -> dict:
        d = asdict(self)
        d["ratios"] = None if self.ratios is None else list(self.ratios)
        if self.imposter_layout == "default":  # absent: a default bake's manifest and cache key as before
            del d["imposter_layout"]
        return d


@dataclass
class BuiltLevel:
    groups: list[Group]
    data: LevelData
    error: LevelError
    ratio: float | None  # the requested fraction of LOD0's triangles (None: the convex hull)
    seconds_decimate: float = 0.0
    seconds_measure: float = 0.0
    area_ratio: float = 1.0  # surface area / LOD0's
    seconds_reunwrap: float = 0.0
    rebake: bool | None = None  # appearance deferred (build_levels(appearance=False)): the re-bake flag
    coverage_loss: float | None = 0.0  # sqrt of the area it loses or adds in its worst view, object
    # units; None: not measured (a scene-aware bake whose scene draws only the imposter)
    projected_area: list | None = None  # (16,) its silhouette's area in each default-layout imposter view


#: ``progress(stage, seconds, detail)``: called once at the end of each stage (load, LOD1, ...,
#: imposter, write) with its wall time and a one-line description.
Progress = Callable[[str, float, str], None]
#: ``step(label, done, total)``: called within long stages (the levels' decimate / measure /
#: re-unwrap steps, the imposter's views) for a progress bar; ``label`` names what runs next.
Step = Callable[[str, int, int], None]


def _decimate(groups: list[Group], ratio: float) -> list[Group]:
    out = []
    for g in groups:
        d = decimate_group(g, round(ratio * len(g.faces)))
        if len(d.faces):
            out.append(d)
    return out


#: The positions-only variant of a textured level replaces the UV-keeping one when its measured
#: error_max is below this fraction of the other's.
PLAIN_ADVANTAGE = 0.5


def _merge_plain(groups: list[Group]) -> list[Group]:
    """All groups as one mesh on positions alone (shared positions merged, no UVs, no normals)."""
    pos = np.concatenate([g.positions for g in groups])
    offs = np.cumsum([0] + [len(g.positions) for g in groups])
    faces = np.concatenate([g.faces + o for g, o in zip(groups, offs[:-1])])
    uniq, inverse = np.unique(pos, axis=0, return_inverse=True)
    return [Group(0, uniq, inverse.reshape(-1)[faces], None, None)]


def _triangles(groups: list[Group]) -> int:
    return sum(len(g.faces) for g in groups)


def _with_appearance(data: LevelData, err: LevelError, lod0: LevelData, materials: list[MaterialData],
                     settings: BakeSettings, radius: float, force: bool) -> LevelData:
    """Re-unwrap and bake colour where the level's UVs are unusable (or ``force``); appends the baked
    material to ``materials``."""
    from instlod.bake import appearance  # noqa: PLC0415 (xatlas, embreex)

    textured = any(m.texture is not None for m in materials)
    if not force:
        if settings.reunwrap == "never" or not textured:
            return data
        if settings.reunwrap == "auto" and appearance.uv_problem(data, lod0) <= appearance.UV_BAD_AREA_FRACTION:
            return data
    offset = max(2.0 * err.max, 1e-3 * radius)
    new, mat = appearance.bake_level_appearance(data, lod0, materials, size=settings.baked_texture_px,
                                                offset=offset)
    mat.name = f"baked_lod_{len(materials)}"
    materials.append(mat)
    new.groups = [(len(materials) - 1, 0, new.triangles)]
    return new


def _hull_level(groups: list[Group], ref: Reference, lod0: LevelData, materials: list[MaterialData],
                settings: BakeSettings, radius: float, n_last: int,
                appearance: bool = True) -> tuple[BuiltLevel | None, int]:
    """(the convex-hull level, or None when it would not have fewer than MIN_REDUCTION of ``n_last``
    triangles; the hull's triangle count)."""
    from instlod.bake import appearance  # noqa: PLC0415

    t = time.perf_counter()
    pos, faces = appearance.convex_hull(np.concatenate([g.positions for g in groups]))
    if len(faces) > MIN_REDUCTION * n_last:
        return None, len(faces)
    hull = [Group(0, pos, faces, None, None)]
    t_dec = time.perf_counter() - t
    t = time.perf_counter()
    err = ref.measure(hull)
    t_meas = time.perf_counter() - t
    t = time.perf_counter()
    data = groups_to_level(hull, "none")
    if not appearance:
        return BuiltLevel(hull, data, err, None, t_dec, t_meas, rebake=True), len(faces)
    data = _with_appearance(data, err, lod0, materials, settings, radius, force=True)
    t_re = time.perf_counter() - t
    return BuiltLevel(hull, data, err, None, t_dec, t_meas, seconds_reunwrap=t_re), len(faces)


def _ratios_text(ratios: list[float]) -> str:
    return ("ratio " if len(ratios) == 1 else "ratios ") + ", ".join(f"{r:g}" for r in ratios)


def _stage_detail(lv: BuiltLevel, radius: float, what: str = "") -> str:
    """The stage line of a level: what it is, its error, and where its time went."""
    times = f"decimate {lv.seconds_decimate:.2f} s, measure {lv.seconds_measure:.2f} s"
    if lv.data.uv_source == "xatlas":
        times += f", re-unwrap {lv.seconds_reunwrap:.2f} s"
    return (f"{what}{lv.data.triangles} triangles, error_max {lv.error.max:.4g} "
            f"({lv.error.max / radius:.2%} of radius); {times}")


def build_levels(groups: list[Group], settings: BakeSettings, radius: float,
                 progress: Progress | None = None,
                 materials: list[MaterialData] | None = None, *,
                 notes: list[str] | None = None, step: Step | None = None,
                 appearance: bool = True) -> list[BuiltLevel]:
    """LOD0 plus the reduced levels, each measured against LOD0.

    ``materials`` (the source's) gains one baked material per re-unwrapped level.  ``notes`` receives
    one line per requested level that was not baked, and for ``--hull`` adding no level.
    ``appearance=False`` leaves out the UV check, re-unwrap and colour bake (each level keeps the flag
    in ``rebake``): :func:`finish_appearance` does them afterwards for the levels that are kept, so a
    scene-aware bake re-unwraps no level it does not store.

    Exit conditions, in order: the target is below MIN_TRIANGLES; a level would keep more than
    MIN_REDUCTION of the previous level's triangles (nothing left to reduce); a level's measured error
    exceeds ``error_max_rel`` (it is discarded); otherwise the ratios (or the halving ladder) run out.
    """
    lod0_data = groups_to_level(groups, "source")
    levels = [BuiltLevel(groups, lod0_data, LevelError(0.0, 0.0, 0), 1.0)]
    n0 = _triangles(groups)
    halving = settings.ratios is None  # error_max_rel alone: halve until the error limit
    if halving:
        ladder = []
        r = 0.5
        while r * n0 >= MIN_TRIANGLES and len(ladder) < 30:
            ladder.append(r)
            r /= 2
    else:
        ladder = list(settings.ratios)
    limit = math.inf if settings.error_max_rel is None else settings.error_max_rel * radius
    say_note = notes.append if notes is not None else (lambda line: None)
    tick = step or (lambda label, done, total: None)
    ref = Reference(groups, samples=settings.hausdorff_samples)
    # A textured source can also be decimated on positions alone (one merged mesh, no UV seams to keep)
    # and get LOD0's colour baked onto fresh UVs: often far more accurate (seams pin vertices).
    rebake_ok = (materials is not None and settings.reunwrap != "never"
                 and any(m.texture is not None for m in materials))
    plain_groups = _merge_plain(groups) if rebake_ok else None
    for k, ratio in enumerate(ladder):
        name = f"LOD{len(levels)}"
        if ratio * n0 < MIN_TRIANGLES:
            if not halving:
                say_note(f"{_ratios_text(ladder[k:])} not baked: {round(ratio * n0)} triangles would be "
                         f"below the minimum of {MIN_TRIANGLES}")
            break
        n_prev = levels[-1].data.triangles
        t_dec = t_meas = 0.0
        candidates = []  # (reduced groups, error, needs a re-bake)
        variants = [(plain_groups, True)] if settings.reunwrap == "always" and rebake_ok else \
            [(groups, False)] + ([(plain_groups, True)] if rebake_ok else [])
        for source, rebake in variants:
            tick(f"{name}: decimate" + (" (positions only)" if rebake and len(variants) > 1 else ""),
                 k, len(ladder))
            t = time.perf_counter()
            reduced = _decimate(source, ratio)
            t_dec += time.perf_counter() - t
            if not reduced or _triangles(reduced) > MIN_REDUCTION * n_prev:
                continue
            tick(f"{name}: measure error", k, len(ladder))
            t = time.perf_counter()
            candidates.append((reduced, ref.measure(reduced), rebake))
            t_meas += time.perf_counter() - t
        if not candidates:
            say_note(f"{_ratios_text(ladder[k:])} not baked: the decimator could not go "
                     f"{1 - MIN_REDUCTION:.0%} below LOD{len(levels) - 1}'s {n_prev} triangles")
            break
        # keep the UV-preserving level unless the plain one is clearly (2x) more accurate
        reduced, err, rebake = candidates[0]
        for cand in candidates[1:]:
            if cand[1].max < PLAIN_ADVANTAGE * err.max:
                reduced, err, rebake = cand
        if err.max > limit:
            if not halving:
                say_note(f"{_ratios_text(ladder[k:])} not baked: at ratio {ratio:g} the measured error_max is "
                         f"{err.max / radius:.2%} of the radius, over --error-max-rel {settings.error_max_rel:g}")
            break
        uv_source = "decimated" if any(g.wedge_uvs is not None for g in reduced) else "none"
        data = groups_to_level(reduced, uv_source)
        if not appearance:
            lv = BuiltLevel(reduced, data, err, ratio, t_dec, t_meas, rebake=rebake)
            levels.append(lv)
            if progress:
                progress(name, t_dec + t_meas, _stage_detail(lv, radius))
            continue
        t = time.perf_counter()
        if materials is not None:
            if rebake or rebake_ok:
                tick(f"{name}: re-unwrap and bake colour" if rebake else f"{name}: check UVs", k, len(ladder))
            data = _with_appearance(data, err, lod0_data, materials, settings, radius, force=rebake)
        t_re = time.perf_counter() - t  # the UV check, and the re-unwrap and colour bake if it ran
        lv = BuiltLevel(reduced, data, err, ratio, t_dec, t_meas, seconds_reunwrap=t_re)
        levels.append(lv)
        if progress:
            progress(name, t_dec + t_meas + t_re, _stage_detail(lv, radius))
    if settings.hull and materials is not None:
        tick(f"LOD{len(levels)}: convex hull", len(ladder), len(ladder) + 1)
        hull, n_hull = _hull_level(groups, ref, lod0_data, materials, settings, radius, levels[-1].data.triangles,
                                   appearance)
        if hull is None:
            say_note(f"--hull added no level: the convex hull has {n_hull} triangles, not fewer than "
                     f"{MIN_REDUCTION:.0%} of LOD{len(levels) - 1}'s {levels[-1].data.triangles}")
        else:
            levels.append(hull)
            if progress:
                progress(f"LOD{len(levels) - 1}",
                         hull.seconds_decimate + hull.seconds_measure + hull.seconds_reunwrap,
                         _stage_detail(hull, radius, "convex hull, "))
    return levels


def finish_appearance(levels: list[BuiltLevel], keep, materials: list[MaterialData], settings: BakeSettings,
                      radius: float, step: Step | None = None) -> None:
    """The appearance step :func:`build_levels` left out (``appearance=False``), for the levels whose
    index is in ``keep`` (in level order, so baked materials are appended in that order); the other
    levels keep their decimated data (their arrays are not stored)."""
    textured = any(m.texture is not None for m in materials)
    rebake_ok = settings.reunwrap != "never" and textured
    lod0 = levels[0].data
    for i, lv in enumerate(levels):
        if i == 0 or lv.rebake is None or i not in keep:
            continue
        t = time.perf_counter()
        if lv.ratio is None:  # the convex hull: always re-baked
            if step:
                step(f"LOD{i}: convex hull colour", i, len(levels))
            lv.data = _with_appearance(lv.data, lv.error, lod0, materials, settings, radius, force=True)
        elif lv.rebake or rebake_ok:
            if step:
                step(f"LOD{i}: re-unwrap and bake colour" if lv.rebake else f"LOD{i}: check UVs", i, len(levels))
            lv.data = _with_appearance(lv.data, lv.error, lod0, materials, settings, radius, force=lv.rebake)
        lv.seconds_reunwrap = time.perf_counter() - t
        lv.rebake = None


@dataclass
class BakeResult:
    """What :func:`bake_file` returns (as ``to_json()``), and ``instlod bake --json`` prints.

    ``levels``: read back from the written pack (:meth:`instlod.runtime.pack.Pack.level_summaries`, the
    per-level shape every JSON document of the command shares).  ``seconds``: wall time per stage
    (load, levels -- of which decimate, measure, reunwrap: the UV check and any re-unwrap with its colour
    bake --, imposter, write) and their ``total``, seconds rounded to 0.1 ms.
    ``warnings``: one line each, naming the source.
    """

    source: str
    output: str
    levels: list[dict]
    imposter: bool
    bytes: int
    seconds: dict = field(default_factory=dict)
    hygiene: dict = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    partial: dict | None = None   # a scene-aware bake: the pack's ``partial`` entry
    plan: dict | None = None      # ... and the plan it was baked to (instlod.runtime.plan.PackPlan)
    calibration: dict | None = None  # the imposter's slab fit (instlod.bake.calibrate.SlabFit), if made

    def to_json(self) -> dict:
        return asdict(self)


#: A level that keeps less than this fraction of LOD0's surface area gets a warning: thin parts
#: (struts, legs, cards) collapsed.  A strut collapsed onto its axis is within half its thickness of
#: LOD0, so the Hausdorff error alone does not show it; the lost area does.
WARN_AREA_RATIO = 0.9
#: A level with more than this many times the triangles its ratio asked for gets a warning: the
#: requested level was not delivered (the decimator stopped early, e.g. on alpha cards).
WARN_RATIO_EXCESS = 1.25


def level_warnings(src: Path, levels: list[BuiltLevel]) -> list[str]:
    """The warnings about the levels as built: too many triangles for the ratio asked, surface lost."""
    out = []
    n0 = levels[0].data.triangles
    for i, lv in enumerate(levels[1:], start=1):
        if lv.ratio is not None and lv.data.triangles > WARN_RATIO_EXCESS * lv.ratio * n0:
            out.append(f"{src}: LOD{i} keeps {lv.data.triangles / n0:.1%} of LOD0's triangles "
                       f"(ratio {lv.ratio:g} requested): the decimator could not reduce it further")
    for i, lv in enumerate(levels):
        if lv.area_ratio < WARN_AREA_RATIO:
            out.append(f"{src}: LOD{i} keeps {lv.area_ratio:.0%} of LOD0's surface area: thin parts collapsed")
    return out


def bake_file(src: str | Path, out: str | Path, settings: BakeSettings = BakeSettings(), *,
              progress: Progress | None = None, step: Step | None = None, limits: Limits | None = None,
              plan=None) -> dict:
    """Bake ``src`` into the pack ``out``.  Returns the JSON-able summary (see :class:`BakeResult`).

    ``progress`` is called at the end of each stage, ``step`` within the long ones (see
    :data:`Progress`, :data:`Step`).  ``limits`` bound what the source may declare (default
    :data:`instlod.runtime.limits.DEFAULT`; see :func:`instlod.bake.load.load_groups`).

    ``out`` is checked first (a folder in which a file can be created) and locked while the bake runs
    (``.<name>.lock`` beside it): a second bake into the same pack is refused at once rather than
    losing one of the two results; temporary files a killed bake left for ``out`` are removed.

    ``plan`` (an :class:`instlod.runtime.plan.PlanRequest`): a **scene-aware** bake.  Every level is
    still decimated from LOD0 and measured (selection needs every level's error), then the plan is
    computed from those errors and coverage losses (:func:`instlod.runtime.plan.plan_pack`), and the pack holds only what it
    asks for: the selectable levels' arrays (re-unwrapped if need be; the others are not), an imposter
    atlas with the plan's tile, or none when no instance can be an imposter (``docs/pack-format.md``).

    Raises :class:`InputError` (one line naming the file) for bad input, :class:`OutputError` when
    ``out`` cannot be written or is being written by another bake; nothing is written then.
    """
    src, out = Path(src), Path(out)
    limits = limits or _limits.DEFAULT
    check_writable(out, "pack")
    made = _make_folders(out.parent)
    try:
        with OutputLock(out):
            remove_own_temps(out)
            return _bake(src, out, settings, progress, step, limits, plan)
    except BaseException:
        for folder in reversed(made):  # a failed bake leaves nothing behind, folders included
            try:
                folder.rmdir()
            except OSError:
                break
        raise


def _make_folders(folder: Path) -> list[Path]:
    """Create ``folder`` and its missing parents; returns those created, outermost first."""
    missing = []
    while not folder.exists() and folder.parent != folder:
        missing.append(folder)
        folder = folder.parent
    try:
        for f in reversed(missing):
            f.mkdir()
    except OSError as err:
        raise OutputError(f"{missing[0]}: cannot create the folder ({os_reason(err)})") from err
    return list(reversed(missing))


def _bake(src: Path, out: Path, settings: BakeSettings, progress: Progress | None, step: Step | None,
          limits: Limits, plan=None) -> dict:
    seconds: dict[str, float] = {}
    say = progress or (lambda stage, s, detail: None)
    warnings: list[str] = []
    if plan is not None:  # what the partial pack will record must be what its reader accepts
        from instlod.runtime.pack import MAX_PARTIAL_TEXT  # noqa: PLC0415

        for what, text in (("scene path", plan.scene), ("pack name", plan.pack)):
            if not (isinstance(text, str) and 0 < len(text) <= MAX_PARTIAL_TEXT and text.isprintable()):
                raise InputError(f"{src}: cannot bake for the scene: its {what} {text!r} must be printable and "
                                 f"1 to {MAX_PARTIAL_TEXT} characters long (a partial pack records it)")

    t = time.perf_counter()
    if step:
        step(f"load: read and clean {src.name}", 0, 1)
    groups, materials, hygiene = load_groups(src, warnings, limits=limits)
    lod0_tris = _triangles(groups)
    seconds["load"] = time.perf_counter() - t
    say("load", seconds["load"], f"{lod0_tris} triangles, {len(materials)} materials")

    positions = np.concatenate([g.positions for g in groups])
    bounds = bounds_of(positions)
    if not bounds["radius"] > 0:
        raise InputError(f"{src}: all vertices coincide (zero-size mesh)")
    quantization = None
    if settings.geometry == "quantized":  # the bounds of LOD0 as it will be stored (snapped when written)
        grid = position_step(bounds)
        bounds = bounds_of(snap(positions, grid))
        quantization = {"position_step": grid, "normal_step": NORMAL_STEP, "uv_step": UV_STEP}

    t = time.perf_counter()
    notes: list[str] = []
    levels = build_levels(groups, settings, bounds["radius"], progress, materials, notes=notes, step=step,
                          appearance=plan is None)
    area0 = surface_area(levels[0].data)
    for lv in levels:
        lv.area_ratio = surface_area(lv.data) / area0
    seconds["decimate"] = sum(lv.seconds_decimate for lv in levels)
    seconds["measure"] = sum(lv.seconds_measure for lv in levels)
    seconds["reunwrap"] = sum(lv.seconds_reunwrap for lv in levels)
    seconds["levels"] = time.perf_counter() - t

    # What each level covers on screen (the Hausdorff error does not see collapsed thin parts); LOD0
    # alone loses nothing (and needs no renderer).  A bake for a scene where every instance is the
    # imposter from every camera the plan allows, whatever the levels' coverage, does not measure it:
    # no coverage can change what the scene draws (its levels are not held; a plan miss draws the
    # imposter) or what its plan holds, and the pack records the coverage as not measured.
    unmeasured = False
    if plan is not None and len(levels) > 1:
        from instlod.runtime.plan import imposter_whatever_the_coverage  # noqa: PLC0415

        unmeasured = imposter_whatever_the_coverage(plan, [lv.error.max for lv in levels],
                                                    np.asarray(bounds["center"]), float(bounds["radius"]),
                                                    settings.imposter)
    if unmeasured:
        for lv in levels[1:]:
            lv.coverage_loss = None
        say("coverage", 0.0, "not measured: every instance is the imposter from every camera of the plan, "
                             "whatever the levels cover")
    elif len(levels) > 1:
        from instlod.bake.atlas import coverage_losses, projected_areas  # noqa: PLC0415 (pyrender/OSMesa)

        t = time.perf_counter()
        areas = projected_areas([(lv.data, materials) for lv in levels], center=np.asarray(bounds["center"]),
                                radius=bounds["radius"])
        for lv, a, loss in zip(levels, areas, coverage_losses(areas)):
            lv.projected_area = [float(x) for x in a]
            lv.coverage_loss = float(loss)
        seconds["coverage"] = time.perf_counter() - t
        say("coverage", seconds["coverage"], f"projected area of {len(levels)} levels in 16 views")

    pack_plan = partial = None
    if plan is not None:  # from every level's measured error and coverage loss, as the runtime selects
        from instlod.runtime.lod import PackLevels  # noqa: PLC0415
        from instlod.runtime.plan import plan_pack  # noqa: PLC0415

        t = time.perf_counter()
        measured = PackLevels.measured([lv.error.max for lv in levels], [lv.coverage_loss or 0.0 for lv in levels],
                                       bounds["radius"], settings.imposter, [lv.data.triangles for lv in levels])
        pack_plan = plan_pack(plan, measured, np.asarray(bounds["center"]), float(bounds["radius"]))
        partial = {"scene": plan.scene, "scene_sha256": plan.scene_sha256, "pack": plan.pack,
                   "inputs_sha256": plan.inputs_sha256(), "levels_held": list(pack_plan.levels_held)}
        finish_appearance(levels, set(pack_plan.levels_held), materials, settings, bounds["radius"], step)
        seconds["levels"] += time.perf_counter() - t
    warnings += [f"{src}: {n}" for n in notes] + level_warnings(src, levels)

    imposter = None
    tile = settings.imposter_tile_px if pack_plan is None else pack_plan.atlas_tile_px
    if tile is not None and settings.imposter_layout == "dense" and tile > DENSE_MAX_TILE_PX:
        warnings.append(f"{src}: the plan asks for {tile} px imposter tiles; the dense layout holds at most "
                        f"{DENSE_MAX_TILE_PX}: {DENSE_MAX_TILE_PX} px tiles")
        tile = DENSE_MAX_TILE_PX
    if settings.imposter and tile is not None:
        from instlod.bake.atlas import bake_imposter  # noqa: PLC0415 (pyrender/OSMesa)

        t = time.perf_counter()
        views = (lambda done, total: step("imposter: render views", done, total)) if step else None
        # A scene-aware tile smaller than a full bake's is rendered as the full bake's and area-resampled,
        # so that its coverage is the full atlas's (bake/atlas.py: resample).
        rt = tile if pack_plan is None else max(tile, settings.imposter_tile_px)
        imposter = bake_imposter(levels[0].data, materials, center=np.asarray(bounds["center"]),
                                 radius=bounds["radius"], tile=tile, step=views, render_tile=rt,
                                 layout=settings.imposter_layout)
        seconds["imposter"] = time.perf_counter() - t
        n_views = len(imposter[0]["alpha_bounds"])
        say("imposter", seconds["imposter"], f"{n_views} views, {tile} px tiles"
            + ("" if pack_plan is None else f" (rendered at {rt} px; the plan's largest imposter: "
                                            f"{pack_plan.imposter_px_max:.1f} px)"))
    if pack_plan is not None:
        held = ", ".join(f"LOD{i}" for i in pack_plan.levels_held) or "no mesh level"
        where = ("" if pack_plan.distance_min_world is None else
                 f", {pack_plan.distance_min_world:.4g} to {pack_plan.distance_max_world:.4g} away")
        say("plan", 0.0, f"{plan.pack} in {plan.scene}: {pack_plan.instances} instances{where}; holds {held}"
            + (" and the imposter" if imposter is not None else ", no imposter"))

    source = {"name": src.name, "sha256": file_sha256(src)}
    calibration = None
    if imposter is not None and settings.imposter_calibrate:
        t = time.perf_counter()
        calibration, note = _calibrate_imposter(source=source, settings=settings, bounds=bounds, materials=materials,
                                                levels=levels, hygiene=hygiene, imposter=imposter,
                                                quantization=quantization,
                                                elevation_range_deg=None if pack_plan is None
                                                else pack_plan.imposter_elevation_deg)
        if calibration is not None and calibration.slab_scale != 1.0:  # 1: no key, the pack as before 1.5
            imposter[0]["slab_scale"] = calibration.slab_scale
        if calibration is not None and calibration.alpha_scale is not None:  # none: no key, as before 1.6
            imposter[0]["alpha_scale"] = calibration.alpha_scale
        seconds["calibrate"] = time.perf_counter() - t
        say("calibrate", seconds["calibrate"], note)

    t = time.perf_counter()
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        nbytes = write_source_pack(out, source=source, settings=settings, bounds=bounds, materials=materials,
                                   levels=levels, hygiene=hygiene, imposter=imposter, partial=partial,
                                   quantization=quantization)
    except OSError as err:
        raise OutputError(f"{out}: cannot write the pack ({os_reason(err)})") from err
    seconds["write"] = time.perf_counter() - t
    say("write", seconds["write"], f"{out} ({nbytes / 1e6:.2f} MB)")
    seconds["total"] = sum(v for k, v in seconds.items()
                           if k in ("load", "levels", "coverage", "imposter", "calibrate", "write"))

    result = BakeResult(source=str(src), output=str(out), levels=load_pack(out, limits=limits).level_summaries(),
                        imposter=imposter is not None, bytes=nbytes,
                        seconds={k: round(v, 4) for k, v in seconds.items()}, hygiene=hygiene,
                        warnings=warnings, partial=partial,
                        plan=None if pack_plan is None else pack_plan.to_json(),
                        calibration=None if calibration is None else calibration.to_json())
    return result.to_json()


def _calibrate_imposter(*, imposter, elevation_range_deg=None, **pack) -> tuple:
    """(the imposter's slab fit (:mod:`instlod.bake.calibrate`) or None, the stage line): measured on a
    pack of LOD0 and this imposter written to a temporary folder (a scene-aware bake's pack may not hold
    LOD0) and removed; only at the knots rays of ``elevation_range_deg`` take (a scene-aware plan's)."""
    import tempfile  # noqa: PLC0415

    from instlod.bake.calibrate import ELEVATIONS_DEG, fit_slab_scale  # noqa: PLC0415
    from instlod.runtime import native  # noqa: PLC0415

    ok, why = native.available()
    if not ok:
        return None, f"imposter not calibrated: {why}"
    with tempfile.TemporaryDirectory(prefix="instlod-calibrate-") as tmp:
        path = Path(tmp) / "calibrate.lodpack"
        write_source_pack(path, imposter=imposter, partial=None, **{**pack, "levels": pack["levels"][:1]})
        fit = fit_slab_scale(path, elevation_range_deg=elevation_range_deg)
    if fit is None:
        return None, "imposter not calibrated: LOD0 covers nothing from the fit's directions"
    def knots(values) -> str:
        where = f" at {ELEVATIONS_DEG[0]:g}..{ELEVATIONS_DEG[-1]:g} deg" if len(set(values)) > 1 else ""
        return ("/".join(f"{v:.3g}" for v in values) if where else f"{values[0]:.3g}") + where

    alpha = "" if fit.alpha_scale is None else f", partly covered texels' alpha x{knots(fit.alphas)}"
    only = ("" if len(fit.knots_fitted) == len(ELEVATIONS_DEG) else
            f" (fitted at {'/'.join(f'{e:g}' for e in fit.knots_fitted)} deg only: the scene's imposters are seen "
            f"from {elevation_range_deg[0]:.1f}..{elevation_range_deg[1]:.1f} deg)")
    return fit, (f"imposter slabs x{knots(fit.scales)}{alpha}{only}: coverage between views "
                 f"{fit.bias_before:+.1%} -> {fit.bias_after:+.1%} of LOD0's ({fit.evaluations} measurements)")
