#!/usr/bin/env python3
"""Generate instlod's bundled test meshes procedurally (nothing is copied from elsewhere).

Run ``python assets/make_assets.py [--out assets] [--no-verify]``.  The output is
byte-for-byte deterministic: every random choice comes from a fixed-seed
``numpy.random.default_rng`` and the PNGs/GLBs contain no timestamps.

All assets are in metres, +Y up (glTF convention), standing on y = 0.  Every
triangle is counter-clockwise seen from outside and every vertex carries a unit
normal consistent with that winding.  UVs are authored in trimesh's convention
(origin bottom-left); trimesh's glTF exporter writes ``1 - v`` (glTF origin
top-left), which the verification step checks by sampling known texels.

tower.glb  A four-legged lattice cell tower, 36 m mast (39 m to the tip of the
           lightning rod), 5 m wide at the base tapering to 1.5 m at the 30 m
           platform.  Thin struts (6-sided tubes for legs/pipes/cables, boxes of
           5-12 cm section for bracing), flanges with bolts, gusset plates, an
           inside ladder, 12 feeder cables, a railed platform, 3 antenna sectors
           (4 panel antennas + 4 remote radio units each) and 3 microwave dishes.
           Repeated parts are single meshes placed by several nodes (sectors are
           rotated group nodes, antennas nested two levels below them, one dish
           instance is uniformly scaled by 0.6).  4 materials (galvanised steel,
           white radome, dark grey, concrete), untextured.
           35,136 triangles stored (11 meshes, 69 nodes), 49,728 once instances are
           flattened (mast alone 23,344).  ~1.5 MB.
tree.glb   A ~8.5 m broadleaf tree: a curved, tapered 12-sided trunk with 7 branches
           and 14 twigs (untextured bark material), plus 240 foliage clumps of 3
           crossed alpha-tested cards (720 quads) using a generated 256x256 RGBA
           leaf texture (alphaMode MASK, alphaCutoff 0.5, doubleSided).
           3,080 triangles (trunk+branches 1,640, cards 1,440).  ~0.2 MB.
house.glb  A small house, 8 m (x) by 6 m (z), 3.5 m eaves, ridge (along x) at
           6.2 m.  Walls (plank siding, painted-in windows and door, brick
           chimney) share one 512x512 atlas with 38 px/m charts; the 15 cm thick
           roof slab has its own 512x512 slate texture and 2 cm of smooth
           displacement noise on its top surface.  Walls are gridded at 0.25 m,
           the roof at ~0.25 m; chimney top at 7.0 m.  7,138 triangles (walls incl.
           floor and chimney 4,618, roof 2,520).  ~0.8 MB.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import struct
import sys
from pathlib import Path

import numpy as np
import trimesh
from PIL import Image
from trimesh.transformations import rotation_matrix, scale_matrix, translation_matrix
from trimesh.visual import TextureVisuals
from trimesh.visual.material import PBRMaterial

TAU = 2.0 * np.pi
Y = np.array([0.0, 1.0, 0.0])


# --------------------------------------------------------------------------------------
# geometry helpers
# --------------------------------------------------------------------------------------


def _unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _frame(axis, ref=None):
    """Orthonormal (u, w, a) with a = axis, u x w = a and w as close to ``ref`` as possible."""
    a = _unit(axis)
    if ref is None or abs(np.dot(_unit(ref), a)) > 0.999:
        ref = Y if abs(a[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    ref = np.asarray(ref, dtype=np.float64)
    w = _unit(ref - np.dot(ref, a) * a)
    u = np.cross(w, a)
    return u, w, a


class Part:
    """Accumulates triangles with per-vertex normals (and UVs when ``uv=True``)."""

    def __init__(self, uv: bool = False):
        self.has_uv = uv
        self._v, self._n, self._f, self._t = [], [], [], []
        self._count = 0

    def add(self, v, n, f, uv=None):
        v = np.asarray(v, dtype=np.float64).reshape(-1, 3)
        n = _unit(np.asarray(n, dtype=np.float64).reshape(-1, 3))
        f = np.asarray(f, dtype=np.int64).reshape(-1, 3)
        assert len(v) == len(n) and f.min() >= 0 and f.max() < len(v)
        if self.has_uv:
            uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
            assert len(uv) == len(v)
            self._t.append(uv)
        self._v.append(v)
        self._n.append(n)
        self._f.append(f + self._count)
        self._count += len(v)

    def add_geo(self, geo, uv=None):
        self.add(*geo, uv=uv)

    def build(self):
        """Concatenate, weld exactly-identical vertices (first-occurrence order), drop degenerates."""
        v = np.concatenate(self._v)
        n = np.concatenate(self._n)
        f = np.concatenate(self._f)
        t = np.concatenate(self._t) if self.has_uv else np.zeros((len(v), 0))
        key = np.round(np.hstack([v, n, t]), 6) + 0.0
        _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
        order = np.argsort(first, kind="stable")
        rank = np.empty_like(order)
        rank[order] = np.arange(len(order))
        remap = rank[inverse.reshape(-1)]
        keep = first[order]
        v, n, t, f = v[keep], n[keep], t[keep], remap[f]
        cross = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        area2 = np.linalg.norm(cross, axis=1)
        good = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2]) & (area2 > 1e-12)
        f = f[good]
        return v, n, f, (t if self.has_uv else None)


def check_winding(v, n, f, what):
    """Every face's geometric normal must agree with its vertices' normals."""
    cross = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    dots = np.einsum("ij,ij->i", cross, n[f].sum(axis=1))
    bad = int((dots <= 0).sum())
    if bad:
        raise AssertionError(f"{what}: {bad} of {len(f)} faces wound against their normals")


def to_mesh(part: Part, material: PBRMaterial, what: str) -> trimesh.Trimesh:
    v, n, f, uv = part.build()
    check_winding(v, n, f, what)
    mesh = trimesh.Trimesh(
        vertices=v,
        faces=f,
        vertex_normals=n,
        visual=TextureVisuals(uv=uv, material=material),
        process=False,
        validate=False,
    )
    assert np.allclose(mesh.vertex_normals, n)
    return mesh


def prism(p0, p1, r0, r1=None, sides=6, caps=True, ref=None, phase=0.0):
    """Closed n-sided (tapered) tube from p0 to p1, smooth sides and flat caps."""
    p0 = np.asarray(p0, dtype=np.float64)
    p1 = np.asarray(p1, dtype=np.float64)
    r1 = r0 if r1 is None else r1
    axis = p1 - p0
    length = float(np.linalg.norm(axis))
    u, w, a = _frame(axis, ref)
    ang = phase + TAU * np.arange(sides) / sides
    radial = np.cos(ang)[:, None] * u + np.sin(ang)[:, None] * w
    side_n = _unit(radial * length + a * (r0 - r1))
    ring0 = p0 + r0 * radial
    ring1 = p1 + r1 * radial
    i = np.arange(sides)
    j = (i + 1) % sides
    faces = [np.stack([i, j, sides + j], 1), np.stack([i, sides + j, sides + i], 1)]
    verts = [ring0, ring1]
    norms = [side_n, side_n]
    if caps:
        k = np.arange(1, sides - 1)
        c0, c1 = 2 * sides, 3 * sides
        verts += [ring0, ring1]
        norms += [np.tile(-a, (sides, 1)), np.tile(a, (sides, 1))]
        faces += [np.stack([c0 + 0 * k, c0 + k + 1, c0 + k], 1), np.stack([c1 + 0 * k, c1 + k, c1 + k + 1], 1)]
    return np.concatenate(verts), np.concatenate(norms), np.concatenate(faces)


def tube(points, radius, sides=6, caps=True, ref=None, start_tangent=None):
    """Tube along a polyline; ``radius`` scalar or per point.  Rings are mitred at bends;
    ``start_tangent`` overrides the first ring's orientation (e.g. a flat trunk base)."""
    pts = np.asarray(points, dtype=np.float64)
    m = len(pts)
    rad = np.broadcast_to(np.asarray(radius, dtype=np.float64), (m,))
    seg = _unit(pts[1:] - pts[:-1])
    tang = np.empty_like(pts)
    tang[0], tang[-1] = seg[0], seg[-1]
    if start_tangent is not None:
        tang[0] = _unit(start_tangent)
    if m > 2:
        tang[1:-1] = _unit(seg[:-1] + seg[1:])
    u, w, _ = _frame(tang[0], ref)
    ang = TAU * np.arange(sides) / sides
    rings, norms = [], []
    prev = tang[0]
    for k in range(m):
        t = tang[k]
        # parallel transport: rotate the frame by the rotation taking the previous tangent to this one
        axis = np.cross(prev, t)
        sn, cs = float(np.linalg.norm(axis)), float(np.dot(prev, t))
        if sn > 1e-12:
            kx = axis / sn
            a = np.arctan2(sn, cs)
            w = w * np.cos(a) + np.cross(kx, w) * np.sin(a) + kx * np.dot(kx, w) * (1 - np.cos(a))
        w = _unit(w - np.dot(w, t) * t)
        u = np.cross(w, t)
        prev = t
        radial = np.cos(ang)[:, None] * u + np.sin(ang)[:, None] * w
        scale = 1.0
        if 0 < k < m - 1:
            scale = 1.0 / max(float(np.dot(seg[k - 1], t)), 0.5)
        # stretch the ring along the bend direction only (mitre), keep it round across
        bend = seg[k] - seg[k - 1] if 0 < k < m - 1 else np.zeros(3)
        if np.linalg.norm(bend) > 1e-9:
            b = _unit(bend - np.dot(bend, t) * t)
            along = radial @ b
            offs = rad[k] * (radial + (scale - 1.0) * along[:, None] * b)
        else:
            offs = rad[k] * radial
        rings.append(pts[k] + offs)
        norms.append(radial)
    verts = list(rings)
    nrm = list(norms)
    i = np.arange(sides)
    j = (i + 1) % sides
    faces = []
    for k in range(m - 1):
        a0, b0 = k * sides, (k + 1) * sides
        faces += [np.stack([a0 + i, a0 + j, b0 + j], 1), np.stack([a0 + i, b0 + j, b0 + i], 1)]
    if caps:
        kk = np.arange(1, sides - 1)
        c0, c1 = m * sides, (m + 1) * sides
        verts += [rings[0], rings[-1]]
        nrm += [np.tile(-tang[0], (sides, 1)), np.tile(tang[-1], (sides, 1))]
        faces += [np.stack([c0 + 0 * kk, c0 + kk + 1, c0 + kk], 1), np.stack([c1 + 0 * kk, c1 + kk, c1 + kk + 1], 1)]
    return np.concatenate(verts), np.concatenate(nrm), np.concatenate(faces)


def box(center, axes, half):
    """Oriented box: ``axes`` rows are the local x, y, z unit vectors (right-handed)."""
    c = np.asarray(center, dtype=np.float64)
    ax = np.asarray(axes, dtype=np.float64)
    h = np.asarray(half, dtype=np.float64)
    verts, norms, faces = [], [], []
    for k in range(3):
        for sign in (1.0, -1.0):
            n = sign * ax[k]
            i1, i2 = ((k + 1) % 3, (k + 2) % 3) if sign > 0 else ((k + 2) % 3, (k + 1) % 3)
            t1, t2 = ax[i1] * h[i1], ax[i2] * h[i2]
            base = c + n * h[k]
            q = len(verts) * 4
            verts.append([base - t1 - t2, base + t1 - t2, base + t1 + t2, base - t1 + t2])
            norms.append([n] * 4)
            faces += [[q, q + 1, q + 2], [q, q + 2, q + 3]]
    return np.array(verts).reshape(-1, 3), np.array(norms).reshape(-1, 3), np.array(faces)


def aabox(lo, hi):
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    return box((lo + hi) / 2, np.eye(3), (hi - lo) / 2)


def beam(p0, p1, width, height, up=Y):
    """Box of section width x height from p0 to p1; ``height`` is measured along ``up``."""
    p0, p1 = np.asarray(p0, dtype=np.float64), np.asarray(p1, dtype=np.float64)
    x = _unit(p1 - p0)
    up = np.asarray(up, dtype=np.float64)
    if abs(np.dot(_unit(up), x)) > 0.999:
        up = np.array([1.0, 0.0, 0.0]) if abs(x[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
    y = _unit(up - np.dot(up, x) * x)
    z = np.cross(x, y)
    return box((p0 + p1) / 2, [x, y, z], [np.linalg.norm(p1 - p0) / 2, height / 2, width / 2])


def lathe(runs, segments):
    """Solid of revolution about +z.  ``runs``: list of (k, 2) arrays of (r, z), each run
    smooth-shaded, creases between runs.  Runs go from the front (+z) around to the back
    so that (-dz, dr) is the outward profile normal."""
    ang = TAU * np.arange(segments) / segments
    ca, sa = np.cos(ang), np.sin(ang)
    verts, norms, faces = [], [], []
    count = 0
    for run in runs:
        run = np.asarray(run, dtype=np.float64)
        d = np.gradient(run, axis=0)
        n2 = _unit(np.stack([-d[:, 1], d[:, 0]], 1))
        on_axis = run[:, 0] < 1e-9
        n2[on_axis] = np.stack([np.zeros(on_axis.sum()), np.sign(n2[on_axis, 1])], 1)
        for (r, z), (nr, nz) in zip(run, n2):
            verts.append(np.stack([r * ca, r * sa, np.full(segments, z)], 1))
            norms.append(np.stack([nr * ca, nr * sa, np.full(segments, nz)], 1))
        i = np.arange(segments)
        j = (i + 1) % segments
        for k in range(len(run) - 1):
            a0, b0 = count + k * segments, count + (k + 1) * segments
            faces += [np.stack([a0 + i, a0 + j, b0 + j], 1), np.stack([a0 + i, b0 + j, b0 + i], 1)]
        count += len(run) * segments
    v, n, f = np.concatenate(verts), np.concatenate(norms), np.concatenate(faces)
    # drop the triangles collapsed on the axis, then orient every face by its normals
    cross = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    f = f[np.linalg.norm(cross, axis=1) > 1e-12]
    cross = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    flip = np.einsum("ij,ij->i", cross, n[f].sum(axis=1)) < 0
    f[flip] = f[flip][:, ::-1]
    return v, n, f


def grid(origin, eu, ev, nu, nv):
    """Planar (nu x nv)-cell grid; returns v, n, f and the (s, t) in [0,1] parameters."""
    s, t = np.meshgrid(np.linspace(0, 1, nu + 1), np.linspace(0, 1, nv + 1), indexing="xy")
    s, t = s.reshape(-1), t.reshape(-1)
    o, eu, ev = (np.asarray(x, dtype=np.float64) for x in (origin, eu, ev))
    v = o + s[:, None] * eu + t[:, None] * ev
    n = np.tile(_unit(np.cross(eu, ev)), (len(v), 1))
    return v, n, _grid_faces(nu, nv), np.stack([s, t], 1)


def _grid_faces(nu, nv):
    i, j = np.meshgrid(np.arange(nu), np.arange(nv), indexing="xy")
    a = (j * (nu + 1) + i).reshape(-1)
    b, c, d = a + 1, a + nu + 2, a + nu + 1
    return np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


def tri_grid(a, b, c, n):
    """Triangle a-b-c (counter-clockwise seen from outside) subdivided into n^2 triangles."""
    a, b, c = (np.asarray(x, dtype=np.float64) for x in (a, b, c))
    idx = {}
    verts, params = [], []
    for r in range(n + 1):
        for k in range(n + 1 - r):
            idx[r, k] = len(verts)
            verts.append(a + (b - a) * k / n + (c - a) * r / n)
            params.append((k / n, r / n))
    faces = []
    for r in range(n):
        for k in range(n - r):
            faces.append((idx[r, k], idx[r, k + 1], idx[r + 1, k]))
            if k + r < n - 1:
                faces.append((idx[r, k + 1], idx[r + 1, k + 1], idx[r + 1, k]))
    v = np.array(verts)
    nrm = np.tile(_unit(np.cross(b - a, c - a)), (len(v), 1))
    return v, nrm, np.array(faces), np.array(params)


def transform_points(matrix, pts):
    pts = np.asarray(pts, dtype=np.float64)
    return pts @ matrix[:3, :3].T + matrix[:3, 3]


def material(name, color, metallic=0.0, roughness=0.6, texture=None, alpha_mode=None, cutoff=None, double=None):
    kw = {}
    if alpha_mode is not None:
        kw["alphaMode"] = alpha_mode
    if cutoff is not None:
        kw["alphaCutoff"] = float(cutoff)
    if double is not None:
        kw["doubleSided"] = bool(double)
    return PBRMaterial(
        name=name,
        baseColorFactor=np.array([*color, 1.0] if len(color) == 3 else color, dtype=np.float64),
        metallicFactor=float(metallic),
        roughnessFactor=float(roughness),
        baseColorTexture=texture,
        **kw,
    )


class SceneBuilder:
    """Thin wrapper over trimesh.Scene that allows one geometry to be placed by several nodes."""

    def __init__(self, root: str):
        self.scene = trimesh.Scene(base_frame="world")
        self.root = root
        self.scene.graph.update(frame_from="world", frame_to=root, matrix=np.eye(4))

    def group(self, name, parent=None, matrix=None):
        self.scene.graph.update(
            frame_from=parent or self.root, frame_to=name, matrix=np.eye(4) if matrix is None else matrix
        )
        return name

    def geometry(self, name, mesh):
        assert name not in self.scene.geometry
        self.scene.geometry[name] = mesh

    def place(self, node, geom, parent=None, matrix=None):
        assert geom in self.scene.geometry
        self.scene.graph.update(
            frame_from=parent or self.root,
            frame_to=node,
            matrix=np.eye(4) if matrix is None else matrix,
            geometry=geom,
            geometry_flags={"visible": True},
        )
        return node

    def export(self) -> bytes:
        return self.scene.export(file_type="glb", include_normals=True)


# --------------------------------------------------------------------------------------
# tower
# --------------------------------------------------------------------------------------

TOWER_LEVELS = [0.35, 3.0, 6.0, 9.0, 12.0, 15.0, 18.0, 21.0, 24.0, 27.0, 30.0, 32.0, 34.0, 36.0]
PLATFORM_Y = 30.0
SECTOR_AZIMUTHS = (0.0, 120.0, 240.0)
ANTENNA_X = (-0.9, -0.3, 0.3, 0.9)


def tower_half_width(y):
    """Half the leg-centre spacing: 2.5 m at the ground, 0.75 m at the platform, straight above."""
    return 2.5 - 1.75 * min(y, PLATFORM_Y) / PLATFORM_Y


def _corners(y):
    w = tower_half_width(y)
    return [np.array([sx * w, y, sz * w]) for sx, sz in ((1, 1), (-1, 1), (-1, -1), (1, -1))]


def _sector_matrix(k):
    return translation_matrix([0.0, PLATFORM_Y, 0.0]) @ rotation_matrix(np.radians(SECTOR_AZIMUTHS[k]), Y)


def _bolt_ring(part, center, axis, ring_r, count, bolt_r=0.011, length=0.07):
    u, w, a = _frame(axis)
    for i in range(count):
        ang = TAU * (i + 0.5) / count
        p = center + ring_r * (np.cos(ang) * u + np.sin(ang) * w)
        part.add_geo(prism(p - a * length / 2, p + a * length / 2, bolt_r, sides=6))


def build_mast():
    part = Part()
    levels = TOWER_LEVELS
    for lv in range(len(levels) - 1):
        y0, y1 = levels[lv], levels[lv + 1]
        c0, c1 = _corners(y0), _corners(y1)
        leg_r = 0.065 if y0 < 15 else 0.05
        brace = 0.07 if y0 < 15 else 0.055
        for q in range(4):
            part.add_geo(prism(c0[q], c1[q], leg_r, sides=6))
        for q in range(4):  # four faces
            a0, b0, a1, b1 = c0[q], c0[(q + 1) % 4], c1[q], c1[(q + 1) % 4]
            outward = _unit(np.array([(a0 + b0)[0], 0.0, (a0 + b0)[2]]))
            # horizontal at the bottom of the panel (the top one is the next panel's bottom)
            part.add_geo(beam(a0, b0, brace, brace * 0.8, up=Y))
            # X bracing, offset slightly outward so the two diagonals do not coincide
            part.add_geo(beam(a0 + outward * 0.02, b1 + outward * 0.02, brace * 0.8, brace * 0.8, up=outward))
            part.add_geo(beam(b0 - outward * 0.02, a1 - outward * 0.02, brace * 0.8, brace * 0.8, up=outward))
            mid = (a0 + b0 + a1 + b1) / 4
            if tower_half_width(y0) > 1.3:
                # redundant members: a mid-height horizontal and two sub-diagonals to the legs
                la, lb = (a0 + a1) / 2, (b0 + b1) / 2
                part.add_geo(beam(la, lb, brace * 0.6, brace * 0.5, up=Y))
                part.add_geo(beam((a0 + la) / 2, mid, brace * 0.5, brace * 0.5, up=outward))
                part.add_geo(beam((b0 + lb) / 2, mid, brace * 0.5, brace * 0.5, up=outward))
            # gusset plates where the diagonals meet the legs, each with two bolts
            for corner, other in ((a0, b1), (b0, a1), (a1, b0), (b1, a0)):
                d = _unit(other - corner)
                gp = corner + d * 0.22 + outward * 0.03
                part.add_geo(box(gp, [_unit(d - np.dot(d, outward) * outward), *_perp_pair(d, outward)], [0.1, 0.08, 0.006]))
                side = np.cross(outward, d)
                for s in (-0.04, 0.04):
                    bp = gp + d * s + side * 0.025
                    part.add_geo(prism(bp - outward * 0.025, bp + outward * 0.025, 0.01, sides=6))
        # plan bracing: a diamond through the mid-points of the faces every other level
        if lv % 2 == 0 and lv > 0:
            mids = [(c0[q] + c0[(q + 1) % 4]) / 2 for q in range(4)]
            for q in range(4):
                part.add_geo(beam(mids[q], mids[(q + 1) % 4], 0.05, 0.04, up=Y))
    # top horizontals
    ct = _corners(levels[-1])
    for q in range(4):
        part.add_geo(beam(ct[q], ct[(q + 1) % 4], 0.055, 0.045, up=Y))
    # leg splice flanges with bolts at every level but the ground and the top
    for y in levels[1:-1]:
        r = 0.065 if y < 15 else 0.05
        for c in _corners(y):
            part.add_geo(prism(c - Y * 0.02, c + Y * 0.02, r * 2.1, sides=12))
            _bolt_ring(part, c, Y, r * 1.6, 6)
    # base plates with anchor bolts
    for c in _corners(levels[0]):
        base = c.copy()
        base[1] = levels[0]
        part.add_geo(aabox(base + [-0.22, 0.0, -0.22], base + [0.22, 0.03, 0.22]))
        for sx in (-0.15, 0.15):
            for sz in (-0.15, 0.15):
                p = base + [sx, 0.0, sz]
                part.add_geo(prism(p, p + Y * 0.09, 0.016, sides=6))
    # top plate and lightning rod
    top = levels[-1]
    part.add_geo(aabox([-0.85, top, -0.85], [0.85, top + 0.03, 0.85]))
    part.add_geo(prism([0, top + 0.03, 0], [0, top + 3.0, 0], 0.03, 0.008, sides=6))
    return part


def _perp_pair(d, outward):
    """Axes (y, z) completing a right-handed box frame whose x is d projected off ``outward``."""
    x = _unit(d - np.dot(d, outward) * outward)
    z = outward
    y = np.cross(z, x)
    return y, z


def build_foundation():
    part = Part()
    for c in _corners(0.0):
        part.add_geo(aabox(c + [-0.45, 0.0, -0.45], c + [0.45, TOWER_LEVELS[0], 0.45]))
    return part


def build_platform():
    """Platform in local coordinates (floor at y = 0), placed at PLATFORM_Y by its node."""
    part = Part()
    half = 1.8
    w = tower_half_width(PLATFORM_Y)
    # perimeter channels and support beams from the legs to the corners
    corners = [np.array([sx * half, -0.08, sz * half]) for sx, sz in ((1, 1), (-1, 1), (-1, -1), (1, -1))]
    for q in range(4):
        part.add_geo(beam(corners[q], corners[(q + 1) % 4], 0.08, 0.15, up=Y))
        leg = np.array([np.sign(corners[q][0]) * w, -0.08, np.sign(corners[q][2]) * w])
        part.add_geo(beam(leg, corners[q], 0.08, 0.15, up=Y))
        # knee brace from the leg below
        part.add_geo(beam(leg - Y * 1.2, (leg + corners[q]) / 2, 0.06, 0.06, up=Y))
    # floor grating bars along x with a ladder hatch at x in (-0.35, 0.35), z in (-0.6, -0.1)
    for z in np.arange(-half + 0.075, half, 0.15):
        if -0.6 < z < -0.1:
            part.add_geo(aabox([-half, -0.03, z - 0.05], [-0.35, 0.0, z + 0.05]))
            part.add_geo(aabox([0.35, -0.03, z - 0.05], [half, 0.0, z + 0.05]))
        else:
            part.add_geo(aabox([-half, -0.03, z - 0.05], [half, 0.0, z + 0.05]))
    # handrail: posts, top and mid rails, toe boards
    for q in range(4):
        a, b = corners[q].copy(), corners[(q + 1) % 4].copy()
        a[1] = b[1] = 0.0
        along = _unit(b - a)
        inward = -_unit(np.array([(a + b)[0], 0.0, (a + b)[2]]))
        for t in np.linspace(0, 1, 5)[:-1]:
            p = a + (b - a) * t
            part.add_geo(prism(p, p + Y * 1.1, 0.025, sides=6))
        for h in (0.55, 1.1):
            part.add_geo(prism(a + Y * h - along * 0.03, b + Y * h + along * 0.03, 0.022, sides=6))
        part.add_geo(beam(a + Y * 0.075 + inward * 0.03, b + Y * 0.075 + inward * 0.03, 0.01, 0.15, up=Y))  # toe board
    return part


def build_ladder():
    """Vertical ladder inside the mast, local coordinates, from y = 0 to 31.1."""
    part = Part()
    top = PLATFORM_Y + 1.1
    for x in (-0.2, 0.2):
        for y0 in np.arange(0.0, top - 1e-6, 3.0):
            y1 = min(y0 + 3.0, top)
            part.add_geo(aabox([x - 0.03, y0, -0.01], [x + 0.03, y1, 0.01]))
    for y in np.arange(0.3, top - 0.1, 0.3):
        part.add_geo(prism([-0.2, y, 0.0], [0.2, y, 0.0], 0.014, sides=6))
    for y in np.arange(1.5, top, 3.0):  # stand-offs to the plan bracing
        part.add_geo(beam([-0.2, y, 0.01], [-0.2, y, 0.3], 0.04, 0.04))
        part.add_geo(beam([0.2, y, 0.01], [0.2, y, 0.3], 0.04, 0.04))
    return part


LADDER_Z = -0.35


def build_feeders():
    """12 coax feeders: up the middle of the mast, then out to each antenna's bottom connector."""
    part = Part()
    ys = list(np.arange(0.6, PLATFORM_Y + 0.01, 1.5))
    cable = 0
    for k in range(3):
        m = _sector_matrix(k)
        for j, ax in enumerate(ANTENNA_X):
            cx = -0.165 + 0.11 * (cable % 4)
            cz = 0.22 + 0.09 * (cable // 4)
            yb = PLATFORM_Y + 0.12 + 0.035 * cable
            local_end = [[ax, yb - PLATFORM_Y, 1.84], [ax, 0.45, 1.84], [ax, 0.45, 2.05], [ax, 0.78, 2.05]]
            world_end = transform_points(m, local_end)
            pts = [[cx, y, cz] for y in ys] + [[cx, yb, cz]] + list(world_end)
            part.add_geo(tube(pts, 0.016, sides=6))
            cable += 1
    return part


def build_sector_frame():
    """Antenna mounting frame, sector-local coordinates (floor of the platform at y = 0, +z outward)."""
    part = Part()
    for x in ANTENNA_X:
        part.add_geo(prism([x, 0.35, 1.92], [x, 2.65, 1.92], 0.04, sides=6))
    for y in (0.5, 2.4):
        part.add_geo(prism([-1.25, y, 1.83], [1.25, y, 1.83], 0.04, sides=6))
        for x in ANTENNA_X:  # cross-over clamps
            part.add_geo(aabox([x - 0.06, y - 0.06, 1.8], [x + 0.06, y + 0.06, 1.95]))
        for x in (-0.6, 0.6):
            part.add_geo(beam([x, y, 1.2], [x, y, 1.83], 0.08, 0.08))
    for x in (-0.6, 0.6):
        part.add_geo(prism([x, 0.0, 1.2], [x, 2.55, 1.2], 0.045, sides=6))
        part.add_geo(aabox([x - 0.1, 0.0, 1.1], [x + 0.1, 0.02, 1.3]))
    return part


def build_antenna_panel():
    """Panel antenna 1.4 x 0.30 x 0.12 m centred on the origin, facing +z."""
    part = Part()
    hw, hd, rad, seg = 0.15, 0.06, 0.03, 5
    prof = []
    for cx, cz, a0 in ((hw - rad, hd - rad, 0.0), (-hw + rad, hd - rad, 90.0), (-hw + rad, -hd + rad, 180.0), (hw - rad, -hd + rad, 270.0)):
        for a in np.radians(a0 + np.linspace(0, 90, seg)):
            prof.append((cx + rad * np.cos(a), cz + rad * np.sin(a), np.cos(a), np.sin(a)))
    prof = np.array(prof)
    # note: profile runs counter-clockwise seen from +y: +x -> +z -> -x -> -z
    rows = np.linspace(-0.7, 0.7, 5)
    m = len(prof)
    verts = np.concatenate([np.stack([prof[:, 0], np.full(m, y), prof[:, 1]], 1) for y in rows])
    norms = np.concatenate([np.stack([prof[:, 2], np.zeros(m), prof[:, 3]], 1) for _ in rows])
    i = np.arange(m)
    j = (i + 1) % m
    faces = []
    for r in range(len(rows) - 1):
        a0, b0 = r * m, (r + 1) * m
        # ring runs clockwise around +y, so wind (a_j, a_i, b_i) to face outward
        faces += [np.stack([a0 + j, a0 + i, b0 + i], 1), np.stack([a0 + j, b0 + i, b0 + j], 1)]
    part.add(verts, norms, np.concatenate(faces))
    for y, s in ((0.7, 1.0), (-0.7, -1.0)):
        ring = np.stack([prof[:, 0] * 0.999, np.full(m, y), prof[:, 1] * 0.999], 1)
        centre = np.array([[0.0, y + 0.004 * s, 0.0]])
        v = np.concatenate([centre, ring])
        n = np.tile([0.0, s, 0.0], (m + 1, 1))
        f = np.stack([np.zeros(m, int), 1 + j, 1 + i], 1) if s > 0 else np.stack([np.zeros(m, int), 1 + i, 1 + j], 1)
        part.add(v, n, f)
    for x in (-0.09, -0.03, 0.03, 0.09):  # 4.3-10 connectors on the bottom cap
        part.add_geo(prism([x, -0.7, 0.0], [x, -0.78, 0.0], 0.012, sides=6))
    return part


def build_antenna_clamp():
    """Two brackets from the antenna back (z = -0.06) to the mount pipe (z = -0.13), antenna-local."""
    part = Part()
    for y in (-0.5, 0.5):
        part.add_geo(aabox([-0.05, y - 0.03, -0.085], [0.05, y + 0.03, -0.06]))
        part.add_geo(aabox([-0.015, y - 0.02, -0.13], [0.015, y + 0.02, -0.085]))
        part.add_geo(aabox([-0.06, y - 0.025, -0.19], [0.06, y + 0.025, -0.175]))
        for x in (-0.05, 0.05):
            part.add_geo(prism([x, y, -0.19], [x, y, -0.085], 0.006, sides=6))
    return part


def build_rru():
    """Remote radio unit 0.30 x 0.45 x 0.14 m with cooling fins on its back (-z), centred."""
    part = Part()
    part.add_geo(aabox([-0.15, -0.225, -0.05], [0.15, 0.225, 0.07]))
    for x in np.linspace(-0.13, 0.13, 8):
        part.add_geo(aabox([x - 0.004, -0.2, -0.07], [x + 0.004, 0.2, -0.05]))
    part.add_geo(prism([-0.06, 0.225, 0.0], [-0.06, 0.27, 0.0], 0.01, sides=6))
    part.add_geo(prism([0.06, 0.225, 0.0], [0.06, 0.27, 0.0], 0.01, sides=6))
    part.add_geo(beam([-0.06, 0.27, 0.0], [0.06, 0.27, 0.0], 0.02, 0.02))
    return part


def build_dish():
    """1.2 m shrouded microwave dish facing +z, front of the rim at z = 0."""
    R = 0.6
    r = np.linspace(0, R, 9)
    front = np.stack([r, 0.05 * (1 - (r / R) ** 2)], 1)
    shroud = np.array([[R, 0.0], [R, -0.22]])
    step = np.array([[R, -0.22], [0.5, -0.24]])
    rb = np.linspace(0.5, 0.14, 9)
    back = np.stack([rb, -0.24 - 0.11 * (1 - (rb / 0.5) ** 2)], 1)
    hub_side = np.array([[0.14, back[-1, 1]], [0.14, -0.45]])
    hub_back = np.array([[0.14, -0.45], [0.0, -0.45]])
    part = Part()
    part.add_geo(lathe([front, shroud, step, back, hub_side, hub_back], 96))
    return part


def build_dish_mount():
    part = Part()
    part.add_geo(prism([0, 0, -0.42], [0, 0, -0.72], 0.04, sides=6))
    part.add_geo(prism([0, -0.5, -0.72], [0, 0.5, -0.72], 0.045, sides=6))
    for y in (-0.35, 0.35):
        part.add_geo(aabox([-0.07, y - 0.03, -0.8], [0.07, y + 0.03, -0.64]))
    return part


def make_tower() -> bytes:
    steel = material("galvanised_steel", (0.62, 0.64, 0.66), metallic=1.0, roughness=0.45)
    white = material("radome_white", (0.90, 0.90, 0.88), metallic=0.0, roughness=0.55)
    dark = material("dark_grey", (0.22, 0.23, 0.25), metallic=0.1, roughness=0.5)
    concrete = material("concrete", (0.55, 0.55, 0.52), metallic=0.0, roughness=0.9)

    sb = SceneBuilder("tower")
    sb.geometry("foundation", to_mesh(build_foundation(), concrete, "foundation"))
    sb.geometry("mast", to_mesh(build_mast(), steel, "mast"))
    sb.geometry("platform", to_mesh(build_platform(), steel, "platform"))
    sb.geometry("ladder", to_mesh(build_ladder(), steel, "ladder"))
    sb.geometry("feeders", to_mesh(build_feeders(), dark, "feeders"))
    sb.geometry("sector_frame", to_mesh(build_sector_frame(), steel, "sector_frame"))
    sb.geometry("antenna_panel", to_mesh(build_antenna_panel(), white, "antenna_panel"))
    sb.geometry("antenna_clamp", to_mesh(build_antenna_clamp(), steel, "antenna_clamp"))
    sb.geometry("rru", to_mesh(build_rru(), dark, "rru"))
    sb.geometry("dish", to_mesh(build_dish(), dark, "dish"))
    sb.geometry("dish_mount", to_mesh(build_dish_mount(), steel, "dish_mount"))

    sb.place("foundation", "foundation")
    sb.place("mast", "mast")
    sb.place("platform", "platform", matrix=translation_matrix([0.0, PLATFORM_Y, 0.0]))
    sb.place("ladder", "ladder", matrix=translation_matrix([0.0, 0.0, LADDER_Z]))
    sb.place("feeders", "feeders")
    tilt = rotation_matrix(np.radians(4.0), [1.0, 0.0, 0.0])  # +4 deg about x tips the top outward: mechanical downtilt
    for k in range(3):
        sector = sb.group(f"sector_{k}", matrix=_sector_matrix(k))
        sb.place(f"sector_{k}_frame", "sector_frame", parent=sector)
        for j, x in enumerate(ANTENNA_X):
            ant = sb.group(f"sector_{k}_antenna_{j}", parent=sector, matrix=translation_matrix([x, 1.6, 2.05]) @ tilt)
            sb.place(f"sector_{k}_antenna_{j}_panel", "antenna_panel", parent=ant)
            sb.place(f"sector_{k}_antenna_{j}_clamp", "antenna_clamp", parent=ant)
            sb.place(f"sector_{k}_rru_{j}", "rru", parent=sector, matrix=translation_matrix([x, 0.95, 1.76]))
    for k, (y, sx, sz, scale) in enumerate(((24.0, 1, 1, 1.0), (26.0, -1, 1, 1.0), (22.0, 1, -1, 0.6))):
        w = tower_half_width(y)
        d = _unit(np.array([sx, 0.0, sz]))
        pos = np.array([sx * w, y, sz * w]) + d * 0.72 * scale
        m = translation_matrix(pos) @ rotation_matrix(np.arctan2(d[0], d[2]), Y)
        if scale != 1.0:
            m = m @ scale_matrix(scale)
        dish = sb.group(f"dish_{k}", matrix=m)
        sb.place(f"dish_{k}_reflector", "dish", parent=dish)
        sb.place(f"dish_{k}_mount", "dish_mount", parent=dish)
    return sb.export()


# --------------------------------------------------------------------------------------
# tree
# --------------------------------------------------------------------------------------


def _seg_distance(px, py, ax, ay, bx, by):
    dx, dy = bx - ax, by - ay
    t = np.clip(((px - ax) * dx + (py - ay) * dy) / (dx * dx + dy * dy), 0.0, 1.0)
    return np.hypot(px - (ax + t * dx), py - (ay + t * dy)), t


def leaf_texture(size=256, seed=20240611) -> Image.Image:
    """RGBA leaf cluster: a twig rising from the bottom centre with leaves; transparent background.
    Image row 0 is the top; the twig's base is at the bottom centre (the card's attachment end)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float64) + 0.5
    s = size / 256.0
    rgb = np.zeros((size, size, 3))
    alpha = np.zeros((size, size))

    def over(cov, col):
        nonlocal rgb, alpha
        cov = np.clip(cov, 0.0, 1.0)
        rgb = rgb * (1 - cov[..., None]) + col * cov[..., None]
        alpha = cov + alpha * (1 - cov)

    bark = np.array([0.30, 0.21, 0.13])
    # main twig as a polyline from the bottom centre upwards
    tt = np.linspace(0, 1, 12)
    twig = np.stack([128 * s + 10 * s * np.sin(np.pi * tt * 0.9), size - tt * 215 * s], 1)
    branches = [twig]
    for t0, side in ((0.22, 1), (0.32, -1), (0.45, 1), (0.58, -1), (0.72, 1), (0.82, -1)):
        p = twig[int(t0 * 11)]
        L = (92 - 45 * t0) * s
        ang = np.radians(90 + side * 48)
        q = p + L * np.array([np.cos(ang), -np.sin(ang)])
        branches.append(np.stack([np.linspace(p[0], q[0], 4), np.linspace(p[1], q[1], 4)], 1))

    def draw_twigs(limit_y=None):
        for bi, br in enumerate(branches):
            for a, b in zip(br[:-1], br[1:]):
                d, t = _seg_distance(xx, yy, a[0], a[1], b[0], b[1])
                width = (2.8 if bi == 0 else 1.6) * s * (1.0 - 0.4 * (size - (a[1] + t * (b[1] - a[1]))) / size)
                cov = np.clip(width - d + 0.5, 0, 1)
                if limit_y is not None:
                    cov = cov * (yy > limit_y)
                over(cov, bark)

    draw_twigs()
    # leaves along the twigs, drawn back-to-front
    leaves = []
    for bi, br in enumerate(branches):
        count = 18 if bi == 0 else 9
        for li in range(count):
            t = (0.22 if bi == 0 else 0.15) + (0.78 if bi == 0 else 0.85) * (li + rng.uniform(0.0, 0.6)) / count
            k = min(int(t * (len(br) - 1)), len(br) - 2)
            f = t * (len(br) - 1) - k
            base = br[k] * (1 - f) + br[k + 1] * f
            d = _unit(br[k + 1] - br[k])
            side = 1 if li % 2 == 0 else -1
            ang = np.arctan2(d[1], d[0]) + side * np.radians(rng.uniform(35, 70))
            if li == count - 1:
                ang = np.arctan2(d[1], d[0])  # a terminal leaf
            length = rng.uniform(40, 58) * s
            width = rng.uniform(17, 25) * s
            tint = rng.uniform(-1, 1)
            col = np.array([0.20 + 0.06 * tint, 0.42 + 0.08 * tint, 0.12 + 0.03 * tint]) * rng.uniform(0.85, 1.1)
            leaves.append((base, ang, length, width, col))
    for base, ang, length, width, col in leaves:
        ca, sa = np.cos(ang), np.sin(ang)
        c = base + 0.5 * length * np.array([ca, sa])
        du = (xx - c[0]) * ca + (yy - c[1]) * sa
        dv = -(xx - c[0]) * sa + (yy - c[1]) * ca
        q = np.clip(du / (0.5 * length), -1.0, 1.0)
        half_w = 0.5 * width * (1 - q * q) * (1 + 0.25 * q)
        edge = np.minimum(half_w - np.abs(dv), 0.5 * length - np.abs(du))
        cov = np.clip(edge + 0.5, 0, 1)
        shade = 0.8 + 0.3 * (0.5 - 0.5 * q) + 0.12 * np.clip(dv / (0.5 * width), -1, 1)
        rib = np.clip(1.0 - np.abs(dv) / (0.9 * s), 0, 1) * (np.abs(q) < 0.95)
        leaf_rgb = col * shade[..., None] * (1 - 0.35 * rib[..., None])
        mask = cov > 0
        cov_full = np.where(mask, cov, 0.0)
        rgb = rgb * (1 - cov_full[..., None]) + np.where(mask[..., None], leaf_rgb, 0.0) * cov_full[..., None]
        alpha = cov_full + alpha * (1 - cov_full)
    draw_twigs(limit_y=size * 0.82)  # keep the stem visible where the card attaches
    # transparent texels take the mean leaf colour so filtering/mips do not fringe
    solid = alpha > 0.5
    mean = rgb[solid].mean(axis=0)
    rgb = np.where(alpha[..., None] > 1e-3, rgb / np.maximum(alpha[..., None], 1e-3), mean)
    rgba = np.concatenate([np.clip(rgb, 0, 1), alpha[..., None]], axis=2)
    return Image.fromarray(np.round(rgba * 255).astype(np.uint8), mode="RGBA")


def build_tree(rng):
    bark = Part()
    # trunk: gently curved, tapered, flared at the root
    ys = np.linspace(0.0, 7.0, 16)
    trunk_pts = np.stack([0.12 * np.sin(ys * 0.55), ys, 0.08 * np.sin(ys * 0.37 + 1.0)], 1)
    trunk_r = 0.21 - 0.022 * ys + 0.1 * np.exp(-ys / 0.25)
    bark.add_geo(tube(trunk_pts, trunk_r, sides=12, start_tangent=Y))

    def trunk_at(y):
        return np.array([0.12 * np.sin(y * 0.55), y, 0.08 * np.sin(y * 0.37 + 1.0)])

    tips = []  # (position, outward direction) where foliage clumps go
    golden = np.radians(137.5)
    for b in range(7):
        y0 = 2.6 + b * 0.5 + rng.uniform(-0.1, 0.1)
        az = b * golden + rng.uniform(-0.2, 0.2)
        elev = np.radians(rng.uniform(30, 50))
        length = rng.uniform(1.8, 2.6) * (1.0 - 0.08 * b)
        d = np.array([np.cos(az) * np.cos(elev), np.sin(elev), np.sin(az) * np.cos(elev)])
        start = trunk_at(y0)
        ts = np.linspace(0, 1, 6)
        pts = start + ts[:, None] * length * d + (ts**2)[:, None] * np.array([0.0, 0.35, 0.0])
        radii = (0.085 - 0.01 * b) * (1 - 0.7 * ts)
        bark.add_geo(tube(pts, radii, sides=8))
        tips.append((pts[-1], _unit(pts[-1] - pts[-2])))
        for sub in range(2):
            t0 = 0.45 + 0.25 * sub
            p0 = start + t0 * length * d + t0**2 * np.array([0.0, 0.35, 0.0])
            sa = az + (1 if sub == 0 else -1) * np.radians(rng.uniform(35, 55))
            se = elev + np.radians(rng.uniform(5, 20))
            sd = np.array([np.cos(sa) * np.cos(se), np.sin(se), np.sin(sa) * np.cos(se)])
            sl = rng.uniform(0.8, 1.2)
            s_ts = np.linspace(0, 1, 4)
            spts = p0 + s_ts[:, None] * sl * sd
            bark.add_geo(tube(spts, 0.03 * (1 - 0.6 * s_ts), sides=6))
            tips.append((spts[-1], sd))

    leaves = Part(uv=True)
    centre = np.array([0.0, 5.6, 0.0])
    radii = np.array([2.5, 2.1, 2.5])
    clumps = []
    # clumps at the branch tips
    for p, d in tips:
        clumps.append((p, d))
    # and a shell of clumps over the crown ellipsoid (Fibonacci lattice, jittered)
    n_shell = 240 - len(clumps)
    for i in range(n_shell):
        zf = 1 - 2 * (i + 0.5) / n_shell
        phi = i * golden
        rr = np.sqrt(max(0.0, 1 - zf * zf))
        dirn = np.array([rr * np.cos(phi), zf, rr * np.sin(phi)])
        if dirn[1] < -0.55:  # keep the underside open around the trunk
            dirn[1] = -0.55
            dirn = _unit(dirn)
        depth = rng.uniform(0.72, 1.0)
        p = centre + dirn * radii * depth
        clumps.append((p, _unit(dirn * radii + rng.normal(0, 0.25, 3))))
    for p, d in clumps:
        axis = _unit(d + np.array([0.0, 0.6, 0.0]))
        size = rng.uniform(1.0, 1.4)
        spin = rng.uniform(0, np.pi)
        u0, w0, _ = _frame(axis)
        base = p - axis * size * 0.15  # card bottom (twig base) slightly inside the clump point
        for c in range(3):
            ang = spin + c * np.pi / 3
            s_dir = np.cos(ang) * u0 + np.sin(ang) * w0
            n = np.cross(s_dir, axis)
            mid = base + axis * size * 0.5
            if np.dot(n, mid - centre) < 0:  # face away from the crown centre
                s_dir, n = -s_dir, -n
            hw = size * 0.5
            quad = np.array([base - s_dir * hw, base + s_dir * hw, base + s_dir * hw + axis * size, base - s_dir * hw + axis * size])
            uv = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
            leaves.add(quad, np.tile(n, (4, 1)), [[0, 1, 2], [0, 2, 3]], uv=uv)
    return bark, leaves


def make_tree() -> bytes:
    rng = np.random.default_rng(7)
    bark, leaves = build_tree(rng)
    bark_mat = material("bark", (0.33, 0.24, 0.16), metallic=0.0, roughness=0.9)
    leaf_mat = material(
        "leaves", (1.0, 1.0, 1.0), metallic=0.0, roughness=0.8, texture=leaf_texture(), alpha_mode="MASK", cutoff=0.5, double=True
    )
    sb = SceneBuilder("tree")
    sb.geometry("trunk", to_mesh(bark, bark_mat, "trunk"))
    sb.geometry("foliage", to_mesh(leaves, leaf_mat, "foliage"))
    sb.place("trunk", "trunk")
    sb.place("foliage", "foliage")
    return sb.export()


# --------------------------------------------------------------------------------------
# house
# --------------------------------------------------------------------------------------

TEX = 512
PPM = 38.0  # wall atlas texels per metre
HOUSE_W, HOUSE_D, EAVE, RIDGE = 8.0, 6.0, 3.5, 6.0
ROOF_THICK = 0.15
OVER_EAVE, OVER_GABLE = 0.4, 0.3

SIDING = np.array([0.56, 0.17, 0.13])
TRIM = np.array([0.92, 0.91, 0.87])
GLASS = np.array([0.16, 0.22, 0.29])
DOOR = np.array([0.13, 0.30, 0.22])
PLINTH = np.array([0.46, 0.46, 0.44])
BRICK = np.array([0.52, 0.24, 0.16])
MORTAR = np.array([0.70, 0.68, 0.63])
SLATE = np.array([0.27, 0.29, 0.32])
WOOD = np.array([0.36, 0.27, 0.19])

# wall atlas charts: name -> (x0, y0 (row of the chart's top edge), width m, height m, ppm)
CHARTS = {
    "front": (4.0, 4.0, HOUSE_W, EAVE, PPM),
    "back": (4.0, 141.0, HOUSE_W, EAVE, PPM),
    "east": (4.0, 278.0, HOUSE_D, RIDGE, PPM),
    "west": (240.0, 278.0, HOUSE_D, RIDGE, PPM),
    "chimney": (314.0, 4.0, 2.4, 2.5, 80.0),
    "chimney_top": (314.0, 214.0, 0.6, 0.6, 80.0),
    "floor": (372.0, 214.0, HOUSE_W, HOUSE_D, 8.0),
}
# windows (s0, t0, s1, t1) in wall metres, s from the left seen from outside, t up
WINDOWS = {
    "front": [(1.0, 1.0, 2.2, 2.2), (5.8, 1.0, 7.0, 2.2)],
    "back": [(1.0, 1.0, 2.2, 2.2), (3.4, 1.0, 4.6, 2.2), (5.8, 1.0, 7.0, 2.2)],
    "east": [(2.4, 1.0, 3.6, 2.2), (2.6, 4.0, 3.4, 4.8)],
    "west": [(2.4, 1.0, 3.6, 2.2), (2.6, 4.0, 3.4, 4.8)],
}
DOORS = {"front": (3.5, 0.3, 4.5, 2.3)}


def chart_uv(name, s, t):
    x0, y0, _, h, ppm = CHARTS[name]
    u = (x0 + np.asarray(s) * ppm) / TEX
    row = y0 + (h - np.asarray(t)) * ppm
    return np.stack([u, 1.0 - row / TEX], -1)  # trimesh convention: v up from the bottom


def _chart_pixels(name, pad=2):
    x0, y0, w, h, ppm = CHARTS[name]
    c0, c1 = int(np.floor(x0 - pad)), int(np.ceil(x0 + w * ppm + pad))
    r0, r1 = int(np.floor(y0 - pad)), int(np.ceil(y0 + h * ppm + pad))
    cols = np.arange(c0, c1) + 0.5
    rows = np.arange(r0, r1) + 0.5
    S, T = np.meshgrid((cols - x0) / ppm, h - (rows - y0) / ppm, indexing="xy")
    return (slice(r0, r1), slice(c0, c1)), S, T


def _table(rng, n=256, spread=0.06):
    return 1.0 + rng.uniform(-spread, spread, n)


def _in_rect(S, T, r, grow=0.0):
    s0, t0, s1, t1 = r
    return (S >= s0 - grow) & (S <= s1 + grow) & (T >= t0 - grow) & (T <= t1 + grow)


def paint_wall(S, T, width, windows, door, var):
    plank = np.floor(T / 0.2).astype(np.int64)
    frac = T / 0.2 - plank
    seg = np.floor((S + 0.83 * plank) / 2.4).astype(np.int64)
    tone = var[np.mod(plank * 31 + seg * 17, len(var))]
    shade = np.where(frac < 0.12, 0.62, 0.9 + 0.15 * frac) * tone
    joint = np.abs((S + 0.83 * plank) / 2.4 - np.round((S + 0.83 * plank) / 2.4)) * 2.4 < 0.012
    shade = np.where(joint, shade * 0.7, shade)
    img = SIDING * shade[..., None]
    img = np.where(((S < 0.12) | (S > width - 0.12))[..., None], TRIM * (0.97 + 0.03 * frac)[..., None], img)
    img = np.where((T < 0.3)[..., None], PLINTH * (0.95 + 0.05 * var[np.mod(np.floor(S / 0.4).astype(np.int64), len(var))])[..., None], img)
    for r in windows:
        s0, t0, s1, t1 = r
        sill = (S >= s0 - 0.13) & (S <= s1 + 0.13) & (T >= t0 - 0.16) & (T < t0 - 0.08)
        img = np.where(sill[..., None], TRIM * 0.85, img)
        img = np.where(_in_rect(S, T, r, 0.08)[..., None], TRIM, img)
        glass = _in_rect(S, T, r)
        gleam = 1.0 + 0.25 * np.clip(1 - np.abs((S - s0) - (T - t0) - 0.3) / 0.15, 0, 1)
        img = np.where(glass[..., None], GLASS * gleam[..., None], img)
        cs, ct = (s0 + s1) / 2, (t0 + t1) / 2
        mull = glass & ((np.abs(S - cs) < 0.025) | (np.abs(T - ct) < 0.025))
        img = np.where(mull[..., None], TRIM, img)
    if door is not None:
        s0, t0, s1, t1 = door
        img = np.where(_in_rect(S, T, (s0, 0.0, s1, t1), 0.08)[..., None], TRIM, img)
        inside = _in_rect(S, T, (s0, 0.0, s1, t1))
        boards = 0.92 + 0.08 * np.cos(TAU * (S - s0) / 0.125)
        img = np.where(inside[..., None], DOOR * boards[..., None], img)
        knob = np.hypot(S - (s1 - 0.12), T - 1.05) < 0.035
        img = np.where(knob[..., None], np.array([0.75, 0.62, 0.30]), img)
        step = (S >= s0 - 0.2) & (S <= s1 + 0.2) & (T < 0.3)
        img = np.where(step[..., None], PLINTH * 1.15, img)
    return img


def paint_brick(S, T, var):
    course = np.floor(T / 0.075).astype(np.int64)
    ft = T / 0.075 - course
    x = S / 0.225 + 0.5 * np.mod(course, 2)
    col = np.floor(x).astype(np.int64)
    fx = x - col
    mortar = (ft < 0.16) | (fx < 0.055)
    tone = var[np.mod(course * 13 + col * 7, len(var))]
    img = np.where(mortar[..., None], MORTAR, BRICK * tone[..., None] * (0.92 + 0.1 * ft)[..., None])
    return np.where((T > 2.4)[..., None], PLINTH * 0.9, img)  # concrete crown


def wall_texture(seed=31) -> Image.Image:
    rng = np.random.default_rng(seed)
    var = _table(rng, spread=0.07)
    img = np.tile(SIDING * 0.5, (TEX, TEX, 1))
    for name in ("front", "back", "east", "west"):
        sl, S, T = _chart_pixels(name)
        img[sl] = paint_wall(S, T, CHARTS[name][2], WINDOWS[name], DOORS.get(name), var)
    sl, S, T = _chart_pixels("chimney")
    img[sl] = paint_brick(S, T, var)
    sl, S, T = _chart_pixels("chimney_top")
    img[sl] = np.where((np.maximum(np.abs(S - 0.3), np.abs(T - 0.3)) < 0.16)[..., None], np.array([0.08, 0.07, 0.07]), PLINTH * 0.9)
    sl, S, T = _chart_pixels("floor")
    img[sl] = PLINTH * 0.8
    img = img * (1.0 + rng.normal(0.0, 0.02, (TEX, TEX, 1)))
    return Image.fromarray(np.round(np.clip(img, 0, 1) * 255).astype(np.uint8), mode="RGB")


ROOF_TILE_ROWS = 448  # image rows 0..447: slate field; 448..511: wood for fascia/soffit


def roof_slope_length():
    run = HOUSE_D / 2 + OVER_EAVE
    return float(np.hypot(run, run * (RIDGE - EAVE) / (HOUSE_D / 2)))


def roof_texture(seed=41) -> Image.Image:
    rng = np.random.default_rng(seed)
    var = _table(rng, spread=0.12)
    rows = np.arange(TEX) + 0.5
    cols = np.arange(TEX) + 0.5
    C, R = np.meshgrid(cols, rows, indexing="xy")
    L = roof_slope_length()
    x = C / TEX * (HOUSE_W + 2 * OVER_GABLE)
    e = L - R / ROOF_TILE_ROWS * L  # distance up the slope from the eave
    course = np.floor(e / 0.3).astype(np.int64)
    fe = e / 0.3 - course
    xt = x / 0.25 + 0.5 * np.mod(course, 2)
    col = np.floor(xt).astype(np.int64)
    fx = xt - col
    tone = var[np.mod(course * 29 + col * 11, len(var))]
    shade = np.where(fe < 0.1, 0.45, 0.85 + 0.2 * fe) * np.where(fx < 0.05, 0.6, 1.0) * tone
    img = SLATE * shade[..., None]
    plank = np.floor((R - ROOF_TILE_ROWS) / 16).astype(np.int64)
    wood = WOOD * (var[np.mod(plank * 5, len(var))] * (0.9 + 0.1 * np.cos(TAU * C / 37.0)))[..., None]
    img = np.where((R >= ROOF_TILE_ROWS)[..., None], wood, img)
    img = img * (1.0 + rng.normal(0.0, 0.025, (TEX, TEX, 1)))
    return Image.fromarray(np.round(np.clip(img, 0, 1) * 255).astype(np.uint8), mode="RGB")


def _wall_grid(part, name, origin, right, nu, nv, gable):
    """Wall ``name`` seen from outside: ``origin`` is its bottom-left corner, ``right`` its width vector."""
    right = np.asarray(right, dtype=np.float64)
    width = float(np.linalg.norm(right))
    v, n, f, st = grid(origin, right, Y * EAVE, nu, nv)
    part.add(v, n, f, uv=chart_uv(name, st[:, 0] * width, st[:, 1] * EAVE))
    if gable:
        a = np.asarray(origin, dtype=np.float64) + Y * EAVE
        b = a + right
        c = a + right / 2 + Y * (RIDGE - EAVE)
        v, n, f, bc = tri_grid(a, b, c, nu)
        s = bc[:, 0] * width + bc[:, 1] * width / 2
        t = EAVE + bc[:, 1] * (RIDGE - EAVE)
        part.add(v, n, f, uv=chart_uv(name, s, t))


def _value_noise(rng, shape):
    lattice = rng.uniform(-1, 1, shape)

    def sample(x, y):  # x, y in lattice units
        x0 = np.clip(np.floor(x).astype(np.int64), 0, shape[0] - 2)
        y0 = np.clip(np.floor(y).astype(np.int64), 0, shape[1] - 2)
        fx, fy = x - x0, y - y0
        fx, fy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
        a = lattice[x0, y0] * (1 - fx) + lattice[x0 + 1, y0] * fx
        b = lattice[x0, y0 + 1] * (1 - fx) + lattice[x0 + 1, y0 + 1] * fx
        return a * (1 - fy) + b * fy

    return sample


def build_house():
    walls = Part(uv=True)
    hw, hd = HOUSE_W / 2, HOUSE_D / 2
    _wall_grid(walls, "front", [-hw, 0, hd], [HOUSE_W, 0, 0], 32, 14, False)
    _wall_grid(walls, "back", [hw, 0, -hd], [-HOUSE_W, 0, 0], 32, 14, False)
    _wall_grid(walls, "east", [hw, 0, hd], [0, 0, -HOUSE_D], 24, 14, True)
    _wall_grid(walls, "west", [-hw, 0, -hd], [0, 0, HOUSE_D], 24, 14, True)
    # floor (faces down)
    v, n, f, st = grid([-hw, 0, -hd], [HOUSE_W, 0, 0], [0, 0, HOUSE_D], 4, 3)
    walls.add(v, n, f, uv=chart_uv("floor", st[:, 0] * HOUSE_W, st[:, 1] * HOUSE_D))
    # chimney on the back slope: 0.6 x 0.6 m, y 4.5 .. 7.0
    cx0, cx1, cz0, cz1, cy0, cy1 = 1.9, 2.5, -1.6, -1.0, 4.5, 7.0
    sides = [  # (bottom-left corner seen from outside, right vector)
        ([cx0, cy0, cz1], [0.6, 0, 0]),
        ([cx1, cy0, cz1], [0, 0, -0.6]),
        ([cx1, cy0, cz0], [-0.6, 0, 0]),
        ([cx0, cy0, cz0], [0, 0, 0.6]),
    ]
    for k, (o, r) in enumerate(sides):
        v, n, f, st = grid(o, r, Y * (cy1 - cy0), 3, 12)
        walls.add(v, n, f, uv=chart_uv("chimney", 0.6 * k + st[:, 0] * 0.6, st[:, 1] * (cy1 - cy0)))
    v, n, f, st = grid([cx0, cy1, cz1], [0.6, 0, 0], [0, 0, -0.6], 3, 3)
    walls.add(v, n, f, uv=chart_uv("chimney_top", st[:, 0] * 0.6, st[:, 1] * 0.6))

    roof = Part(uv=True)
    rng = np.random.default_rng(51)
    slope = (RIDGE - EAVE) / hd
    h = ROOF_THICK * np.hypot(1.0, slope)  # vertical thickness of the slab
    run = hd + OVER_EAVE
    xg = hw + OVER_GABLE
    y_eave_under = RIDGE - slope * run
    wood_v0, wood_v1 = 1.0 - 508.0 / TEX, 1.0 - 452.0 / TEX
    noise = _value_noise(rng, (12, 8))
    L = roof_slope_length()
    nu, nv = 34, 18
    for side in (1.0, -1.0):
        # top surface: from the eave corner, u along x (left to right seen from outside), v up the slope
        origin = np.array([-side * xg, y_eave_under + h, side * run])
        eu = np.array([2 * side * xg, 0.0, 0.0])
        ev = np.array([0.0, slope * run, -side * run])
        v, n0, f, st = grid(origin, eu, ev, nu, nv)
        s, t = st[:, 0], st[:, 1]
        edge_m = np.minimum(np.minimum(s, 1 - s) * 2 * xg, np.minimum(t, 1 - t) * L)  # metres to the border
        taper = np.clip(edge_m / 0.3, 0, 1)
        taper = taper * taper * (3 - 2 * taper)
        disp = 0.02 * noise(s * 10.0 + (side < 0) * 0.37, t * 6.0) * taper
        disp = disp + 0.004 * np.sin(TAU * t * L / 0.9 + 1.3 * side) * taper
        pos = v + n0 * disp[:, None]
        P = pos.reshape(nv + 1, nu + 1, 3)
        dPs = np.gradient(P, axis=1)
        dPt = np.gradient(P, axis=0)
        nrm = _unit(np.cross(dPs, dPt)).reshape(-1, 3)
        uv = np.stack([s, 1.0 - (1.0 - t) * ROOF_TILE_ROWS / TEX], 1)
        roof.add(pos, nrm, f, uv=uv)
        # underside (faces down, towards the house), mapped to the wood strip
        o2 = np.array([side * xg, y_eave_under, side * run])
        v, n, f, st = grid(o2, -eu, ev, 4, 2)
        roof.add(v, n, f, uv=np.stack([st[:, 0], wood_v0 + st[:, 1] * (wood_v1 - wood_v0)], 1))
        # fascia board along the eave
        o3 = np.array([-side * xg, y_eave_under, side * run])
        v, n, f, st = grid(o3, eu, Y * h, 8, 1)
        roof.add(v, n, f, uv=np.stack([st[:, 0], wood_v0 + st[:, 1] * (wood_v1 - wood_v0)], 1))
        # verge (gable-end) strips of this slope, one at each end
        for xs in (-1.0, 1.0):
            a = np.array([xs * xg, y_eave_under, side * run])
            top_a = a + Y * h
            ridge_low = np.array([xs * xg, RIDGE, 0.0])
            ridge_top = ridge_low + Y * h
            quad = np.array([a, ridge_low, ridge_top, top_a])
            nrm = np.array([xs, 0.0, 0.0])
            # order so the quad is counter-clockwise seen from +xs
            face_n = np.cross(quad[1] - quad[0], quad[2] - quad[0])
            if np.dot(face_n, nrm) < 0:
                quad = quad[::-1]
            uvq = np.stack([0.5 + 0.5 * quad[:, 2] / run, wood_v0 + (quad[:, 1] - y_eave_under) / (RIDGE + h - y_eave_under) * (wood_v1 - wood_v0)], 1)
            roof.add(quad, np.tile(nrm, (4, 1)), [[0, 1, 2], [0, 2, 3]], uv=uvq)
    return walls, roof


def make_house() -> bytes:
    walls, roof = build_house()
    wall_mat = material("house_walls", (1.0, 1.0, 1.0), metallic=0.0, roughness=0.8, texture=wall_texture())
    roof_mat = material("house_roof", (1.0, 1.0, 1.0), metallic=0.0, roughness=0.7, texture=roof_texture())
    sb = SceneBuilder("house")
    sb.geometry("walls", to_mesh(walls, wall_mat, "walls"))
    sb.geometry("roof", to_mesh(roof, roof_mat, "roof"))
    sb.place("walls", "walls")
    sb.place("roof", "roof")
    return sb.export()


# --------------------------------------------------------------------------------------
# verification
# --------------------------------------------------------------------------------------


def _read_glb(path):
    data = Path(path).read_bytes()
    magic, version, length = struct.unpack_from("<III", data, 0)
    assert magic == 0x46546C67 and version == 2 and length == len(data)
    jlen, jtype = struct.unpack_from("<II", data, 12)
    header = json.loads(data[20 : 20 + jlen])
    blen, btype = struct.unpack_from("<II", data, 20 + jlen)
    binary = data[28 + jlen : 28 + jlen + blen]
    return header, binary


def _raw_accessor(header, binary, index):
    acc = header["accessors"][index]
    view = header["bufferViews"][acc["bufferView"]]
    dtype = {5126: np.float32, 5125: np.uint32, 5123: np.uint16, 5121: np.uint8}[acc["componentType"]]
    width = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}[acc["type"]]
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    arr = np.frombuffer(binary, dtype=dtype, count=acc["count"] * width, offset=start)
    return arr.reshape(acc["count"], width) if width > 1 else arr


def _raw_texel_at(path, mesh_name, point):
    """Independent of trimesh: the texel (glTF UV, origin top-left) at the vertex nearest ``point``."""
    header, binary = _read_glb(path)
    mesh = next(m for m in header["meshes"] if m["name"] == mesh_name)
    prim = mesh["primitives"][0]
    pos = _raw_accessor(header, binary, prim["attributes"]["POSITION"])
    uv = _raw_accessor(header, binary, prim["attributes"]["TEXCOORD_0"])
    i = int(np.argmin(np.linalg.norm(pos - np.asarray(point), axis=1)))
    mat = header["materials"][prim["material"]]
    tex = header["textures"][mat["pbrMetallicRoughness"]["baseColorTexture"]["index"]]
    view = header["bufferViews"][header["images"][tex["source"]]["bufferView"]]
    png = binary[view.get("byteOffset", 0) : view.get("byteOffset", 0) + view["byteLength"]]
    img = np.asarray(Image.open(io.BytesIO(png)))
    h, w = img.shape[:2]
    return img[min(int(uv[i, 1] * h), h - 1), min(int(uv[i, 0] * w), w - 1)]


def _trimesh_texel_at(geom, point):
    """Through trimesh (UV origin bottom-left): the texel at the vertex nearest ``point``."""
    i = int(np.argmin(np.linalg.norm(geom.vertices - np.asarray(point), axis=1)))
    img = np.asarray(geom.visual.material.baseColorTexture)
    h, w = img.shape[:2]
    u, v = geom.visual.uv[i]
    return img[min(int((1 - v) * h), h - 1), min(int(u * w), w - 1)]


def _close(texel, colour, tol=0.12):
    return bool(np.all(np.abs(np.asarray(texel[:3], dtype=np.float64) / 255.0 - colour) < tol))


def verify(out: Path):
    ok = True
    for name in ("tower", "tree", "house"):
        path = out / f"{name}.glb"
        header, _ = _read_glb(path)
        scene = trimesh.load(path, force="scene", process=False)
        parts = scene.dump(concatenate=False)
        flat = sum(len(g.faces) for g in parts)
        stored = sum(len(g.faces) for g in scene.geometry.values())
        lo, hi = scene.bounds
        print(f"{path}  {path.stat().st_size / 1e6:.2f} MB  sha256 {hashlib.sha256(path.read_bytes()).hexdigest()}")
        print(f"  nodes {len(header['nodes'])}, meshes {len(header['meshes'])}, materials "
              f"{[m.get('name') for m in header.get('materials', [])]}")
        print(f"  triangles: {stored} stored, {flat} flattened; bounds {np.round(lo, 3).tolist()} .. {np.round(hi, 3).tolist()}")
        for gname, g in scene.geometry.items():
            mat = g.visual.material
            uv = getattr(g.visual, "uv", None)
            uses = len(scene.graph.geometry_nodes.get(gname, []))
            extra = ""
            if getattr(mat, "alphaMode", None):
                extra = f" alphaMode={mat.alphaMode} cutoff={mat.alphaCutoff} doubleSided={mat.doubleSided}"
            tex = mat.baseColorTexture
            print(f"    {gname:15s} x{uses:<2d} {len(g.faces):6d} tris  material={mat.name}"
                  f" colour={np.round(np.asarray(mat.baseColorFactor) / 255.0, 2).tolist()}"
                  f" uv={'yes' if uv is not None else 'no'} texture={tex.size if tex is not None else None}{extra}")
        if abs(lo[1]) > 1e-4:
            print("  !! does not stand on y = 0")
            ok = False
        for g in parts:  # winding vs normals and outward orientation after flattening
            cross = g.triangles_cross
            dots = np.einsum("ij,ij->i", cross, g.vertex_normals[g.faces].sum(axis=1))
            if (dots <= 0).any():
                print(f"  !! {int((dots <= 0).sum())} faces disagree with their normals")
                ok = False
    # texture orientation checks: (file, mesh, world point, expected colour, label)
    scene = trimesh.load(out / "house.glb", force="scene", process=False)
    walls = scene.geometry["walls"]
    roof = scene.geometry["roof"]
    probes = [
        ("walls", walls, [-2.5, 1.5, HOUSE_D / 2], GLASS, "front window glass"),
        ("walls", walls, [0.25, 1.5, HOUSE_D / 2], DOOR, "front door"),
        ("walls", walls, [-2.5, 3.25, HOUSE_D / 2], SIDING, "siding above the window"),
        ("walls", walls, [HOUSE_W / 2, 4.5, -0.25], GLASS, "east attic window"),
        ("walls", walls, [-3.0, 0.0, HOUSE_D / 2], PLINTH, "plinth at the ground"),
    ]
    for mname, geom, p, colour, label in probes:
        a = _trimesh_texel_at(geom, p)
        b = _raw_texel_at(out / "house.glb", mname, p)
        good = _close(a, colour) and _close(b, colour)
        ok &= good
        print(f"  house texel at {label:26s}: trimesh {a[:3].tolist()} raw-glTF {b[:3].tolist()} {'ok' if good else '!! WRONG'}")
    i_ridge = int(np.argmax(roof.vertices[:, 1] - 0.01 * np.abs(roof.vertices[:, 0])))
    print(f"  roof ridge vertex uv v = {roof.visual.uv[i_ridge, 1]:.3f} (1 = image top)")
    ok &= roof.visual.uv[i_ridge, 1] > 0.99
    tree = trimesh.load(out / "tree.glb", force="scene", process=False).geometry["foliage"]
    img = np.asarray(tree.visual.material.baseColorTexture)
    h, w = img.shape[:2]
    stem = img[int((1 - 0.01) * h), w // 2]
    corner = img[0, 0]
    good = stem[3] > 200 and corner[3] < 10 and stem[0] > stem[1]
    ok &= good
    print(f"  leaf texture: uv(0.5, 0.01) stem RGBA {stem.tolist()}, top-left RGBA {corner.tolist()}, "
          f"alpha coverage {float((img[..., 3] >= 128).mean()):.2f} {'ok' if good else '!! WRONG'}")
    return ok


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent, help="output directory (default: assets/)")
    ap.add_argument("--no-verify", action="store_true", help="skip loading the files back")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    for name, fn in (("tower", make_tower), ("tree", make_tree), ("house", make_house)):
        (args.out / f"{name}.glb").write_bytes(fn())
    if not args.no_verify and not verify(args.out):
        print("verification FAILED", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
