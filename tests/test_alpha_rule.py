"""The one alpha rule (``runtime/materials.py``), at its boundaries and at run time.

* OPAQUE keeps every hit; MASK keeps a hit whose alpha (factor x nearest texel) is ``>= alpha_cutoff``
  (glTF: equal to the cutoff is opaque), tested with cutoffs 1.0 and 0.2 and texel alphas on both
  sides of them (51 / 255 == 0.2 exactly);
* BLEND meshes and imposter cards keep a hit when ``hash_uniform(seed, instance, triangle) < alpha``
  (cards: ``triangle`` = CARD_KEY): the decisions are checked exactly, key by key, and as a coverage
  fraction over many seeds within a binomial tolerance computed here.

The run-time tests go through the public API only (``Scene``, ``Scene.trace``, ``Hits``,
``Scene.render``) and run on each tracer in turn (the ``tracer`` fixture: the compiled one, which
applies the rule in its own code, and embreex, whose peeled traversal applies ``materials.py``'s)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from packs import box_mesh, imposter_entry, make_pack

from instlod.runtime.camera import Camera
from instlod.runtime.hashes import hash_uniform
from instlod.runtime.lod import LodSettings
from instlod.runtime.materials import CARD_KEY, accept, accept_card_hits
from instlod.runtime.scene import Scene

OPAQUE, MASK, BLEND = 0, 1, 2
F32 = np.float32


def binomial_tolerance(p: float, n: int, sigmas: float = 5.0) -> float:
    """``sigmas`` standard deviations of the fraction of ``n`` Bernoulli(p) draws."""
    return sigmas * math.sqrt(p * (1.0 - p) / n)


# ----------------------------------------------------------------------------------------------
# accept(): the rule itself
# ----------------------------------------------------------------------------------------------

def test_opaque_keeps_every_hit_whatever_its_alpha():
    k = 5
    keep = accept(np.zeros(k, np.int8), F32([0.0, 0.1, 0.5, 0.99, 1.0]), F32([1.0] * k), np.arange(k),
                  np.arange(k), np.arange(k))
    assert keep.all()


@pytest.mark.parametrize("cutoff, alphas, want", [
    (1.0, [1.0, np.nextafter(F32(1.0), F32(0.0)), 254 / 255, 0.0], [True, False, False, False]),
    (0.2, [F32(51) / F32(255), np.nextafter(F32(0.2), F32(1.0)), np.nextafter(F32(0.2), F32(0.0)),
           F32(50) / F32(255), F32(52) / F32(255), 0.0, 1.0], [True, True, False, False, True, False, True]),
    (0.0, [0.0, 1e-30, 1.0], [True, True, True]),
    (0.5, [0.5, 0.49999997, 0.50000006], [True, False, True]),
])
def test_mask_keeps_alpha_at_or_above_the_cutoff(cutoff, alphas, want):
    a = np.asarray(alphas, F32)
    assert F32(51) / F32(255) == F32(0.2)  # the texel value 51 is the cutoff 0.2 exactly, in float32
    k = a.size
    keep = accept(np.full(k, MASK, np.int8), a, np.full(k, cutoff, F32), np.arange(k), np.zeros(k, np.int64),
                  np.arange(k))
    assert keep.tolist() == want


def test_blend_keeps_a_hit_exactly_when_its_hash_is_below_alpha():
    rng = np.random.default_rng(7)
    k = 5000
    seeds = rng.integers(0, 2 ** 40, k).astype(np.uint64)
    inst = rng.integers(0, 10_000, k)
    prim = rng.integers(0, 1000, k)
    alpha = rng.random(k).astype(F32)
    keep = accept(np.full(k, BLEND, np.int8), alpha, np.zeros(k, F32), seeds, inst, prim)
    np.testing.assert_array_equal(keep, hash_uniform(seeds, inst, prim) < alpha)
    assert 0.45 < keep.mean() < 0.55
    # Each key matters: the same draws with instance or triangle changed decide differently somewhere.
    assert (accept(np.full(k, BLEND, np.int8), alpha, np.zeros(k, F32), seeds, inst + 1, prim) != keep).any()
    assert (accept(np.full(k, BLEND, np.int8), alpha, np.zeros(k, F32), seeds, inst, prim + 1) != keep).any()
    assert (accept(np.full(k, BLEND, np.int8), alpha, np.zeros(k, F32), seeds + np.uint64(1), inst, prim)
            != keep).any()


def _splitmix_reference(*keys: int) -> float:
    """hash_uniform in plain Python integers (runtime/hashes.py; the compiled tracer computes the same
    function bit for bit): per key ``h = (h ^ k) * C1; h ^= h >> 31``, then the splitmix64 finaliser,
    the top 53 bits as a fraction."""
    mask = (1 << 64) - 1
    c1, c2 = 0xBF58476D1CE4E5B9, 0x94D049BB133111EB
    h = 0x9E3779B97F4A7C15
    for k in keys:
        h = ((h ^ (k & mask)) * c1) & mask
        h ^= h >> 31
    h ^= h >> 30
    h = (h * c1) & mask
    h ^= h >> 27
    h = (h * c2) & mask
    h ^= h >> 31
    return (h >> 11) / float(1 << 53)


def test_the_coverage_hash_is_pinned_bit_for_bit():
    """Every tracer draws its coverage decisions from this function: a change of it changes every
    stochastic image, so it is pinned to its definition and to stored values."""
    seeds, inst, prim = [0, 1, 2, 12345, 2 ** 40], [0, 0, 7, 3, 99], [0, 5, CARD_KEY, 17, 2 ** 31]
    got = hash_uniform(np.array(seeds, np.uint64), np.array(inst), np.array(prim)).tolist()
    assert got == [_splitmix_reference(*k) for k in zip(seeds, inst, prim)]
    assert got == [0.6462888214224575, 0.12474080275340704, 0.24319357264295471, 0.22264380295992214,
                   0.11314598244023966]
    rng = np.random.default_rng(11)
    keys = rng.integers(0, 2 ** 62, (200, 3), dtype=np.int64)
    np.testing.assert_array_equal(hash_uniform(keys[:, 0], keys[:, 1], keys[:, 2]),
                                  [_splitmix_reference(*map(int, k)) for k in keys])


def test_blend_at_alpha_equal_to_the_hash_is_rejected_and_just_above_kept():
    seeds, inst, prim = np.arange(50, dtype=np.uint64), np.arange(50) * 3, np.arange(50) + 9
    u = hash_uniform(seeds, inst, prim)
    modes = np.full(50, BLEND, np.int8)
    assert not accept(modes, u, np.zeros(50), seeds, inst, prim).any()
    assert accept(modes, np.nextafter(u, 2.0), np.zeros(50), seeds, inst, prim).all()
    assert not accept(modes, np.zeros(50, F32), np.zeros(50), seeds, inst, prim).any()
    assert accept(modes, np.ones(50, F32), np.zeros(50), seeds, inst, prim).all()


def test_modes_are_applied_hit_by_hit_in_one_call():
    modes = np.array([OPAQUE, MASK, MASK, BLEND, BLEND], np.int8)
    alpha = F32([0.0, 0.2, 0.1, 0.0, 1.0])
    cutoff = F32([0.9, 0.2, 0.2, 0.0, 0.0])
    assert accept(modes, alpha, cutoff, np.arange(5), np.arange(5), np.arange(5)).tolist() == \
        [True, True, False, False, True]


# ----------------------------------------------------------------------------------------------
# accept_card_hits(): cards are BLEND with the card key, alpha 0 outside the tile
# ----------------------------------------------------------------------------------------------

class _Card:
    """The parts of an imposter that the card lookup reads: a T x T tile per view."""

    def __init__(self, alpha: np.ndarray, views: int = 2):
        t = alpha.shape[0]
        self.tile = t
        self.albedo = np.zeros((views, t, t, 4), np.uint8)
        self.albedo[..., 3] = alpha
        self.normal = np.zeros((views, t, t, 3), np.float32)


def test_card_hits_use_the_coverage_hash_with_the_card_key():
    alpha = np.arange(16, dtype=np.uint8).reshape(4, 4) * 17  # 0 .. 255
    card = _Card(alpha)
    rng = np.random.default_rng(2)
    k = 3000
    x, y = rng.uniform(-1, 1, k), rng.uniform(-1, 1, k)
    views = rng.integers(0, 2, k)
    seeds, inst = rng.integers(0, 1 << 30, k).astype(np.uint64), rng.integers(0, 500, k)
    col = np.floor((x + 1) * 4 / 2).astype(int)
    row = np.floor((1 - y) * 4 / 2).astype(int)
    a = alpha[row, col].astype(F32) / F32(255)
    want = hash_uniform(seeds, inst, np.full(k, CARD_KEY)) < a
    np.testing.assert_array_equal(accept_card_hits(card, views, x, y, seeds, inst), want)


def test_card_texels_are_looked_up_half_open_and_nothing_outside_the_tile():
    card = _Card(np.full((4, 4), 255, np.uint8))
    eps = 1e-9
    x = np.array([-1.0, 1.0 - eps, 1.0, -1.0 - eps, 0.0, 0.0, 0.0])
    y = np.array([0.0, 0.0, 0.0, 0.0, 1.0, -1.0 + eps, -1.0])
    keep = accept_card_hits(card, np.zeros(7, np.int64), x, y, np.arange(7), np.zeros(7, np.int64))
    # Column (x + 1) T / 2 and row (1 - y) T / 2, floored: x = 1 and y = -1 fall just outside.
    assert keep.tolist() == [True, True, False, False, True, True, False]
    # Texel rows run down the tile: a transparent top row cuts y in (0.5, 1].
    top = np.full((4, 4), 255, np.uint8)
    top[0] = 0
    keep = accept_card_hits(_Card(top), np.zeros(3, np.int64), np.zeros(3), np.array([0.9, 0.4, -0.9]),
                            np.arange(3), np.zeros(3, np.int64))
    assert keep.tolist() == [False, True, True]


# ----------------------------------------------------------------------------------------------
# At run time, through Scene.trace
# ----------------------------------------------------------------------------------------------

#: A vertical quad: object x in [-1, 1], y in [0, 2] (world z with +Z up), facing object +Z (world -Y).
QUAD = np.array([[-1, 0, 0], [1, 0, 0], [1, 2, 0], [-1, 2, 0]], np.float32)
QUAD_UV = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)
QUAD_TRIS = np.array([[0, 1, 2], [0, 2, 3]])  # triangle 0 below the diagonal from (-1, 0) to (1, 2)
WALL_Y = 3.0


def quad_pack(tmp_path, name, mode, *, cutoff=0.5, factor_alpha=1.0, texture=None):
    mats = [{"name": name, "base_color_factor": [1.0, 1.0, 1.0, float(factor_alpha)], "alpha_mode": mode,
             "alpha_cutoff": float(cutoff), "double_sided": True,
             "base_color_texture": None if texture is None else "textures/0"}]
    return make_pack(tmp_path / f"{name}.lodpack", [(QUAD, QUAD_TRIS, QUAD_UV)], errors=[0.0], materials=mats,
                     textures=None if texture is None else {"textures/0": texture})


def scene_with(tracer, tmp_path, *quads, wall=True):
    """A wall (group 0, instance 0) at y = 3 behind quads (one group each, instances from 1 on, at
    the given world y), traced by ``tracer`` (the ``tracer`` fixture: the compiled tracer and embreex)."""
    sc = Scene(arrangement=tracer)
    if wall:
        sc.add_group(make_pack(tmp_path / "wall.lodpack", [box_mesh((-20, 0, -0.1), (20, 10, 0.1))], errors=[0.0]),
                     [[0.0, WALL_Y, 0.0]])
    for pack, y in quads:
        sc.add_group(pack, [[0.0, y, 0.0]])
    return sc


def rays_through(points_xz, y0=-20.0):
    """Rays along +Y from y = y0 through world points (x, z)."""
    p = np.asarray(points_xz, float)
    o = np.column_stack([p[:, 0], np.full(len(p), y0), p[:, 1]])
    return o, np.tile([0.0, 1.0, 0.0], (len(p), 1))


def texel_centres(w, h):
    """World (x, z) of the centre of every texel (row-major from the image's top row) of a (h, w)
    texture on QUAD: u = (i + 0.5) / w, v = 1 - (j + 0.5) / h; x = 2 u - 1, z = 2 v."""
    j, i = np.divmod(np.arange(w * h), w)
    u, v = (i + 0.5) / w, 1.0 - (j + 0.5) / h
    return np.column_stack([2 * u - 1, 2 * v])


@pytest.mark.parametrize("cutoff, rows", [
    (0.2, [[50, 51, 52, 255], [255, 0, 51, 50]]),
    (1.0, [[254, 255, 0, 255], [255, 254, 255, 128]]),
])
def test_mask_keeps_texels_at_or_above_the_cutoff_when_traced(tmp_path, tracer, cutoff, rows):
    alpha = np.array(rows, np.uint8)
    tex = np.full(alpha.shape + (4,), 255, np.uint8)
    tex[..., 3] = alpha
    sc = scene_with(tracer, tmp_path, (quad_pack(tmp_path, "leaf", "MASK", cutoff=cutoff, texture=tex), 0.0))
    h = sc.trace(*rays_through(texel_centres(4, 2)))
    want_quad = (alpha.astype(F32) / F32(255) >= F32(cutoff)).ravel()
    assert want_quad.any() and not want_quad.all()
    assert h.instance.tolist() == np.where(want_quad, 1, 0).tolist()
    np.testing.assert_allclose(h.distance, np.where(want_quad, 20.0, 20.0 + WALL_Y - 0.1), atol=1e-4)


@pytest.mark.parametrize("shift", [1.0, -1.0, 7.0])
def test_textures_repeat_outside_the_unit_square(tmp_path, tracer, shift):
    """UVs shifted by whole numbers look up the same texels (repeat wrapping)."""
    alpha = np.array([[0, 255, 0, 255], [255, 255, 0, 0]], np.uint8)
    tex = np.full(alpha.shape + (4,), 255, np.uint8)
    tex[..., 3] = alpha
    mats = [{"name": "leaf", "base_color_factor": [1, 1, 1, 1], "alpha_mode": "MASK", "alpha_cutoff": 0.5,
             "double_sided": True, "base_color_texture": "textures/0"}]
    pack = make_pack(tmp_path / "wrap.lodpack", [(QUAD, QUAD_TRIS, QUAD_UV + np.float32(shift))], errors=[0.0],
                     materials=mats, textures={"textures/0": tex})
    h = scene_with(tracer, tmp_path, (pack, 0.0)).trace(*rays_through(texel_centres(4, 2)))
    assert h.instance.tolist() == np.where(alpha.ravel() > 0, 1, 0).tolist()
    np.testing.assert_allclose(h.uv[h.instance == 1] - shift, texel_uvs(4, 2)[alpha.ravel() > 0], atol=1e-5)


def texel_uvs(w, h):
    j, i = np.divmod(np.arange(w * h), w)
    return np.column_stack([(i + 0.5) / w, 1.0 - (j + 0.5) / h])


def test_each_triangle_uses_its_own_materials_mode_and_cutoff(tmp_path, tracer):
    """Triangle 0 (below the diagonal) MASK with cutoff 0.2, triangle 1 MASK with cutoff 1.0, over one
    texture of alpha 51 (exactly 0.2): triangle 0 keeps it, triangle 1 cuts it out."""
    tex = np.full((2, 2, 4), 255, np.uint8)
    tex[..., 3] = 51
    mats = [{"name": f"m{c}", "base_color_factor": [1, 1, 1, 1], "alpha_mode": "MASK", "alpha_cutoff": c,
             "double_sided": True, "base_color_texture": "textures/0"} for c in (0.2, 1.0)]
    path = tmp_path / "two.lodpack"
    make_pack(path, [(QUAD, QUAD_TRIS, QUAD_UV)], errors=[0.0], materials=mats, textures={"textures/0": tex})
    from instlod.runtime.pack import load_pack, write_pack  # noqa: PLC0415 (regroup: one triangle each)

    p = load_pack(path)
    m = {k: v for k, v in p.manifest.items() if k not in ("format", "version", "blobs")}
    m["levels"][0]["groups"] = [{"material": 0, "first": 0, "count": 1}, {"material": 1, "first": 1, "count": 1}]
    write_pack(path, m, {name: np.array(p.blob(name)) for name in p.manifest["blobs"]})
    sc = scene_with(tracer, tmp_path, (load_pack(path), 0.0))
    h = sc.trace(*rays_through([[0.5, 0.4], [-0.5, 1.6], [0.9, 0.1], [-0.9, 1.9]]))
    assert h.instance.tolist() == [1, 0, 1, 0]
    assert h.triangle[[0, 2]].tolist() == [0, 0]


def test_mask_multiplies_the_factor_alpha_into_the_texel_alpha(tmp_path, tracer):
    alpha = np.array([[101, 102, 103, 255]], np.uint8)  # x 0.5: 0.198, 0.2, 0.202, 0.5
    tex = np.full((1, 4, 4), 255, np.uint8)
    tex[..., 3] = alpha
    half = quad_pack(tmp_path, "half", "MASK", cutoff=0.2, factor_alpha=0.5, texture=tex)
    sc = scene_with(tracer, tmp_path, (half, 0.0))
    h = sc.trace(*rays_through(texel_centres(4, 1)))
    assert h.instance.tolist() == [0, 1, 1, 1]


@pytest.mark.parametrize("factor, kept", [(0.2, True), (float(np.nextafter(F32(0.2), F32(0.0))), False), (1.0, True)])
def test_mask_on_an_untextured_material_compares_its_factor_alpha(tmp_path, tracer, factor, kept):
    sc = scene_with(tracer, tmp_path, (quad_pack(tmp_path, "flat", "MASK", cutoff=0.2, factor_alpha=factor), 0.0))
    h = sc.trace(*rays_through([[0.0, 1.0], [0.5, 0.3]]))
    assert h.instance.tolist() == ([1, 1] if kept else [0, 0])


def test_opaque_ignores_alpha_and_blend_alpha_zero_or_one_is_absolute(tmp_path, tracer):
    tex = np.zeros((2, 2, 4), np.uint8)  # alpha 0 everywhere
    pts = texel_centres(2, 2)
    n = len(pts)
    sc = scene_with(tracer, tmp_path, (quad_pack(tmp_path, "o", "OPAQUE", factor_alpha=0.0, texture=tex), 0.0))
    assert sc.trace(*rays_through(pts)).instance.tolist() == [1] * n
    seeds = np.arange(400)
    many = np.repeat(pts, 100, axis=0)
    sc = scene_with(tracer, tmp_path, (quad_pack(tmp_path, "b0", "BLEND", factor_alpha=0.0), 0.0))
    assert (sc.trace(*rays_through(many), seeds=seeds).instance == 0).all()
    sc = scene_with(tracer, tmp_path, (quad_pack(tmp_path, "b1", "BLEND", factor_alpha=1.0), 0.0))
    assert (sc.trace(*rays_through(many), seeds=seeds).instance == 1).all()


@pytest.mark.parametrize("alpha", [0.1, 0.5, 0.9])
def test_blend_mesh_coverage_over_many_seeds_is_its_alpha(tmp_path, tracer, alpha):
    n = 4000
    sc = scene_with(tracer, tmp_path, (quad_pack(tmp_path, "glass", "BLEND", factor_alpha=alpha), 0.0))
    h = sc.trace(*rays_through(np.tile([[0.3, 0.5]], (n, 1))), seeds=np.arange(n))
    on_quad = (h.instance == 1).mean()
    assert abs(on_quad - F32(alpha)) <= binomial_tolerance(alpha, n)
    assert ((h.instance == 1) | (h.instance == 0)).all()  # the rest continues to the wall
    np.testing.assert_allclose(h.distance[h.instance == 0], 20.0 + WALL_Y - 0.1, atol=1e-4)


def test_blend_texture_alpha_times_factor_sets_the_coverage(tmp_path, tracer):
    tex = np.full((1, 2, 4), 255, np.uint8)
    tex[0, :, 3] = [64, 204]  # left 0.251, right 0.8; x 0.75 factor
    n = 4000
    sc = scene_with(tracer, tmp_path, (quad_pack(tmp_path, "tint", "BLEND", factor_alpha=0.75, texture=tex), 0.0))
    for x, a in ((-0.5, 64 / 255 * 0.75), (0.5, 204 / 255 * 0.75)):
        h = sc.trace(*rays_through(np.tile([[x, 1.0]], (n, 1))), seeds=np.arange(n))
        assert abs((h.instance == 1).mean() - a) <= binomial_tolerance(a, n)


def test_blend_decisions_are_the_hash_of_seed_global_instance_and_triangle(tmp_path, tracer):
    """Two BLEND quads one behind the other (global instances 1 and 2, after the wall), many seeds:
    each ray stops on the first quad whose hash is below alpha, else on the wall; the layers decide
    independently (coverage a, (1 - a) a, (1 - a)^2)."""
    a = 0.4
    glass = quad_pack(tmp_path, "glass", "BLEND", factor_alpha=a)
    sc = scene_with(tracer, tmp_path, (glass, 0.0), (glass, 1.0))
    n = 6000
    seeds = np.arange(n, dtype=np.uint64) * np.uint64(7919) + np.uint64(11)
    pts = np.where((np.arange(n) % 2 == 0)[:, None], [0.5, 0.4], [-0.5, 1.6])  # triangle 0, triangle 1
    tri = np.where(np.arange(n) % 2 == 0, 0, 1)
    h = sc.trace(*rays_through(pts), seeds=seeds)
    first = hash_uniform(seeds, np.full(n, 1), tri) < F32(a)
    second = hash_uniform(seeds, np.full(n, 2), tri) < F32(a)
    want = np.where(first, 1, np.where(second, 2, 0))
    np.testing.assert_array_equal(h.instance, want)
    np.testing.assert_array_equal(h.triangle[want > 0], tri[want > 0])
    for inst, p in ((1, a), (2, (1 - a) * a), (0, (1 - a) ** 2)):
        assert abs((h.instance == inst).mean() - p) <= binomial_tolerance(p, n)


def test_default_seeds_are_the_ray_index(tmp_path, tracer):
    sc = scene_with(tracer, tmp_path, (quad_pack(tmp_path, "glass", "BLEND", factor_alpha=0.5), 0.0))
    o, d = rays_through(np.tile([[0.3, 0.5]], (500, 1)))
    np.testing.assert_array_equal(sc.trace(o, d).instance, sc.trace(o, d, seeds=np.arange(500)).instance)
    assert (sc.trace(o, d, seeds=np.full(500, 3)).instance == sc.trace(o[:1], d[:1], seeds=[3]).instance[0]).all()


def test_rendered_blend_coverage_is_its_alpha(tmp_path, tracer):
    """A BLEND quad filling a 16 x 16 view, 16 samples a pixel: the frame's mean coverage is alpha."""
    a = 0.3
    sc = scene_with(tracer, tmp_path, (quad_pack(tmp_path, "glass", "BLEND", factor_alpha=a), 0.0), wall=False)
    cam = Camera.look_at([0.0, -4.0, 1.0], [0.0, 0.0, 1.0], width=16, height=16, fov_y_deg=20.0)
    r = sc.render(cam, lod=LodSettings(mode="full"), samples=16)
    n = 16 * 16 * 16
    assert abs(float(r.coverage.mean()) - a) <= binomial_tolerance(a, n)
    assert (r.coverage > 0).mean() > 0.9 and (r.coverage < 1).mean() > 0.9


def test_an_imposter_card_shows_its_texels_the_right_way_round(tmp_path, tracer):
    """Views opaque in an L in their top-left corner (as each view's camera sees it: column 0 on the
    left, row 0 at the top): traced from a camera in front of the card, the L is on the rays' left and
    up, the texel inside the L's box but outside the L lets rays through to the wall, and so do the
    other quadrants.  A mirrored or flipped lookup (the card is trimmed to the L's box) swaps texels."""
    t = 12
    alpha = np.zeros((t, t), np.uint8)
    alpha[:6, :2] = 255   # the L's upright
    alpha[:2, :6] = 255   # its top bar
    # The mesh holds what the views show (as every baked imposter's does): cards are tested inside it.
    pack = make_pack(tmp_path / "corner.lodpack", [box_mesh((-0.9, -0.4, -0.9), (0.9, 1.4, 0.9))], errors=[0.0],
                     imposter=imposter_entry((0.0, 0.5, 0.0), 0.9, alpha))
    sc = scene_with(tracer, tmp_path, (pack, 0.0))
    cam = Camera.look_at([0.0, -20.0, 0.5], [0.0, 0.0, 0.5], width=16, height=16)
    sc.update(cam, LodSettings(mode="full"))
    sc.set_levels([np.array([0], np.int16), np.array([1], np.int16)])  # the wall at LOD0, the card

    def world(col, row):  # a texel centre on the card: x along the camera's right, z up (centre z 0.5)
        return [0.9 * (2 * (col + 0.5) / t - 1), 0.5 + 0.9 * (1 - 2 * (row + 0.5) / t)]

    cells = [(0, 0), (4, 4), (0, 4), (4, 0), (1, 1), (4, 1), (1, 4), (9, 2), (2, 8), (9, 8)]
    h = sc.trace(*rays_through([world(c, r) for c, r in cells]))
    want = [1 if alpha[r, c] else 0 for c, r in cells]
    assert want == [1, 0, 1, 1, 1, 1, 1, 0, 0, 0]
    assert h.instance.tolist() == want
    assert h.level[0] == 1  # the imposter of a one-level pack
