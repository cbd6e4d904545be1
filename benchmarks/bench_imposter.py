#!/usr/bin/env python3
"""Imposter fidelity and cost (a measurement, not a test).

Silhouette fidelity: every tile's alpha mask against an independent silhouette of LOD0 from embreex
rays through the texel centres, orthographic, along the view's forward f from far behind the camera
plane (origins = ``Imposter.texel_points(k) - 3 R f``; the convention itself is checked by the tests).
Rays honour the materials as the bake should: OPAQUE stops a ray; MASK stops it where texture alpha x
factor alpha >= cutoff and is passed through elsewhere; BLEND multiplies the transmittance by
(1 - alpha) and goes on (opacity = 1 - prod(1 - alpha)); back faces are hit too, as the runtime's
tracers and the imposter's views do (``--cull`` passes through those of single-sided materials, as glTF says).  Textures are sampled nearest at full resolution,
``row = (1 - v) H``, repeat wrap.  Reported per mesh, min and mean over the 16 views:

* IoU>0: imposter alpha > 0 against centre-ray opacity > 0 (what the brief asked; MSAA coverage of
  any of 4 samples counts on the imposter side, one centre sample on the ray side);
* IoU.5: alpha >= 0.5 against centre-ray opacity >= 0.5;
* covIoU: alpha >= 0.5 against coverage >= 0.5, coverage = mean opacity of 4 x 4 rays spread over
  the texel: the same definition on both sides, fair to geometry thinner than a texel;
* soft64: sum(min(alpha, coverage)) / sum(max(alpha, coverage)), the IoU of fractional coverage (the
  fair measure for lattices and foliage), against the coverage of 8 x 8 rays a texel; soft16: the same
  against 4 x 4 rays; ceil16: the 4 x 4-ray coverage against the 8 x 8-ray one.  16 rays are a noisy
  estimate of a thin strut's coverage (the tower's ceil16 is ~0.81: no imposter, however exact, scores
  above the reference's own noise), so the targets are read on soft64; area: sum(alpha) /
  sum(64-ray coverage) over all views;
* depth err/R: median |imposter depth - centre-ray depth| / radius on texels both see.

Cost: the imposter stage (``bake_imposter``, tile 128, renderer created per call as in the pipeline),
best (least disturbed: the machine is shared) of ``--repeat`` calls after one warm-up call in this
process, against triangle count; plus a sweep over icospheres of 5k..1.3M triangles and over tiles.

Meshes: ``assets/*.glb`` (made by ``assets/make_assets.py``) and the real meshes in
``../shared/realassets``; missing ones are skipped.

    .venv/bin/python benchmarks/bench_imposter.py [--tile 128] [--repeat 3] [--only NAME,...] [--no-sweep]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
REAL = ROOT.parent / "shared" / "realassets"


#: Closed, opaque objects, for which the target IoU >= 0.97 at 128 px applies.  Not: tower (a lattice of
#: struts thinner than a texel), tree / pine_tree (alpha cards), spider (thin legs, open), soup (loose
#: triangles).
SOLID = {"house", "BoxTextured", "Duck", "CesiumMilkTruck", "spot_triangulated"}


def sources() -> list[tuple[str, Path]]:
    out = [(p.stem, p) for p in sorted((ROOT / "assets").glob("*.glb"))]
    for rel in ("BoxTextured.glb", "Duck.glb", "CesiumMilkTruck.glb", "pine_tree.glb",
                "spot/spot_triangulated.obj", "spider/spider.obj", "soup.stl"):
        p = REAL / rel
        if p.exists():
            out.append((p.stem, p))
        else:
            print(f"skip {p} (missing)", file=sys.stderr)
    return out


def load(path: Path):
    from instlod.bake.load import load_mesh
    from instlod.bake.pipeline import bounds_of

    src = load_mesh(path)
    b = bounds_of(src.lod0.positions.astype(np.float64))
    return src.lod0, src.materials, np.asarray(b["center"]), b["radius"]


class Imp:
    """The reader's geometry functions over a bake's entry, without writing a pack."""

    def __init__(self, entry, arrays):
        from instlod.runtime.imposter import Imposter

        class _Pack:
            path = "<memory>"

            def blob(self, name):
                return arrays[name]

        self.imp = Imposter(_Pack(), entry)


class RayCaster:
    """LOD0 in an embreex scene (rebased on ``center``), traced with the materials' alpha."""

    def __init__(self, lod0, materials, center, radius, *, cull=False):
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        self.lod0, self.materials, self.center, self.radius = lod0, materials, center, radius
        self.cull = cull
        self.scene = rtcore_scene.EmbreeScene()
        TriangleMesh(self.scene, (lod0.positions.astype(np.float64) - center).astype(np.float32),
                     lod0.indices.astype(np.int32))
        self.face_mat = lod0.face_materials()
        self.alpha_tex = [None if (m.texture is None or lod0.uvs is None) else m.texture[..., 3] / 255.0
                          for m in materials]

    def _alpha(self, prim, u, v):
        """Material alpha at each hit (factor x nearest full-resolution texel)."""
        a = np.ones(prim.size)
        mats = self.face_mat[prim]
        for mi, m in enumerate(self.materials):
            sel = mats == mi
            if not sel.any() or m.alpha_mode == "OPAQUE":
                continue
            a[sel] = float(m.base_color_factor[3])
            tex = self.alpha_tex[mi]
            if tex is not None:
                tri = self.lod0.indices[prim[sel]]
                uvs = self.lod0.uvs
                uv = ((1 - u[sel] - v[sel])[:, None] * uvs[tri[:, 0]] + u[sel][:, None] * uvs[tri[:, 1]]
                      + v[sel][:, None] * uvs[tri[:, 2]])
                h, w = tex.shape
                col = np.floor(np.mod(uv[:, 0], 1.0) * w).astype(int).clip(0, w - 1)
                row = np.floor(np.mod(1.0 - uv[:, 1], 1.0) * h).astype(int).clip(0, h - 1)
                a[sel] *= tex[row, col]
        return a, mats

    def trace(self, origins, direction):
        """(opacity (N,), depth of the first surface not cut out (N,), +inf on a miss) of rays from
        object-space ``origins`` along ``direction``.  OPAQUE stops a ray; MASK stops it where alpha >=
        cutoff and is skipped elsewhere; BLEND multiplies the transmittance by (1 - alpha) and goes on.
        With ``cull``, back faces (Ng . direction > 0) of single-sided materials are skipped, as glTF
        says; by default they are not, as the runtime's tracers and the imposter's views do."""
        n = len(origins)
        o = origins - self.center
        trans = np.ones(n)
        first = np.full(n, np.inf)
        travelled = np.zeros(n)
        todo = np.arange(n)
        d32 = np.asarray(direction, np.float32)
        for _ in range(128):
            if not todo.size:
                break
            res = self.scene.run(o[todo].astype(np.float32), np.tile(d32, (todo.size, 1)), output=1)
            hit = res["geomID"] >= 0
            todo, prim, tfar = todo[hit], res["primID"][hit], res["tfar"][hit].astype(np.float64)
            a, mats = self._alpha(prim, res["u"][hit].astype(np.float64), res["v"][hit].astype(np.float64))
            modes = np.array([m.alpha_mode for m in self.materials])[mats]
            cut = np.array([m.alpha_cutoff for m in self.materials])[mats]
            if self.cull:
                single = ~np.array([m.double_sided for m in self.materials])[mats]
                back = (res["Ng"][hit].astype(np.float64) @ np.asarray(direction, np.float64)) > 0
                a = np.where(single & back, 0.0, a)
                modes = np.where(single & back, "BLEND", modes)  # a skipped surface: alpha 0, go on
            stop = (modes == "OPAQUE") | ((modes == "MASK") & (a >= cut))
            counts = stop | ((modes == "BLEND") & (a > 0.5 / 255))
            depth_here = travelled[todo] + tfar
            first[todo] = np.where(counts & np.isinf(first[todo]), depth_here, first[todo])
            trans[todo] = np.where(stop, 0.0, np.where(modes == "BLEND", trans[todo] * (1 - a), trans[todo]))
            go = ~stop & (trans[todo] > 1e-3)
            step = tfar[go] + 1e-5 * self.radius
            cont = todo[go]
            o[cont] += step[:, None] * np.asarray(direction, np.float64)
            travelled[cont] += step
            todo = cont
        return 1.0 - trans, first


def ray_silhouettes(caster, imp, supersample=4):
    """Per view: centre-ray opacity (V, T, T), centre-ray depth from the centre plane (V, T, T), and
    the coverage (V, T, T) = mean opacity of ``supersample``^2 rays spread evenly over each texel."""
    t, v = imp.tile, imp.n_views
    back = 3.0 * caster.radius
    centre = np.zeros((v, t, t))
    depth = np.full((v, t, t), np.inf)
    cover = np.zeros((v, t, t))
    texel = 2.0 * imp.half_extent / t
    offs = (np.arange(supersample) + 0.5) / supersample - 0.5
    for k in range(v):
        f, r, u = imp.basis(k)
        pts = imp.texel_points(k)
        op, dep = caster.trace((pts - back * f).reshape(-1, 3), f)
        centre[k], depth[k] = op.reshape(t, t), dep.reshape(t, t) - back
        acc = np.zeros((t, t))
        for oy in offs:
            for ox in offs:
                sub = pts + texel * (ox * r - oy * u) - back * f
                acc += caster.trace(sub.reshape(-1, 3), f)[0].reshape(t, t)
        cover[k] = acc / supersample ** 2
    return centre, depth, cover


def soft_iou(a, b):
    """(V,) sum(min(a, b)) / sum(max(a, b)) per view of fractional coverages (V, T, T) in [0, 1]."""
    return np.minimum(a, b).sum(axis=(1, 2)) / np.maximum(np.maximum(a, b).sum(axis=(1, 2)), 1e-12)


def iou(a, b):
    union = (a | b).sum(axis=(1, 2))
    return np.where(union > 0, (a & b).sum(axis=(1, 2)) / np.maximum(union, 1), 1.0)


def timed_bake(lod0, materials, center, radius, tile, repeat):
    from instlod.bake.atlas import bake_imposter

    times, result = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        result = bake_imposter(lod0, materials, center=center, radius=radius, tile=tile)
        times.append(time.perf_counter() - t0)
    return min(times), result  # the least disturbed run: the machine is shared


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tile", type=int, default=128)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--only", default="")
    ap.add_argument("--no-sweep", action="store_true")
    ap.add_argument("--cull", action="store_true",
                    help="ground-truth rays pass through back faces of single-sided materials (glTF's rule)")
    args = ap.parse_args(argv)
    only = {s for s in args.only.split(",") if s}

    import trimesh

    from instlod.bake.atlas import bake_imposter
    from instlod.bake.mesh import LevelData, MaterialData

    t0 = time.perf_counter()
    warm = trimesh.creation.icosphere(subdivisions=2)
    bake_imposter(LevelData(warm.vertices.astype(np.float32), warm.faces.astype(np.uint32),
                            groups=[(0, 0, len(warm.faces))]), [MaterialData()], center=np.zeros(3), radius=1.0)
    first = time.perf_counter() - t0
    print(f"first bake in the process (imports, context, shader compile): {first:.2f} s\n")

    rows = []
    hdr = (f"{'mesh':<20} {'tris':>7} {'alpha':>5} | {'IoU>0 min':>9} {'mean':>6} | {'IoU.5 min':>9} {'mean':>6} | "
           f"{'covIoU min':>10} {'mean':>6} | {'soft64 min':>10} {'mean':>6} | {'soft16 min':>10} {'ceil16':>6} | "
           f"{'area':>6} | {'depth err/R':>11} {'time s':>7}")
    print(hdr)
    print("-" * len(hdr))
    for name, path in sources():
        if only and name not in only:
            continue
        try:
            lod0, mats, center, radius = load(path)
        except Exception as err:  # a loader failure is a finding, not a crash of the benchmark
            print(f"{name:<20} load failed: {err}")
            continue
        seconds, (entry, arrays, _) = timed_bake(lod0, mats, center, radius, args.tile, args.repeat)
        imp = Imp(entry, arrays).imp
        caster = RayCaster(lod0, mats, center, radius, cull=args.cull)
        centre, ray_depth, cover = ray_silhouettes(caster, imp)
        _, _, cover64 = ray_silhouettes(caster, imp, supersample=8)
        alpha = imp.albedo[..., 3]
        i0 = iou(alpha > 0, centre > 0)
        i5 = iou(alpha >= 128, centre >= 0.5)
        ic = iou(alpha >= 128, cover >= 0.5)
        af = alpha / 255.0
        soft = soft_iou(af, cover64)
        soft16 = soft_iou(af, cover)
        ceil16 = soft_iou(cover, cover64)
        area = af.sum() / max(cover64.sum(), 1e-12)
        both = np.isfinite(ray_depth) & np.isfinite(imp.depth)
        derr = np.abs(imp.depth[both] - ray_depth[both]) / radius
        modes = sorted({m.alpha_mode for m in mats})
        kind = "/".join(mm[0] for mm in modes)  # O, M, B
        solid = name in SOLID
        rows.append((name, lod0.triangles, solid, i0.min(), i5.min(), ic.min(), seconds, soft.min()))
        print(f"{name:<20} {lod0.triangles:>7} {kind:>5} | {i0.min():>9.4f} {i0.mean():>6.3f} | {i5.min():>9.4f} "
              f"{i5.mean():>6.3f} | {ic.min():>10.4f} {ic.mean():>6.3f} | {soft.min():>10.4f} {soft.mean():>6.3f} | "
              f"{soft16.min():>10.4f} {ceil16.min():>6.3f} | {area:>6.3f} | {np.median(derr):>11.2e} {seconds:>7.3f}")
    solid = [r for r in rows if r[2]]
    if solid:
        print(f"\nmin over solid meshes ({', '.join(r[0] for r in solid)}) at {args.tile} px: IoU(alpha>0 vs centre ray) "
              f"{min(r[3] for r in solid):.4f}, IoU(alpha>=0.5 vs centre ray) {min(r[4] for r in solid):.4f}, "
              f"IoU(alpha>=0.5 vs 16-ray coverage>=0.5) {min(r[5] for r in solid):.4f}; soft IoU vs 64-ray coverage "
              f"{min(r[7] for r in solid):.4f}  (target >= 0.97)")
    thin = [r for r in rows if r[0] in ("tower", "pine_tree")]
    if thin:
        print("soft IoU vs 64-ray coverage, min over views: "
              + ", ".join(f"{r[0]} {r[7]:.4f}" for r in thin) + "  (target >= 0.9)")

    if args.no_sweep:
        return
    print(f"\nimposter stage vs triangle count (icospheres, tile {args.tile}, best of {args.repeat}):")
    print(f"{'triangles':>10} {'seconds':>8}")
    for sub in (4, 5, 6, 7, 8):
        s = trimesh.creation.icosphere(subdivisions=sub)
        lv = LevelData(s.vertices.astype(np.float32), s.faces.astype(np.uint32),
                       s.vertex_normals.astype(np.float32), groups=[(0, 0, len(s.faces))])
        sec, _ = timed_bake(lv, [MaterialData()], np.zeros(3), 1.0, args.tile, args.repeat)
        print(f"{len(s.faces):>10} {sec:>8.3f}")
    print(f"\nimposter stage vs tile (icosphere 20,480 triangles, best of {args.repeat}):")
    s = trimesh.creation.icosphere(subdivisions=5)
    lv = LevelData(s.vertices.astype(np.float32), s.faces.astype(np.uint32), s.vertex_normals.astype(np.float32),
                   groups=[(0, 0, len(s.faces))])
    for tile in (64, 128, 256, 512):
        sec, _ = timed_bake(lv, [MaterialData()], np.zeros(3), 1.0, tile, args.repeat)
        print(f"{tile:>10} {sec:>8.3f}")


if __name__ == "__main__":
    main()
