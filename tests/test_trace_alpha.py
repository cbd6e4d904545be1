"""Imposter cards and alpha: continuation through transparent texels, stochastic coverage, trimming."""
import numpy as np
import pytest

from packs import box_mesh, imposter_entry, make_pack, plane_imposter

from instlod.runtime.scene import Scene

T = 16
BEHIND = 5.0  # world y of the box behind the card


def stripes():
    """Opaque columns 0-3 and 12-15, transparent 4-11 (x in [-0.5, 0.5) of the view)."""
    a = np.zeros((T, T), np.uint8)
    a[:, :4] = 255
    a[:, 12:] = 255
    return a


#: The box the tests' imposter stands for: what its views show (centre (0, 0.5, 0), half extent 0.9)
#: lies inside it, as in every baked imposter (the compiled tracer tests cards only inside the box).
BOX_LO, BOX_HI = (-0.9, -0.4, -0.9), (0.9, 1.4, 0.9)


def card_scene(tmp_path, alpha, offset=(0.0, 0.0, 0.0), name="card", tracer=None):
    """Instance 0: an imposter (its card faces a camera on -y) at the origin; instance 1: a box at
    LOD0 behind it at y = 5.  +Z up."""
    box = box_mesh(BOX_LO, BOX_HI)
    # The imposter of a flat sheet showing ``alpha`` toward -y (world), seen in views at elevations 0 and
    # 45 degrees, azimuths 0, 45, ...: view 0 looks along +y, as the test rays do, and meets the sheet
    # through the imposter centre exactly; every other view shows the same sheet foreshortened.
    views = dict(elevations_deg=(0.0, 45.0), azimuths_deg=tuple(45.0 * k for k in range(8)))
    a, depth = plane_imposter(alpha, (0.0, 0.5, 0.0), 0.9, **views)
    pack = make_pack(tmp_path / f"{name}.lodpack", [box], errors=[0.0],
                     imposter=imposter_entry((0.0, 0.5, 0.0), 0.9, a, depth=depth, **views))
    sc = Scene(arrangement=tracer)
    off = np.asarray(offset)
    sc.add_group(pack, np.array([[0.0, 0.0, 0.0], [0.0, BEHIND, 0.0]]) + off)
    cam_pos = off + [0.0, -20.0, 0.5]
    from instlod.runtime.camera import Camera
    sc.update(Camera.look_at(cam_pos, off + [0, 0, 0.5], width=16, height=16))  # faces the cards
    sc.set_levels([np.array([1, 0], np.int16)])  # 1 = the imposter of a one-level pack
    return sc, pack, off


def rays_at(off, xs, z=0.5, n=1):
    o = np.repeat(np.array([[x, -20.0, z] for x in xs]), n, axis=0) + off
    return o, np.tile([0.0, 1.0, 0.0], (len(o), 1))


def test_a_ray_through_a_transparent_texel_continues_behind_the_card(tmp_path, tracer):
    sc, pack, off = card_scene(tmp_path, stripes(), tracer=tracer)
    o, d = rays_at(off, [0.0, 0.6, -0.6])
    h = sc.trace(o, d)
    # Through the transparent middle: the box behind, front face at y = BEHIND + BOX_LO.
    assert (h.instance[0], h.level[0]) == (1, 0)
    assert h.distance[0] == pytest.approx(20.0 + BEHIND + BOX_LO[2], abs=1e-4)
    # Through the opaque stripes: the card itself, in the plane through the imposter centre.
    assert h.instance[1:].tolist() == [0, 0] and h.level[1:].tolist() == [1, 1]
    np.testing.assert_allclose(h.distance[1:], 20.0, atol=1e-4)
    np.testing.assert_allclose(h.base_color[1:, :3], [[1, 0, 0], [1, 0, 0]], atol=1e-6)  # sRGB red = linear red
    # The shading normal is the baked one (toward the view's camera) turned into the world.
    assert h.normal_shading[1, 1] < -0.9


def test_alpha_continuation_is_as_robust_1e7_from_the_origin(tmp_path, tracer):
    near = card_scene(tmp_path, stripes(), name="a", tracer=tracer)
    far = card_scene(tmp_path, stripes(), offset=(1e7 + 0.37, 1e7 - 0.61, 1e6 + 0.29), name="b", tracer=tracer)
    xs = np.linspace(-0.85, 0.85, 41)
    hits = []
    for sc, _, off in (near, far):
        o, d = rays_at(off, xs)
        hits.append(sc.trace(o, d))
    np.testing.assert_array_equal(hits[0].instance, hits[1].instance)
    np.testing.assert_allclose(hits[0].distance, hits[1].distance, atol=2e-3)
    assert set(hits[0].instance.tolist()) == {0, 1}


def test_stochastic_alpha_preserves_coverage(tmp_path, tracer):
    alpha = np.full((T, T), 128, np.uint8)
    sc, pack, off = card_scene(tmp_path, alpha, tracer=tracer)
    n = 4000
    o, d = rays_at(off, [0.1], n=n)
    h = sc.trace(o, d, seeds=np.arange(n))
    on_card = (h.instance == 0).mean()
    assert on_card == pytest.approx(128 / 255, abs=0.03)
    assert ((h.instance == 0) | (h.instance == 1)).all()  # the rest reaches the box behind
    # The same seeds make the same decisions.
    again = sc.trace(o, d, seeds=np.arange(n))
    np.testing.assert_array_equal(again.instance, h.instance)


def test_a_card_shows_only_its_views_alpha(tmp_path, tracer):
    alpha = np.zeros((T, T), np.uint8)
    alpha[6:10, 6:10] = 255  # a small square in the middle: x, y in [-0.25, 0.25)
    sc, pack, off = card_scene(tmp_path, alpha, tracer=tracer)
    o, d = rays_at(off, [0.0, 0.4, 1.2])
    h = sc.trace(o, d)
    assert h.instance.tolist() == [0, 1, -1]  # the card, the box behind beside it, nothing


def test_embreex_cards_are_trimmed_to_the_views_alpha_bounds(tmp_path):
    alpha = np.zeros((T, T), np.uint8)
    alpha[6:10, 6:10] = 255  # a small square in the middle: x, y in [-0.25, 0.25)
    sc, pack, off = card_scene(tmp_path, alpha, tracer="combined")
    sc.trace(*rays_at(off, [0.0]))
    # The card is two triangles spanning only the alpha box (within the projection's skew).
    chunk = next(b for b in sc._backend.blocks if b is not None and b.kind == "chunk")
    card_geom = next(g for g in chunk.geoms if g.level == 1)
    assert card_geom.tris_per == 2
    from instlod.runtime.arrangement import card_corners
    imp = pack.imposter
    corners = card_corners(imp, np.array([sc.groups[0].card_view[0]]), np.array([sc.groups[0].card_azimuth[0]]))
    width = np.ptp(corners[0, :, 0])
    assert width < 0.5 * 2 * imp.half_extent  # a full card would be 1.8 wide


def test_mask_material_cuts_out_by_its_texture(tmp_path, tracer):
    # A vertical quad (object space, facing +Z) with a texture whose left half is transparent.
    p = np.array([[-1, 0, 0], [1, 0, 0], [1, 2, 0], [-1, 2, 0]], np.float32)
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)
    tex = np.full((4, 4, 4), 255, np.uint8)
    tex[:, :2, 3] = 0
    mats = [{"name": "leaf", "base_color_factor": [1, 1, 1, 1], "alpha_mode": "MASK", "alpha_cutoff": 0.5,
             "double_sided": True, "base_color_texture": "textures/0"}]
    pack = make_pack(tmp_path / "leaf.lodpack", [(p, np.array([[0, 1, 2], [0, 2, 3]]), uv)], errors=[0.0],
                     materials=mats, textures={"textures/0": tex})
    wall = make_pack(tmp_path / "wall.lodpack", [box_mesh((-5, 0, -0.1), (5, 3, 0.1))], errors=[0.0])
    sc = Scene(arrangement=tracer)
    sc.add_group(pack, [[0.0, 0.0, 0.0]])
    sc.add_group(wall, [[0.0, 3.0, 0.0]])
    o, d = rays_at(np.zeros(3), [-0.5, 0.5], z=1.0)
    h = sc.trace(o, d)
    assert h.instance.tolist() == [1, 0]
    assert h.distance[0] == pytest.approx(22.9, abs=1e-4) and h.distance[1] == pytest.approx(20.0, abs=1e-4)
    np.testing.assert_allclose(h.uv[1], [0.75, 0.5], atol=1e-5)
