"""Where the samples of a pixel go: stratified, jittered offsets from the deterministic hash.

Images are sampled the same on every run, thread count and machine; the compiled tracer generates the
same offsets itself (``runtime/native/tracer.cpp``, ``get_ray``) when it is handed a :class:`Stratified`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from instlod.runtime.hashes import hash_uniform


def sample_offsets(pixels: np.ndarray, samples: int, seed: int = 0) -> np.ndarray:
    """(P, S, 2) float64 stratified, jittered offsets in [0, 1)^2 for flat pixel indices ``pixels``: the
    pixel cut into ``gx = ceil(sqrt S)`` columns and ``ceil(S / gx)`` rows, sample k in cell
    ``(k % gx, k // gx)`` jittered by ``hash_uniform(pixel, k, 0xA11[, seed])`` (x) and ``0xB22`` (y);
    seed 0 is ``render``'s jitter, other seeds jitter independently in the same cells.  One sample:
    the pixel centre."""
    if samples == 1:
        return np.full((len(pixels), 1, 2), 0.5)
    gx = math.ceil(math.sqrt(samples))
    gy = math.ceil(samples / gx)
    k = np.arange(samples)
    cx, cy = k % gx, k // gx
    p = np.asarray(pixels, dtype=np.int64)[:, None]
    extra = () if seed == 0 else (seed,)
    jx = hash_uniform(p, k[None, :], 0xA11, *extra)
    jy = hash_uniform(p, k[None, :], 0xB22, *extra)
    return np.stack([(cx[None, :] + jx) / gx, (cy[None, :] + jy) / gy], axis=-1)


@dataclass(frozen=True)
class Stratified:
    """The sample pattern :func:`sample_offsets` ``(pixels, samples, seed)`` as an object: callable on a
    batch's pixels (P,) -> (P, S, 2), and readable by the compiled tracer, which then generates the
    same rays itself (:func:`instlod.runtime.trace.trace_camera`)."""

    samples: int
    seed: int = 0

    def __call__(self, pixels: np.ndarray) -> np.ndarray:
        return sample_offsets(pixels, self.samples, self.seed)
