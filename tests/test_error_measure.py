"""The measured error of a level: the symmetric Hausdorff distance to LOD0, sampled both ways.

Tiny flat meshes with known answers: a level that bulges out of LOD0 (a tent over a plate), one that
bridges a gap (one plate over two), and a LOD0 part a level erased (a far triangle).  Each is wrong
in one direction only, so dropping or swapping a direction shows; ``error_rms`` is recomputed here
from the same samples with an exact point-to-triangle distance, and ``samples`` is every vertex plus
``samples`` area points per side.  Then through the pipeline: the stored ``error_max``, ``error_rms``
and ``error_samples`` of a level whose decimation is replaced by one of these meshes, and the
``error_max_rel`` limit at its exact boundary."""
from __future__ import annotations

import math

import numpy as np
import pytest

from meshes import write_obj

from instlod.bake import pipeline
from instlod.bake.decimate import Reference, measure_error, surface_samples
from instlod.bake.load import Group
from instlod.bake.pipeline import BakeSettings, bake_file
from instlod.runtime.pack import load_pack


def grid(x0, x1, y0, y1, nx, ny, z=0.0):
    """A flat (nx by ny quads) grid in the plane z, CCW seen from +z: (positions (V, 3), faces (F, 3))."""
    xs, ys = np.linspace(x0, x1, nx + 1), np.linspace(y0, y1, ny + 1)
    xx, yy = np.meshgrid(xs, ys)
    p = np.column_stack([xx.ravel(), yy.ravel(), np.full(xx.size, float(z))])
    f = []
    for j in range(ny):
        for i in range(nx):
            a = j * (nx + 1) + i
            f += [(a, a + 1, a + nx + 2), (a, a + nx + 2, a + nx + 1)]
    return p, np.array(f, dtype=np.int64)


def merge(*meshes):
    ps, fs, off = [], [], 0
    for p, f in meshes:
        ps.append(p)
        fs.append(f + off)
        off += len(p)
    return np.concatenate(ps), np.concatenate(fs)


def group(mesh) -> list[Group]:
    return [Group(0, np.asarray(mesh[0], float), np.asarray(mesh[1], np.int64), None, None)]


def tent(height=0.5, n=2):
    """The 2 x 2 plate [-1, 1]^2 with its centre vertex raised by ``height``."""
    p, f = grid(-1, 1, -1, 1, n, n)
    p[np.argmin(np.linalg.norm(p, axis=1)), 2] = height
    return p, f


PLATE = grid(-1, 1, -1, 1, 4, 4)                                        # 25 vertices, 32 triangles
TWO_PLATES = merge(grid(-1, -0.2, -1, 1, 4, 4), grid(0.2, 1, -1, 1, 4, 4))  # a 0.4 gap at |x| < 0.2
BRIDGE = grid(-1, 1, -1, 1, 2, 2)                                       # vertices at x = 0: 0.2 from LOD0
FAR_TRIANGLE = (np.array([[0.0, 0.0, 2.5], [0.1, 0.0, 2.5], [0.0, 0.1, 2.5]]), np.array([[0, 1, 2]]))


# ----------------------------------------------------------------------------------------------
# An exact point-to-mesh distance (closest point on a triangle, Ericson's regions)
# ----------------------------------------------------------------------------------------------

def point_triangle_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """(N,) distances from points p (N, 3) to one triangle (a, b, c)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = ap @ ab, ap @ ac
    bp = p - b
    d3, d4 = bp @ ab, bp @ ac
    cp = p - c
    d5, d6 = cp @ ab, cp @ ac
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = 1.0 / (va + vb + vc)
        v_in, w_in = vb * denom, vc * denom
        q = a + v_in[:, None] * ab + w_in[:, None] * ac                       # inside the face
        t_ab = np.clip(d1 / (d1 - d3), 0, 1)
        t_ac = np.clip(d2 / (d2 - d6), 0, 1)
        t_bc = np.clip((d4 - d3) / ((d4 - d3) + (d5 - d6)), 0, 1)
    q = np.where(((vc <= 0) & (d1 >= 0) & (d3 <= 0))[:, None], a + t_ab[:, None] * ab, q)
    q = np.where(((vb <= 0) & (d2 >= 0) & (d6 <= 0))[:, None], a + t_ac[:, None] * ac, q)
    q = np.where(((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0))[:, None], b + t_bc[:, None] * (c - b), q)
    q = np.where(((d1 <= 0) & (d2 <= 0))[:, None], a, q)
    q = np.where(((d3 >= 0) & (d4 <= d3))[:, None], b, q)
    q = np.where(((d6 >= 0) & (d5 <= d6))[:, None], c, q)
    return np.linalg.norm(p - q, axis=1)


def distance_to_mesh(points, mesh) -> np.ndarray:
    p, f = mesh
    return np.min([point_triangle_distance(points, *p[t]) for t in f], axis=0)


def expected(lod0, level, n):
    """(max, rms, samples) from the documented definition, on the module's deterministic samples."""
    s0 = surface_samples(*lod0, n)
    s1 = surface_samples(*level, n)
    assert len(s0) == len(lod0[0]) + n and len(s1) == len(level[0]) + n
    d = np.concatenate([distance_to_mesh(s0, level), distance_to_mesh(s1, lod0)])
    return d.max(), math.sqrt(np.mean(d * d)), len(d)


def test_the_exact_distance_is_right_on_a_worked_example():
    a, b, c = np.array([0.0, 0, 0]), np.array([1.0, 0, 0]), np.array([0.0, 1, 0])
    pts = np.array([[0.2, 0.2, 3.0], [-1.0, -1.0, 0.0], [2.0, 0.0, 0.0], [0.5, -1.0, 0.0], [1.0, 1.0, 0.0],
                    [-2.0, 0.5, 0.0]])
    np.testing.assert_allclose(point_triangle_distance(pts, a, b, c),
                               [3.0, math.sqrt(2), 1.0, 1.0, math.sqrt(0.5), 2.0], atol=1e-15)


# ----------------------------------------------------------------------------------------------
# Reference.measure on known answers
# ----------------------------------------------------------------------------------------------

N = 400
# pymeshlab measures in float32: its distances agree with the exact ones to ~1e-7 relative (rel=1e-6).


@pytest.mark.parametrize("height", [0.5, 0.125, 2.0])
def test_a_level_bulging_out_of_lod0_measures_the_bulge(height):
    """LOD0 -> level stays under the bulge (the plate is under the tent's slopes); level -> LOD0 finds
    the apex, a vertex, at exactly ``height``."""
    level = tent(height)
    err = Reference(group(PLATE), samples=N).measure(group(level))
    want_max, want_rms, want_n = expected(PLATE, level, N)
    assert want_max == height
    assert err.max == pytest.approx(height, rel=1e-6)
    assert err.rms == pytest.approx(want_rms, rel=1e-6)
    assert err.samples == want_n == len(PLATE[0]) + len(level[0]) + 2 * N
    # LOD0's side alone would not see the apex: its farthest point, the vertex under the apex, is
    # h / sqrt(1 + 2 h^2) from the nearest slope (normal (-h, h, 1)); the level's side measures the bulge.
    from_lod0 = distance_to_mesh(surface_samples(*PLATE, N), level).max()
    assert from_lod0 == pytest.approx(height / math.sqrt(1 + 2 * height ** 2), rel=1e-12) and from_lod0 < height


def test_a_level_bridging_a_gap_measures_the_bridge():
    """Two plates 0.4 apart, a level spanning both: every LOD0 point lies on the level (0 that way);
    the level's vertices in the gap's middle are 0.2 from LOD0."""
    err = Reference(group(TWO_PLATES), samples=N).measure(group(BRIDGE))
    want_max, want_rms, want_n = expected(TWO_PLATES, BRIDGE, N)
    assert want_max == pytest.approx(0.2, abs=1e-15)
    assert distance_to_mesh(surface_samples(*TWO_PLATES, N), BRIDGE).max() < 1e-12
    assert err.max == pytest.approx(0.2, rel=1e-6)
    assert err.rms == pytest.approx(want_rms, rel=1e-6) and err.rms > 0
    assert err.samples == want_n == 50 + 9 + 2 * N


def test_a_part_the_level_erased_measures_its_distance():
    """LOD0 is the plate and a small triangle 2.5 above it; the level the plate alone: the level is
    on LOD0 (0 that way), LOD0's triangle is 2.5 from the level."""
    lod0 = merge(PLATE, FAR_TRIANGLE)
    err = Reference(group(lod0), samples=N).measure(group(PLATE))
    want_max, want_rms, want_n = expected(lod0, PLATE, N)
    assert want_max == pytest.approx(2.5, abs=1e-12)
    assert err.max == pytest.approx(2.5, rel=1e-6)
    assert err.rms == pytest.approx(want_rms, rel=1e-6)
    assert err.samples == want_n == 28 + 25 + 2 * N


def test_lod0_against_itself_is_zero_and_the_function_form_agrees():
    err = Reference(group(PLATE), samples=N).measure(group(PLATE))
    assert (err.max, err.rms, err.samples) == (0.0, 0.0, 2 * (25 + N))
    again = measure_error(group(TWO_PLATES), group(BRIDGE), samples=N)
    ref = Reference(group(TWO_PLATES), samples=N).measure(group(BRIDGE))
    assert again == ref


def test_one_reference_measures_many_levels_each_as_if_alone():
    ref = Reference(group(PLATE), samples=N)
    first = [ref.measure(group(tent(h))) for h in (0.5, 0.25, 1.0)]
    alone = [Reference(group(PLATE), samples=N).measure(group(tent(h))) for h in (0.5, 0.25, 1.0)]
    assert first == alone


def test_a_level_made_of_several_groups_is_measured_as_one_surface():
    """The two plates as two material groups of the level: LOD0 (one plate over both) is 0.2 from the
    level in the gap, measured from LOD0's side."""
    left, right = grid(-1, -0.2, -1, 1, 4, 4), grid(0.2, 1, -1, 1, 4, 4)
    level = [Group(0, left[0], left[1], None, None), Group(1, right[0], right[1], None, None)]
    lod0 = grid(-1, 1, -1, 1, 10, 10)  # a vertex at x = 0
    err = Reference(group(lod0), samples=N).measure(level)
    assert err.max == pytest.approx(0.2, rel=1e-6)
    assert err.samples == 121 + 50 + 2 * N


# ----------------------------------------------------------------------------------------------
# The samples
# ----------------------------------------------------------------------------------------------

def test_samples_are_every_vertex_and_area_weighted_points_on_the_surface():
    big = grid(0, 3, 0, 1, 1, 1)       # area 3
    small = grid(5, 6, 0, 1, 1, 1)     # area 1
    mesh = merge(big, small)
    n = 20_000
    s = surface_samples(*mesh, n)
    assert len(s) == len(mesh[0]) + n
    # Every vertex is among them (exactly), the rest lie on the surface.
    assert {tuple(v) for v in mesh[0].tolist()} <= {tuple(x) for x in s.tolist()}
    assert distance_to_mesh(s, mesh).max() < 1e-12
    # Spread by area: 3/4 on the big quad, within 5 binomial standard deviations.
    on_big = (s[:, 0] <= 3.0).sum() - 4
    sd = math.sqrt(n * 0.75 * 0.25)
    assert abs(on_big - 0.75 * n) < 5 * sd
    # Uniform within a triangle: the mean of the big quad's points is its centre.
    pts = s[s[:, 0] <= 3.0]
    np.testing.assert_allclose(pts[:, :2].mean(axis=0), [1.5, 0.5], atol=0.03)
    # Deterministic: the same mesh gives the same samples.
    np.testing.assert_array_equal(surface_samples(*mesh, n), s)


# ----------------------------------------------------------------------------------------------
# Through the pipeline: what the pack stores
# ----------------------------------------------------------------------------------------------

@pytest.fixture()
def fake_decimation(monkeypatch):
    """Replace the decimator: every reduced level is ``level[0]`` (a mesh of the test's choosing)."""
    level = []

    def decimate(groups, ratio):
        p, f = level[0]
        return [Group(groups[0].material, np.asarray(p, float), np.asarray(f, np.int64), None, None)]

    monkeypatch.setattr(pipeline, "_decimate", decimate)
    return level


@pytest.mark.parametrize("lod0, level, want_max", [(PLATE, tent(0.5), 0.5), (TWO_PLATES, BRIDGE, 0.2),
                                                     (merge(PLATE, FAR_TRIANGLE), BRIDGE, 2.5)],
                         ids=["bulge", "bridge", "erased"])
def test_the_pack_stores_the_measured_error_of_each_level(tmp_path, fake_decimation, lod0, level, want_max):
    fake_decimation.append(level)
    src = write_obj(tmp_path / "src.obj", *lod0)
    n = 3000
    summary = bake_file(src, tmp_path / "p.lodpack", BakeSettings(ratios=(0.5,), imposter=False,
                                                                 hausdorff_samples=n))
    pack = load_pack(tmp_path / "p.lodpack")
    assert [lv.triangles for lv in pack.levels] == [len(lod0[1]), len(level[1])]
    lv = pack.levels[1]
    entry = pack.manifest["levels"][1]
    assert lv.error_max == pytest.approx(want_max, rel=1e-6)
    # The same samples as measured here (the loader keeps these vertices and faces as they are).
    _, want_rms, want_n = expected(lod0, level, n)
    assert entry["error_samples"] == want_n == len(lod0[0]) + len(level[0]) + 2 * n
    assert lv.error_rms == pytest.approx(want_rms, rel=1e-6)
    assert 0 < lv.error_rms < lv.error_max
    assert (pack.levels[0].error_max, pack.levels[0].error_rms, pack.manifest["levels"][0]["error_samples"]) == \
        (0.0, 0.0, 0)
    assert summary["levels"][1]["error_max"] == lv.error_max and summary["levels"][1]["error_rms"] == lv.error_rms


def test_the_bridge_error_rms_is_the_integral_of_the_gap(tmp_path, fake_decimation):
    """An analytic check of error_rms: LOD0 side all 0; the level's area samples are uniform on
    [-1, 1]^2 at distance max(0, 0.2 - |x|), mean square 0.2^3 / 3; its 3 vertices at x = 0 are 0.2."""
    fake_decimation.append(BRIDGE)
    src = write_obj(tmp_path / "src.obj", *TWO_PLATES)
    n = 20_000
    bake_file(src, tmp_path / "p.lodpack", BakeSettings(ratios=(0.5,), imposter=False, hausdorff_samples=n))
    lv = load_pack(tmp_path / "p.lodpack").levels[1]
    total = 50 + 9 + 2 * n
    want = math.sqrt((n * 0.2 ** 3 / 3 + 3 * 0.04) / total)
    assert lv.error_rms == pytest.approx(want, rel=0.05)


def test_error_max_rel_keeps_a_level_at_exactly_the_limit_and_drops_it_just_past(tmp_path, fake_decimation):
    fake_decimation.append(tent(0.5))
    src = write_obj(tmp_path / "src.obj", *PLATE)
    radius = math.sqrt(2.0)  # the plate's bounding sphere: box centre to a corner
    rel = 0.5 / radius
    while rel * radius < 0.5:
        rel = np.nextafter(rel, 1.0)
    while rel * radius > 0.5:
        rel = np.nextafter(rel, 0.0)
    assert rel * radius == 0.5
    for r, want in ((float(rel), 2), (float(np.nextafter(rel, 0.0)), 1), (0.36, 2), (0.35, 1)):
        out = tmp_path / f"{r!r}.lodpack"
        bake_file(src, out, BakeSettings(error_max_rel=r, imposter=False, hausdorff_samples=500))
        pack = load_pack(out)
        assert pack.radius == radius
        assert len(pack.levels) == want, r
        assert all(lv.error_max <= r * radius for lv in pack.levels)


def test_a_textured_level_takes_the_positions_only_variant_only_when_twice_as_accurate(tmp_path, monkeypatch):
    """Textured sources are decimated two ways; the positions-only variant (re-baked) replaces the
    UV-keeping one when its measured error_max is under half of the other's."""
    from meshes import write_obj as write_textured  # noqa: PLC0415

    p, f = PLATE
    uv = (p[:, :2] + 1.0) / 2.0
    from PIL import Image  # noqa: PLC0415

    Image.new("RGBA", (4, 4), (200, 100, 50, 255)).save(tmp_path / "t.png")
    (tmp_path / "m.mtl").write_text("newmtl mat\nKd 1 1 1\nmap_Kd t.png\n")
    src = write_textured(tmp_path / "src.obj", p, f, vt=uv, mtl="m.mtl", material="mat")
    monkeypatch.setattr(pipeline, "_with_appearance", lambda data, *a, **k: data)
    for plain_height, want in ((0.24, 0.24), (0.25, 0.5), (0.3, 0.5)):
        def decimate(groups, ratio, plain_height=plain_height):
            plain = groups[0].wedge_uvs is None
            tp, tf = tent(plain_height if plain else 0.5)
            wuv = None if plain else ((tp[tf][..., :2] + 1.0) / 2.0)
            return [Group(groups[0].material, tp, tf, wuv, None)]

        monkeypatch.setattr(pipeline, "_decimate", decimate)
        out = tmp_path / f"t{plain_height}.lodpack"
        bake_file(src, out, BakeSettings(ratios=(0.5,), imposter=False, hausdorff_samples=300))
        lv = load_pack(out).levels[1]
        assert lv.error_max == pytest.approx(want, rel=1e-6), plain_height
        assert lv.uv_source == ("none" if want < 0.5 else "decimated")
