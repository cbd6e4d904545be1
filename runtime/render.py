"""Render a camera view of a scene: Lambert plus ambient over base colour, or LOD debug colours.

Images are (H, W, 3) float32 linear RGB (row 0 the top); :func:`to_srgb8` encodes them for files.
AOVs (arbitrary output variables), per pixel: ``coverage`` (H, W) float32 the fraction of the
pixel's samples that hit an instance (terrain hits do not count); ``instance`` (H, W) int64 the
instance hit by the pixel's centre sample (-1 for none); ``depth`` (H, W) float32 that sample's hit
distance (world units, inf for none; terrain counts); ``level`` (H, W) int16 its level (-1 none).

Samples: ``samples = N`` shoots N stratified samples per pixel: the pixel is cut into
``gx = ceil(sqrt N)`` columns and ``ceil(N / gx)`` rows, sample k takes cell ``(k % gx, k // gx)``,
jittered by a deterministic hash of (pixel, k).  With N = 1 the one sample is the pixel centre; with
N > 1 one extra ray through the centre gives the instance, depth and level AOVs.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from instlod.runtime.sampling import Stratified, sample_offsets  # noqa: F401 (sample_offsets: re-exported)
from instlod.runtime.lod import horizontal_axes, up_vector
from instlod.runtime.trace import trace_camera

#: Debug colours (linear RGB) of LOD0, LOD1, ... (cycled) and of the imposter.
LOD_COLORS = np.array([[0.10, 0.75, 0.15], [0.95, 0.85, 0.10], [1.00, 0.45, 0.05], [0.85, 0.10, 0.10],
                       [0.70, 0.20, 0.80], [0.10, 0.80, 0.80]], dtype=np.float32)
IMPOSTER_COLOR = np.array([0.15, 0.35, 1.00], dtype=np.float32)
TERRAIN_DEBUG_COLOR = np.array([0.35, 0.35, 0.35], dtype=np.float32)
SKY_COLOR = (0.62, 0.74, 0.90)


@dataclass
class RenderResult:
    """A rendered frame (see the module docstring for the arrays) and its figures.

    ``stats``: the scene's :meth:`~instlod.runtime.scene.Scene.stats` plus ``update_s`` (level
    selection), ``build_s`` (embree building), ``trace_s`` (tracing and shading), ``rays``.
    """

    image: np.ndarray
    coverage: np.ndarray
    instance: np.ndarray
    depth: np.ndarray
    level: np.ndarray
    stats: dict = field(default_factory=dict)
    lod_image: np.ndarray | None = None

    def __repr__(self) -> str:
        """A short summary (``print(frame)``), never the arrays."""
        h, w = self.image.shape[:2]
        s = self.stats
        parts = [f"{w}x{h}"]
        if "instances" in s:
            parts.append(f"{s['instances']} instances")
        per = s.get("instances_per_level")
        if per:
            parts.append("levels " + "/".join(str(c) for c in per[:-1]) + f" + {per[-1]} imposters")
        parts.append(f"coverage {float(self.coverage.mean()):.1%}")
        if "triangles" in s:
            parts.append(f"{s['triangles']:,} triangles")
        times = [f"{k[:-2]} {s[k] * 1e3:.1f} ms" for k in ("update_s", "build_s", "trace_s") if k in s]
        if times:
            parts.append(", ".join(times))
        return "RenderResult(" + "; ".join(parts) + ")"


def sun_direction(up: str, elevation_deg: float = 50.0, azimuth_deg: float = 225.0) -> np.ndarray:
    """(3,) float64 unit world direction toward the sun, ``azimuth`` measured from h1 toward h2."""
    h1, h2 = horizontal_axes(up)
    e, a = math.radians(elevation_deg), math.radians(azimuth_deg)
    return math.cos(e) * (math.cos(a) * h1 + math.sin(a) * h2) + math.sin(e) * up_vector(up)


def shade(hits, *, sun: np.ndarray, ambient: float, lod_colors: bool,
          imposter_level: np.ndarray | None = None) -> np.ndarray:
    """(n, 3) float32 linear colours of :class:`~instlod.runtime.trace.Hits` (sky where nothing was
    hit).  ``imposter_level`` (n,): the imposter level of each hit's group (for LOD colours)."""
    n = hits.distance.shape[0]
    out = np.empty((n, 3), np.float32)
    out[:] = SKY_COLOR
    hit = np.flatnonzero(hits.hit)
    if hit.size == 0:
        return out
    lam = np.maximum(hits.normal_shading[hit] @ sun.astype(np.float32), 0.0)
    light = (ambient + (1.0 - ambient) * lam)[:, None]
    if lod_colors:
        lv = hits.level[hit]
        grp = hits.group[hit]
        base = np.empty((hit.size, 3), np.float32)
        base[:] = TERRAIN_DEBUG_COLOR
        inst = grp >= 0
        base[inst] = LOD_COLORS[np.maximum(lv[inst], 0) % len(LOD_COLORS)]
        if imposter_level is not None:
            is_imp = inst & (lv == imposter_level[hit])
            base[is_imp] = IMPOSTER_COLOR
    else:
        base = hits.base_color[hit, :3]
    out[hit] = base * light
    return out


def to_srgb8(linear: np.ndarray) -> np.ndarray:
    """(..., 3) linear float -> uint8 sRGB."""
    c = np.clip(np.asarray(linear, dtype=np.float32), 0.0, 1.0)
    s = np.where(c <= 0.0031308, 12.92 * c, 1.055 * np.power(c, 1.0 / 2.4) - 0.055)
    return np.round(s * 255.0).astype(np.uint8)


def render(scene, camera, *, lod=None, lod_colors: bool = False, samples: int = 1, ambient: float = 0.3,
           sun=None, update: bool = True, also_lod_colors: bool = False, threads: int | None = None
           ) -> RenderResult:
    """Render ``camera``'s view of ``scene``.

    Parameters
    ----------
    scene : :class:`~instlod.runtime.scene.Scene`.
    camera : :class:`~instlod.runtime.camera.Camera`.
    lod : :class:`~instlod.runtime.lod.LodSettings` for the selection (default: the scene's last, or
        the defaults).
    lod_colors : colour instances by level (LOD0 green, LOD1 yellow, LOD2 orange, LOD3 red, ...,
        imposter blue; terrain grey) instead of their base colour.
    samples : stratified samples per pixel (>= 1).
    ambient : ambient fraction of the lighting in [0, 1].
    sun : (3,) world direction toward the light (default: 50 degrees up).
    update : select levels for this camera first (:meth:`Scene.update`, which skips the work when the
        camera has not moved past its thresholds).
    also_lod_colors : also return the LOD-colour image of the same samples as ``lod_image``.
    threads : tracing threads (default: the scene's).
    """
    if type(samples) is not int or not 1 <= samples <= 1024:
        raise ValueError(f"samples must be an integer in [1, 1024], not {samples!r}")
    if not 0.0 <= ambient <= 1.0:
        raise ValueError(f"ambient must be in [0, 1], not {ambient!r}")
    threads = threads or scene.threads
    upd = scene.update(camera, lod) if update else {"update_s": 0.0, "build_s": 0.0}
    arr = scene.arrangement_snapshot()
    sun = sun_direction(scene.up) if sun is None else np.asarray(sun, dtype=np.float64) / np.linalg.norm(sun)
    w, h = camera.width, camera.height
    t0 = time.perf_counter()
    image = np.empty((h * w, 3), np.float32)
    image[:] = SKY_COLOR
    lod_image = None
    if also_lod_colors:
        lod_image = np.empty((h * w, 3), np.float32)
        lod_image[:] = SKY_COLOR
    coverage = np.zeros(h * w, np.float32)
    instance = np.full(h * w, -1, np.int64)
    depth = np.full(h * w, np.inf, np.float32)
    level = np.full(h * w, -1, np.int16)
    imp_of_group = np.array([g.imposter_level for g in scene.groups] + [-2], dtype=np.int16)
    rays = [0]

    def consume(px, s, hits):
        imp_level = imp_of_group[np.where(hits.group >= 0, hits.group, len(scene.groups))]
        colors = shade(hits, sun=sun, ambient=ambient, lod_colors=lod_colors, imposter_level=imp_level)
        image[px] = colors.reshape(-1, s, 3).mean(axis=1)
        if lod_image is not None:
            lc = shade(hits, sun=sun, ambient=ambient, lod_colors=True, imposter_level=imp_level)
            lod_image[px] = lc.reshape(-1, s, 3).mean(axis=1)
        coverage[px] = (hits.instance >= 0).reshape(-1, s).mean(axis=1)
        if s == 1:
            centre(px, 1, hits)
        rays[0] += px.size * s

    def centre(px, s, hits):
        instance[px] = hits.instance
        depth[px] = hits.distance
        level[px] = hits.level
        if samples > 1:
            rays[0] += px.size

    trace_camera(arr, camera, offsets=Stratified(samples), threads=threads,
                 consume=consume)
    if samples > 1:
        trace_camera(arr, camera, threads=threads, consume=centre)
    image = image.reshape(h, w, 3)
    if lod_image is not None:
        lod_image = lod_image.reshape(h, w, 3)
    trace_s = time.perf_counter() - t0
    stats = scene.stats()
    stats.update({"update_s": upd["update_s"], "build_s": upd["build_s"], "trace_s": trace_s,
                  "rays": int(rays[0]), "reselected": bool(upd.get("reselected", True))})
    return RenderResult(image, coverage.reshape(h, w), instance.reshape(h, w), depth.reshape(h, w),
                        level.reshape(h, w), stats, lod_image)


def write_image(path, pixels: np.ndarray) -> None:
    """Write ``pixels`` (H, W[, C]) uint8 or float32 with OpenImageIO; RGBA is written as straight
    alpha (``oiio:UnassociatedAlpha``), so PNG bytes equal the array's."""
    import OpenImageIO as oiio  # noqa: PLC0415 (optional: only for files)

    px = np.ascontiguousarray(pixels)
    if px.ndim == 2:
        px = px[..., None]  # OIIO reads a 2-D array as one scanline-interleaved channel: wrong strides
    h, w, c = px.shape
    fmt = oiio.UINT8 if px.dtype == np.uint8 else oiio.FLOAT
    spec = oiio.ImageSpec(w, h, c, fmt)
    if c == 4:
        spec.attribute("oiio:UnassociatedAlpha", 1)
    if c == 1 and fmt == oiio.FLOAT:
        spec.channelnames = ("Z",)
    out = oiio.ImageOutput.create(str(path))
    if out is None:
        raise OSError(f"{path}: OpenImageIO cannot write this format ({oiio.geterror()})")
    try:
        if not out.open(str(path), spec):
            raise OSError(f"{path}: cannot open for writing ({out.geterror()})")
        if not out.write_image(px):
            raise OSError(f"{path}: cannot write ({out.geterror()})")
    finally:
        out.close()
