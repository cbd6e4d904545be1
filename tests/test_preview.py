"""``instlod preview``: the contact sheet of a pack, and one-line errors."""
from __future__ import annotations

import numpy as np

from meshes import icosphere
from test_atlas import level, make_pack

from instlod.bake.mesh import MaterialData
from instlod.runtime.errors import InstlodError

def test_preview_writes_a_sheet_of_every_level_and_the_atlas(tmp_path):
    from click.testing import CliRunner
    from PIL import Image

    from instlod.cli.cmd_preview import command

    lod0 = level(icosphere(0.5, subdivisions=3))
    lod1 = level(icosphere(0.5, subdivisions=1))
    make_pack(tmp_path / "p.lodpack", lod0, [MaterialData(base_color_factor=(1.0, 0.5, 0.0, 1.0))],
              center=np.zeros(3), radius=0.5, tile=32, levels=[lod1])
    out = tmp_path / "sheet.png"
    result = CliRunner().invoke(command, [str(tmp_path / "p.lodpack"), "-o", str(out), "--size", "96"])
    assert result.exit_code == 0, result.output
    img = np.asarray(Image.open(out).convert("RGB"))
    assert img.shape[1] >= 2 * 96 and img.shape[0] > 96 + 2 * 64
    # both levels are drawn (orange-ish pixels in each level's cell), and the atlas below them
    cells = img[30:30 + 96]
    for x0 in (8, 8 + 96 + 8):
        cell = cells[:, x0:x0 + 96].astype(int)
        assert ((cell[..., 0] > 150) & (cell[..., 2] < 60)).sum() > 1000
    atlas = img[30 + 96 + 48:].astype(int)
    assert ((atlas[..., 0] > 200) & (atlas[..., 2] < 60)).sum() > 16 * 200


def test_preview_of_a_missing_pack_is_one_line_naming_it(tmp_path):
    from click.testing import CliRunner

    from instlod.cli.cmd_preview import command

    result = CliRunner().invoke(command, [str(tmp_path / "nope.lodpack"), "-o", str(tmp_path / "s.png")])
    assert isinstance(result.exception, InstlodError)
    assert "nope.lodpack" in str(result.exception) and "\n" not in str(result.exception)
