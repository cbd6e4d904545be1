"""The bake side's in-memory mesh: what loaders produce and the stages (decimate, measure, imposter,
write) consume.  numpy only.  Conventions (axes, winding, UV origin) are in docs/conventions.md.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class MaterialData:
    """A material.  ``texture``: (H, W, 4) uint8 RGBA, straight alpha, row 0 = top of the image, or None.
    ``base_color_factor``: (4,) float RGBA in [0, 1] multiplied into the texture."""

    name: str = "default"
    base_color_factor: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    alpha_mode: str = "OPAQUE"  # "OPAQUE" | "MASK" | "BLEND"
    alpha_cutoff: float = 0.5
    double_sided: bool = False
    texture: np.ndarray | None = None


@dataclass
class LevelData:
    """One level's geometry, per-vertex attributes (vertices split where UVs or normals differ).

    positions : (n, 3) float32, object space, object units.
    indices : (m, 3) uint32, counter-clockwise front faces, sorted by group.
    normals : (n, 3) float32 unit vectors or None.
    uvs : (n, 2) float32, origin bottom-left (OpenGL / OBJ convention), or None.
    groups : list of (material index, first triangle, triangle count), tiling ``indices`` in order.
    """

    positions: np.ndarray
    indices: np.ndarray
    normals: np.ndarray | None = None
    uvs: np.ndarray | None = None
    groups: list[tuple[int, int, int]] = field(default_factory=list)
    uv_source: str = "none"  # "source" | "decimated" | "xatlas" | "none"

    @property
    def triangles(self) -> int:
        return int(self.indices.shape[0])

    @property
    def vertices(self) -> int:
        return int(self.positions.shape[0])

    def face_materials(self) -> np.ndarray:
        """(m,) int32 material index per triangle."""
        out = np.zeros(self.triangles, np.int32)
        for mat, first, count in self.groups:
            out[first:first + count] = mat
        return out


@dataclass
class SourceMesh:
    """A loaded, cleaned source: LOD0 plus its materials and provenance."""

    lod0: LevelData
    materials: list[MaterialData]
    source_name: str = ""
    hygiene: dict = field(default_factory=dict)  # counts of what cleaning removed
