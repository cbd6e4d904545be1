"""Generate the two scenes of ``instlod plan`` (docs/cli.md) and its benchmark (benchmarks/bench_plan.py).

Writes (deterministically: the same bytes on every run)::

    assets/far_towers.json   400 towers 2.7 to 4.3 km from the origin in a 70 degree sector ahead,
                             a camera 40 m up that may be anywhere in a 200 x 200 x 60 m box around
                             it (camera_region), so every tower is 2.5 to 4.5 km from every camera
                             position; its pack at ../out/far_towers/tower.lodpack
    assets/near_tower.json   one tower 60 m ahead of a camera 1.8 m up, flying 40 m toward it
                             (camera_path); its pack at ../out/near_tower/tower.lodpack

Usage: ``python assets/make_plan_scenes.py [--out assets] [--packs ../out]``; then bake the packs
scene-aware (``make bake-assets SCENE=assets/far_towers.json``) and ``instlod plan`` or
``instlod render`` them.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

SEED = 20251215
#: Tower field: ring radii (m) from the origin and half the sector's angle (degrees) about +Y.
FAR_RADII_M = (2700.0, 4300.0)
FAR_HALF_ANGLE_DEG = 35.0
FAR_TOWERS = 400
#: Where the far scene's camera may be (a box around its camera), metres.
FAR_REGION = ([-100.0, -100.0, 20.0], [100.0, 100.0, 80.0])


def far_towers(packs: str, n: int = FAR_TOWERS, seed: int = SEED) -> dict:
    """The far scene (see the module doc): towers placed uniformly by area in the sector."""
    rng = np.random.default_rng(seed)
    r0, r1 = FAR_RADII_M
    r = np.sqrt(rng.uniform(r0 * r0, r1 * r1, n))
    a = np.radians(rng.uniform(-FAR_HALF_ANGLE_DEG, FAR_HALF_ANGLE_DEG, n))
    pos = np.column_stack([r * np.sin(a), r * np.cos(a), np.zeros(n)])
    yaw = rng.uniform(0.0, 360.0, n)
    return {
        "comment": "instlod plan: every tower is 2.5-4.5 km from every camera position "
                   "(written by assets/make_plan_scenes.py)",
        "up": "+Z",
        "packs": {"tower": f"{packs}/far_towers/tower.lodpack"},
        "instances": [{"pack": "tower", "positions": np.round(pos, 1).tolist(),
                       "yaw_deg": np.round(yaw, 1).tolist()}],
        "camera": {"position": [0.0, 0.0, 40.0], "look_at": [0.0, 3500.0, 20.0], "fov_y_deg": 60,
                   "width": 640, "height": 360},
        "camera_region": {"min": FAR_REGION[0], "max": FAR_REGION[1]},
        "lod": {"mode": "error", "error_px": 1.0, "imposter_px": 16, "hysteresis": 0.1},
        "render": {"samples": 16},
    }


def near_tower(packs: str) -> dict:
    """The near scene: one tower 60 m ahead; the camera flies from 100 m to 60 m away."""
    return {
        "comment": "instlod plan: one tower 60 m away keeps LOD0 (written by assets/make_plan_scenes.py)",
        "up": "+Z",
        "packs": {"tower": f"{packs}/near_tower/tower.lodpack"},
        "instances": [{"pack": "tower", "positions": [[0.0, 60.0, 0.0]], "yaw_deg": 22.5}],
        "camera": {"position": [0.0, 0.0, 1.8], "look_at": [0.0, 60.0, 15.0], "fov_y_deg": 60,
                   "width": 640, "height": 360},
        "camera_path": {"positions": [[0.0, -40.0, 1.8], [0.0, 0.0, 1.8]]},
        "lod": {"mode": "error", "error_px": 1.0, "imposter_px": 16, "hysteresis": 0.1},
    }


def write(out: Path, packs: str) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, doc in (("far_towers.json", far_towers(packs)), ("near_tower.json", near_tower(packs))):
        p = out / name
        p.write_text(json.dumps(doc, indent=1) + "\n")
        paths.append(p)
    return paths


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent)
    ap.add_argument("--packs", default="../out", help="where the scenes' packs are, relative to --out")
    args = ap.parse_args()
    for p in write(args.out, args.packs):
        print(p)
