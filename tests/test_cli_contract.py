"""The command's contract as a new user meets it (issue 9, section 2): exit codes, usage errors in
click's words, outputs that cannot be written, what ``-o`` means, warnings (alone and in a batch, in
text and JSON), one JSON shape with a ``schema_version``, missing material libraries and textures,
progress and ``-q``/``-v``, failures remembered by content, the Python API, the README's snippets, the
demo's files and images."""
from __future__ import annotations

import io
import json
import math
import re
import shutil
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from meshes import box, uv_sphere, write_gltf, write_obj
from packs import box_pack, box_scene_file

from instlod.cli.main import main
from instlod.runtime import load_pack

ROOT = Path(__file__).resolve().parents[1]
FAST = ["--no-imposter", "--error-samples", "2000"]
#: The per-level keys every JSON document shares (docs/cli.md).
LEVEL_KEYS = {"index", "triangles", "vertices", "error_max", "error_rms", "error_max_rel", "area_ratio",
              "uv_source", "ratio", "ratio_achieved"}


def run(*args, **kw):
    return CliRunner().invoke(main, [str(a) for a in args], **kw)


def error_line(r) -> str:
    """The one stderr line of a failed command (and no traceback)."""
    assert "Traceback" not in r.output, r.output
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    return lines[0]


def write_png(path: Path, rgb=(200, 30, 30)) -> Path:
    raw = b"".join(b"\0" + bytes(rgb) * 2 for _ in range(2))

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))

    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", 2, 2, 8, 2, 0, 0, 0))
                     + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))
    return path


def scene_in(folder: Path) -> Path:
    """:func:`packs.box_scene_file` in a new ``folder``."""
    folder.mkdir()
    return box_scene_file(folder)


@pytest.fixture(scope="module")
def sphere(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("sphere")
    v, f = uv_sphere(24, 48)
    return write_obj(d / "sphere.obj", v, f)


# ----------------------------------------------------------------------------------------------
# Exit codes: usage (2), output (3), input (4), pack (5)
# ----------------------------------------------------------------------------------------------





def _blocked(tmp_path: Path) -> Path:
    """A folder path that cannot be created: under a regular file (holds for root too)."""
    (tmp_path / "file.txt").write_text("x")
    return tmp_path / "file.txt" / "sub"








def test_a_missing_pack_is_a_file_not_found_error_and_one_line_exit_5(tmp_path):
    from instlod.runtime import PackFormatError, PackNotFoundError

    with pytest.raises(FileNotFoundError) as info:
        load_pack(tmp_path / "nope.lodpack")
    assert isinstance(info.value, PackNotFoundError) and isinstance(info.value, PackFormatError)
    r = run("info", tmp_path / "nope.lodpack")
    assert r.exit_code == 5
    assert error_line(r) == f"instlod: error: {tmp_path / 'nope.lodpack'}: cannot read (No such file or directory)"




# ----------------------------------------------------------------------------------------------
# What -o means
# ----------------------------------------------------------------------------------------------











# ----------------------------------------------------------------------------------------------
# Requested levels, warnings, --ratios with --error-max-rel
# ----------------------------------------------------------------------------------------------







# ----------------------------------------------------------------------------------------------
# Missing material libraries and textures: load the geometry, warn
# ----------------------------------------------------------------------------------------------





# ----------------------------------------------------------------------------------------------
# Batches carry warnings; one JSON shape with a schema_version
# ----------------------------------------------------------------------------------------------





# ----------------------------------------------------------------------------------------------
# Progress: stage lines, a bar on a terminal, -q and -v
# ----------------------------------------------------------------------------------------------

class _Tty(io.StringIO):
    def isatty(self):
        return True












# ----------------------------------------------------------------------------------------------
# Failures remembered by content
# ----------------------------------------------------------------------------------------------

def _counting_bake(src, out, settings):
    """The real bake, counting its calls per source (a ``.calls`` file beside it)."""
    from instlod.bake.pipeline import bake_file

    calls = Path(src).with_suffix(".calls")
    calls.write_text(calls.read_text() + "x" if calls.exists() else "x")
    return bake_file(src, out, settings)




# ----------------------------------------------------------------------------------------------
# The Python API
# ----------------------------------------------------------------------------------------------

def test_version_write_image_and_a_short_frame_summary(tmp_path):
    import instlod
    from instlod import runtime
    from instlod.runtime.scenefile import load_scene_file

    assert re.fullmatch(r"\d+\.\d+\.\d+", instlod.__version__)
    assert runtime.write_image is runtime.render.__globals__["write_image"]
    sf = load_scene_file(box_scene_file(tmp_path))
    frame = sf.scene.render(sf.camera, lod=sf.lod)
    text = repr(frame)
    assert str(frame) == text and "\n" not in text and len(text) < 200
    assert re.fullmatch(r"RenderResult\(48x32; 27 instances; levels \d+/\d+ \+ \d+ imposters; coverage \d+\.\d%; "
                        r"[\d,]+ triangles; update [\d.]+ ms, build [\d.]+ ms, trace [\d.]+ ms\)", text), text
    runtime.write_image(tmp_path / "f.png", runtime.render.__globals__["to_srgb8"](frame.image))
    assert (tmp_path / "f.png").stat().st_size > 0


# ----------------------------------------------------------------------------------------------
# The README's snippets, make demo's folder, the demo's images
# ----------------------------------------------------------------------------------------------

def readme_python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), re.S)














