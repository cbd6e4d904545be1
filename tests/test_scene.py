"""The scene: transforms, tracing, arrangements, rebuilds, precision far from the origin, stats."""
import numpy as np
import pytest

from packs import box_mesh, box_pack, make_pack

from instlod.runtime.camera import Camera
from instlod.runtime.lod import LodSettings
from instlod.runtime.scene import Scene
from instlod.runtime.terrain import Terrain


@pytest.fixture(scope="module")
def box(tmp_path_factory):
    return box_pack(tmp_path_factory.mktemp("packs") / "box.lodpack", n_levels=3, errors=[0.0, 0.01, 0.1])


def ray(origin, direction):
    return np.array([origin], float), np.array([direction], float)


def test_a_box_is_hit_at_its_exact_distance_and_stands_upright(box):
    sc = Scene()  # +Z up: object +Y (the box's height) becomes world +Z
    sc.add_group(box, [[10.0, 0.0, 0.0]])
    h = sc.trace(*ray([0, 0, 0.5], [1, 0, 0]))
    assert h.distance[0] == pytest.approx(9.5, abs=1e-5)
    assert np.allclose(h.point[0], [9.5, 0, 0.5], atol=1e-5)
    assert np.allclose(h.normal_geometric[0], [-1, 0, 0], atol=1e-6)
    assert (h.instance[0], h.group[0], h.level[0]) == (0, 0, 0)
    # Its top is at z = 1 (object y = 1), not at y = 1.
    top = sc.trace(*ray([10, 0, 5], [0, 0, -1]))
    assert top.distance[0] == pytest.approx(4.0, abs=1e-5)
    assert np.allclose(top.normal_geometric[0], [0, 0, 1], atol=1e-6)


def test_up_axis_y_keeps_object_space(box):
    sc = Scene(up="+Y")
    sc.add_group(box, [[0.0, 0.0, 0.0]])
    assert sc.trace(*ray([0, 5, 0], [0, -1, 0])).distance[0] == pytest.approx(4.0, abs=1e-5)


def test_yaw_rotates_about_the_up_axis_and_scale_scales(tmp_path):
    long = make_pack(tmp_path / "long.lodpack", [box_mesh((-2, 0, -0.5), (2, 1, 0.5))])
    sc = Scene()
    sc.add_group(long, [[0, 0, 0], [100, 0, 0]], yaw_deg=[90.0, 0.0], scale=[1.0, 3.0])
    # Yawed 90 degrees: the long axis (object x) lies along world y.
    assert sc.trace(*ray([0, -10, 0.5], [0, 1, 0])).distance[0] == pytest.approx(8.0, abs=1e-5)
    assert sc.trace(*ray([-10, 0, 0.5], [1, 0, 0])).distance[0] == pytest.approx(9.5, abs=1e-5)
    # Scale 3: half-length 6 along world x, height 3.
    h = sc.trace(*ray([80, 0, 2.9], [1, 0, 0]))
    assert h.distance[0] == pytest.approx(14.0, abs=1e-4) and h.instance[0] == 1
    assert sc.trace(*ray([80, 0, 3.1], [1, 0, 0])).hit[0] == False  # noqa: E712


def test_instances_are_numbered_across_groups_in_order(box, tmp_path):
    other = box_pack(tmp_path / "b.lodpack", n_levels=1)
    sc = Scene()
    sc.add_group(box, [[0, 0, 0], [0, 10, 0]])
    sc.add_group(other, [[0, 20, 0], [0, 30, 0], [0, 40, 0]])
    o = np.array([[-5.0, y, 0.5] for y in (0, 10, 20, 30, 40, 50)])
    h = sc.trace(o, np.tile([1.0, 0, 0], (6, 1)))
    assert h.instance.tolist() == [0, 1, 2, 3, 4, -1]
    assert h.group.tolist() == [0, 0, 1, 1, 1, -1]


def grid_positions(n=6, spacing=3.0, offset=(0.0, 0.0, 0.0)):
    x, y = np.meshgrid(np.arange(n) * spacing, np.arange(n) * spacing)
    return np.column_stack([x.ravel(), y.ravel(), np.zeros(n * n)]) + np.asarray(offset)


def frame(sc, cam, **kw):
    r = sc.render(cam, **kw)
    return r


@pytest.mark.parametrize("arrangement", ["combined", "flat", "instanced"])
def test_a_scene_1e7_from_the_origin_gives_the_same_image(box, arrangement):
    results = []
    for offset in ((0.0, 0.0, 0.0), (1e7 + 0.37, -1e7 - 0.61, 5e6 + 0.29)):  # not float32-representable
        sc = Scene(arrangement=arrangement, chunk_instances=8, deep_min_triangles=1)
        sc.add_group(box, grid_positions(offset=offset), yaw_deg=np.arange(36) * 10.0)
        cam = Camera.look_at(np.array([-4.0, -5.0, 6.0]) + offset, np.array([8.0, 8.0, 0.0]) + offset,
                             width=96, height=64, fov_y_deg=60.0)
        results.append(sc.render(cam, lod=LodSettings(mode="full")))
    a, b = results
    assert (a.instance >= 0).mean() > 0.1 and len(np.unique(a.instance)) == 37
    np.testing.assert_array_equal(a.instance, b.instance)
    hit = np.isfinite(a.depth)
    np.testing.assert_allclose(a.depth[hit], b.depth[hit], rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(a.image, b.image, atol=2e-3)


def test_the_arrangements_give_the_same_hits(box):
    images = {}
    for arrangement in ("combined", "flat", "instanced"):
        sc = Scene(arrangement=arrangement, chunk_instances=10, deep_min_triangles=12)
        sc.add_group(box, grid_positions(8, 2.0), yaw_deg=np.arange(64) * 7.0)
        cam = Camera.look_at([-3, -4, 5], [8, 8, 0], width=80, height=60)
        images[arrangement] = sc.render(cam, lod=LodSettings(mode="distance", distances=(7.5, 12.0), imposter_px=0))
    ref = images["flat"]
    for other in ("combined", "instanced"):
        np.testing.assert_array_equal(images[other].instance, ref.instance)
        np.testing.assert_array_equal(images[other].level, ref.level)
        hit = np.isfinite(ref.depth)
        np.testing.assert_allclose(images[other].depth[hit], ref.depth[hit], atol=1e-4)
    assert set(np.unique(ref.level)) == {-1, 0, 1, 2}


def test_general_rays_and_camera_rays_agree(box):
    sc = Scene(chunk_instances=6, deep_min_triangles=12)
    sc.add_group(box, grid_positions(6, 2.5), yaw_deg=np.arange(36) * 5.0)
    cam = Camera.look_at([-3, -4, 5], [8, 8, 0], width=64, height=48)
    r = sc.render(cam, lod=LodSettings(mode="distance", distances=(6.0, 12.0), imposter_px=0))
    o, d = cam.rays()
    h = sc.trace(o, d)
    np.testing.assert_array_equal(h.instance.reshape(48, 64), r.instance)
    hit = np.isfinite(r.depth)
    np.testing.assert_allclose(h.distance.reshape(48, 64)[hit], r.depth[hit], atol=1e-5)


def test_camera_inside_an_instance_or_at_distance_zero_gives_finite_results(box):
    sc = Scene()
    sc.add_group(box, [[0.0, 0.0, 0.0], [5.0, 0.0, 0.0]])
    for pos in ([0.0, 0.0, 0.5], [0.0, 0.0, 0.5 + 1e-12]):  # inside box 0, at its bounding-sphere centre
        cam = Camera.look_at(pos, [5, 0, 0.5], width=32, height=24)
        r = sc.render(cam)
        assert np.isfinite(r.image).all()
        assert (r.instance == 0).all()  # every ray meets box 0 from inside
        assert np.isfinite(r.depth).all() and (r.depth <= 1.0).all()
        # Box 0 contains the camera (LOD0); box 1, 5 units away, is past LOD2's 1 px boundary
        # (0.866 + 0.1 * 24 / (2 tan 30 deg) = 2.95); the pack has no imposter.
        assert r.stats["instances_per_level"] == [1, 0, 1, 0]
    o, d = ray([0.0, 0.0, 0.5], [0.0, 0.0, 0.0])  # a zero direction misses, without NaN in the rest
    h = sc.trace(o, d)
    assert not h.hit[0] and h.instance[0] == -1


def test_stats_add_up(box, tmp_path):
    other = box_pack(tmp_path / "c.lodpack", n_levels=2, errors=[0.0, 0.05], imposter=True)
    sc = Scene(chunk_instances=5, deep_min_triangles=12)
    sc.add_group(box, grid_positions(5, 4.0))
    sc.add_group(other, grid_positions(4, 4.0, offset=(100.0, 0.0, 0.0)))
    cam = Camera.look_at([-2, -2, 2], [10, 10, 0], width=64, height=48)
    r = sc.render(cam, lod=LodSettings(error_px=1.0, frustum_cull=True))
    s = r.stats
    assert s["instances"] == 25 + 16
    assert sum(s["instances_per_level"]) + s["culled"] == s["instances"]
    assert len(s["instances_per_level"]) == 3 + 1  # most levels of any pack, then the imposter
    assert s["triangles"] == s["triangles_top"] + s["triangles_blocks"] + s["triangles_terrain"]
    assert s["scene_bytes"] == s["embree_bytes"] + s["pack_bytes"] + s["instance_bytes"]
    assert s["pack_bytes"] == box.loaded_bytes + other.loaded_bytes
    assert s["culled"] > 0 and s["trace_s"] > 0 and 0 < s["rays"] <= 64 * 48


def test_levels_and_atlases_are_read_only_once_used_and_culled_instances_cost_nothing(tmp_path):
    pack = box_pack(tmp_path / "lazy.lodpack", n_levels=3, errors=[0.0, 0.01, 0.1], imposter=True)
    sc = Scene()
    sc.add_group(pack, grid_positions(3, 3.0))
    # Looking away from every instance, with frustum culling: nothing is read.
    away = Camera.look_at([-10, -10, 1], [-20, -20, 1], width=32, height=24)
    r = sc.render(away, lod=LodSettings(frustum_cull=True))
    assert r.stats["culled"] == 9 and pack.loaded_bytes == 0 and r.stats["triangles_blocks"] == 0
    # Far enough for imposters only (< 16 px): the mesh levels stay unread, the atlas is read once a
    # ray meets a card.
    far = Camera.look_at([-12, -12, 1], [3, 3, 0.5], width=64, height=48)
    r = sc.render(far, lod=LodSettings(frustum_cull=True))
    assert r.stats["instances_per_level"] == [0, 0, 0, 9]
    assert (r.level == 3).any()
    assert not any(lv.loaded for lv in pack.levels)
    assert pack.loaded_bytes == r.stats["pack_bytes"] > 0


def test_reselection_waits_until_the_camera_moves_or_turns_past_a_threshold(box):
    sc = Scene()
    sc.add_group(box, grid_positions(4, 3.0))
    lod = LodSettings(move_threshold_world=1.0, turn_threshold_deg=2.0)
    cam = Camera.look_at([-5, -5, 2], [5, 5, 0])
    assert sc.update(cam, lod)["reselected"]
    assert not sc.update(Camera.look_at([-5.5, -5, 2], [4.5, 5, 0]), lod)["reselected"]  # moved 0.5
    assert not sc.update(Camera.look_at([-5, -5, 2], [5, 5.2, 0]), lod)["reselected"]    # turned < 2 deg
    assert sc.update(Camera.look_at([-5, -5, 2], [5, 6.0, 0]), lod)["reselected"]        # turned > 2 deg
    assert sc.update(Camera.look_at([-6.5, -5, 2], [3.5, 6.0, 0]), lod)["reselected"]    # moved 1.5
    assert sc.update(Camera.look_at([-6.5, -5, 2], [3.5, 6.0, 0], width=100), lod)["reselected"]  # new lens


def test_a_level_change_of_instanced_objects_rebuilds_nothing_but_the_mapping(box):
    sc = Scene(arrangement="instanced")
    sc.add_group(box, grid_positions(6, 3.0))
    lod = LodSettings(mode="distance", distances=(8.0, 16.0), imposter_px=0, hysteresis=0.0)
    first = sc.update(Camera.look_at([-2, -2, 1], [8, 8, 0]), lod)
    assert first["top_rebuilt"]
    again = sc.update(Camera.look_at([20, 20, 1], [8, 8, 0]), lod)
    assert again["changed_instances"] > 0
    assert not again["top_rebuilt"] and again["rebuilt_chunks"] == 0


def test_a_flat_level_change_rebuilds_only_the_chunks_it_touches(box):
    sc = Scene(arrangement="flat", chunk_instances=4)
    sc.add_group(box, grid_positions(8, 3.0))
    lod = LodSettings(mode="distance", distances=(4.0, 50.0), imposter_px=0, hysteresis=0.0)
    sc.update(Camera.look_at([-1, -1, 1], [8, 8, 0]), lod)
    n_chunks = sum(1 for c in sc._backend.chunks if c.block >= 0)
    u = sc.update(Camera.look_at([22, 22, 1], [8, 8, 0]), lod)  # only the corners near the two spots change
    assert 0 < u["rebuilt_chunks"] < n_chunks
    assert u["changed_instances"] < 64


def test_instances_stand_on_the_terrain_actually_traced(box):
    y, x = np.mgrid[0:9, 0:9].astype(float)
    heights = 0.5 * x + 0.25 * y ** 1.5  # a tilted, curved surface
    for stride in (1, 4):
        t = Terrain(heights, origin=(0.0, 0.0), spacing=2.0, stride=stride)
        sc = Scene()
        sc.set_terrain(t)
        pos = np.array([[3.3, 5.1, 100.0], [9.9, 13.7, -50.0]])
        sc.add_group(box, pos, on_terrain=True)
        g = sc.groups[0]
        sc.origin  # places the instances
        # Straight down just beside each box: the traced terrain is where the box stands.
        o = g.positions + [0.6, 0.0, 50.0]
        h = sc.trace(o, np.tile([0, 0, -1.0], (2, 1)))
        assert h.terrain.all()
        expected = t.height_at(g.positions[:, 0] + 0.6, g.positions[:, 1])
        np.testing.assert_allclose(h.point[:, 2], expected, atol=1e-4)
        # The box's base is exactly on the traced surface below its origin.
        np.testing.assert_allclose(g.positions[:, 2], t.height_at(pos[:, 0], pos[:, 1]), atol=1e-9)
        under = sc.trace(g.positions[:, :] + [0, 0, 0.5], np.tile([0, 0, -1.0], (2, 1)))
        np.testing.assert_allclose(under.distance, 0.5, atol=1e-4)  # the box's bottom face
    # The coarse terrain really is a different surface from the fine one.
    assert abs(Terrain(heights, spacing=2.0, stride=4).height_at(np.array([3.3]), np.array([5.1]))[0]
               - Terrain(heights, spacing=2.0).height_at(np.array([3.3]), np.array([5.1]))[0]) > 1e-3


def test_bad_placements_are_refused_with_the_value(box):
    sc = Scene()
    with pytest.raises(ValueError, match=r"positions must be \(N, 3\)"):
        sc.add_group(box, np.zeros((4, 2)))
    with pytest.raises(ValueError, match="scale must be a finite number > 0, not -1.0"):
        sc.add_group(box, np.zeros((4, 3)), scale=-1.0)
    with pytest.raises(ValueError, match="give yaw_deg or rotation, not both"):
        sc.add_group(box, np.zeros((1, 3)), yaw_deg=1.0, rotation=np.eye(3))
    with pytest.raises(ValueError, match="arrangement must be one of"):
        Scene(arrangement="bvh")


def test_full_rotations_match_the_equivalent_yaw(tmp_path):
    long = make_pack(tmp_path / "l.lodpack", [box_mesh((-2, 0, -0.5), (2, 1, 0.5))])
    yaw = np.radians(30.0)
    rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    a, b = Scene(), Scene()
    a.add_group(long, [[0, 0, 0]], yaw_deg=30.0)
    b.add_group(long, [[0, 0, 0]], rotation=rz[None])
    o = np.column_stack([np.linspace(-3, 3, 25), np.full(25, -10.0), np.full(25, 0.5)])
    d = np.tile([0.0, 1.0, 0.0], (25, 1))
    ha, hb = a.trace(o, d), b.trace(o, d)
    np.testing.assert_array_equal(ha.hit, hb.hit)
    np.testing.assert_allclose(ha.distance[ha.hit], hb.distance[hb.hit], atol=1e-5)
    # A tilt: rotated 90 degrees about world x, the box's height (object y, world z) lies along -y.
    rx = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], float)
    c = Scene()
    c.add_group(long, [[0, 0, 0]], rotation=rx[None])
    assert c.trace(*ray([0, -5, 0], [0, 1, 0])).distance[0] == pytest.approx(4.0, abs=1e-5)


def test_orthographic_camera_renders_parallel_rays(box):
    sc = Scene()
    sc.add_group(box, [[0.0, 0.0, 0.0], [3.0, 0.0, 0.0]])
    cam = Camera.look_at([1.5, -20.0, 0.5], [1.5, 0.0, 0.5], width=60, height=20, projection="orthographic",
                         half_height=1.0)
    r = sc.render(cam, lod=LodSettings(imposter_px=0))
    # 6 world units across 60 px: each unit box covers 10 columns, centred at columns 15 and 45.
    row = r.instance[10]
    assert (row[11:19] == 0).all() and (row[41:49] == 1).all() and (row[21:39] == -1).all()
    # Orthographic: 10 px per unit whatever the distance, so LOD2's error of 0.1 is exactly 1 px and
    # allowed; LOD2 is the box shrunk by 2 %, its front face 0.49 in front of the centre.
    assert set(np.unique(r.level)) == {-1, 2}
    np.testing.assert_allclose(r.depth[10, 15], 19.51, atol=1e-5)


@pytest.mark.parametrize("arrangement", ["native", "combined"])
def test_finalising_in_blocks_gives_what_one_block_gives(tmp_path, arrangement, monkeypatch):
    """Scene._finalize works through the instances FINALIZE_BLOCK at a time (small temporaries at 1e6
    instances); centres, boxes, transforms and the scene's box must not depend on the block size."""
    import instlod.runtime.scene as scene_mod
    from instlod.runtime import native

    if arrangement == "native" and not native.available()[0]:
        pytest.skip("the compiled tracer is not built")
    boxy = box_pack(tmp_path / "imp.lodpack", n_levels=2, imposter=True)
    rng = np.random.default_rng(5)
    n = 23

    def finalised(block):
        monkeypatch.setattr(scene_mod, "FINALIZE_BLOCK", block)
        sc = Scene(arrangement=arrangement, up="+Y")
        sc.add_group(boxy, rng_pos, yaw_deg=rng_yaw, scale=rng_scale)
        sc.add_group(boxy, rng_pos[:5] + 50.0, rotation=rng_rot)
        seen = {}
        real_prepare = sc._backend.prepare

        def prepare():  # what the arrangement is handed (dropped after it)
            seen["xfm"] = [None if getattr(g, "transforms", None) is None else g.transforms.copy()
                           for g in sc.groups]
            seen["reach"] = [(g.reach_lo.copy(), g.reach_hi.copy()) for g in sc.groups
                             if g.reach_lo is not None]  # (native: only their union is kept)
            real_prepare()
        sc._backend.prepare = prepare
        sc._finalize()
        return sc, seen

    rng_pos = rng.uniform(-100, 100, (n, 3))
    rng_yaw = rng.uniform(0, 360, n)
    rng_scale = rng.uniform(0.5, 3.0, n)
    q, _ = np.linalg.qr(rng.normal(size=(5, 3, 3)))
    rng_rot = q
    (a, sa), (b, sb) = finalised(4), finalised(1 << 16)
    np.testing.assert_array_equal(a._box_lo, b._box_lo)
    np.testing.assert_array_equal(a._box_hi, b._box_hi)
    for ga, gb in zip(a.groups, b.groups):
        np.testing.assert_array_equal(ga.centres, gb.centres)
        assert ga.centres.shape == (3, ga.n) and ga.centres.dtype == np.float32
        if arrangement == "combined":  # the embreex arrangement keeps every instance's box
            np.testing.assert_array_equal(ga.box_lo, gb.box_lo)
            np.testing.assert_array_equal(ga.box_hi, gb.box_hi)
        else:
            assert ga.box_lo is None and not hasattr(ga, "transforms")
    if arrangement == "native":  # (s R U) columns, then p - origin, rounded once to float32
        rot = scene_mod.object_rotations(np.radians(rng_yaw), None, n, "+Y") * rng_scale[:, None, None]
        want = np.concatenate([rot[:, :, 0], rot[:, :, 1], rot[:, :, 2], rng_pos - a._origin], axis=1)
        np.testing.assert_array_equal(sa["xfm"][0], want.astype(np.float32))
    for xa, xb in zip(sa["xfm"], sb["xfm"]):
        if arrangement == "native":
            assert xa.shape[1] == 12 and xa.dtype == np.float32
            np.testing.assert_array_equal(xa, xb)
        else:
            assert xa is None and xb is None
    assert len(sa["reach"]) == (2 if arrangement == "combined" else 0)
    for (la, ha), (lb, hb) in zip(sa["reach"], sb["reach"]):
        np.testing.assert_array_equal(la, lb)
        np.testing.assert_array_equal(ha, hb)
    # The same hits (rays toward every instance), and the scene's box holds every instance's reach.
    targets = np.concatenate([rng_pos, rng_pos[:5] + 50.0])
    o = targets + [0.0, 0.5, -40.0]
    d = np.tile([0.0, 0.0, 1.0], (len(o), 1))
    ha, hb = a.trace(o, d), b.trace(o, d)
    assert ha.hit.sum() >= n  # (some boxes overlap: a ray may meet a nearer one)
    np.testing.assert_array_equal(ha.instance, hb.instance)
    np.testing.assert_array_equal(ha.distance, hb.distance)
    for lo, hi in sa["reach"]:
        assert (lo >= a._box_lo).all() and (hi <= a._box_hi).all()
