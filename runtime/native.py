"""The compiled tracer (``runtime/native/tracer.cpp``), loaded with ctypes, and the arrangement that uses it.

The library is built by ``pip install`` / ``make setup`` (``setup.py``: a C++17 shared object with no
Python API and no Embree at build time) and opens, at run time, the libembree4 that the embreex wheel
ships (``embreex.libs/libembree4-*.so.4``).  Where either is missing, :func:`available` says why, and
:class:`~instlod.runtime.scene.Scene` falls back to the embreex arrangement (it says so once).
``INSTLOD_NATIVE=0`` turns the compiled tracer off.

The arrangement (``docs/runtime.md``): one Embree instance array per instance group, pointing at its
pack's proxy (a user geometry bounding every level and card of the pack); the proxy's callback traces
the instance's current level (an Embree scene per (pack, level), built the first time an instance uses
it and released when none does) or the imposter card facing the ray.  Changing levels writes one int16
per instance and rebuilds nothing; only a level used for the first time costs a build.
"""
from __future__ import annotations

import ctypes
import glob
import math
import os
import sys
import threading
import time
from importlib import machinery
from pathlib import Path

import numpy as np

from instlod.runtime.errors import InstlodError
from instlod.runtime.hits import RawHits
from instlod.runtime.lod import traceable_box
from instlod.runtime.materials import ALPHA_CODES, pack_look
from instlod.runtime.sharing import BufferPool, RWLock

#: Where ``setup.py`` puts the compiled library: ``instlod/runtime/_native<EXT_SUFFIX>``.
_LIB_STEM = "_native"
#: Relief imposters (docs/imposters.md): a texel's slab reaches down to a deeper 4-neighbour at most
#: this many texels away (a step larger than that is a gap: a strut in front of another) ...
RELIEF_JOIN_TEXELS = 2.0
#: ... and this many between two opaque texels (a solid surface seen at a grazing angle).
RELIEF_JOIN_OPAQUE_TEXELS = 8.0
_F32_EPS = 2.0 ** -23
#: The C ABI of runtime/native/tracer.cpp this module calls (``inl_abi_version``).
ABI_VERSION = 5
#: Transform rows checked for finiteness at a time (a small temporary at any scene size).
FINITE_BLOCK = 1 << 16


class NativeError(InstlodError, RuntimeError):
    """The compiled tracer or Embree refused an operation (the message is Embree's, when it has one)."""


# ----------------------------------------------------------------------------------------------
# Loading
# ----------------------------------------------------------------------------------------------

_load_lock = threading.Lock()
_state: dict = {}
_lib_state: list = []  # [(library or None, reason or None)] once opened


def _library_path() -> Path | None:
    here = Path(__file__).resolve().parent
    for suffix in machinery.EXTENSION_SUFFIXES:
        p = here / (_LIB_STEM + suffix)
        if p.is_file():
            return p
    return None


def embree_library_path() -> Path | None:
    """The libembree4 the embreex wheel bundles (``embreex.libs/libembree4*.so*``), or None."""
    try:
        import embreex  # noqa: PLC0415
    except ImportError:
        return None
    libs = Path(embreex.__file__).resolve().parent.parent / "embreex.libs"
    found = sorted(glob.glob(str(libs / "libembree4*.so*")))
    return Path(found[0]) if found else None


def _declare(lib) -> None:
    c = ctypes
    P, D, F, I16, I32, I64, U8, U16, U32, U64 = (c.c_void_p, c.POINTER(c.c_double), c.POINTER(c.c_float),
                                                  c.POINTER(c.c_int16), c.POINTER(c.c_int32),
                                                  c.POINTER(c.c_int64), c.POINTER(c.c_uint8),
                                                  c.POINTER(c.c_uint16), c.POINTER(c.c_uint32),
                                                  c.POINTER(c.c_uint64))
    sigs = {
        "inl_last_error": (c.c_char_p, []),
        "inl_abi_version": (c.c_int, []),
        "inl_device_new": (P, [c.c_char_p, c.c_char_p]),
        "inl_device_version": (c.c_long, [P]),
        "inl_device_packet": (c.c_int, [P]),
        "inl_scene_new": (P, [P, D, D, D]),
        "inl_scene_free": (None, [P]),
        "inl_pack_new": (c.c_int, [P, c.c_int, c.c_int, c.POINTER(c.c_int), F, F, c.POINTER(c.c_int), c.c_int,
                                   c.POINTER(c.c_int), c.POINTER(c.c_int), c.POINTER(U8), F, F]),
        "inl_pack_imposter": (c.c_int, [P, c.c_int, c.c_int, c.c_int, F, F, F, F, c.c_float, U8, F, c.c_float,
                                        c.c_float, c.c_int, F, F, F]),
        "inl_level_build": (c.c_int, [P, c.c_int, c.c_int, F, c.c_size_t, U32, c.c_size_t, F, U16]),
        "inl_level_release": (c.c_int, [P, c.c_int, c.c_int]),
        "inl_group_new": (c.c_int, [P, c.c_int, c.c_size_t, F, c.c_int64]),
        "inl_group_set_levels": (c.c_int, [P, c.c_int, I16, c.c_int, c.POINTER(c.c_int)]),
        "inl_terrain": (c.c_int, [P, F, c.c_size_t, U32, c.c_size_t]),
        "inl_commit": (c.c_int, [P]),
        "inl_trace": (c.c_int, [P, c.c_size_t, D, D, D, U64, c.c_int, c.c_int, I64, D, I32, I64, I16, I64, F, F,
                                F, I16, U8]),
        "inl_occluded": (c.c_int, [P, c.c_size_t, D, D, D, U64, c.c_int, c.c_int, I64, U8]),
        "inl_trace_camera": (c.c_int, [P, D, c.c_int, c.c_int, c.c_int, c.c_size_t, I64, c.c_int, c.c_int,
                                       c.c_uint64, U64, c.c_double, c.c_int, U64, D, D, D, I32, I64, I16, I64,
                                       F, F, F, I16, U8]),
        "inl_scene_bytes": (c.c_long, [P, c.POINTER(c.c_long), c.POINTER(c.c_long)]),
        "inl_selftest_embree_error": (c.c_int, [P]),
        "inl_select_levels": (c.c_int, [c.c_size_t, P, P, P, P, c.c_int, c.c_float, P, c.c_double, c.c_int,
                                        c.c_int, P, P, P, P, c.c_int, c.c_int, P, P]),
        "inl_decode_quantized": (c.c_int, [P, P, c.c_size_t, c.c_size_t, c.c_size_t, c.c_int, c.c_int, c.c_int,
                                           P, P, c.POINTER(c.c_int)]),
    }
    for name, (res, args) in sigs.items():
        fn = getattr(lib, name)
        fn.restype = res
        fn.argtypes = args


def _open_library() -> tuple:
    """(library, None) or (None, why not): the compiled library opened and its ABI checked, once per
    process (thread-safe; no Embree device: the pack reader's decoder needs none)."""
    with _load_lock:
        if not _lib_state:
            _lib_state.append(_open_library_unlocked())
        return _lib_state[0]


def _open_library_unlocked() -> tuple:
    if os.environ.get("INSTLOD_NATIVE", "1").strip().lower() in ("0", "no", "off", "false"):
        return None, "INSTLOD_NATIVE=0"
    lib_path = _library_path()
    if lib_path is None:
        return None, "the compiled tracer is not built (pip install . or make setup builds it)"
    try:
        lib = ctypes.CDLL(str(lib_path))
        if lib.inl_abi_version() != ABI_VERSION:  # a library built from other sources (rebuild it)
            return None, (f"{lib_path.name} is ABI {lib.inl_abi_version()}, this runtime needs {ABI_VERSION} "
                          f"(pip install . or make setup rebuilds it)")
        _declare(lib)
    except (OSError, AttributeError) as err:
        return None, f"cannot load {lib_path.name}: {err}"
    return lib, None


def _load() -> dict:
    """{"lib", "device", "reason", "embree"}: loaded once per process (thread-safe)."""
    lib, reason = _open_library()
    with _load_lock:
        if _state:
            return _state
        _state.update(lib=None, device=None, reason=reason, embree=None)
        if lib is None:
            return _state
        emb = embree_library_path()
        if emb is None:
            _state["reason"] = "no libembree4 found beside embreex (embreex.libs/libembree4*.so*)"
            return _state
        threads = os.environ.get("INSTLOD_BUILD_THREADS")
        config = f"threads={int(threads)}" if threads else ""
        dev = lib.inl_device_new(str(emb).encode(), config.encode())
        if not dev:
            _state["reason"] = f"Embree at {emb}: {_one_line(lib.inl_last_error().decode(errors='replace'))}"
            return _state
        _state.update(lib=lib, device=dev, embree=str(emb), version=int(lib.inl_device_version(dev)))
        return _state


#: Words of a line of the compiled library's ABI self-test report that say a check failed.
_REPORT_FAILS = ("MISMATCH", "FAIL", "OVERWRITTEN", "errors:", "untouched: NO", "untouched: no")


def _one_line(message: str) -> str:
    """``message`` as one line: a multi-line report (the ABI self-test's: a heading, then one line a
    check) becomes its heading and the lines of the checks that failed (all its lines if none says so)."""
    lines = [line.strip() for line in message.splitlines() if line.strip()]
    if len(lines) <= 1:
        return lines[0] if lines else message
    failed = [line for line in lines[1:] if any(w in line for w in _REPORT_FAILS)] or lines[1:]
    return lines[0].rstrip(":") + ": " + "; ".join(failed)


def quantized_decoder():
    """The compiled library's ``inl_decode_quantized`` (see ``runtime/native/tracer.cpp``), or None
    where the library is not built, is disabled (``INSTLOD_NATIVE=0``) or is of another ABI: the pack
    reader (:func:`instlod.runtime.codec.decode`) then dequantizes with numpy, to the same floats."""
    lib, _ = _open_library()
    return None if lib is None else lib.inl_decode_quantized


def available() -> tuple[bool, str | None]:
    """(True, None) if the compiled tracer can be used here, else (False, why not)."""
    st = _load()
    return st["lib"] is not None, st["reason"]


def packet_width() -> int:
    """Rays an Embree packet holds in the compiled tracer: the widest Embree traces natively on this CPU
    (16 with AVX-512, 8 with AVX2, 4 with SSE only), or ``INSTLOD_PACKET`` (4, 8 or 16) where set when
    the library is first loaded.  Hits do not depend on it; speed does (Embree emulates a width the CPU
    lacks, several times slower)."""
    lib, dev = _lib()
    return int(lib.inl_device_packet(dev))


def _lib():
    st = _load()
    if st["lib"] is None:
        raise NativeError(f"the compiled tracer is not available: {st['reason']}")
    return st["lib"], st["device"]


def selftest_embree_error() -> None:
    """Provoke an Embree error in compiled code; raises the :class:`NativeError` carrying Embree's message."""
    lib, dev = _lib()
    _check(lib, lib.inl_selftest_embree_error(dev), "the compiled tracer")


def _ptr(a: np.ndarray, ctype):
    return a.ctypes.data_as(ctypes.POINTER(ctype))


def _fptr(a: np.ndarray, wanted: bool):
    return _ptr(a, ctypes.c_float) if wanted else None


def _dptr(a: np.ndarray | None):
    return None if a is None else _ptr(a, ctypes.c_double)


def _raise_bad(status: int, bad) -> None:
    if status == 2:
        raise ValueError(f"ray origins, directions and t_max must be finite (ray {bad.value} is not): nothing traced")


def _check(lib, status: int, what: str) -> None:
    if status != 0:
        raise NativeError(f"{what}: {lib.inl_last_error().decode(errors='replace')}")


# ----------------------------------------------------------------------------------------------
# The scene held by the compiled tracer
# ----------------------------------------------------------------------------------------------

def _c(a, dtype) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=dtype)


class NativeScene:
    """One Embree top level and what it instances.  Owned by :class:`NativeArrangement`."""

    def __init__(self, origin: np.ndarray, lo: np.ndarray, hi: np.ndarray):
        self.lib, dev = _lib()
        self._o = _c(origin, np.float64)
        h = self.lib.inl_scene_new(dev, _ptr(self._o, ctypes.c_double), _ptr(_c(lo, np.float64), ctypes.c_double),
                                   _ptr(_c(hi, np.float64), ctypes.c_double))
        if not h:
            raise NativeError(f"cannot create a scene: {self.lib.inl_last_error().decode(errors='replace')}")
        self.handle = h
        self.lock = RWLock()
        self._pool = BufferPool()

    def _outputs(self, n: int, attributes: bool) -> RawHits:
        """Output arrays of a trace of ``n`` rays (those of an earlier call nobody holds any more are
        reused: fresh arrays of a few MB cost a page fault per 4 KiB, a sizeable part of a frame)."""
        take = self._pool.take
        return RawHits(take("t", (n,), np.float64), take("terrain", (n,), np.bool_), take("group", (n,), np.int32),
                       take("inst", (n,), np.int64), take("level", (n,), np.int16), take("tri", (n,), np.int64),
                       np.empty(n, np.float32), np.empty(n, np.float32), np.empty((n, 3), np.float32),
                       np.ones(n, bool) if attributes else np.empty(0, bool), take("view", (n,), np.int16))

    def __del__(self):
        h = getattr(self, "handle", None)
        if h:
            self.lib.inl_scene_free(h)
            self.handle = None

    def add_pack(self, pack, lo: np.ndarray, hi: np.ndarray) -> int:
        """The pack's materials and proxy bounds (object space float32 ``lo``, ``hi`` (3,)); its id."""
        look = pack_look(pack)
        mats = pack.materials
        tex_index, textures = [], []
        for m in mats:
            if m.texture_blob is not None and ALPHA_CODES[m.alpha_mode] != 0:
                tex = m.base_color_texture
                textures.append(_c(tex[..., 3], np.uint8))
                tex_index.append(len(textures) - 1)
            else:
                tex_index.append(-1)
        modes = _c(look.mode, np.int32)
        ti = np.array(tex_index, dtype=np.int32)
        tw = np.array([t.shape[1] for t in textures] or [0], dtype=np.int32)
        th = np.array([t.shape[0] for t in textures] or [0], dtype=np.int32)
        tptr = (ctypes.POINTER(ctypes.c_uint8) * max(1, len(textures)))(*[_ptr(t, ctypes.c_uint8) for t in textures])
        pid = self.lib.inl_pack_new(self.handle, len(pack.levels), len(mats), _ptr(modes, ctypes.c_int),
                                    _ptr(_c(look.cutoff, np.float32), ctypes.c_float),
                                    _ptr(_c(look.factor[:, 3], np.float32), ctypes.c_float),
                                    _ptr(ti, ctypes.c_int), len(textures), _ptr(tw, ctypes.c_int),
                                    _ptr(th, ctypes.c_int), tptr, _ptr(_c(lo, np.float32), ctypes.c_float),
                                    _ptr(_c(hi, np.float32), ctypes.c_float))
        if pid < 0:
            _check(self.lib, -1, f"{pack.path}: cannot hand the pack to the tracer")
        return int(pid)

    def attach_imposter(self, pid: int, imp, relief: bool = True) -> None:
        """The imposter's views, texel alpha and depth (read now: the first time an instance shows it).
        ``relief``: the parallax-corrected intersection over the depth (else flat cards)."""
        views = _c(imp.views, np.float32)
        right = _c(imp._right, np.float32)
        up = _c(imp._up, np.float32)
        alpha = _c(imp.albedo[..., 3], np.uint8)
        depth = _c(imp.depth, np.float32) if relief else None
        # The joins are lengths of the views as rendered: an atlas resampled from a larger render
        # (scene-aware) joins over as much of the object as the full one, not over its coarser texels
        # (joins of 2 coarse texels made the far towers' imposters cover 7.6 % more than the full pack's).
        scale = float(imp.tile) / float(getattr(imp, "rendered_tile", imp.tile))
        # The bake's calibration (format 1.5, docs/imposters.md "Slabs"): by the ray's elevation,
        # partly covered texels' slabs s times as deep, joined over min(1, s)^(1/3) times the lengths.
        from instlod.runtime.imposter import UNIFORM_SLABS  # noqa: PLC0415 (as pack.py: the optional part)

        elev, scales = getattr(imp, "slab_table", UNIFORM_SLABS)
        knot_sin = _c(np.sin(np.radians(np.asarray(elev, dtype=np.float64))), np.float32)
        knot_scale = _c(scales, np.float32)
        # Format 1.6: by the same knots, what partly covered texels' alpha is multiplied by (None: 1).
        alphas = getattr(imp, "alpha_scales", None)
        knot_alpha = None if alphas is None else _c(alphas, np.float32)
        if knot_alpha is not None and knot_alpha.shape != knot_scale.shape:
            raise ValueError(f"the alpha scales ({knot_alpha.size}) must be as many as the slab knots ({knot_scale.size})")
        st = self.lib.inl_pack_imposter(self.handle, pid, int(imp.tile), int(imp.n_views),
                                        _ptr(views, ctypes.c_float), _ptr(right, ctypes.c_float),
                                        _ptr(up, ctypes.c_float), _ptr(_c(imp.center, np.float32), ctypes.c_float),
                                        float(imp.half_extent), _ptr(alpha, ctypes.c_uint8),
                                        None if depth is None else _ptr(depth, ctypes.c_float),
                                        RELIEF_JOIN_TEXELS * scale, RELIEF_JOIN_OPAQUE_TEXELS * scale,
                                        int(knot_sin.size), _ptr(knot_sin, ctypes.c_float),
                                        _ptr(knot_scale, ctypes.c_float),
                                        None if knot_alpha is None else _ptr(knot_alpha, ctypes.c_float))
        _check(self.lib, st, "cannot hand the imposter to the tracer")

    def build_level(self, pid: int, pack, level: int) -> None:
        lv = pack.levels[level]
        pos = _c(lv.positions, np.float32)
        idx = _c(lv.indices, np.uint32)
        look = pack_look(pack)
        uvs = fm = None
        if look.alpha_test.any():
            fm = _c(look.face_materials(level), np.uint16)
            if lv.uvs is not None:
                uvs = _c(lv.uvs, np.float32)
        # Read what resolving hits will need now, so that a pack file replaced later cannot fail a frame.
        lv.normals  # noqa: B018
        lv.uvs  # noqa: B018
        st = self.lib.inl_level_build(self.handle, pid, level, _ptr(pos, ctypes.c_float), pos.shape[0],
                                      _ptr(idx, ctypes.c_uint32), idx.shape[0],
                                      None if uvs is None else _ptr(uvs, ctypes.c_float),
                                      None if fm is None else _ptr(fm, ctypes.c_uint16))
        _check(self.lib, st, f"{pack.path}: cannot build level {level}")

    def release_level(self, pid: int, level: int) -> None:
        _check(self.lib, self.lib.inl_level_release(self.handle, pid, level), "cannot release a level")

    def add_group(self, pid: int, xfm: np.ndarray, first: int) -> int:
        x = _c(xfm, np.float32)
        gid = self.lib.inl_group_new(self.handle, pid, x.shape[0], _ptr(x, ctypes.c_float), int(first))
        if gid < 0:
            _check(self.lib, -1, "cannot create an instance group")
        return int(gid)

    def set_levels(self, gid: int, levels: np.ndarray, allow_direct: bool) -> bool:
        """Write a group's levels; True if its instancing switched (the top level needs a commit).
        ``allow_direct``: a static selection may instance a level directly when all share it."""
        lv = _c(levels, np.int16)
        changed = ctypes.c_int(0)
        _check(self.lib, self.lib.inl_group_set_levels(self.handle, gid, _ptr(lv, ctypes.c_int16), int(allow_direct),
                                                       ctypes.byref(changed)), "set levels")
        return bool(changed.value)

    def set_terrain(self, verts: np.ndarray, idx: np.ndarray) -> None:
        v = _c(verts, np.float32)
        i = _c(idx, np.uint32)
        _check(self.lib, self.lib.inl_terrain(self.handle, _ptr(v, ctypes.c_float), v.shape[0],
                                              _ptr(i, ctypes.c_uint32), i.shape[0]), "terrain")

    def commit(self) -> None:
        _check(self.lib, self.lib.inl_commit(self.handle), "commit")

    def trace(self, o: np.ndarray, d: np.ndarray, tmax: np.ndarray, seeds: np.ndarray, threads: int,
              checked: bool = False, attributes: bool = True) -> RawHits:
        """Nearest hits of rays ``o`` (n, 3) float64 world, unit ``d`` (n, 3), ``tmax`` (n,) float64
        (<= 0: not traced), ``seeds`` (n,) uint64.  ``checked``: ``d`` need not be unit (normalised in
        compiled code; zero: not traced), and a ray that is not finite (or a NaN ``tmax``) is a
        ValueError naming it, nothing traced.  Without ``attributes`` the hits' ``u``, ``v`` and ``ng``
        are not filled."""
        n = o.shape[0]
        raw = self._outputs(n, attributes)
        if n == 0:
            return raw
        oo, dd, tm, sd = _c(o, np.float64), _c(d, np.float64), _c(tmax, np.float64), _c(seeds, np.uint64)
        terrain = raw.terrain  # bool: one byte, 0 or 1, written as uint8
        bad = ctypes.c_int64(-1)
        with self.lock.read():
            st = self.lib.inl_trace(self.handle, n, _ptr(oo, ctypes.c_double), _ptr(dd, ctypes.c_double),
                                    _ptr(tm, ctypes.c_double), _ptr(sd, ctypes.c_uint64), int(threads),
                                    int(checked), ctypes.byref(bad), _ptr(raw.t, ctypes.c_double), _ptr(raw.group, ctypes.c_int32),
                                    _ptr(raw.inst, ctypes.c_int64), _ptr(raw.level, ctypes.c_int16),
                                    _ptr(raw.tri, ctypes.c_int64), _fptr(raw.u, attributes),
                                    _fptr(raw.v, attributes), _fptr(raw.ng, attributes),
                                    _ptr(raw.view, ctypes.c_int16), _ptr(terrain, ctypes.c_uint8))
        _raise_bad(st, bad)
        _check(self.lib, st, "trace")
        if attributes:
            raw.ng_object = ~raw.terrain
        return raw

    def trace_camera(self, camera, pixels: np.ndarray, samples: int, jitter_seed: int | None, sample_seeds,
                     tmax: float, threads: int, attributes: bool = True) -> tuple[RawHits, np.ndarray, np.ndarray]:
        """The primary rays of ``camera`` through ``pixels`` (P,) int64, ``samples`` each, generated by
        the compiled tracer as :meth:`Camera.rays` with :class:`~instlod.runtime.sampling.Stratified`
        offsets (``jitter_seed`` None: the pixel centre, one sample) would; alpha seeds as
        :func:`instlod.runtime.trace.ray_seeds`.  Returns (raw hits, origins (n, 3), directions (n, 3));
        without ``attributes`` the rays are not returned (None) and the hits' ``u``, ``v``, ``ng`` not
        filled."""
        px = _c(pixels, np.int64)
        n = px.size * samples
        cam = np.concatenate([camera.position, camera.forward, camera.right, camera.up,
                              [math.tan(math.radians(camera.fov_y_deg) / 2.0) if not camera.orthographic
                               else camera.half_height, camera.aspect]]).astype(np.float64)
        raw = self._outputs(n, attributes)
        o = np.empty((n, 3)) if attributes else None
        d = np.empty((n, 3)) if attributes else None
        if n == 0:
            return raw, o, d
        seeds = self._pool.take("seeds", (n,), np.uint64)
        terrain = raw.terrain
        ss = None if sample_seeds is None else _c(np.asarray(sample_seeds).astype(np.uint64), np.uint64)
        with self.lock.read():
            st = self.lib.inl_trace_camera(
                self.handle, _ptr(cam, ctypes.c_double), camera.width, camera.height, int(camera.orthographic),
                px.size, _ptr(px, ctypes.c_int64), int(samples), int(jitter_seed is not None),
                int(jitter_seed or 0), None if ss is None else _ptr(ss, ctypes.c_uint64), float(tmax), int(threads),
                _ptr(seeds, ctypes.c_uint64), _dptr(o), _dptr(d),
                _ptr(raw.t, ctypes.c_double), _ptr(raw.group, ctypes.c_int32), _ptr(raw.inst, ctypes.c_int64),
                _ptr(raw.level, ctypes.c_int16), _ptr(raw.tri, ctypes.c_int64), _fptr(raw.u, attributes),
                _fptr(raw.v, attributes), _fptr(raw.ng, attributes), _ptr(raw.view, ctypes.c_int16),
                _ptr(terrain, ctypes.c_uint8))
        _check(self.lib, st, "trace a camera")
        if attributes:
            raw.ng_object = ~raw.terrain
        return raw, o, d

    def occluded(self, o, d, tmax, seeds, threads: int, checked: bool = False) -> np.ndarray:
        n = o.shape[0]
        out = np.zeros(n, np.uint8)
        if n == 0:
            return out.astype(bool)
        oo, dd, tm, sd = _c(o, np.float64), _c(d, np.float64), _c(tmax, np.float64), _c(seeds, np.uint64)
        bad = ctypes.c_int64(-1)
        with self.lock.read():
            st = self.lib.inl_occluded(self.handle, n, _ptr(oo, ctypes.c_double), _ptr(dd, ctypes.c_double),
                                       _ptr(tm, ctypes.c_double), _ptr(sd, ctypes.c_uint64), int(threads),
                                       int(checked), ctypes.byref(bad), _ptr(out, ctypes.c_uint8))
        _raise_bad(st, bad)
        _check(self.lib, st, "occluded")
        return out.astype(bool)

    def figures(self) -> tuple[int, int, int]:
        """(estimated bytes, triangles in built levels, levels built)."""
        tris, built = ctypes.c_long(0), ctypes.c_long(0)
        b = self.lib.inl_scene_bytes(self.handle, ctypes.byref(tris), ctypes.byref(built))
        return int(b), int(tris.value), int(built.value)


# ----------------------------------------------------------------------------------------------
# The arrangement
# ----------------------------------------------------------------------------------------------

class NativeSnapshot:
    """What :mod:`instlod.runtime.trace` needs of the compiled arrangement (a live view: levels change
    in place, guarded by the scene's lock)."""

    kind = "native"

    def __init__(self, arr: "NativeArrangement"):
        self._arr = arr
        s = arr.scene
        self.origin = s._origin
        self.groups = s.groups
        self.up = s.up
        self.extent = s._extent
        self.terrain_color = None if s.terrain is None else s.terrain.color

    def trace_raw(self, o_world: np.ndarray, d: np.ndarray, tmax: np.ndarray, seeds: np.ndarray,
                  threads: int, checked: bool = False, attributes: bool = True) -> RawHits:
        return self._arr.native.trace(o_world, d, tmax, seeds, threads, checked, attributes)

    def occluded(self, o_world, d, tmax, seeds, threads: int, checked: bool = False) -> np.ndarray:
        return self._arr.native.occluded(o_world, d, tmax, seeds, threads, checked)

    def trace_camera_raw(self, camera, pixels, samples, jitter_seed, sample_seeds, tmax, threads,
                         attributes: bool = True):
        return self._arr.native.trace_camera(camera, pixels, samples, jitter_seed, sample_seeds, tmax, threads,
                                             attributes)


class NativeArrangement:
    """The compiled arrangement of a :class:`~instlod.runtime.scene.Scene` (see the module docstring)."""

    mode = "native"
    #: Scene._finalize builds every group's (N, 12) float32 ``transforms`` for :meth:`prepare`.
    needs_transforms = True
    #: ... and keeps only the union of the instances' boxes (the proxies hold each pack's box).
    needs_instance_boxes = False

    def __init__(self, scene):
        self.scene = scene
        self.native: NativeScene | None = None
        self._pids: dict[int, int] = {}        # id(pack) -> native pack id
        self._imposters: set[int] = set()      # native pack ids with the imposter attached
        self._static: dict[int, bool] = {}     # group index -> whether its last selection was static
        self._built: dict[tuple[int, int], int] = {}  # (pid, level) -> built
        self._gids: list[int] = []
        self._snapshot: NativeSnapshot | None = None
        self._terrain = None
        self._terrain_tris = 0
        self._user_counts: list[np.ndarray] = []
        self._selectors: dict = {}  # group index -> native_select.GroupSelector

    def selector(self, index: int, group):
        """The compiled selection of the scene's group number ``index`` (made once, over its centres):
        a :class:`~instlod.runtime.native_select.GroupSelector`."""
        from instlod.runtime.native_select import GroupSelector  # noqa: PLC0415

        sel = self._selectors.get(index)
        if sel is None or sel.centres is not group.centres:
            sel = self._selectors[index] = GroupSelector(self.native.lib, group.centres, group.scale)
        return sel

    def prepare(self) -> None:
        """Once, when the scene is finalised: packs, proxies and the instance arrays (no level yet)."""
        s = self.scene
        pad = 64.0 * 8.0 * 8.0 * _F32_EPS * s._extent + 1e-9
        self.native = NativeScene(s._origin, s._box_lo - pad, s._box_hi + pad)
        for g in s.groups:
            key = id(g.pack)
            if key not in self._pids:
                p = g.pack
                # Cards too are tested only for rays that enter this box: a ray that misses the box
                # cannot hit the object the imposter stands for (docs/runtime.md).
                lo, hi = traceable_box(p, g.levels)
                size = np.abs(hi - lo).max() + np.abs(lo).max() + np.abs(hi).max()
                lo = lo - 8 * _F32_EPS * size
                hi = hi + 8 * _F32_EPS * size
                self._pids[key] = self.native.add_pack(p, lo, hi)
            # Object -> scene frame, column-major 3x4 float32: (s R U) columns x, y, z, then p - origin
            # (built by the scene, block by block: Scene._finalize).
            xfm = g.transforms
            if not all(np.isfinite(xfm[a:a + FINITE_BLOCK]).all() for a in range(0, g.n, FINITE_BLOCK)):
                raise ValueError(f"group {g.name!r}: instance transforms must be finite (scale "
                                 f"{float(np.max(g.scale)):.4g} overflows float32?)")
            self._gids.append(self.native.add_group(self._pids[key], xfm, g.first))
            self._user_counts.append(np.zeros(g.n_levels + 1, np.int64))
        self._snapshot = None

    def prepare_terrain(self, terrain, frame: np.ndarray) -> None:
        verts, idx = terrain.mesh(frame)
        off = (frame - self.scene._origin).astype(np.float64)
        v = np.asarray(verts, dtype=np.float64) + off
        self.native.set_terrain(v, idx)
        self._terrain = terrain
        self._terrain_tris = len(idx)

    def apply(self, new_levels: list, camera, settings) -> tuple[int, int, bool, float]:
        """Take the new levels: build the levels used for the first time, write every group's levels,
        release the levels no instance uses any more.  Returns (changed instances, levels built,
        top level rebuilt, seconds)."""
        t0 = time.perf_counter()
        s = self.scene
        ns = self.native
        changed_total, built = 0, 0
        first = self._snapshot is None
        top = first
        # Static selections (LOD0 everywhere, or levels imposed) may instance a shared level directly;
        # camera-driven ones stay on the proxies, so that no update ever rebuilds the top level.
        static = camera is None or getattr(settings, "mode", None) == "full"
        with ns.lock.write():
            for gi, (g, lv) in enumerate(zip(s.groups, new_levels)):
                lv = np.asarray(lv, dtype=np.int16)
                diff = lv != g.level
                n_changed = int(np.count_nonzero(diff))
                if n_changed == 0 and not first and self._static.get(gi) == static:
                    continue
                self._static[gi] = static
                pid = self._pids[id(g.pack)]
                counts = np.bincount(lv.astype(np.int64) + 1, minlength=g.n_levels + 2)[1:]
                for level in np.flatnonzero(counts[:g.n_levels]):
                    if (pid, int(level)) not in self._built:
                        ns.build_level(pid, g.pack, int(level))
                        self._built[(pid, int(level))] = 1
                        built += 1
                if counts[g.n_levels] and pid not in self._imposters:
                    ns.attach_imposter(pid, g.pack.imposter, relief=os.environ.get("INSTLOD_FLAT_CARDS") != "1")
                    self._imposters.add(pid)
                top |= ns.set_levels(self._gids[gi], lv, static)
                g.level = lv.copy()
                self._user_counts[gi] = counts[:g.n_levels + 1].astype(np.int64)
                changed_total += n_changed
            if top:  # before any release: the old top level may still refer to a level's scene
                ns.commit()
            # Release the levels no group uses any more.
            in_use: dict[tuple[int, int], int] = {}
            for gi, g in enumerate(s.groups):
                pid = self._pids[id(g.pack)]
                for level in np.flatnonzero(self._user_counts[gi][:g.n_levels]):
                    in_use[(pid, int(level))] = 1
            for key in [k for k in self._built if k not in in_use]:
                ns.release_level(*key)
                del self._built[key]
        if first:
            self._snapshot = NativeSnapshot(self)
        return changed_total, built, bool(top), time.perf_counter() - t0

    def snapshot(self) -> NativeSnapshot | None:
        return self._snapshot

    def stats(self) -> dict:
        nbytes, tris, built = self.native.figures() if self.native is not None else (0, 0, 0)
        tb = 0
        if self._terrain is not None:
            tb = 76 * self._terrain_tris
        return {"chunks": 0, "chunk_blocks": 0, "mesh_blocks": built,
                "references": sum(g.n for g in self.scene.groups),
                "triangles": tris + self._terrain_tris, "triangles_top": 0, "triangles_blocks": tris,
                "triangles_terrain": self._terrain_tris, "embree_bytes": nbytes + tb, "reference_bytes": 0}


def warn_once(reason: str) -> None:
    """One line on stderr, once per process, when the compiled tracer cannot be used."""
    if _state.get("warned"):
        return
    _state["warned"] = True
    import sys  # noqa: PLC0415

    print(f"instlod: note: using the embreex tracer (slower): {reason}", file=sys.stderr)


__all__ = ["available", "NativeError", "NativeArrangement", "NativeSnapshot", "embree_library_path"]
