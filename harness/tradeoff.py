"""What LOD settings buy and cost on a scene: camera paths, accuracy renders, metrics, one measurement.

This is the measurement harness behind ``instlod bench`` (``docs/tradeoff.md``).  numpy and
:mod:`instlod.runtime` only; the command, the plot and the peers live on the bake side.

Accuracy is measured on **fractional coverage**, not on per-pixel ids: with ``S >= 16`` stratified
samples a pixel, ``coverage`` (H, W) float32 is the fraction of a pixel's samples that hit an
instance (terrain and sky do not count).  At 1 spp a thin strut aliases so much that the reference
shifted by a quarter pixel differs from itself in more pixels than the objects cover, so a per-pixel
mismatch count measures noise; block sums of fractional coverage do not.

Metrics (small pure functions over numpy arrays; leading axes, e.g. frames, are summed over):

* :func:`coverage_error` ``= sum_blocks |C_b - R_b| / sum R`` with ``C_b`` the coverage summed over a
  4 x 4 pixel block: 0 for the same image, 2 for disjoint ones; a shift within a block costs nothing.
* :func:`coverage_bias` ``= sum C / sum R - 1``: objects that thin out (< 0) or fatten (> 0); a
  setting's is measured on a render with the reference's own seed (:func:`with_paired_bias`).
* :func:`psnr_db` of the shaded sRGB image (peak 1).
* :func:`depth_error`: median and 95th percentile of ``|z - z_ref| / z_ref`` over the pixels where
  both see an instance, ``z`` the mean hit distance of a pixel's samples that hit an instance.

The **noise floor** is the same metrics between two references (LOD0 everywhere) rendered with
independent sample seeds: a setting whose error is at the floor is indistinguishable from LOD0 at
this sampling rate.
"""
from __future__ import annotations

import dataclasses
import math
import os
import time
from dataclasses import dataclass

import numpy as np

from instlod.runtime.camera import Camera
from instlod.runtime.lod import LodSettings, horizontal_axes, up_vector, yaw_matrices
from instlod.runtime.render import SKY_COLOR, Stratified, sample_offsets, shade, sun_direction, to_srgb8
from instlod.runtime.trace import trace_camera

#: Side of the pixel blocks :func:`coverage_error` compares, pixels.
BLOCK_PX = 4
#: Fewest samples a pixel that an accuracy measurement accepts.
MIN_SAMPLES = 16


# ----------------------------------------------------------------------------------------------
# Metrics (pure)
# ----------------------------------------------------------------------------------------------

def block_sums(a: np.ndarray, block: int = BLOCK_PX) -> np.ndarray:
    """Sums of ``a`` (..., H, W) over ``block`` x ``block`` tiles of its last two axes (the last row
    and column of tiles are partial when H or W is not a multiple of ``block``: zero padding).
    Returns (..., ceil(H / block), ceil(W / block)) float64."""
    a = np.asarray(a, dtype=np.float64)
    if a.ndim < 2:
        raise ValueError(f"block_sums needs an array of at least 2 dimensions, not shape {a.shape}")
    if type(block) is not int or block < 1:
        raise ValueError(f"block must be an integer >= 1, not {block!r}")
    h, w = a.shape[-2:]
    hb, wb = -(-h // block), -(-w // block)
    pad = [(0, 0)] * (a.ndim - 2) + [(0, hb * block - h), (0, wb * block - w)]
    p = np.pad(a, pad)
    return p.reshape(p.shape[:-2] + (hb, block, wb, block)).sum(axis=(-3, -1))


def _same_shape(a, b, what: str):
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.shape != b.shape:
        raise ValueError(f"{what}: shapes differ: {a.shape} and {b.shape}")
    return a, b


def coverage_error(coverage: np.ndarray, reference: np.ndarray, block: int = BLOCK_PX) -> float:
    """``sum over blocks |C_b - R_b| / sum R``: coverage (..., H, W) in [0, 1] against the reference's.

    0 when every block holds the same coverage; 2 when the two cover disjoint blocks; 0 when both are
    empty; inf when only the reference is empty."""
    c, r = _same_shape(coverage, reference, "coverage_error")
    total = float(r.sum())
    diff = float(np.abs(block_sums(c, block) - block_sums(r, block)).sum())
    if total == 0.0:
        return 0.0 if diff == 0.0 else math.inf
    return diff / total


def coverage_bias(coverage: np.ndarray, reference: np.ndarray) -> float:
    """``sum C / sum R - 1``: the relative change of total coverage (0 both empty, inf if only R is)."""
    c, r = _same_shape(coverage, reference, "coverage_bias")
    total = float(r.sum())
    if total == 0.0:
        return 0.0 if float(c.sum()) == 0.0 else math.inf
    return float(c.sum()) / total - 1.0


def psnr_db(image: np.ndarray, reference: np.ndarray, peak: float = 1.0) -> float:
    """Peak signal-to-noise ratio, dB: ``10 log10(peak^2 / mean((image - reference)^2))``; inf for
    identical images.  Any shape (both the same); values in the units of ``peak``."""
    a, b = _same_shape(image, reference, "psnr_db")
    mse = float(np.mean((a - b) ** 2)) if a.size else 0.0
    if mse == 0.0:
        return math.inf
    return 10.0 * math.log10(peak * peak / mse)


def depth_error(depth: np.ndarray, reference: np.ndarray) -> tuple[float, float]:
    """(median, 95th percentile) of ``|z - z_ref| / z_ref`` over the entries where both depths are
    finite and ``z_ref > 0`` (NaN, NaN if there are none).  ``depth``, ``reference`` (...) float."""
    z, zr = _same_shape(depth, reference, "depth_error")
    ok = np.isfinite(z) & np.isfinite(zr) & (zr > 0)
    if not ok.any():
        return math.nan, math.nan
    rel = np.abs(z[ok] - zr[ok]) / zr[ok]
    return float(np.median(rel)), float(np.percentile(rel, 95))


# ----------------------------------------------------------------------------------------------
# Sampling and the accuracy render
# ----------------------------------------------------------------------------------------------

def stratified_offsets(pixels: np.ndarray, samples: int, seed: int = 0) -> np.ndarray:
    """(P, S, 2) float64 stratified, jittered sample offsets in [0, 1)^2 for flat pixel indices
    ``pixels`` (P,): :func:`instlod.runtime.render.sample_offsets` (seed 0 is what ``render`` uses;
    other seeds jitter independently, same strata)."""
    return sample_offsets(pixels, samples, seed)


def sample_seeds(samples: int, seed: int = 0) -> np.ndarray | None:
    """Per-sample alpha-test seeds for :func:`~instlod.runtime.trace.trace_camera` (None for seed 0,
    the runtime's default, so that seed 0 reproduces ``render``)."""
    if seed == 0:
        return None
    return (np.uint64(seed) * np.uint64(0x9E3779B1) + np.arange(samples, dtype=np.uint64))


@dataclass
class AccuracyFrame:
    """One frame rendered for accuracy (all (H, W) with row 0 the top).

    coverage : float32, fraction of the pixel's samples that hit an instance.
    image : uint8 (H, W, 3) sRGB, Lambert + ambient shading (as ``render``), averaged over samples.
    depth : float32, mean hit distance (world units) of the pixel's samples that hit an instance;
        inf where none did.
    rays : rays traced.
    hit_samples : (K, 2) int64 (flat pixel, sample index) of the samples that hit an instance, in
        pixel order (with ``record_hits``; else None).
    group_coverage : (G, H, W) float32, the coverage of each instance group (scene.groups order)
        alone: the fraction of the pixel's samples that hit one of its instances; sums to ``coverage``.
    """

    coverage: np.ndarray
    image: np.ndarray
    depth: np.ndarray
    rays: int
    hit_samples: np.ndarray | None = None
    group_coverage: np.ndarray | None = None


def accuracy_frame(scene, camera: Camera, *, samples: int = MIN_SAMPLES, seed: int = 0,
                   threads: int | None = None, ambient: float = 0.3, record_hits: bool = False
                   ) -> AccuracyFrame:
    """Render ``camera`` with the scene's current selection (no update) at ``samples`` stratified
    samples a pixel, jittered and alpha-tested with ``seed`` (:func:`stratified_offsets`);
    ``record_hits``: also list the samples that hit an instance (:func:`sample_rays` re-creates them)."""
    if type(samples) is not int or samples < 1:
        raise ValueError(f"samples must be an integer >= 1, not {samples!r}")
    threads = threads or scene.threads
    arr = scene.arrangement_snapshot()
    sun = sun_direction(scene.up)
    w, h = camera.width, camera.height
    image = np.empty((h * w, 3), np.float32)
    image[:] = SKY_COLOR
    coverage = np.zeros(h * w, np.float32)
    depth = np.full(h * w, np.inf, np.float32)
    # Instance ids are numbered across groups in order: group g holds [starts[g], starts[g + 1]).
    starts = np.cumsum([0] + [g.n for g in scene.groups])
    n_groups = len(scene.groups)
    group_cov = np.zeros((n_groups, h * w), np.float32)
    rays = [0]
    recorded = []

    def consume(px, s, hits):
        colours = shade(hits, sun=sun, ambient=ambient, lod_colors=False)
        image[px] = colours.reshape(-1, s, 3).mean(axis=1)
        inst = (hits.instance >= 0).reshape(-1, s)
        coverage[px] = inst.mean(axis=1)
        if n_groups:
            gi = np.searchsorted(starts, hits.instance.reshape(-1, s), side="right") - 1  # -1: none
            for g in range(n_groups):
                group_cov[g, px] = (gi == g).mean(axis=1)
        dist = np.where(inst, hits.distance.reshape(-1, s), 0.0).sum(axis=1)
        n = inst.sum(axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            depth[px] = np.where(n > 0, dist / np.maximum(n, 1), np.inf)
        rays[0] += px.size * s
        if record_hits:
            r, k = np.nonzero(inst)
            recorded.append(np.column_stack([px[r], k]).astype(np.int64))

    trace_camera(arr, camera, offsets=Stratified(samples, seed),
                 seeds=sample_seeds(samples, seed), threads=threads, consume=consume)
    hit_samples = None
    if record_hits:
        hit_samples = np.concatenate(recorded) if recorded else np.zeros((0, 2), np.int64)
        hit_samples = hit_samples[np.lexsort((hit_samples[:, 1], hit_samples[:, 0]))]
    return AccuracyFrame(coverage.reshape(h, w), to_srgb8(image.reshape(h, w, 3)), depth.reshape(h, w),
                         int(rays[0]), hit_samples, group_cov.reshape(n_groups, h, w))


def sample_rays(camera: Camera, pixel_samples: np.ndarray, samples: int, seed: int = 0
                ) -> tuple[np.ndarray, np.ndarray]:
    """The rays of (pixel, sample) pairs ``pixel_samples`` (K, 2) of :func:`accuracy_frame` with
    ``samples`` and ``seed``: (origins, directions) (K, 3) float64 world."""
    ps = np.asarray(pixel_samples, dtype=np.int64).reshape(-1, 2)
    if ps.shape[0] == 0:
        return np.zeros((0, 3)), np.zeros((0, 3))
    px, inv = np.unique(ps[:, 0], return_inverse=True)
    off = stratified_offsets(px, samples, seed)[inv, ps[:, 1]]
    return camera.rays(off[:, None, :], ps[:, 0])


def with_paired_bias(metrics: dict, paired: dict, reference: dict) -> dict:
    """``metrics`` (of a setting rendered with another seed than the reference) with its frame's and
    groups' ``coverage_bias`` measured instead on ``paired``: the setting rendered with the
    reference's own seed, so the same rays and alpha draws (common random numbers).  The bias is a
    difference of two totals; from independent seeds it carries both frames' sampling noise (several
    points where instances cover a few dozen pixels), from the same rays only what the setting changes.
    The error keeps the independent seed, to compare with the noise floor."""
    paired_m = accuracy_metrics(paired, reference)
    out = dict(metrics, coverage_bias=paired_m["coverage_bias"])
    if metrics.get("groups") is not None and paired_m.get("groups") is not None:
        out["groups"] = [dict(g, coverage_bias=p["coverage_bias"]) for g, p in zip(metrics["groups"], paired_m["groups"])]
    return out


def accuracy_metrics(frames: dict, reference: dict) -> dict:
    """Metrics of stacked accuracy frames against the reference's: both dicts hold ``coverage``
    (F, H, W), ``image`` (F, H, W, 3) uint8 or None, ``depth`` (F, H, W), and optionally
    ``group_coverage`` (F, G, H, W): then ``groups`` lists each group's ``coverage_error`` and
    ``coverage_bias`` (its own coverage against its own in the reference; None where the reference
    shows none of it)."""
    out = {"coverage_error": coverage_error(frames["coverage"], reference["coverage"]),
           "coverage_bias": coverage_bias(frames["coverage"], reference["coverage"])}
    gc, gr = frames.get("group_coverage"), reference.get("group_coverage")
    if gc is not None and gr is not None:
        groups = []
        for g in range(gr.shape[1]):
            seen = float(gr[:, g].sum()) > 0
            groups.append({"coverage_error": coverage_error(gc[:, g], gr[:, g]) if seen else None,
                           "coverage_bias": coverage_bias(gc[:, g], gr[:, g]) if seen else None,
                           "reference_coverage_px": float(gr[:, g].sum()) / gr.shape[0]})
        out["groups"] = groups
    if frames.get("image") is not None and reference.get("image") is not None:
        out["psnr_db"] = psnr_db(frames["image"].astype(np.float64) / 255.0,
                                 reference["image"].astype(np.float64) / 255.0)
    else:
        out["psnr_db"] = None
    med, p95 = depth_error(frames["depth"], reference["depth"])
    out["depth_error"], out["depth_error_p95"] = med, p95
    return out


# ----------------------------------------------------------------------------------------------
# The camera path
# ----------------------------------------------------------------------------------------------

def camera_path(camera: Camera, *, frames: int = 8, step: float, yaw_step_deg: float = 0.5,
                up: str = "+Z", ground=None) -> list[Camera]:
    """A short fly-through derived from ``camera``: a forward dolly with a slight yaw.

    Frame ``k`` (0 = ``camera`` itself) has turned ``k * yaw_step_deg`` degrees about the world up
    axis (counter-clockwise seen from above) and moved ``step`` world units per frame along the
    horizontal part of the direction it faced during each step (along ``forward`` itself for a camera
    looking straight up or down).  With ``ground`` (a function of (N, 3) world points returning their
    ground height (N,), NaN where unknown, e.g. a terrain's), the camera keeps its initial height
    above the ground, as a user flying over terrain would; else it keeps its height.

    Returns ``frames`` cameras (same lens and resolution).
    """
    if type(frames) is not int or frames < 1:
        raise ValueError(f"frames must be an integer >= 1, not {frames!r}")
    if not (math.isfinite(step) and step >= 0):
        raise ValueError(f"step must be a finite number >= 0, not {step!r}")
    w = up_vector(up)
    p = camera.position.copy()
    clearance = None
    if ground is not None:
        g0 = float(np.asarray(ground(p[None]))[0])
        clearance = float(p @ w) - g0 if math.isfinite(g0) else None
    out = [camera]
    for k in range(1, frames):
        turn = yaw_matrices(np.array([math.radians(yaw_step_deg * k)]), w)[0]
        fwd = turn @ camera.forward
        cam_up = turn @ camera.up
        horiz = fwd - w * float(fwd @ w)
        n = float(np.linalg.norm(horiz))
        move = horiz / n if n > 1e-6 else fwd
        p = p + step * move
        if clearance is not None:
            g = float(np.asarray(ground(p[None]))[0])
            if math.isfinite(g):
                p = p + w * (g + clearance - float(p @ w))
        out.append(dataclasses.replace(camera, position=p.copy(), forward=fwd, up=cam_up))
    return out


def default_step(scene) -> float:
    """World units a frame of the default path moves: 1/400 of the horizontal diagonal of the
    instances' positions (the demo scene's 4 km field: ~14 m a frame), at least 1e-9."""
    pts = np.concatenate([g.positions for g in scene.groups]) if scene.groups else np.zeros((1, 3))
    h1, h2 = horizontal_axes(scene.up)
    a, b = pts @ h1, pts @ h2
    diag = math.hypot(float(a.max() - a.min()), float(b.max() - b.min()))
    if diag == 0.0:
        diag = 2.0 * max((g.pack.radius * float(np.max(g.scale)) for g in scene.groups), default=1.0)
    return max(diag / 400.0, 1e-9)


def ground_of(scene):
    """The ground-height function of ``scene``'s terrain for :func:`camera_path`, or None."""
    t = scene.terrain
    if t is None:
        return None
    return lambda pts: t.height_at(pts @ t.h1, pts @ t.h2)


# ----------------------------------------------------------------------------------------------
# One setting, measured
# ----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Setting:
    """One point of the trade-off: ``error_px`` 0 means LOD0 everywhere (``mode="full"``: the
    reference; ``imposter_px`` is then ignored and reported as 0)."""

    error_px: float
    imposter_px: float
    hysteresis: float

    def __post_init__(self):
        if not (math.isfinite(self.error_px) and self.error_px >= 0):
            raise ValueError(f"error_px must be a finite number >= 0, not {self.error_px!r}")
        if not (math.isfinite(self.imposter_px) and self.imposter_px >= 0):
            raise ValueError(f"imposter_px must be a finite number >= 0, not {self.imposter_px!r}")

    @property
    def is_reference(self) -> bool:
        return self.error_px == 0

    def lod(self, base: LodSettings) -> LodSettings:
        """The scene file's rules ``base`` with this setting's knobs (error mode, or full)."""
        if self.is_reference:
            return dataclasses.replace(base, mode="full", hysteresis=self.hysteresis)
        return dataclasses.replace(base, mode="error", error_px=float(self.error_px),
                                   imposter_px=float(self.imposter_px), hysteresis=self.hysteresis)


def _rss_bytes() -> int:
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except OSError:  # pragma: no cover (not Linux)
        return 0


def _peak_rss_bytes() -> int:
    try:
        import resource  # noqa: PLC0415 (POSIX only)
    except ImportError:  # pragma: no cover
        return 0
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def _median_time(fn, repeat: int) -> float:
    ts = []
    for _ in range(max(1, repeat)):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def measure_setting(scene_file, setting: Setting, path: list, *, samples: int = MIN_SAMPLES,
                    accuracy_frames=(0,), seeds=(1,), threads: int | None = None,
                    arrangement: str | None = None, hit_samples: np.ndarray | None = None,
                    hit_seed: int = 0, repeat: int = 3, isolated: bool = True) -> dict:
    """Measure ``setting`` on ``scene_file`` along ``path`` (cameras); meant to run in a fresh
    process (``isolated``) so that load times and the peak resident size are this setting's alone.

    1. **Timing pass** (a freshly loaded scene): ``first_frame_s`` = load the scene file, select,
       build and trace ``path[0]``'s primary rays (1 per pixel; distance and instance only, as the
       peers); then for every further frame ``update`` (select + rebuild) and trace, timed apart.
       ``memory_bytes``: the process's peak resident size above its size before loading, read here
       (None unless ``isolated``).
    2. **Accuracy pass** (another fresh scene, walked along the same path so that hysteresis sees
       the same history): at each frame of ``accuracy_frames`` an :func:`accuracy_frame` per seed.
    3. **Rays that hit instances**: ``hit_samples`` ((K, 2) int64 (pixel, sample) pairs of the last
       accuracy frame's samples, seed ``hit_seed``; the reference's, so every setting traces the same
       rays; default: this setting's own for its first seed) are traced alone with
       :meth:`~instlod.runtime.scene.Scene.trace` against the timing pass's scene, still at the last
       frame (``hit_trace_s``, median of ``repeat``).

    Returns a dict of figures (see ``docs/tradeoff.md``) plus ``accuracy``: {seed: {"coverage",
    "image", "depth"}} stacked over the accuracy frames, and ``hit_samples_own``: the instance hits
    (pixel, sample) of the first seed at the last accuracy frame.
    """
    from instlod.runtime.scenefile import load_scene_file  # noqa: PLC0415

    if type(samples) is not int or samples < MIN_SAMPLES:
        raise ValueError(f"samples must be an integer >= {MIN_SAMPLES}, not {samples!r}")
    rss0 = _rss_bytes()
    t0 = time.perf_counter()
    sf = load_scene_file(scene_file, arrangement=arrangement, threads=threads)
    t_load = time.perf_counter() - t0
    scene = sf.scene
    threads = threads or scene.threads
    lod = setting.lod(sf.lod)
    cam0 = path[0]
    upd0 = scene.update(cam0, lod)
    arr = scene.arrangement_snapshot()
    trace_camera(arr, cam0, threads=threads, attributes=False)
    first_frame_s = time.perf_counter() - t0
    st0 = scene.stats()
    first = {"first_frame_s": first_frame_s, "load_s": t_load, "first_update_s": upd0["update_s"],
             "first_build_s": upd0["build_s"], "first_trace_s": first_frame_s - t_load - upd0["update_s"]
             - upd0["build_s"]}
    upd_s, trace_s, build_s, changed, scene_bytes = [], [], [], [], [st0["scene_bytes"]]
    for cam in path[1:]:
        t = time.perf_counter()
        u = scene.update(cam, lod)
        t1 = time.perf_counter()
        arr = scene.arrangement_snapshot()
        trace_camera(arr, cam, threads=threads, attributes=False)
        t2 = time.perf_counter()
        upd_s.append(t1 - t)
        build_s.append(u["build_s"])
        trace_s.append(t2 - t1)
        changed.append(int(u.get("changed_instances", 0)))
        scene_bytes.append(scene.stats()["scene_bytes"])
    if not trace_s:  # a one-frame path: time the first frame's trace again
        t = time.perf_counter()
        trace_camera(arr, cam0, threads=threads, attributes=False)
        trace_s.append(time.perf_counter() - t)
        upd_s.append(0.0)
        build_s.append(0.0)
    st = scene.stats()
    memory = _peak_rss_bytes() - rss0 if isolated else None
    rays = cam0.width * cam0.height
    out = {
        "error_px": float(setting.error_px), "imposter_px": 0.0 if setting.is_reference else float(setting.imposter_px),
        "hysteresis": float(setting.hysteresis), "reference": setting.is_reference, "floor": False,
        "arrangement": st["arrangement"], "instances": st["instances"],
        "instances_per_level": st0["instances_per_level"], "instances_per_level_last": st["instances_per_level"],
        "triangles": int(st0["instanced_triangles"]), "embree_triangles": int(st0["triangles"]),
        "terrain_triangles": int(st0["triangles_terrain"]),
        "scene_bytes": int(max(scene_bytes)), "memory_bytes": memory,
        **first,
        "frame_s": float(np.mean(np.add(upd_s, trace_s))), "update_s": float(np.mean(upd_s)),
        "build_s": float(np.mean(build_s)), "trace_s": float(np.mean(trace_s)),
        "rays": rays, "rays_per_s": rays / float(np.mean(trace_s)),
        "changed_per_frame": float(np.mean(changed)) if changed else 0.0,
        "frames": len(path), "threads": threads,
    }
    # Accuracy pass.
    sf2 = load_scene_file(scene_file, arrangement=arrangement, threads=threads)
    acc = {s: {"coverage": [], "image": [], "depth": [], "group_coverage": []} for s in seeds}
    want = sorted(set(int(i) for i in accuracy_frames))
    own_hits = np.zeros((0, 2), np.int64)
    for k, cam in enumerate(path):
        sf2.scene.update(cam, lod)
        if k not in want:
            continue
        for j, s in enumerate(seeds):
            fr = accuracy_frame(sf2.scene, cam, samples=samples, seed=int(s), threads=threads,
                                record_hits=(k == want[-1] and j == 0))
            acc[s]["coverage"].append(fr.coverage)
            acc[s]["image"].append(fr.image)
            acc[s]["depth"].append(fr.depth)
            acc[s]["group_coverage"].append(fr.group_coverage)
            if fr.hit_samples is not None:
                own_hits = fr.hit_samples
    out["accuracy"] = {s: {key: np.stack(v) for key, v in a.items()} for s, a in acc.items()}
    out["hit_samples_own"] = own_hits
    out["samples"] = samples
    # The rays that hit instances (the reference's, else this setting's own), traced alone against
    # the timing pass's scene (still at the last frame's selection).
    if hit_samples is None:
        hit_samples, hit_seed = own_hits, int(seeds[0])
    cam_hit = path[want[-1]]
    o, d = sample_rays(cam_hit, hit_samples, samples, hit_seed)
    out["hit_rays"] = int(o.shape[0])
    out["hit_trace_s"] = None
    if o.shape[0]:
        out["hit_trace_s"] = _median_time(lambda: scene.trace(o, d, threads=threads, attributes=False), repeat)
    return out
