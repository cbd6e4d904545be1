"""Level selection in compiled code for :meth:`Scene.select <instlod.runtime.scene.Scene.select>` on the
compiled tracer (``runtime/native/tracer.cpp``: ``inl_select_levels``; ``docs/runtime.md``)."""
from __future__ import annotations

import numpy as np

from instlod.runtime.native import _check


class GroupSelector:
    """:meth:`Scene.select <instlod.runtime.scene.Scene.select>`'s per-instance work for one group in
    compiled code (``inl_select_levels``): the distance from the group's float32 centres (3, N) to the
    camera, the metric and the comparisons of a :class:`~instlod.runtime.lod.LevelRule`.  Gives the
    levels :func:`~instlod.runtime.lod.select_levels` gives on the same float32 distances, bit for bit
    (``tests/test_native.py``), in ~1/10 of its time (numpy's per-call overhead dominates at the sizes
    of a scene's groups)."""

    def __init__(self, lib, centres: np.ndarray, scale):
        self.lib = lib
        self.centres = np.ascontiguousarray(centres, dtype=np.float32)
        self.n = int(self.centres.shape[1])
        self._c = [self.centres[a].ctypes.data for a in range(3)]
        if np.ndim(scale) == 0:
            self.scalar = True
            self.inv_s = 1.0 / float(scale)
            self.scale32 = None
        else:
            self.scalar = False
            self.scale32 = np.ascontiguousarray(np.asarray(scale, dtype=np.float32))
        self._scale_ptr = None if self.scale32 is None else self.scale32.ctypes.data

    def __call__(self, cam: np.ndarray, orthographic: bool, rule, current: np.ndarray) -> np.ndarray:
        """(N,) int16 levels: ``cam`` (3,) float32 the camera in the centres' frame, ``rule`` a
        :class:`~instlod.runtime.lod.LevelRule`, ``current`` (N,) int16 the levels now (none at or above
        0: no hysteresis)."""
        if self.scalar:
            kind = 2 if orthographic else 0
        else:
            kind = 3 if orthographic else 1
        nb = int(rule.raw.size)
        if cam.dtype != np.float32 or not cam.flags.c_contiguous:
            cam = np.ascontiguousarray(cam, dtype=np.float32)
        if current.dtype != np.int16 or not current.flags.c_contiguous:
            current = np.ascontiguousarray(current, dtype=np.int16)
        if current.shape != (self.n,) or cam.shape != (3,):
            raise ValueError(f"current levels must be ({self.n},) and the camera (3,)")
        out = np.empty(self.n, np.int16)
        b = rule.table.ctypes.data  # raw, lo, hi (nb each), then the imposter's three thresholds
        st = self.lib.inl_select_levels(
            self.n, self._c[0], self._c[1], self._c[2], cam.ctypes.data, kind,
            self.inv_s if self.scalar else 0.0, self._scale_ptr, self.inv_s if self.scalar else 0.0,
            int(rule.on_distance), nb, b, b + 8 * nb, b + 16 * nb, current.ctypes.data, rule.n_levels,
            int(rule.imposter is not None), b + 24 * nb, out.ctypes.data)
        _check(self.lib, st, "selecting levels")
        return out
