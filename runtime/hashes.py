"""Deterministic uniform numbers from integer keys: the one source of "randomness" in the runtime.

Sample jitter (:func:`instlod.runtime.render.sample_offsets`) and the stochastic alpha test
(:func:`instlod.runtime.materials.accept`) draw from :func:`hash_uniform`, so a frame is the same on
every run, thread count and machine.  The compiled tracer computes the same function bit for bit
(``runtime/native/tracer.cpp``, ``hash_uniform``).
"""
from __future__ import annotations

import numpy as np


def hash_uniform(*keys: np.ndarray) -> np.ndarray:
    """Deterministic uniform numbers in [0, 1) from integer keys (broadcast together): a 64-bit
    mix (splitmix64 finaliser) of the combined keys.  Returns float64."""
    with np.errstate(over="ignore"):
        h = np.uint64(0x9E3779B97F4A7C15)
        for k in keys:
            h = (h ^ np.asarray(k).astype(np.uint64)) * np.uint64(0xBF58476D1CE4E5B9)
            h = h ^ (h >> np.uint64(31))
        h = h ^ (h >> np.uint64(30))
        h = h * np.uint64(0xBF58476D1CE4E5B9)
        h = h ^ (h >> np.uint64(27))
        h = h * np.uint64(0x94D049BB133111EB)
        h = h ^ (h >> np.uint64(31))
    return (h >> np.uint64(11)).astype(np.float64) * (1.0 / (1 << 53))
