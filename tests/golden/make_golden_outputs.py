"""Golden outputs of the toolchain: a bake of a small fixed mesh, a rendered frame of a small scene, the
``instlod bench`` rows and ``instlod info --json`` of the golden pack.  ``tests/test_golden_outputs.py``
recomputes them and compares with what is stored here, with the tolerances stated there.

    python tests/golden/make_golden_outputs.py        # rewrite outputs.json and outputs.npz

Regenerate only for an intended change of the output (a new decimator version, a changed atlas
convention, ...), and say in the commit which numbers moved and why.  Everything is made by code: the
mesh (a bumpy sphere with a trunk), the packs of the scene (written directly, no bake) and the scene.
"""
from __future__ import annotations

import hashlib
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
TESTS = HERE.parent
OUTPUTS_JSON = HERE / "outputs.json"
OUTPUTS_NPZ = HERE / "outputs.npz"

if str(TESTS) not in sys.path:
    sys.path.insert(0, str(TESTS))


# ----------------------------------------------------------------------------------------------
# The golden bake
# ----------------------------------------------------------------------------------------------

def bake_settings():
    from instlod.bake.pipeline import BakeSettings

    return BakeSettings(ratios=(0.5, 0.1), imposter=True, imposter_tile_px=32, hausdorff_samples=4000)


def bake_source(folder: Path) -> Path:
    """A bumpy unit sphere (seeded) on a box trunk: 372 triangles, two materials, as OBJ + MTL."""
    from meshes import box, uv_sphere

    v, f = uv_sphere(10, 20, bumps=0.04, seed=5, center=(0.0, 1.6, 0.0))
    tv, tf = box((-0.12, 0.0, -0.12), (0.12, 0.7, 0.12))
    lines = ["mtllib tree.mtl"]
    lines += [f"v {x!r} {y!r} {z!r}" for x, y, z in np.concatenate([v, tv]).tolist()]
    lines.append("usemtl crown")
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in f.tolist()]
    lines.append("usemtl trunk")
    lines += [f"f {a + 1 + len(v)} {b + 1 + len(v)} {c + 1 + len(v)}" for a, b, c in tf.tolist()]
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "tree.mtl").write_text("newmtl crown\nKd 0.2 0.6 0.25\nnewmtl trunk\nKd 0.45 0.3 0.15\n")
    src = folder / "tree.obj"
    src.write_text("\n".join(lines) + "\n")
    return src


def manifest_schema(obj, path="") -> list[str]:
    """Every key path of a manifest with its JSON type ("levels[].error_max: number"); blob tables by
    blob name.  A field added, removed, renamed or retyped changes it."""
    out = []
    if isinstance(obj, dict):
        for k in sorted(obj):
            out += manifest_schema(obj[k], f"{path}.{k}" if path else k)
    elif isinstance(obj, list):
        kinds = sorted({json.dumps(manifest_schema(x, "")) for x in obj})
        out.append(f"{path}: list")
        for k in kinds:
            out += [f"{path}[].{s}" if s and not s.startswith(":") else f"{path}[]{s}" for s in json.loads(k)]
        out = sorted(set(out), key=out.index)
    else:
        kind = {bool: "bool", int: "number", float: "number", str: "string", type(None): "null"}[type(obj)]
        out.append(f"{path}: {kind}" if path else f": {kind}")
    return out


def array_sha256(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()


def bake_outputs(folder: Path) -> tuple[dict, dict]:
    """Bake the golden mesh; (figures as JSON, arrays) of the pack."""
    from instlod.bake.pipeline import bake_file
    from instlod.runtime.pack import load_pack

    src = bake_source(folder)
    out = folder / "tree.lodpack"
    bake_file(src, out, bake_settings())
    pack = load_pack(out)
    m = pack.manifest
    imp = pack.imposter
    alpha = imp.albedo[..., 3]
    depth = np.where(alpha > 0, imp.depth, np.nan).astype(np.float32)
    lv0 = pack.levels[0]
    figures = {
        "levels": [{k: e[k] for k in ("index", "triangles", "vertices", "error_max", "error_rms", "error_samples",
                                      "ratio", "area_ratio", "uv_source")}
                   | {"groups": e["groups"]} for e in m["levels"]],
        "bounds": m["bounds"],
        "materials": m["materials"],
        "hygiene": m["hygiene"],
        "settings": m["settings"],
        "lod0_sha256": {"positions": array_sha256(lv0.positions), "indices": array_sha256(lv0.indices),
                        "normals": array_sha256(lv0.normals)},
        "imposter": {k: v for k, v in m["imposter"].items() if k != "blobs"},
        "coverage_per_view": (alpha > 0).mean(axis=(1, 2)).tolist(),
        "schema": manifest_schema({k: v for k, v in m.items() if k != "blobs"}),
        "blobs": {name: {"dtype": b["dtype"], "shape": b["shape"], "encoding": b["encoding"]}
                  for name, b in sorted(m["blobs"].items())},
    }
    arrays = {"bake_alpha": alpha, "bake_depth": depth.astype(np.float16),
              "bake_albedo": imp.albedo[..., :3]}
    return figures, arrays


# ----------------------------------------------------------------------------------------------
# The golden frame
# ----------------------------------------------------------------------------------------------

#: Terrain heights of the golden scene: 8 x 8 samples 4 units apart from (-12, -6), a tilted bowl.
def scene_heights() -> np.ndarray:
    r, c = np.mgrid[0:8, 0:8]
    return 0.15 * c + 0.05 * (r - 3.5) ** 2


def render_scene(folder: Path) -> Path:
    """A small scene: boxes (2 levels and an imposter) on a 4 x 4 grid on the terrain (LOD1 near,
    imposters far), a near box, a BLEND glass pane and a MASK leaf with a striped texture in front;
    96 x 64 camera."""
    from packs import box_pack, make_pack

    folder.mkdir(parents=True, exist_ok=True)
    box_pack(folder / "box.lodpack", n_levels=2, errors=[0.0, 0.02], imposter=True)
    quad = (np.array([[-1, 0, 0], [1, 0, 0], [1, 2, 0], [-1, 2, 0]], np.float32), np.array([[0, 1, 2], [0, 2, 3]]),
            np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32))
    glass = [{"name": "glass", "base_color_factor": [0.3, 0.5, 0.9, 0.45], "alpha_mode": "BLEND",
              "alpha_cutoff": 0.5, "double_sided": True, "base_color_texture": None}]
    make_pack(folder / "glass.lodpack", [quad], errors=[0.0], materials=glass)
    tex = np.full((4, 8, 4), 255, np.uint8)
    tex[..., 0] = np.arange(8)[None, :] * 30
    tex[:, 1::2, 3] = 0  # every other column cut out
    leaf = [{"name": "leaf", "base_color_factor": [1.0, 1.0, 1.0, 1.0], "alpha_mode": "MASK", "alpha_cutoff": 0.5,
             "double_sided": True, "base_color_texture": "textures/0"}]
    make_pack(folder / "leaf.lodpack", [quad], errors=[0.0], materials=leaf, textures={"textures/0": tex})
    np.save(folder / "heights.npy", scene_heights())
    x, y = np.meshgrid(np.arange(4) * 4.0 - 4.0, np.arange(4) * 5.0 + 4.0)
    doc = {"up": "+Z", "packs": {"box": "box.lodpack", "glass": "glass.lodpack", "leaf": "leaf.lodpack"},
           "instances": [
               {"pack": "box", "positions": np.column_stack([x.ravel(), y.ravel(), np.zeros(16)]).tolist(),
                "yaw_deg": (np.arange(16) * 23.0).tolist(), "scale": 1.5, "on_terrain": True},
               {"pack": "box", "positions": [[2.5, -2.0, 0.0]], "yaw_deg": 15.0, "on_terrain": True,
                "terrain_offset": 0.1},
               {"pack": "glass", "positions": [[-1.5, -3.5, 0.0]], "yaw_deg": 10.0, "on_terrain": True},
               {"pack": "leaf", "positions": [[0.8, -4.5, 0.0]], "yaw_deg": -20.0, "scale": 0.8, "on_terrain": True}],
           "terrain": {"heights_file": "heights.npy", "origin": [-12.0, -6.0], "spacing": 4.0},
           "camera": {"position": [0.0, -9.0, 3.0], "look_at": [0.0, 6.0, 0.5], "fov_y_deg": 60,
                      "width": 96, "height": 64, "projection": "perspective"},
           "lod": {"mode": "error", "error_px": 1.0, "imposter_px": 6, "hysteresis": 0.1}}
    (folder / "scene.json").write_text(json.dumps(doc))
    return folder / "scene.json"


#: The figures of ``instlod render --json`` that depend on the selection alone (not on the tracer's
#: arrangement or on time).
RENDER_FIGURES = ("instances", "instances_per_level", "culled", "instanced_triangles", "samples")


def render_outputs(folder: Path) -> tuple[dict, dict]:
    from click.testing import CliRunner

    import OpenImageIO as oiio

    from instlod.cli.main import main

    scene = render_scene(folder)
    r = CliRunner().invoke(main, ["render", str(scene), "-o", str(folder / "frame.png"), "--samples", "4",
                                  "--aov", str(folder / "aov"), "--json"])
    if r.exit_code != 0:
        raise RuntimeError(r.output)
    fig = json.loads(r.output)
    img = oiio.ImageBuf(str(folder / "frame.png"))
    image = np.asarray(img.get_pixels(oiio.UINT8)).reshape(64, 96, 3)
    aov = {k: np.load(folder / "aov" / f"{k}.npy") for k in ("coverage", "instance", "depth", "level")}
    arrays = {"frame_image": image, "frame_coverage": (aov["coverage"] * 4).round().astype(np.uint8),
              "frame_instance": aov["instance"].astype(np.int16), "frame_level": aov["level"].astype(np.int8),
              "frame_depth": aov["depth"].astype(np.float32)}
    return {k: fig[k] for k in RENDER_FIGURES}, arrays


# ----------------------------------------------------------------------------------------------
# instlod bench and instlod info
# ----------------------------------------------------------------------------------------------

BENCH_ARGS = ("--budgets", "0,1,4", "--imposter-px", "0,8", "--width", "48", "--height", "32", "--frames", "3",
              "--accuracy-frames", "2", "--no-isolate", "--threads", "1")
#: Row fields compared exactly (counts) and within a tolerance (accuracy); timings and memory are not.
BENCH_EXACT = ("error_px", "imposter_px", "hysteresis", "reference", "floor", "instances", "instances_per_level",
               "instances_per_level_last", "terrain_triangles", "frames", "samples", "peer")
BENCH_CLOSE = ("coverage_error", "coverage_bias", "psnr_db", "depth_error", "depth_error_p95", "hit_rays")


def bench_rows(folder: Path) -> list[dict]:
    from click.testing import CliRunner

    from instlod.cli.main import main

    scene = render_scene(folder)
    r = CliRunner().invoke(main, ["bench", str(scene), *BENCH_ARGS, "-o", str(folder / "bench"), "--json"])
    if r.exit_code != 0:
        raise RuntimeError(r.output)
    doc = json.loads(r.stdout)  # {"schema_version", "instlod", "rows", "run"} (docs/cli.md)
    return [{k: row[k] for k in BENCH_EXACT + BENCH_CLOSE} for row in doc["rows"]]


def info_json() -> dict:
    from click.testing import CliRunner

    from instlod.cli.main import main

    r = CliRunner().invoke(main, ["info", str(HERE / "v1.1-box.lodpack"), "--json"])
    if r.exit_code != 0:
        raise RuntimeError(r.output)
    doc = json.loads(r.stdout)
    doc.pop("path")
    doc.pop("instlod")  # the version: it changes every release, the rest must not
    return doc


def all_outputs(folder: Path) -> tuple[dict, dict]:
    bake, bake_arrays = bake_outputs(folder / "bake")
    frame, frame_arrays = render_outputs(folder / "frame")
    return ({"bake": bake, "frame": frame, "bench": bench_rows(folder / "frame"), "info": info_json()},
            {**bake_arrays, **frame_arrays})


def main():
    import os

    os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
    with tempfile.TemporaryDirectory() as tmp:
        figures, arrays = all_outputs(Path(tmp))
    OUTPUTS_JSON.write_text(json.dumps(figures, indent=1, sort_keys=True) + "\n")
    np.savez_compressed(OUTPUTS_NPZ, **arrays)
    print(f"wrote {OUTPUTS_JSON} and {OUTPUTS_NPZ} ({OUTPUTS_NPZ.stat().st_size} bytes)")


if __name__ == "__main__":
    main()
