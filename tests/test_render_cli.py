"""``instlod render``: the scene file, the image, the AOVs, the figures, and one-line errors."""
import json

import numpy as np
import pytest
from click.testing import CliRunner

from packs import box_scene_file

from instlod.cli.main import main
from instlod.runtime.scenefile import load_scene_file


@pytest.fixture()
def scene_dir(tmp_path):
    box_scene_file(tmp_path)
    return tmp_path


def run(*args):
    return CliRunner().invoke(main, ["render", *map(str, args)])


def test_render_writes_the_frame_the_aovs_and_figures_that_add_up(scene_dir):
    out = scene_dir / "out"
    r = run(scene_dir / "scene.json", "-o", out / "frame.png", "--samples", "4", "--aov", out / "aov", "--json",
            "--lod-colors-out", out / "lod.png")
    assert r.exit_code == 0, r.output
    fig = json.loads(r.output)
    assert fig["instances"] == 27 and sum(fig["instances_per_level"]) + fig["culled"] == 27
    assert len(fig["instances_per_level"]) == 3  # LOD0, LOD1, imposter last
    for key in ("triangles", "scene_bytes", "update_s", "build_s", "trace_s"):
        assert fig[key] > 0
    import OpenImageIO as oiio
    img = oiio.ImageBuf(str(out / "frame.png"))
    assert (img.spec().width, img.spec().height, img.spec().nchannels) == (48, 32, 3)
    assert (out / "lod.png").exists()
    cov = np.load(out / "aov" / "coverage.npy")
    inst = np.load(out / "aov" / "instance.npy")
    depth = np.load(out / "aov" / "depth.npy")
    assert cov.shape == inst.shape == depth.shape == (32, 48)
    assert cov.dtype == np.float32 and inst.dtype == np.int64 and depth.dtype == np.float32
    assert ((cov >= 0) & (cov <= 1)).all() and set(np.unique(cov * 4)) <= {0, 1, 2, 3, 4}
    assert (cov == 1).any() and (cov == 0).any()
    # The instance AOV is the pixel-centre ray's (an extra ray: the 4 samples sit elsewhere in the
    # pixel, so at a silhouette they may all miss where the centre hits): the same ray traced again.
    sf = load_scene_file(scene_dir / "scene.json")
    sf.scene.update(sf.camera, sf.lod)
    px = np.arange(48 * 32)
    o, d = sf.camera.rays(np.full((px.size, 1, 2), 0.5), px)
    again = sf.scene.trace(o, d)
    np.testing.assert_array_equal(inst.reshape(-1), np.where(again.instance >= 0, again.instance, -1))
    full = (cov == 0) | (cov == 1)  # ... and where all 4 samples agree, the centre mostly does too
    assert ((cov[full] == 1) == (inst[full] >= 0)).mean() > 0.99
    assert inst.max() < 27
    # Terrain everywhere below the horizon: depth is finite there even where no instance is.
    assert np.isfinite(depth[inst >= 0]).all() and np.isfinite(depth[-1]).all()


def test_text_summary_and_lod_colors(scene_dir):
    r = run(scene_dir / "scene.json", "-o", scene_dir / "f.png", "--lod-colors")
    assert r.exit_code == 0, r.output
    assert "27 instances" in r.output and "triangles traced" in r.output


#: Non-flat, non-planar terrain heights (6 x 6 samples 5 units apart from (-10, -10)): a bowl and a tilt.
HEIGHTS = np.array([[0.5 * c + 0.3 * (r - 2.5) ** 2 + (1.7 if (r, c) == (3, 2) else 0.0) for c in range(6)]
                    for r in range(6)])


def terrain_height(x, y, heights=HEIGHTS, origin=(-10.0, -10.0), spacing=5.0):
    """The documented triangulation (docs/scene-file.md, runtime/terrain.py), written out: cell (r, c)
    split along its diagonal from sample (r, c) to (r + 1, c + 1), linear on each triangle."""
    fc, fr = (x - origin[0]) / spacing, (y - origin[1]) / spacing
    c, r = int(np.floor(fc)), int(np.floor(fr))
    u, v = fc - c, fr - r
    h00, h01, h10, h11 = heights[r, c], heights[r, c + 1], heights[r + 1, c], heights[r + 1, c + 1]
    if u >= v:  # (r, c), (r, c + 1), (r + 1, c + 1)
        return h00 + u * (h01 - h00) + v * (h11 - h01)
    return h00 + v * (h10 - h00) + u * (h11 - h10)


def test_scene_file_places_instances_on_the_terrain(tmp_path):
    box_scene_file(tmp_path, heights=HEIGHTS)
    sf = load_scene_file(tmp_path / "scene.json")
    sf.scene.origin  # places them
    xy = sf.scene.groups[0].positions[:, :2]
    want = np.array([terrain_height(x, y) for x, y in xy])
    assert np.ptp(want) > 2.0  # not flat
    np.testing.assert_allclose(sf.scene.groups[0].positions[:, 2], want, atol=1e-5)
    np.testing.assert_array_equal(sf.scene.groups[1].positions[:, 2], [0.0, 0.0])  # on_terrain false
    assert sf.camera.width == 48 and sf.lod.error_px == 1.0
    # The boxes (1 unit tall) stand on the traced ground: a ray down onto each meets its top at h + 1.
    o = np.column_stack([xy, np.full(len(xy), 50.0)])
    h = sf.scene.trace(o, np.tile([0.0, 0.0, -1.0], (len(o), 1)))
    assert (h.instance == np.arange(25)).all()
    np.testing.assert_allclose(h.distance, 50.0 - (want + 1.0), atol=1e-4)
    # Beside them, the ray meets the terrain itself at its height.
    o = np.column_stack([xy + 1.4, np.full(len(xy), 50.0)])
    h = sf.scene.trace(o, np.tile([0.0, 0.0, -1.0], (len(o), 1)))
    assert h.terrain.all()
    np.testing.assert_allclose(h.distance, 50.0 - np.array([terrain_height(x, y) for x, y in xy + 1.4]), atol=1e-4)


@pytest.mark.parametrize("edit, message", [
    (lambda d: d.pop("packs"), r"'packs' must be a non-empty object"),
    (lambda d: d["packs"].update(box="missing.lodpack"), r"packs.box: .*missing.lodpack does not exist"),
    (lambda d: d["instances"][0].update(pack="nope"), r"instances\[0\].pack: 'nope' is not one of the packs"),
    (lambda d: d["instances"][0].update(positions_file="heights.npy"),
     r"instances\[0\].positions_file must hold an \(N, 3\) array, not shape \(6, 6\)"),
    (lambda d: d["instances"][1].update(scale=[1.0]), r"instances\[1\].scale: 1 values for 2 instances"),
    (lambda d: d["instances"][1].update(scale=-2), r"instances\[1\].scale must be > 0, not -2"),
    (lambda d: d["instances"][0].update(colour="red"), r"instances\[0\]: unknown key 'colour'"),
    (lambda d: d["camera"].pop("look_at"), r"camera.look_at is missing"),
    (lambda d: d["camera"].update(width=0), r"camera.width must be >= 1, not 0"),
    (lambda d: d["camera"].update(position=[1e300, 0.0, 0.0]), r": camera.position must be <= 1e\+18, not 1e\+300$"),
    (lambda d: d["camera"].update(look_at=d["camera"]["position"]), r": camera: .*"),
    (lambda d: d["terrain"].update(color=[1.0, "red", 0.0]), r": terrain.color"),
    (lambda d: d["lod"].update(mode="magic"), r"lod: lod mode must be 'error', 'distance' or 'full', not 'magic'"),
    (lambda d: d["lod"].update(mode="distance"), r"lod: lod mode 'distance' needs a non-empty list of distances"),
    (lambda d: d.update(up="sideways"), r"up must be one of"),
])
def test_bad_scene_files_are_one_line_errors_naming_the_file(scene_dir, edit, message):
    doc = json.loads((scene_dir / "scene.json").read_text())
    edit(doc)
    bad = scene_dir / "bad.json"
    bad.write_text(json.dumps(doc))
    r = run(bad, "-o", scene_dir / "x.png")
    assert r.exit_code == 4
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"instlod: error: {bad}: ")
    assert lines[0].count(str(bad)) == 1, lines[0]  # the file is named once, however deep the check
    import re
    assert re.search(message, lines[0]), lines[0]
    assert not (scene_dir / "x.png").exists()


def test_unreadable_scene_files(tmp_path):
    (tmp_path / "broken.json").write_text("{nope")
    r = run(tmp_path / "broken.json", "-o", tmp_path / "x.png")
    assert r.exit_code == 4 and "broken.json: not valid JSON (line 1, column 2" in r.output
    r = run(tmp_path / "absent.json", "-o", tmp_path / "x.png")
    assert r.exit_code == 4 and "absent.json: no such scene file" in r.output
