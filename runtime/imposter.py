"""The imposter atlas of a pack: baked orthographic views of LOD0 and their exact convention.

numpy only.  The convention, channels and layout are documented in ``docs/imposters.md``; in short:

* Views: ``len(elevations_deg) * len(azimuths_deg)`` unit vectors ``v`` from the object centre toward
  the camera, object space, +Y up: ``v = (cos e sin a, sin e, cos e cos a)`` (azimuth a measured
  about +Y from +Z toward +X).  View k = elevation index * len(azimuths) + azimuth index.
* Basis of view v: forward ``f = -v``, right ``r = normalize(cross(f, Y))``, up ``u = cross(r, f)``.
* Texel (row j, column i) of a T x T tile is the orthographic projection of the point
  ``center + half_extent * (x r + y u)`` with ``x = 2 (i + 0.5) / T - 1``, ``y = 1 - 2 (j + 0.5) / T``.
* Depth: signed distance along f from the plane through ``center`` perpendicular to v, object units
  (negative = nearer the camera); the surface point of a texel is ``texel_point + depth * f``.
  +inf where the texel shows nothing (alpha == 0).
* Atlas: ``len(elevations)`` rows x ``len(azimuths)`` columns of tiles; tile k at tile row
  ``k // len(azimuths)``, tile column ``k % len(azimuths)``.
"""
from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from instlod.runtime.errors import PackFormatError
from instlod.runtime.pack_format import (ALPHA_SCALE_RANGE, ALPHA_VERSION, MAX_SLAB_KNOTS, SLAB_SCALE_RANGE,
                                         SLAB_VERSION)

#: The slab table of an imposter without a calibration, (elevations_deg, scales): scale 1 everywhere.
UNIFORM_SLABS = ((0.0,), (1.0,))

#: Up axis of the object space (glTF).
UP = np.array([0.0, 1.0, 0.0])
#: The version of the imposter entry this reader understands.
IMPOSTER_VERSION = 1
#: Largest tile (texels a side) the reader accepts; the bake writes at most 2048.  The atlases' bytes
#: are bounded by the pack's blob limits too (``instlod.runtime.limits``).
MAX_TILE = 8192


def _knot_elevations(ke: Any) -> bool:
    """A calibration table's knots (``slab_scale``, ``alpha_scale``): a list of 1 to
    :data:`MAX_SLAB_KNOTS` strictly increasing finite numbers in [-90, 90]."""
    return (isinstance(ke, list) and 1 <= len(ke) <= MAX_SLAB_KNOTS and _numbers(ke)
            and all(-90.0 <= float(x) <= 90.0 for x in ke) and all(float(b) > float(a) for a, b in zip(ke, ke[1:])))


def _numbers(v: Any) -> bool:
    """A list of finite JSON numbers (not bools; huge integers are not finite as floats)."""
    if not isinstance(v, list):
        return False
    for x in v:
        if type(x) not in (int, float):
            return False
        try:
            if not np.isfinite(float(x)):
                return False
        except OverflowError:
            return False
    return True


def _short(v: Any) -> str:
    """``repr(v)``, cut to 60 characters (a manifest value can be 4,000 digits long)."""
    text = repr(v)
    return text if len(text) <= 60 else text[:57] + "..."
#: Texels the baker leaves empty (at least) between the bounding sphere's outline and the tile border
#: (so a tile of T texels shows the sphere's diameter across T - 2 * MARGIN_TEXELS of them).
MARGIN_TEXELS = 2


def view_directions(elevations_deg, azimuths_deg) -> np.ndarray:
    """(E * A, 3) float64 unit vectors toward the camera; row k = e * A + a (see the module doc)."""
    e = np.radians(np.asarray(elevations_deg, dtype=np.float64))[:, None]
    a = np.radians(np.asarray(azimuths_deg, dtype=np.float64))[None, :]
    v = np.stack(np.broadcast_arrays(np.cos(e) * np.sin(a), np.sin(e), np.cos(e) * np.cos(a)), axis=-1)
    return v.reshape(-1, 3)


def view_basis(views: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(f, r, u), each shaped like ``views`` (..., 3) float64: forward, right, up of each view.

    ``f = -v``, ``r = normalize(cross(f, +Y))``, ``u = cross(r, f)``.  Views must not be parallel to Y.
    """
    v = np.asarray(views, dtype=np.float64)
    f = -v / np.linalg.norm(v, axis=-1, keepdims=True)
    r = np.cross(f, UP)
    r = r / np.linalg.norm(r, axis=-1, keepdims=True)
    u = np.cross(r, f)
    return f, r, u


def texel_coordinates(tile: int) -> tuple[np.ndarray, np.ndarray]:
    """(x, y): (T,) float64 each; x[i] = 2 (i + 0.5) / T - 1 (columns), y[j] = 1 - 2 (j + 0.5) / T (rows)."""
    k = (np.arange(tile, dtype=np.float64) + 0.5) / tile
    return 2.0 * k - 1.0, 1.0 - 2.0 * k


def decode_normals(encoded: np.ndarray) -> np.ndarray:
    """uint8 RGB (n * 0.5 + 0.5 in [0, 255]) -> float32 unit vectors (renormalised)."""
    n = encoded.astype(np.float32) * np.float32(2.0 / 255.0) - np.float32(1.0)
    length = np.linalg.norm(n, axis=-1, keepdims=True)
    return np.divide(n, length, out=np.zeros_like(n), where=length > 0)


class Imposter:
    """The imposter of a pack, read lazily: the manifest entry at construction, pixels on first use.

    Attributes (from the manifest, no blob read)
    ----------
    tile : int T, texels on a side of a view's tile.
    elevations_deg, azimuths_deg : (E,), (A,) float64.
    views : (E * A, 3) float64 unit vectors from the centre toward each camera, object space.
    center : (3,) float64, object space.
    half_extent : float, half the width of every tile's orthographic window, object units.
    alpha_bounds : (E * A, 4) int32: per view [row0, col0, row1, col1), the half-open tight box (tile
      texels) of texels with alpha > 0; [0, 0, 0, 0] for an empty view.
    atlas_shape : (rows, cols) = (E * T, A * T) texels.

    Pixels (read, checksummed and validated on first use; read-only arrays)
    ------
    albedo : (V, T, T, 4) uint8, RGB sRGB-encoded unlit base colour, STRAIGHT alpha (coverage x
      material alpha).  RGB is dilated into alpha == 0 texels (never background).
    normal : (V, T, T, 3) float32 object-space unit normals (facing the camera), dilated likewise.
    normal_encoded : (V, T, T, 3) uint8, the stored encoding: round(255 (n * 0.5 + 0.5)).
    depth : (V, T, T) float32, object units along f from the centre plane, +inf where alpha == 0.
    albedo_atlas, normal_atlas, depth_atlas : the stored atlases, (E T, A T, 4 | 3) uint8, (E T, A T) float32.
    """

    def __init__(self, pack: Any, entry: Mapping[str, Any]):
        self._pack = pack
        self.path = getattr(pack, "path", "<pack>")
        self._entry = entry
        self._parse_entry(entry)
        self._cache: dict[str, np.ndarray] = {}

    # -- manifest --------------------------------------------------------------------------

    def _fail(self, problem: str) -> PackFormatError:
        return PackFormatError(f"{self.path}: imposter: {problem}")

    def _parse_entry(self, e: Mapping[str, Any]) -> None:
        """Check every field before converting it (JSON numbers can be 10**400, or 1e999 = inf)."""
        if not isinstance(e, Mapping):
            raise self._fail("manifest entry is not an object")
        missing = [k for k in ("version", "tile", "elevations_deg", "azimuths_deg", "center", "half_extent",
                               "alpha_bounds", "blobs") if k not in e]
        if missing:
            raise self._fail(f"malformed manifest entry (KeyError: {missing[0]!r})")
        version, tile = e["version"], e["tile"]
        if type(version) is not int or version > IMPOSTER_VERSION or version < 1:
            raise self._fail(f"entry version {_short(version)} is not one this reader knows "
                             f"(<= {IMPOSTER_VERSION}); upgrade instlod")
        if type(tile) is not int or not 1 <= tile <= MAX_TILE:
            raise self._fail(f"tile must be an integer in [1, {MAX_TILE}], not {_short(tile)}")
        ev, av = e["elevations_deg"], e["azimuths_deg"]
        if not (_numbers(ev) and _numbers(av) and 1 <= len(ev) <= 16 and 1 <= len(av) <= 64):
            raise self._fail(f"needs 1-16 elevations and 1-64 azimuths (finite numbers), found "
                             f"{_short(ev)} and {_short(av)}")
        elev = np.asarray(ev, dtype=np.float64)
        azim = np.asarray(av, dtype=np.float64)
        if not (np.abs(elev) < 89.0).all():
            raise self._fail(f"bad view angles {elev.tolist()} / {azim.tolist()} (|elevation| must be < 89)")
        if not (_numbers(e["center"]) and len(e["center"]) == 3):
            raise self._fail(f"center must be 3 finite numbers, not {_short(e['center'])}")
        center = np.asarray(e["center"], dtype=np.float64)
        if not (_numbers([e["half_extent"]]) and e["half_extent"] > 0):
            raise self._fail(f"half_extent must be a finite number > 0, not {_short(e['half_extent'])}")
        half_extent = float(e["half_extent"])
        n_views = elev.size * azim.size
        ab = e["alpha_bounds"]
        if not (isinstance(ab, list) and len(ab) == n_views
                and all(isinstance(b, list) and len(b) == 4 and all(type(x) is int and 0 <= x <= tile for x in b)
                        for b in ab)):
            raise self._fail(f"alpha_bounds must be {n_views} boxes within the {tile}-texel tile")
        bounds = np.asarray(ab, dtype=np.int64).reshape(n_views, 4)
        blobs = e["blobs"]
        depth_ref = e.get("depth_reference", "center_plane")
        if depth_ref != "center_plane":
            raise self._fail(f"unknown depth_reference {_short(depth_ref)}")
        rendered = e.get("rendered_tile", tile)  # format 1.3: a scene-aware tile resampled from a larger render
        if type(rendered) is not int or not tile <= rendered <= MAX_TILE:
            raise self._fail(f"rendered_tile must be an integer in [{tile}, {MAX_TILE}], not {_short(rendered)}")
        if not isinstance(blobs, Mapping) or not all(isinstance(blobs.get(k), str)
                                                     for k in ("albedo", "normal", "depth")):
            raise self._fail("blobs must name albedo, normal and depth")
        slab = e.get("slab_scale", 1.0)  # format 1.5: the relief slabs' calibrated scale (or table)
        if "slab_scale" in e and tuple(getattr(self._pack, "version", SLAB_VERSION)) < SLAB_VERSION:
            raise self._fail(f"key 'slab_scale' needs format {SLAB_VERSION[0]}.{SLAB_VERSION[1]}")
        lo, hi = SLAB_SCALE_RANGE
        if isinstance(slab, Mapping):
            ke, ks = slab.get("elevations_deg"), slab.get("scale")
            if not (_knot_elevations(ke) and isinstance(ks, list) and len(ks) == len(ke)):
                raise self._fail(f"slab_scale table must list 1 to {MAX_SLAB_KNOTS} increasing elevations_deg "
                                 f"in [-90, 90] and as many scales, not {_short(slab)}")
            if not (_numbers(ks) and all(lo <= float(x) <= hi for x in ks)):
                raise self._fail(f"slab_scale table scales must be numbers in [{lo:g}, {hi:g}], not {_short(ks)}")
            table = (tuple(float(x) for x in ke), tuple(float(x) for x in ks))
        elif _numbers([slab]) and lo <= float(slab) <= hi:
            table = ((0.0,), (float(slab),))
        else:
            raise self._fail(f"slab_scale must be a number in [{lo:g}, {hi:g}] or a table, not {_short(slab)}")
        table, alphas = self._alpha_table(e, table)
        self.version = version
        #: How deep the relief's slabs of partly covered texels are, against a texel times its alpha
        #: (and how far they join), by the elevation of the ray (``docs/imposters.md``, "Slabs"):
        #: (elevations_deg (K,) increasing, scales (K,)); fitted at bake so that the imposter covers what
        #: LOD0 covers from directions between its views; :data:`UNIFORM_SLABS` where not recorded.
        self.slab_table = table
        #: Format 1.6: per knot of :attr:`slab_table`, what the nearest view's partly covered texels'
        #: alpha is multiplied by for a ray of that elevation (fitted at bake where the slabs alone
        #: cannot bring the coverage to LOD0's); None: 1 everywhere (no ``alpha_scale`` in the file).
        self.alpha_scales = alphas
        self.tile = tile
        #: The tile the views were rendered at (a scene-aware atlas is area-resampled from a larger
        #: render; else ``tile``).
        self.rendered_tile = rendered
        self.elevations_deg = elev
        self.azimuths_deg = azim
        self.views = view_directions(elev, azim)
        self.center = center
        self.half_extent = half_extent
        self.alpha_bounds = bounds.astype(np.int32)
        self.atlas_shape = (elev.size * tile, azim.size * tile)
        self.blob_names = {k: blobs[k] for k in ("albedo", "normal", "depth")}
        table = getattr(self._pack, "manifest", {}).get("blobs")
        if isinstance(table, Mapping):  # shapes and dtypes from the blob table: no pixel read
            for key, name in self.blob_names.items():
                meta = table.get(name)
                if meta is None:
                    raise self._fail(f"blob {name!r} ({key}) is missing from the pack")
                shape, dtype = self._expected(key)
                try:
                    found = np.dtype(meta.get("dtype"))
                except TypeError:
                    found = None
                if list(meta.get("shape", ())) != list(shape) or found != np.dtype(dtype):
                    raise self._fail(f"blob {name!r} must be {shape} {np.dtype(dtype).name}, found "
                                     f"{tuple(meta.get('shape', ()))} {found.name if found else meta.get('dtype')}")
        self._forward, self._right, self._up = view_basis(self.views)

    def _alpha_table(self, e: Mapping, table: tuple) -> tuple[tuple, tuple | None]:
        """(the slab table, the alpha scale per knot of it or None) from the entry's ``alpha_scale``
        (format 1.6): a number (every knot), or a table {"elevations_deg", "scale"} whose knots are the
        slab table's (a slab table of one number takes the alpha table's knots)."""
        if "alpha_scale" not in e:
            return table, None
        if tuple(getattr(self._pack, "version", ALPHA_VERSION)) < ALPHA_VERSION:
            raise self._fail(f"key 'alpha_scale' needs format {ALPHA_VERSION[0]}.{ALPHA_VERSION[1]}")
        a, (lo, hi) = e["alpha_scale"], ALPHA_SCALE_RANGE
        if isinstance(a, Mapping):
            ke, ks = a.get("elevations_deg"), a.get("scale")
            if not (isinstance(ke, list) and isinstance(ks, list) and len(ke) == len(ks) and _numbers(ke)
                    and (tuple(float(x) for x in ke) == table[0] or (len(table[0]) == 1 and _knot_elevations(ke)))):
                raise self._fail("alpha_scale table must list the slab_scale table's elevations_deg (or, beside a "
                                 f"single slab_scale, 1 to {MAX_SLAB_KNOTS} increasing ones in [-90, 90]) and as many "
                                 f"scales, not {_short(a)}")
            if not (_numbers(ks) and all(lo <= float(x) <= hi for x in ks)):
                raise self._fail(f"alpha_scale table scales must be numbers in [{lo:g}, {hi:g}], not {_short(ks)}")
            knots = tuple(float(x) for x in ke)
            if knots != table[0]:  # one slab scale: the same at each of the alpha table's knots
                table = (knots, table[1] * len(knots))
            return table, tuple(float(x) for x in ks)
        if _numbers([a]) and lo <= float(a) <= hi:
            return table, (float(a),) * len(table[0])
        raise self._fail(f"alpha_scale must be a number in [{lo:g}, {hi:g}] or a table, not {_short(a)}")

    @property
    def slab_scale(self) -> float | None:
        """The one slab scale of a table of one knot (a number in the file), else None."""
        return self.slab_table[1][0] if len(self.slab_table[1]) == 1 else None

    @slab_scale.setter
    def slab_scale(self, value: float) -> None:
        self.slab_table = ((0.0,), (float(value),))
        self.alpha_scales = None

    @property
    def n_views(self) -> int:
        return int(self.views.shape[0])

    def tile_origin(self, view_index: int) -> tuple[int, int]:
        """(row, column) of the top-left texel of tile ``view_index`` in the atlas."""
        k = self._check_index(view_index)
        n_az = self.azimuths_deg.size
        return (k // n_az) * self.tile, (k % n_az) * self.tile

    def _check_index(self, view_index: int) -> int:
        k = int(view_index)
        if not 0 <= k < self.n_views:
            raise IndexError(f"view index {view_index!r} out of range [0, {self.n_views})")
        return k

    # -- pixels ----------------------------------------------------------------------------

    def _atlas(self, key: str) -> np.ndarray:
        arr = self._cache.get(key + "_atlas")
        if arr is not None:
            return arr
        name = self.blob_names[key]
        arr = self._pack.blob(name)
        expect = self._expected(key)
        if arr.shape != expect[0] or arr.dtype != expect[1]:
            raise self._fail(f"blob {name!r} must be {expect[0]} {np.dtype(expect[1]).name}, "
                             f"found {arr.shape} {arr.dtype}")
        if key == "depth" and np.isnan(arr).any():
            raise self._fail(f"blob {name!r} contains NaN")
        self._cache[key + "_atlas"] = arr
        return arr

    def _expected(self, key: str) -> tuple[tuple[int, ...], type]:
        rows, cols = self.atlas_shape
        return {"albedo": ((rows, cols, 4), np.uint8), "normal": ((rows, cols, 3), np.uint8),
                "depth": ((rows, cols), np.float32)}[key]

    def _tiles(self, atlas: np.ndarray) -> np.ndarray:
        """(E T, A T, ...) atlas -> (E A, T, T, ...) read-only copy, view k = e * A + a."""
        n_el, n_az, t = self.elevations_deg.size, self.azimuths_deg.size, self.tile
        rest = atlas.shape[2:]
        out = atlas.reshape(n_el, t, n_az, t, *rest).swapaxes(1, 2).reshape(n_el * n_az, t, t, *rest)
        out = np.ascontiguousarray(out)
        out.flags.writeable = False
        return out

    def _cached(self, key: str, make) -> np.ndarray:
        arr = self._cache.get(key)
        if arr is None:
            arr = make()
            arr.flags.writeable = False
            self._cache[key] = arr
        return arr

    @property
    def albedo_atlas(self) -> np.ndarray:
        return self._atlas("albedo")

    @property
    def normal_atlas(self) -> np.ndarray:
        return self._atlas("normal")

    @property
    def depth_atlas(self) -> np.ndarray:
        return self._atlas("depth")

    @property
    def albedo(self) -> np.ndarray:
        return self._cached("albedo", lambda: self._tiles(self.albedo_atlas))

    @property
    def normal_encoded(self) -> np.ndarray:
        return self._cached("normal_encoded", lambda: self._tiles(self.normal_atlas))

    @property
    def normal(self) -> np.ndarray:
        return self._cached("normal", lambda: decode_normals(self.normal_encoded))

    @property
    def depth(self) -> np.ndarray:
        return self._cached("depth", lambda: self._tiles(self.depth_atlas))

    # -- geometry of the views (pure numpy) ------------------------------------------------

    def basis(self, view_index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(f, r, u) (3,) float64 of view ``view_index``."""
        k = self._check_index(view_index)
        return self._forward[k].copy(), self._right[k].copy(), self._up[k].copy()

    def texel_points(self, view_index: int) -> np.ndarray:
        """(T, T, 3) float64 object-space texel centres on the view plane through ``center``
        ([row j, column i] = center + half_extent (x_i r + y_j u))."""
        _, r, u = self.basis(view_index)
        x, y = texel_coordinates(self.tile)
        return (self.center + self.half_extent * (x[None, :, None] * r + y[:, None, None] * u))

    def surface_points(self, view_index: int) -> np.ndarray:
        """(T, T, 3) float64 object-space points the texels show (texel point + depth * f); +-inf or
        nan where the texel is empty."""
        f, _, _ = self.basis(view_index)
        with np.errstate(invalid="ignore"):
            return self.texel_points(view_index) + self.depth[view_index][..., None].astype(np.float64) * f

    def project(self, view_index: int, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Continuous texel coordinates of object-space ``points`` (..., 3) in tile ``view_index``.

        Returns (row, column, depth), each (...,) float64, in coordinates where texel (j, i)'s centre
        is exactly (j, i) (it covers [j - 0.5, j + 0.5) x [i - 0.5, i + 0.5)); depth as stored
        (along f from the centre plane).
        """
        f, r, u = self.basis(view_index)
        d = np.asarray(points, dtype=np.float64) - self.center
        x = d @ r / self.half_extent
        y = d @ u / self.half_extent
        col = (x + 1.0) * self.tile / 2.0 - 0.5
        row = (1.0 - y) * self.tile / 2.0 - 0.5
        return row, col, d @ f

    def nearest_view(self, directions: np.ndarray) -> np.ndarray:
        """Index of the baked view closest in angle to each direction.

        ``directions``: (..., 3) object-space vectors from the object centre toward the camera (need not
        be unit).  Returns (...,) int64.  A zero vector gets view 0.
        """
        d = np.asarray(directions, dtype=np.float64)
        return np.argmax(d @ self.views.T, axis=-1)

    def __repr__(self) -> str:
        return (f"Imposter(views={self.n_views}, tile={self.tile}, half_extent={self.half_extent:.4g}, "
                f"elevations_deg={self.elevations_deg.tolist()})")
