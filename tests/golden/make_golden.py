"""Write the golden pack of each released format version (run once per version; keep the files).

    python tests/golden/make_golden.py

v1.1-box.lodpack: a 12-triangle box baked with an 16-texel imposter; the test reads it with today's
reader and checks every field, so a reader change that breaks version 1.1 files fails the tests.
"""
from pathlib import Path


HERE = Path(__file__).resolve().parent


def main():
    import sys

    sys.path.insert(0, str(HERE.parent))
    from meshes import box, write_obj

    from instlod.bake.pipeline import BakeSettings, bake_file

    v, f = box((0, 0, 0), (1, 2, 1))
    src = write_obj(HERE / "box.obj", v, f)
    try:
        bake_file(src, HERE / "v1.1-box.lodpack", BakeSettings(imposter_tile_px=16, hausdorff_samples=1000))
    finally:
        src.unlink()


if __name__ == "__main__":
    main()
