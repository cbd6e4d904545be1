"""Quadric edge-collapse decimation (pymeshlab, GPL-3) and the measured error of a level.

pymeshlab is not thread-safe: call these from one thread per process.
"""
from __future__ import annotations

import math
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from instlod.bake.load import Group

#: Parameters shared by both quadric variants; boundaries (open edges, material borders, UV seams in
#: the textured variant) are kept, normals are not allowed to flip, vertices take optimal positions.
QUADRIC = dict(qualitythr=0.3, preserveboundary=True, boundaryweight=1.0, preservenormal=True,
               optimalplacement=True, planarquadric=True)


def _meshset():
    import pymeshlab  # noqa: PLC0415 (GPL-3; bake side only)

    return pymeshlab, pymeshlab.MeshSet()


def _write_obj(path: Path, positions: np.ndarray, faces: np.ndarray, wedge_uvs: np.ndarray) -> None:
    """An OBJ with per-wedge UVs, the only form pymeshlab's textured decimator accepts."""
    uv_unique, uv_index = np.unique(wedge_uvs.reshape(-1, 2), axis=0, return_inverse=True)
    uv_index = uv_index.reshape(-1, 3) + 1
    f = faces + 1
    with open(path, "w") as fh:
        fh.write("".join(f"v {x!r} {y!r} {z!r}\n" for x, y, z in positions.tolist()))
        fh.write("".join(f"vt {u!r} {v!r}\n" for u, v in uv_unique.tolist()))
        fh.write("".join(f"f {a}/{ta} {b}/{tb} {c}/{tc}\n"
                         for (a, b, c), (ta, tb, tc) in zip(f.tolist(), uv_index.tolist())))


def decimate_group(group: Group, target_faces: int) -> Group:
    """Decimate one material group to about ``target_faces`` triangles (never more than it has).

    Groups with UVs use the texture-aware variant (UV seams kept, wedge UVs carried); the others the
    plain one.  Normals of the result are left to be recomputed (``wedge_normals`` None).
    """
    target_faces = max(1, int(target_faces))
    if target_faces >= len(group.faces):
        return group
    ml, ms = _meshset()
    if group.wedge_uvs is not None:
        with tempfile.TemporaryDirectory(prefix="instlod-dec-") as tmp:
            obj = Path(tmp) / "g.obj"
            _write_obj(obj, group.positions, group.faces, group.wedge_uvs)
            ms.load_new_mesh(str(obj))
        ms.meshing_decimation_quadric_edge_collapse_with_texture(targetfacenum=target_faces,
                                                                 extratcoordw=1.0, **QUADRIC)
        m = ms.current_mesh()
        faces = m.face_matrix().astype(np.int64)
        wuv = m.wedge_tex_coord_matrix().reshape(-1, 3, 2).astype(np.float64)
    else:
        ms.add_mesh(ml.Mesh(group.positions, group.faces))
        ms.meshing_decimation_quadric_edge_collapse(targetfacenum=target_faces, preservetopology=False,
                                                    autoclean=True, **QUADRIC)
        m = ms.current_mesh()
        faces = m.face_matrix().astype(np.int64)
        wuv = None
    pos = m.vertex_matrix().astype(np.float64)
    # pymeshlab leaves unreferenced vertices behind; compact
    used = np.zeros(len(pos), bool)
    used[faces.reshape(-1)] = True
    remap = np.cumsum(used) - 1
    return Group(group.material, pos[used], remap[faces], wuv, None)


@dataclass(frozen=True)
class LevelError:
    """Symmetric Hausdorff distance between a level and LOD0, object units."""

    max: float
    rms: float
    samples: int


def _merged(groups: list[Group]) -> tuple[np.ndarray, np.ndarray]:
    pos = np.concatenate([g.positions for g in groups])
    offs = np.cumsum([0] + [len(g.positions) for g in groups])
    faces = np.concatenate([g.faces + o for g, o in zip(groups, offs[:-1])])
    return pos, faces


def surface_samples(positions: np.ndarray, faces: np.ndarray, n_face: int, *, edges: bool = True,
                    seed: int = 0) -> np.ndarray:
    """Deterministic samples of a surface: every vertex, every edge midpoint (if ``edges``), and
    ``n_face`` points spread by area (seeded generator, so the same mesh always gives the same samples).
    (k, 3) float64."""
    if edges:
        e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
        e = np.unique(e, axis=0)
        mids = (positions[e[:, 0]] + positions[e[:, 1]]) / 2
    else:
        mids = np.empty((0, 3))
    a, b, c = positions[faces[:, 0]], positions[faces[:, 1]], positions[faces[:, 2]]
    area = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    rng = np.random.default_rng(seed)
    total = area.sum()
    if n_face > 0 and total > 0:
        tri = rng.choice(len(faces), size=n_face, p=area / total)
        u, v = rng.random(n_face), rng.random(n_face)
        flip = u + v > 1
        u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
        pts = a[tri] + u[:, None] * (b[tri] - a[tri]) + v[:, None] * (c[tri] - a[tri])
    else:
        pts = np.empty((0, 3))
    return np.concatenate([positions, mids, pts])


def _distances(ms, ml, samples: np.ndarray, target: int, maxdist: float) -> np.ndarray:
    """Unsigned distance from each sample point to mesh ``target`` of the MeshSet."""
    ms.add_mesh(ml.Mesh(vertex_matrix=samples))
    idx = ms.current_mesh_id()
    ms.compute_scalar_by_distance_from_another_mesh_per_vertex(measuremesh=idx, refmesh=target,
                                                                 signeddist=False,
                                                                 maxdist=ml.PureValue(maxdist))
    return np.abs(ms.mesh(idx).vertex_scalar_array().astype(np.float64))


def measure_error(lod0: list[Group], level: list[Group], *, samples: int) -> LevelError:
    """Symmetric Hausdorff distance, sampled both ways; deterministic.

    Each way: every vertex of the sampled mesh and ``samples`` points spread by its area.  LOD0 ->
    level catches a strut that decimation erased (all its vertices are sampled and far from the level);
    level -> LOD0 catches a collapsed fan or a triangle bridging a gap (it sticks out of LOD0).  A point
    costs ~10 us here, so edge midpoints (as many again as vertices and triangles) are left out.
    """
    ml, ms = _meshset()
    p0, f0 = _merged(lod0)
    p1, f1 = _merged(level)
    ms.add_mesh(ml.Mesh(p0, f0))
    ms.add_mesh(ml.Mesh(p1, f1))
    diag = float(np.linalg.norm(np.ptp(p0, axis=0))) or 1.0
    d01 = _distances(ms, ml, surface_samples(p0, f0, samples, edges=False), 1, 4.0 * diag)
    d10 = _distances(ms, ml, surface_samples(p1, f1, samples, edges=False), 0, 4.0 * diag)
    d = np.concatenate([d01, d10])
    return LevelError(max=float(d.max()), rms=float(np.sqrt(np.mean(d * d))), samples=int(len(d)))
