"""Write the golden pack of each released format version (run once per version; keep the files).

    python tests/golden/make_golden.py               # the current version's: v1.4-box, v1.4-writer
    python tests/golden/make_golden.py writer14      # only v1.4-writer.lodpack
    python tests/golden/make_golden.py writer        # only v1.1-writer.lodpack (the same bytes again)
    python tests/golden/make_golden.py partial       # only v1.3-partial.lodpack (the same bytes again)

The version 1.1 box was written by instlod 0.2.0 and is kept as it is: today's bake writes 1.4 (and
records settings 0.2.0 did not have), so a bake would not give the same bytes again; ``writer`` and
``partial`` still do (the tests check it).  Likewise ``box14`` is a bake: regenerate it only for a new
format version (a change of the bake alone is seen by ``make_golden_outputs.py``).

v1.1-box.lodpack: a 12-triangle box baked with an 16-texel imposter; the test reads it with today's
reader and checks every field, so a reader change that breaks version 1.1 files fails the tests.

v1.1-writer.lodpack: :func:`writer_content` written by ``write_pack`` (no bake): every blob dtype, raw
and zlib blobs of 1 to 4 dimensions, a non-ASCII name.  The test writes the same content again and
compares bytes, so any change of what the writer puts in a file (header, canonical JSON, alignment,
blob order, compression) fails the tests; a deliberate one is a new format version.

v1.3-partial.lodpack: :func:`partial_content` (the writer's content made a partial pack of format 1.3:
LOD0 not held, an imposter of 8-texel tiles) written by ``write_pack``; read field by field and written
again byte for byte, like the writer's golden.

v1.4-box.lodpack: the same box baked by today's bake (default ``geometry="quantized"``: every level
array in the meshopt encoding of format 1.4), read field by field.

v1.4-writer.lodpack: :func:`writer14_content`, the writer content with its level arrays meshopt-encoded
(positions and UVs as exact integers, normals as floats, indices in the index codec) and a float64
array as a float vertex stream; written again and compared byte for byte.
"""
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def writer_content():
    """(manifest, arrays, compress) of the writer's golden pack: two levels of a tetrahedron, a
    texture, and extra blobs of every dtype the format allows."""
    pos = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float32)
    idx = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]], np.uint32)
    arrays = {"levels/0/positions": pos, "levels/0/indices": idx,
              "levels/0/normals": (pos - 0.25) / np.linalg.norm(pos - 0.25, axis=1, keepdims=True),
              "levels/0/uvs": pos[:, :2].copy(),
              "levels/1/positions": pos[:3].copy(), "levels/1/indices": idx[:1].copy(),
              "textures/0": np.arange(2 * 3 * 4, dtype=np.uint8).reshape(2, 3, 4),
              "extra/f2": np.array([0.5, -2.0, 65504.0], np.float16),
              "extra/f8": np.array([[np.pi, -0.0], [1e300, 5e-324]], np.float64),
              "extra/i4": np.array([-(2 ** 31), 2 ** 31 - 1, 0], np.int32),
              "extra/u2": np.arange(2 * 2 * 2 * 3, dtype=np.uint16).reshape(2, 2, 2, 3),
              "extra/empty": np.zeros((0, 3), np.float32)}
    levels = [{"index": 0, "triangles": 4, "vertices": 4, "error_max": 0.0, "error_rms": 0.0, "error_samples": 0,
               "arrays": {"positions": "levels/0/positions", "indices": "levels/0/indices",
                          "normals": "levels/0/normals", "uvs": "levels/0/uvs"},
               "groups": [{"material": 0, "first": 0, "count": 3}, {"material": 1, "first": 3, "count": 1}]},
              {"index": 1, "triangles": 1, "vertices": 3, "error_max": 0.5773502691896258, "error_rms": 0.25,
               "error_samples": 17, "arrays": {"positions": "levels/1/positions", "indices": "levels/1/indices"},
               "groups": [{"material": 1, "first": 0, "count": 1}]}]
    manifest = {"generator": "golden writer", "source": {"name": "t\u00e9tra\u00e8dre.obj", "sha256": "0" * 64},
                "up_axis": "+Y", "units": "metres",
                "bounds": {"center": [0.5, 0.5, 0.5], "radius": 0.8660254037844386, "min": [0, 0, 0],
                           "max": [1, 1, 1]},
                "materials": [{"name": "opaque", "base_color_factor": [1, 0.5, 0.25, 1], "alpha_mode": "OPAQUE",
                               "alpha_cutoff": 0.5, "double_sided": False, "base_color_texture": None},
                              {"name": "leaf", "base_color_factor": [1, 1, 1, 1], "alpha_mode": "MASK",
                               "alpha_cutoff": 0.2, "double_sided": True, "base_color_texture": "textures/0"}],
                "levels": levels, "imposter": None}
    compress = {"textures/0": True, "extra/u2": True, "levels/1/positions": True}
    return manifest, arrays, compress


def partial_content():
    """(manifest, arrays, compress) of the 1.3 golden: :func:`writer_content` with LOD0 not held
    (arrays null, its blobs gone), a ``partial`` entry, and an imposter of 8-texel tiles."""
    sys.path.insert(0, str(HERE.parent))
    from packs import imposter_entry

    manifest, arrays, compress = writer_content()
    for key in ("positions", "indices", "normals", "uvs"):
        arrays.pop(f"levels/0/{key}")
    manifest["levels"][0]["arrays"] = None
    alpha = np.zeros((8, 8), np.uint8)
    alpha[2:6, 3:5] = 255
    entry, imp = imposter_entry((0.5, 0.5, 0.5), 0.9, alpha)
    manifest["imposter"] = entry
    arrays.update(imp)
    compress.update({name: True for name in imp})
    manifest["partial"] = {"scene": "../scenes/far.json", "scene_sha256": "5c" * 32, "pack": "tetra",
                           "inputs_sha256": "e1" * 32, "levels_held": [1]}
    return manifest, arrays, compress


def write_partial_golden(path: Path) -> None:
    sys.path.insert(0, str(HERE.parent))
    from instlod.runtime.pack import write_pack

    manifest, arrays, compress = partial_content()
    write_pack(path, manifest, arrays, compress=compress, version=(1, 3))


def writer14_content():
    """(manifest, arrays, compress) of the format 1.4 writer golden: :func:`writer_content` with the
    level arrays and ``extra/f8`` meshopt-encoded."""
    manifest, arrays, compress = writer_content()
    compress = dict(compress)
    for name in arrays:
        if name.startswith("levels/"):
            compress[name] = "meshopt_triangles" if name.endswith("/indices") else "meshopt"
    compress["extra/f8"] = "meshopt"
    return manifest, arrays, compress


def write_writer14_golden(path: Path) -> None:
    sys.path.insert(0, str(HERE.parent))
    from instlod.runtime.pack import write_pack

    manifest, arrays, compress = writer14_content()
    write_pack(path, manifest, arrays, compress=compress)


def write_box14_golden(path: Path) -> None:
    sys.path.insert(0, str(HERE.parent))
    from meshes import box, write_obj

    from instlod.bake.pipeline import BakeSettings, bake_file

    v, f = box((0, 0, 0), (1, 2, 1))
    src = write_obj(HERE / "box.obj", v, f)
    try:
        bake_file(src, path, BakeSettings(imposter_tile_px=16, hausdorff_samples=1000))
    finally:
        src.unlink()


def write_writer_golden(path: Path) -> None:
    sys.path.insert(0, str(HERE.parent))
    from instlod.runtime.pack import write_pack

    manifest, arrays, compress = writer_content()
    write_pack(path, manifest, arrays, compress=compress, version=(1, 1))


def main(which=("box14", "writer14")):
    if "writer" in which:
        write_writer_golden(HERE / "v1.1-writer.lodpack")
    if "partial" in which:
        write_partial_golden(HERE / "v1.3-partial.lodpack")
    if "box14" in which:
        write_box14_golden(HERE / "v1.4-box.lodpack")
    if "writer14" in which:
        write_writer14_golden(HERE / "v1.4-writer.lodpack")


if __name__ == "__main__":
    main(sys.argv[1:] or ("box14", "writer14"))
