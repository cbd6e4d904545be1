"""Pinhole (perspective) and orthographic cameras, and the primary rays they shoot.

World space, float64, world units.  The image has ``height`` rows and ``width`` columns; row 0 is the
top.  Pixel ``(row j, column i)`` spans ``[i, i + 1) x [j, j + 1)`` in pixel coordinates; a sample at
offset ``(ox, oy)`` in ``[0, 1)^2`` inside it (0.5, 0.5 = the centre) looks along::

    x = (2 (i + ox) / width - 1) * aspect * t,   y = (1 - 2 (j + oy) / height) * t
    perspective:  origin = position,              direction = normalize(forward + x right + y up)
    orthographic: origin = position + x right + y up,  direction = forward

with ``t = tan(fov_y / 2)`` (perspective) or ``half_height`` (orthographic), ``aspect = width / height``
and ``right = forward x up``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from instlod.runtime.lod import ViewParams


def _unit(v, what: str) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    if a.shape != (3,) or not np.isfinite(a).all():
        raise ValueError(f"{what} must be 3 finite numbers, not {v!r}")
    n = float(np.linalg.norm(a))
    if n == 0:
        raise ValueError(f"{what} must not be the zero vector")
    return a / n


@dataclass(frozen=True)
class Camera:
    """A camera in world space.  Build one with :meth:`look_at` (or give an orthonormal frame).

    Attributes
    ----------
    position : (3,) float64, world.
    forward : (3,) float64 unit view direction.
    up : (3,) float64 unit, orthogonal to ``forward`` (the image's up).
    width, height : image size in pixels.
    fov_y_deg : vertical field of view, degrees (perspective).
    projection : ``"perspective"`` or ``"orthographic"``.
    half_height : half the view's height in world units (orthographic).
    """

    position: np.ndarray
    forward: np.ndarray
    up: np.ndarray
    width: int = 640
    height: int = 360
    fov_y_deg: float = 60.0
    projection: str = "perspective"
    half_height: float = 1.0

    def __post_init__(self):
        object.__setattr__(self, "position", np.asarray(self.position, dtype=np.float64).reshape(3).copy())
        if not np.isfinite(self.position).all():
            raise ValueError(f"camera position must be finite, not {self.position!r}")
        f = _unit(self.forward, "camera forward")
        u = np.asarray(self.up, dtype=np.float64).reshape(3)
        u = u - f * float(u @ f)
        if np.linalg.norm(u) < 1e-9:
            raise ValueError("camera up must not be parallel to the view direction")
        object.__setattr__(self, "forward", f)
        object.__setattr__(self, "up", u / np.linalg.norm(u))
        if type(self.width) is not int or type(self.height) is not int or not (
                1 <= self.width <= 1 << 15 and 1 <= self.height <= 1 << 15):
            raise ValueError(f"camera width and height must be integers in [1, 32768], not "
                             f"{self.width!r} x {self.height!r}")
        if self.projection not in ("perspective", "orthographic"):
            raise ValueError(f"projection must be 'perspective' or 'orthographic', not {self.projection!r}")
        if self.projection == "perspective" and not (0 < self.fov_y_deg < 180):
            raise ValueError(f"fov_y_deg must be in (0, 180), not {self.fov_y_deg!r}")
        if self.projection == "orthographic" and not (self.half_height > 0 and math.isfinite(self.half_height)):
            raise ValueError(f"half_height must be a finite number > 0, not {self.half_height!r}")

    @classmethod
    def look_at(cls, position, target, up=(0.0, 0.0, 1.0), **kwargs) -> "Camera":
        """A camera at ``position`` looking at ``target`` (both (3,) world), with ``up`` (3,) the world
        direction that appears up in the image (default +Z).  ``kwargs``: the other attributes."""
        p = np.asarray(position, dtype=np.float64)
        f = np.asarray(target, dtype=np.float64) - p
        if not np.linalg.norm(f) > 0:
            raise ValueError("camera look_at target must differ from its position")
        return cls(p, f, up, **kwargs)

    @property
    def right(self) -> np.ndarray:
        """(3,) float64 unit ``forward x up`` (the image's +x)."""
        return np.cross(self.forward, self.up)

    @property
    def orthographic(self) -> bool:
        return self.projection == "orthographic"

    @property
    def aspect(self) -> float:
        return self.width / self.height

    def view_params(self) -> ViewParams:
        """The numbers level selection needs."""
        return ViewParams(self.position, self.height, float(self.fov_y_deg), self.orthographic,
                          float(self.half_height))

    def key(self) -> tuple:
        """What, besides position and direction, invalidates a selection (resolution, lens)."""
        return (self.width, self.height, self.projection,
                float(self.fov_y_deg) if not self.orthographic else float(self.half_height))

    def rays(self, offsets: np.ndarray | None = None, pixels: np.ndarray | None = None
             ) -> tuple[np.ndarray, np.ndarray]:
        """Primary rays.

        Parameters
        ----------
        offsets : (S, 2) float64 sample offsets ``(ox, oy)`` in [0, 1)^2 within the pixel, or None for
            the pixel centre only.  May also be (P, S, 2) with one set per pixel of ``pixels``.
        pixels : (P,) int64 flat pixel indices ``row * width + col`` to shoot, or None for all,
            in row-major order.

        Returns
        -------
        origins, directions : (P * S, 3) float64 world (pixel-major: the S samples of a pixel are
            consecutive); directions are unit vectors.
        """
        w, h = self.width, self.height
        if pixels is None:
            pixels = np.arange(w * h, dtype=np.int64)
        pixels = np.asarray(pixels, dtype=np.int64)
        col = (pixels % w).astype(np.float64)
        row = (pixels // w).astype(np.float64)
        if offsets is None:
            offsets = np.array([[0.5, 0.5]])
        off = np.asarray(offsets, dtype=np.float64)
        if off.ndim == 2:
            ox = col[:, None] + off[None, :, 0]
            oy = row[:, None] + off[None, :, 1]
        else:
            ox = col[:, None] + off[:, :, 0]
            oy = row[:, None] + off[:, :, 1]
        t = math.tan(math.radians(self.fov_y_deg) / 2.0) if not self.orthographic else self.half_height
        # Reciprocals, not divisions: the compiled tracer makes the same rays with the same operations.
        x = ((ox * (2.0 / w) - 1.0) * self.aspect * t).reshape(-1)
        y = ((1.0 - oy * (2.0 / h)) * t).reshape(-1)
        r, u, f = self.right, self.up, self.forward
        if self.orthographic:
            origins = self.position + x[:, None] * r + y[:, None] * u
            directions = np.broadcast_to(f, origins.shape).copy()
        else:
            directions = f + x[:, None] * r + y[:, None] * u
            directions *= 1.0 / np.linalg.norm(directions, axis=1, keepdims=True)
            origins = np.broadcast_to(self.position, directions.shape).copy()
        return origins, directions

    def frustum_planes(self) -> np.ndarray:
        """(5, 4) float64 planes ``(n, c)`` keeping ``n . x + c >= 0`` for camera-relative points ``x``
        (``x = world - position``) inside the view: left, right, bottom, top, near (through the eye).
        """
        f, r, u = self.forward, self.right, self.up
        if self.orthographic:
            hh = self.half_height
            hw = hh * self.aspect
            return np.array([[*r, hw], [*(-r), hw], [*u, hh], [*(-u), hh], [*f, 0.0]])
        t = math.tan(math.radians(self.fov_y_deg) / 2.0)
        tw = t * self.aspect
        planes = []
        for side, tan in ((r, tw), (u, t)):
            for sgn in (1.0, -1.0):
                n = f * tan + sgn * side
                planes.append(np.concatenate([n / np.linalg.norm(n), [0.0]]))
        planes.append(np.concatenate([f, [0.0]]))
        return np.array(planes)

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Continuous pixel coordinates of world ``points`` (N, 3): (col, row, depth along forward),
        each (N,) float64; depth <= 0 is behind the camera (perspective: col, row then meaningless)."""
        q = np.asarray(points, dtype=np.float64) - self.position
        z = q @ self.forward
        x = q @ self.right
        y = q @ self.up
        if self.orthographic:
            t = self.half_height
            xs, ys = x / t, y / t
        else:
            t = math.tan(math.radians(self.fov_y_deg) / 2.0)
            with np.errstate(divide="ignore", invalid="ignore"):
                xs, ys = x / (z * t), y / (z * t)
        col = (xs / self.aspect + 1.0) * 0.5 * self.width
        row = (1.0 - ys) * 0.5 * self.height
        return col, row, z
