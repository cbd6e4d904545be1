"""Generate the demo scene: towers, trees and houses on rolling terrain over 4 km x 4 km.

Writes (deterministically: the same bytes on every run)::

    assets/demo/terrain.npy                     (257, 257) float32 heights, metres, 16 m spacing
    assets/demo/{towers,trees,houses}.npy       (N, 3) float64 positions (x, y, 0: snapped onto the terrain)
    assets/demo/{towers,trees,houses}_yaw.npy   (N,) float64 degrees
    assets/demo/trees_scale.npy                 (N,) float64
    assets/demo_scene.json                      the scene file (docs/scene-file.md), packs at ../out/
    assets/demo_ground.json                     the same scene from 1.8 m above the ground (the benchmarks')

Usage: ``python assets/make_demo_scene.py [--out assets] [--packs ../out]`` (then bake the packs to
out/tower.lodpack, out/tree.lodpack, out/house.lodpack, as ``make demo`` does, and run ``instlod render``).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

SIZE_M = 4096.0
GRID = 257
SEED = 20240611


def terrain(grid: int = GRID, size: float = SIZE_M) -> np.ndarray:
    """(grid, grid) float32 smooth hills (a sum of a few sinusoids), 0 to ~40 m."""
    y, x = np.meshgrid(np.linspace(0, size, grid), np.linspace(0, size, grid), indexing="ij")
    h = (12.0 * np.sin(x / 610.0) * np.cos(y / 830.0) + 7.0 * np.sin((x + 2.0 * y) / 415.0)
         + 3.0 * np.cos((3.0 * x - y) / 190.0))
    return (h - h.min()).astype(np.float32)


def scatter(rng: np.random.Generator, n: int, lo: float, hi: float, min_gap: float,
            taken: np.ndarray | None = None) -> np.ndarray:
    """(n, 2) points in [lo, hi]^2 at least ``min_gap`` apart (and from ``taken``), by rejection on a grid."""
    pts = [] if taken is None else [tuple(p) for p in taken]
    out = []
    cell = min_gap
    grid: dict = {}
    for p in pts:
        grid.setdefault((int(p[0] // cell), int(p[1] // cell)), []).append(p)
    while len(out) < n:
        cand = rng.uniform(lo, hi, size=(4 * n, 2))
        for c in cand:
            gx, gy = int(c[0] // cell), int(c[1] // cell)
            ok = True
            for dx in (-1, 0, 1):
                for dy in (-1, 0, 1):
                    for q in grid.get((gx + dx, gy + dy), ()):
                        if (q[0] - c[0]) ** 2 + (q[1] - c[1]) ** 2 < min_gap ** 2:
                            ok = False
                            break
            if ok:
                grid.setdefault((gx, gy), []).append(tuple(c))
                out.append(c)
                if len(out) == n:
                    break
    return np.array(out)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent), help="assets folder")
    ap.add_argument("--packs", default="../out", help="pack folder, relative to the scene file")
    ap.add_argument("--towers", type=int, default=400)
    ap.add_argument("--trees", type=int, default=2000)
    ap.add_argument("--houses", type=int, default=150)
    args = ap.parse_args(argv)
    out = Path(args.out)
    demo = out / "demo"
    demo.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(SEED)

    np.save(demo / "terrain.npy", terrain())
    towers = scatter(rng, args.towers, 100.0, SIZE_M - 100.0, 60.0)
    houses = scatter(rng, args.houses, 300.0, SIZE_M - 300.0, 25.0, towers)
    trees = scatter(rng, args.trees, 50.0, SIZE_M - 50.0, 9.0, np.concatenate([towers, houses]))
    for name, xy in (("towers", towers), ("trees", trees), ("houses", houses)):
        pos = np.column_stack([xy, np.zeros(len(xy))]).astype(np.float64)
        np.save(demo / f"{name}.npy", pos)
        np.save(demo / f"{name}_yaw.npy", rng.uniform(0.0, 360.0, len(xy)))
    np.save(demo / "trees_scale.npy", rng.uniform(0.7, 1.4, len(trees)))

    from instlod.runtime.terrain import Terrain  # noqa: PLC0415

    ground = Terrain(terrain(), spacing=SIZE_M / (GRID - 1))

    def height(xy) -> float:
        return float(ground.height_at(np.array([xy[0]]), np.array([xy[1]]))[0])

    # demo_scene.json (make demo's frame): 60 m above the ground near the field's edge, looking down
    # the field through a 20-degree lens onto the ground 500 m ahead: the frame is filled from ~200 m
    # (full-detail towers at the bottom) to the horizon (imposters), with only a strip of sky, so the
    # LOD fall-off shows.
    eye_xy, target_xy = (2048.0, 300.0), (2048.0, 800.0)
    framed = {"position": [eye_xy[0], eye_xy[1], round(height(eye_xy) + 60.0, 3)],
              "look_at": [target_xy[0], target_xy[1], round(height(target_xy), 3)], "fov_y_deg": 20.0}
    # demo_ground.json (the trade-off and runtime benchmarks' scene, docs/tradeoff.md): the same
    # scene from 1.8 m above the ground inside the field, looking across it (most instances far).
    eye_xy, target_xy = (2048.0, 700.0), (2048.0, 2600.0)
    eye_level = {"position": [eye_xy[0], eye_xy[1], round(height(eye_xy) + 1.8, 3)],
                 "look_at": [target_xy[0], target_xy[1], round(height(target_xy) + 12.0, 3)], "fov_y_deg": 50.0}
    packs = args.packs.rstrip("/")
    scene = {
        "comment": "instlod demo: towers, trees and houses on rolling terrain (assets/make_demo_scene.py)",
        "up": "+Z",
        "packs": {"tower": f"{packs}/tower.lodpack", "tree": f"{packs}/tree.lodpack",
                  "house": f"{packs}/house.lodpack"},
        "terrain": {"heights_file": "demo/terrain.npy", "origin": [0.0, 0.0],
                    "spacing": SIZE_M / (GRID - 1), "color": [0.32, 0.38, 0.22]},
        "instances": [
            {"pack": "tower", "positions_file": "demo/towers.npy", "yaw_deg_file": "demo/towers_yaw.npy",
             "on_terrain": True},
            {"pack": "tree", "positions_file": "demo/trees.npy", "yaw_deg_file": "demo/trees_yaw.npy",
             "scale_file": "demo/trees_scale.npy", "on_terrain": True},
            {"pack": "house", "positions_file": "demo/houses.npy", "yaw_deg_file": "demo/houses_yaw.npy",
             "on_terrain": True},
        ],
        "camera": None,
        "lod": {"mode": "error", "error_px": 1.0, "imposter_px": 16.0, "hysteresis": 0.1},
        "render": {"samples": 4},
    }
    for name, camera in (("demo_scene.json", framed), ("demo_ground.json", eye_level)):
        scene["camera"] = {**camera, "width": 1280, "height": 720, "projection": "perspective"}
        (out / name).write_text(json.dumps(scene, indent=2) + "\n", encoding="utf-8")
        print(f"wrote {out / name}: {len(towers)} towers, {len(trees)} trees, {len(houses)} houses")


if __name__ == "__main__":
    main()
