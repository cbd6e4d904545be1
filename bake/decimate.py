"""Quadric edge-collapse decimation (pymeshlab, GPL-3) and the measured error of a level.

pymeshlab is not thread-safe: call these from one thread per process.
"""
from __future__ import annotations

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


def _write_ply_wedge(path: Path, positions: np.ndarray, faces: np.ndarray, wedge_uvs: np.ndarray) -> None:
    """Binary PLY with per-face ``texcoord`` lists (wedge UVs): the form pymeshlab's textured decimator
    accepts (a mesh built from numpy arrays is refused), written in one go by numpy.  VCG reads
    ``texcoord`` only as float32 (a ``double`` list is silently ignored)."""
    nf = len(faces)
    header = "\n".join([
        "ply", "format binary_little_endian 1.0", f"element vertex {len(positions)}",
        "property double x", "property double y", "property double z", f"element face {nf}",
        "property list uchar int vertex_indices", "property list uchar float texcoord",
        "property int texnumber", "end_header"]) + "\n"
    rec = np.zeros(nf, dtype=[("n", "u1"), ("i", "<i4", (3,)), ("m", "u1"), ("t", "<f4", (6,)), ("tn", "<i4")])
    rec["n"], rec["i"], rec["m"], rec["t"] = 3, faces, 6, wedge_uvs.reshape(nf, 6)
    with open(path, "wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(np.ascontiguousarray(positions, dtype="<f8").tobytes())
        fh.write(rec.tobytes())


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
            ply = Path(tmp) / "g.ply"
            _write_ply_wedge(ply, group.positions, group.faces, group.wedge_uvs)
            ms.load_new_mesh(str(ply))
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


def surface_samples(positions: np.ndarray, faces: np.ndarray, n_face: int, *, seed: int = 0) -> np.ndarray:
    """Deterministic samples of a surface, (k, 3) float64: every vertex and ``n_face`` points spread by
    area (seeded generator, so the same mesh always gives the same samples), in Z-order (which makes
    pymeshlab's closest-face grid queries cache-friendly)."""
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
    pts = np.concatenate([positions, pts])
    return pts[morton_order(pts)]


def _part1by2(x: np.ndarray) -> np.ndarray:
    """Spread the low 21 bits of each uint64 to every third bit (Morton code helper)."""
    x = x & np.uint64(0x1FFFFF)
    for shift, mask in ((32, 0x1F00000000FFFF), (16, 0x1F0000FF0000FF), (8, 0x100F00F00F00F00F),
                        (4, 0x10C30C30C30C30C3), (2, 0x1249249249249249)):
        x = (x | (x << np.uint64(shift))) & np.uint64(mask)
    return x


def morton_order(points: np.ndarray) -> np.ndarray:
    """Indices that put ``points`` (k, 3) in Z-order on a 2^21 grid over their box."""
    if not len(points):
        return np.zeros(0, np.int64)
    lo, hi = points.min(axis=0), points.max(axis=0)
    q = ((points - lo) / np.maximum(hi - lo, 1e-300) * (2 ** 21 - 1)).astype(np.uint64)
    code = _part1by2(q[:, 0]) | (_part1by2(q[:, 1]) << np.uint64(1)) | (_part1by2(q[:, 2]) << np.uint64(2))
    return np.argsort(code, kind="stable")


def _distances(ms, ml, samples: np.ndarray, target: int, maxdist: float) -> np.ndarray:
    """Unsigned distance from each sample point to mesh ``target`` of the MeshSet."""
    ms.add_mesh(ml.Mesh(vertex_matrix=samples))
    idx = ms.current_mesh_id()
    ms.compute_scalar_by_distance_from_another_mesh_per_vertex(measuremesh=idx, refmesh=target,
                                                                 signeddist=False,
                                                                 maxdist=ml.PureValue(maxdist))
    d = np.abs(ms.mesh(idx).vertex_scalar_array().astype(np.float64))
    ms.delete_current_mesh()
    return d


class Reference:
    """LOD0 prepared once for measuring every level against it: merged arrays, its samples, a MeshSet.

    Symmetric Hausdorff distance, sampled both ways; deterministic.  Each way: every vertex of the
    sampled mesh and ``samples`` points spread by its area.  LOD0 -> level catches a strut that
    decimation erased (all its vertices are sampled and far from the level); level -> LOD0 catches a
    collapsed fan or a triangle bridging a gap (it sticks out of LOD0).  A point costs ~3-10 us here,
    so edge midpoints (as many again as vertices and triangles) are left out.
    """

    def __init__(self, lod0: list[Group], *, samples: int):
        self.ml, self.ms = _meshset()
        self.samples = int(samples)
        p0, f0 = _merged(lod0)
        self.ms.add_mesh(self.ml.Mesh(p0, f0))  # mesh 0
        self.lod0_samples = surface_samples(p0, f0, self.samples)
        self.maxdist = 4.0 * (float(np.linalg.norm(np.ptp(p0, axis=0))) or 1.0)

    def measure(self, level: list[Group]) -> LevelError:
        ms, ml = self.ms, self.ml
        p1, f1 = _merged(level)
        ms.add_mesh(ml.Mesh(p1, f1))
        target = ms.current_mesh_id()
        d01 = _distances(ms, ml, self.lod0_samples, target, self.maxdist)
        d10 = _distances(ms, ml, surface_samples(p1, f1, self.samples), 0, self.maxdist)
        ms.set_current_mesh(target)
        ms.delete_current_mesh()
        d = np.concatenate([d01, d10])
        return LevelError(max=float(d.max()), rms=float(np.sqrt(np.mean(d * d))), samples=int(len(d)))


def measure_error(lod0: list[Group], level: list[Group], *, samples: int) -> LevelError:
    """Symmetric Hausdorff distance between ``level`` and ``lod0`` (see :class:`Reference`)."""
    return Reference(lod0, samples=samples).measure(level)
