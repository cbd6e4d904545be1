"""The stored per-level error of a real bake against an independent dense measurement (issue 11).

What the pack stores (``docs/pack-format.md``, ``bake/decimate.py: Reference``): the symmetric
Hausdorff distance between a level and LOD0, in object units, sampled both ways -- from LOD0 to the
level and from the level to LOD0, each way every vertex of the sampled mesh plus
``settings.hausdorff_samples`` points spread by area (seeded), each measured to the other surface with
pymeshlab's point-to-mesh distance.  ``error_max`` is the largest of all those distances,
``error_rms`` the RMS over all of them (vertices and area points alike).

Measured again here with nothing of the bake's: libigl's AABB closest-point query
(``igl.point_mesh_squared_distance``, exact point-to-triangle distances in float64), on samples drawn
here with numpy (a seeded generator, a multinomial draw of 1,000,000 points a way by triangle area,
uniform barycentric coordinates by the fold rule), plus every vertex of each surface, as the bake
samples them (no edge points: the bake takes none).  The surfaces are what the pack holds:
LOD0's positions and indices are what was decimated (a glTF scene is flattened by the bake, so the
pack's LOD0 is the reference, not the file), each level's what was stored.

- ``error_max`` must be within 1.25x of the independent maximum, both ways.  The bake samples fewer
  points, so its maximum is at most the dense one (up to float32) and the ratio says how much of the
  error its samples miss.
- ``error_rms`` is an RMS over the bake's sample set, in which every vertex weighs as much as an area
  point: at 30,000 area points a side a mesh's vertices are a few per cent of the samples, and they
  are where a decimated surface is farthest from LOD0.  The same quantity is measured here (every
  distinct vertex position, plus the area points' mean square weighted as the bake's
  ``hausdorff_samples`` points), within 1.25x; and the plain area-weighted surface RMS (what the
  name suggests) must be within 1.25x too.  Measured (libigl 2.6.3, pymeshlab 2025.7): error_max
  0.91-1.00 of the dense maximum (pine_tree LOD2 the lowest: 30,000 points a side miss 9 % of the
  farthest distance from LOD0 to the level); error_rms 0.99-1.01 of the same quantity, but up to 1.23 of the surface
  RMS (CesiumMilkTruck LOD1: its 2,894 vertices, 5 % of the samples, are ~3.5x as far from the other
  surface as its area points, in RMS), close to the bound.
- The vertices are each material group's distinct positions, as the bake's groups hold them: with
  the area points that makes exactly the bake's ``error_samples`` on every level here but
  CesiumMilkTruck's LOD2 (2,234 vertices against the bake's 2,354: decimated per group, measured,
  then re-unwrapped into one group, which merges the positions the groups shared; the same surface,
  so no effect on the max, well under 1 % on the RMS).

One test per mesh under ``../shared/realassets``, baked with the pipeline's normal level ratios (no
imposter: it does not touch the levels).  A mesh the bake keeps at one level (nothing to decimate:
BoxTextured's 12 triangles, soup's 100 disconnected triangles) skips, with the bake's own note as the
reason.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from meshes import REALASSETS

from instlod.bake.pipeline import BakeSettings, bake_file
from instlod.bake.sources import SUPPORTED
from instlod.runtime.pack import load_pack

igl = pytest.importorskip("igl", reason="libigl (the independent closest-point engine) is not installed: "
                                       "pip install libigl (the test extra has it)")

#: Area samples per surface per level, each way (the issue asks for >= 1M).
DENSE = 1_000_000
#: The largest ratio allowed between the stored and the independent value, either way round.
BOUND = 1.25


def _meshes() -> list:
    if not REALASSETS.is_dir():
        return [pytest.param(None, marks=pytest.mark.skip(reason=f"{REALASSETS} not present"), id="no-realassets")]
    found = sorted(p for p in REALASSETS.rglob("*") if p.is_file() and p.suffix.lower() in SUPPORTED
                   and not any(part.startswith(".") for part in p.relative_to(REALASSETS).parts))
    return [pytest.param(p, id=str(p.relative_to(REALASSETS))) for p in found]


def area_samples(positions: np.ndarray, faces: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` points uniform by area on the triangles (positions (V, 3) float64, faces (F, 3)): a
    multinomial count per triangle (probability area / total), then uniform barycentric coordinates
    (u, v folded back into the triangle when u + v > 1).  The points come out grouped by triangle,
    which keeps libigl's tree queries local (3x faster than in random order)."""
    a, b, c = positions[faces[:, 0]], positions[faces[:, 1]], positions[faces[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    counts = rng.multinomial(n, area / area.sum())
    tri = np.repeat(np.arange(len(faces)), counts)
    u, v = rng.random(n), rng.random(n)
    fold = u + v > 1.0
    u[fold], v[fold] = 1.0 - u[fold], 1.0 - v[fold]
    return a[tri] + u[:, None] * (b[tri] - a[tri]) + v[:, None] * (c[tri] - a[tri])


def distances(points: np.ndarray, positions: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unsigned distance from each point to the triangle mesh, libigl (float64, exact per triangle)."""
    sq, _, _ = igl.point_mesh_squared_distance(np.ascontiguousarray(points, np.float64),
                                               np.ascontiguousarray(positions, np.float64),
                                               np.ascontiguousarray(faces, np.int64))
    return np.sqrt(np.maximum(sq, 0.0))


def vertices(positions: np.ndarray, faces: np.ndarray, groups) -> np.ndarray:
    """The vertices the bake samples: each material group's distinct positions (the pack splits them
    per wedge; the bake measures groups of merged positions, a position shared by two groups in each)."""
    return np.concatenate([np.unique(positions[np.unique(faces[first:first + count])], axis=0)
                           for _, first, count in groups])


def one_way(src: tuple, dst: tuple, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(distances of src's vertices to dst, distances of DENSE area points of src to dst)."""
    pos, faces, groups = src
    return (distances(vertices(pos, faces, groups), *dst[:2]),
            distances(area_samples(pos, faces, DENSE, rng), *dst[:2]))


def independent(lod0: tuple, level: tuple, n_bake: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    v01, a01 = one_way(lod0, level, rng)
    v10, a10 = one_way(level, lod0, rng)
    sq_bake = (v01 @ v01 + v10 @ v10 + n_bake * (np.mean(a01 * a01) + np.mean(a10 * a10)))
    return {"max": float(max(v01.max(), a01.max(), v10.max(), a10.max())),
            "max_01": float(max(v01.max(), a01.max())), "max_10": float(max(v10.max(), a10.max())),
            "rms_bake_def": math.sqrt(sq_bake / (len(v01) + len(v10) + 2 * n_bake)),
            "rms_surface": math.sqrt((np.mean(a01 * a01) + np.mean(a10 * a10)) / 2),
            "vertices": len(v01) + len(v10)}


def ratio_ok(stored: float, measured: float) -> tuple[float, bool]:
    if stored == measured:
        return 1.0, True
    if stored <= 0 or measured <= 0:
        return math.inf, False
    r = stored / measured
    return r, r <= BOUND and 1 / r <= BOUND


@pytest.mark.parametrize("src", _meshes())
def test_stored_error_is_within_1_25x_of_a_dense_libigl_measurement(src, tmp_path):
    settings = BakeSettings(imposter=False)  # the normal ratios and sample count
    out = tmp_path / "m.lodpack"
    result = bake_file(src, out, settings)
    pack = load_pack(out)
    if len(pack.levels) < 2:
        pytest.skip(f"{src.name}: the bake kept LOD0 only, no level to check ({'; '.join(result['warnings'])})")
    n_bake = pack.manifest["settings"]["hausdorff_samples"]
    l0 = pack.levels[0]
    lod0 = (l0.positions.astype(np.float64), l0.indices.astype(np.int64), l0.groups)
    rows, bad = [], []
    for lv in pack.levels[1:]:
        level = (lv.positions.astype(np.float64), lv.indices.astype(np.int64), lv.groups)
        m = independent(lod0, level, n_bake, seed=lv.index)
        n_stored = pack.manifest["levels"][lv.index]["error_samples"]
        checks = {"error_max": ratio_ok(lv.error_max, m["max"]),
                  "error_rms": ratio_ok(lv.error_rms, m["rms_bake_def"]),
                  "error_rms against the surface RMS": ratio_ok(lv.error_rms, m["rms_surface"])}
        rows.append(f"LOD{lv.index}: error_max {lv.error_max:.6g} vs {m['max']:.6g} (LOD0->level "
                    f"{m['max_01']:.6g}, level->LOD0 {m['max_10']:.6g}) ratio {checks['error_max'][0]:.4f}; "
                    f"error_rms {lv.error_rms:.6g} vs {m['rms_bake_def']:.6g} (bake's weighting) ratio "
                    f"{checks['error_rms'][0]:.4f}, vs {m['rms_surface']:.6g} (surface) ratio "
                    f"{checks['error_rms against the surface RMS'][0]:.4f}; error_samples {n_stored}, "
                    f"vertices {m['vertices']} + 2 x {n_bake}")
        bad += [f"LOD{lv.index} {k}: ratio {r:.4f}" for k, (r, ok) in checks.items() if not ok]
    print(f"\n{src.name}:\n  " + "\n  ".join(rows))
    assert not bad, f"{src.name}: stored error not within {BOUND}x of libigl's: {bad}\n  " + "\n  ".join(rows)
