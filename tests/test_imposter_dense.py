"""The dense imposter layout (issue 11: ``instlod bake --imposter-layout dense``): 4 elevations x 16
azimuths = 64 views, baked by the real pipeline, read back, and traced by both tracers; the cache key
tells the layouts apart, and the default layout's settings (so its packs and keys) are as before.

A small icosphere and 24-texel tiles keep it fast (a dense bake here is ~0.5 s).
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from conftest import NATIVE_OK
from meshes import icosphere, write_obj

from instlod.bake import cache
from instlod.bake.atlas import LAYOUTS
from instlod.bake.pipeline import IMPOSTER_LAYOUTS, BakeSettings, bake_file
from instlod.harness.tradeoff import accuracy_frame
from instlod.runtime.camera import Camera
from instlod.runtime.errors import UsageError
from instlod.runtime.imposter import view_directions
from instlod.runtime.lod import LodSettings
from instlod.runtime.pack import load_pack
from instlod.runtime.scene import Scene

TILE = 24
DENSE_ELEVATIONS = [5.0, 20.0, 40.0, 70.0]
DENSE_AZIMUTHS = [11.25 + 22.5 * k for k in range(16)]


@pytest.fixture(scope="module")
def src(tmp_path_factory):
    v, f, _ = icosphere(1.0, (0.0, 1.0, 0.0), subdivisions=3)
    return write_obj(tmp_path_factory.mktemp("dense") / "sphere.obj", v, f)


@pytest.fixture(scope="module")
def dense(src):
    out = src.parent / "dense.lodpack"
    bake_file(src, out, BakeSettings(ratios=(), imposter_tile_px=TILE, imposter_layout="dense"))
    return load_pack(out)


def test_a_dense_bake_has_64_views_at_the_stated_angles(dense):
    imp = dense.imposter
    assert imp.n_views == 64
    assert imp.elevations_deg.tolist() == DENSE_ELEVATIONS
    assert imp.azimuths_deg.tolist() == DENSE_AZIMUTHS
    np.testing.assert_allclose(imp.views, view_directions(DENSE_ELEVATIONS, DENSE_AZIMUTHS))
    e = dense.manifest["imposter"]
    assert e["layout"]["rows"] == 4 and e["layout"]["cols"] == 16 and len(e["alpha_bounds"]) == 64
    assert dense.manifest["settings"]["imposter_layout"] == "dense"


def test_a_dense_atlas_has_4_rows_of_16_tiles_and_round_trips(dense):
    imp = dense.imposter
    assert imp.atlas_shape == (4 * TILE, 16 * TILE)
    assert imp.albedo_atlas.shape == (4 * TILE, 16 * TILE, 4) and imp.albedo_atlas.dtype == np.uint8
    assert imp.normal_atlas.shape == (4 * TILE, 16 * TILE, 3)
    assert imp.depth_atlas.shape == (4 * TILE, 16 * TILE) and imp.depth_atlas.dtype == np.float32
    assert imp.albedo.shape == (64, TILE, TILE, 4) and imp.depth.shape == (64, TILE, TILE)
    # Tile k at tile row k // 16 (the elevation), column k % 16 (the azimuth).
    k = 37
    r, c = imp.tile_origin(k)
    assert (r, c) == ((k // 16) * TILE, (k % 16) * TILE)
    np.testing.assert_array_equal(imp.albedo[k], imp.albedo_atlas[r:r + TILE, c:c + TILE])
    alpha = imp.albedo[..., 3]
    assert (alpha.reshape(64, -1).max(axis=1) == 255).all()  # every view sees the sphere
    assert np.isfinite(imp.depth[alpha > 0]).all() and np.isinf(imp.depth[alpha == 0]).all()
    # A sphere covers the same area in every view.
    area = alpha.reshape(64, -1).sum(axis=1) / 255.0
    assert area.max() / area.min() < 1.03
    again = load_pack(dense.path)
    np.testing.assert_array_equal(again.imposter.depth_atlas, imp.depth_atlas)
    assert dense.parts()["atlas"]["decoded_bytes"] == 64 * TILE * TILE * (4 + 3 + 4)


def test_the_layouts_the_bake_offers_are_the_atlas_module_s():
    assert tuple(LAYOUTS) == IMPOSTER_LAYOUTS
    assert LAYOUTS["dense"] == (tuple(DENSE_ELEVATIONS), tuple(DENSE_AZIMUTHS))


def _frames(pack, tracer, elevation_deg, azimuth_deg):
    """(LOD0 frame, imposter frame) of one instance at the origin, 35 radii away, 10 degree lens."""
    c = np.array([0.0, 0.0, pack.center[1]])
    e, a = math.radians(elevation_deg), math.radians(azimuth_deg)
    eye = c + 35.0 * pack.radius * np.array([math.cos(e) * math.sin(a), -math.cos(e) * math.cos(a), math.sin(e)])
    cam = Camera.look_at(eye, c, up=(0.0, 0.0, 1.0), width=48, height=48, fov_y_deg=10.0)
    out = []
    for level in (0, len(pack.levels)):
        sc = Scene(arrangement=tracer)
        sc.add_group(pack, np.zeros((1, 3)), yaw_deg=0.0)
        sc.update(cam, LodSettings(mode="full"))
        sc.set_levels([np.array([level], np.int16)])
        out.append(accuracy_frame(sc, cam, samples=16, seed=3))
    return out


@pytest.mark.parametrize("elevation_deg, azimuth_deg", [(2.0, 0.0), (30.0, 100.0), (60.0, 200.0), (80.0, 300.0)])
def test_a_dense_imposter_traces_with_the_compiled_tracer_close_to_lod0(dense, elevation_deg, azimuth_deg):
    if not NATIVE_OK:
        pytest.skip("the compiled tracer is not built")
    ref, imp = _frames(dense, "native", elevation_deg, azimuth_deg)
    total = ref.coverage.sum()
    assert total > 100  # the sphere is ~20 px across
    assert abs(imp.coverage.sum() / total - 1.0) < 0.06, (imp.coverage.sum(), total)
    assert np.abs(imp.coverage - ref.coverage).sum() / total < 0.15
    assert np.isfinite(imp.depth[imp.coverage > 0]).all()


def test_a_dense_imposter_traces_with_the_embreex_cards_too(dense, src):
    """The embreex path's flat cards (textured by the nearest of the 64 views) are as far from LOD0 as
    the default layout's, no farther (measured, this sphere: +12 % / +25 % from 30 degrees, +24 % / -29 %
    from 60: a flat card is the fallback, not the relief)."""
    out = src.parent / "default.lodpack"
    bake_file(src, out, BakeSettings(ratios=(), imposter_tile_px=TILE))
    default = load_pack(out)
    assert default.imposter.n_views == 16
    for elevation_deg, azimuth_deg in [(30.0, 100.0), (60.0, 200.0)]:
        ref, imp = _frames(dense, "combined", elevation_deg, azimuth_deg)
        _, imp16 = _frames(default, "combined", elevation_deg, azimuth_deg)
        ratio, ratio16 = imp.coverage.sum() / ref.coverage.sum(), imp16.coverage.sum() / ref.coverage.sum()
        assert abs(ratio - 1.0) <= max(0.15, abs(ratio16 - 1.0) + 0.03), (ratio, ratio16)


def test_the_cache_key_tells_the_layouts_apart_and_keeps_the_default_s(src):
    default, dense = BakeSettings(), BakeSettings(imposter_layout="dense")
    assert "imposter_layout" not in default.to_json()  # a default bake's manifest and key as before
    assert dense.to_json()["imposter_layout"] == "dense"
    assert cache.compute_key(src, default).key != cache.compute_key(src, dense).key
    assert cache.compute_key(src, default).key == cache.compute_key(src, BakeSettings(imposter_layout="default")).key


def test_bad_layout_settings_are_usage_errors():
    with pytest.raises(UsageError, match="--imposter-layout must be one of default, dense, not 'sparse'"):
        BakeSettings(imposter_layout="sparse")
    with pytest.raises(UsageError, match="at most 1024 texels with --imposter-layout dense"):
        BakeSettings(imposter_layout="dense", imposter_tile_px=2048)
    BakeSettings(imposter_layout="dense", imposter_tile_px=1024)  # 256 MiB a blob: the reader's limit
