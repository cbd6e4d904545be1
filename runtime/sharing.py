"""What the compiled tracer's callers share between Python threads: a readers-writer lock (traces share a
scene, changes to it are exclusive) and a pool of output arrays handed out again once nobody holds
them (moved out of ``runtime/native.py``)."""
from __future__ import annotations

import sys
import threading

import numpy as np


class RWLock:
    """Many readers or one writer: traces share a scene (``read()``), changes to it are exclusive
    (``write()``); both are context managers."""

    def __init__(self):
        self._cond = threading.Condition()
        self._readers = 0
        self._writer = False

    def read(self):
        lock = self

        class _R:
            def __enter__(self_):
                with lock._cond:
                    while lock._writer:
                        lock._cond.wait()
                    lock._readers += 1

            def __exit__(self_, *exc):
                with lock._cond:
                    lock._readers -= 1
                    lock._cond.notify_all()
        return _R()

    def write(self):
        lock = self

        class _W:
            def __enter__(self_):
                with lock._cond:
                    while lock._writer or lock._readers:
                        lock._cond.wait()
                    lock._writer = True

            def __exit__(self_, *exc):
                with lock._cond:
                    lock._writer = False
                    lock._cond.notify_all()
        return _W()


class BufferPool:
    """Arrays handed out again once their last user dropped them (``sys.getrefcount``: only the pool
    and the call hold one).  Thread-safe: an array taken is held by its taker, so never handed twice."""

    def __init__(self):
        self._lock = threading.Lock()
        self._arrays: dict[str, np.ndarray] = {}

    def take(self, name: str, shape: tuple, dtype) -> np.ndarray:
        with self._lock:
            a = self._arrays.get(name)
            # 3 = the dict, ``a`` and getrefcount's argument: nobody else holds it (nor a view of it).
            if a is not None and a.shape == shape and a.dtype == dtype and sys.getrefcount(a) <= 3:
                return a
            a = np.empty(shape, dtype)
            self._arrays[name] = a
            return a
