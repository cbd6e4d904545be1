"""The camera: primary rays, frustum planes and projection against their formulas (written out here),
for a camera in a tilted frame ~1e7 units from the origin at coordinates float32 cannot hold.

The convention (``runtime/camera.py``): pixel (row j, column i), sample offset (ox, oy) in [0, 1)^2,
``x = (2 (i + ox) / W - 1) aspect t``, ``y = (1 - 2 (j + oy) / H) t`` with ``aspect = W / H`` and ``t =
tan(fov_y / 2)`` (orthographic: ``t = half_height``); perspective rays start at the position along
``normalize(f + x r + y u)``, orthographic ones at ``position + x r + y u`` along ``f``; ``r = f x u``.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from instlod.runtime.camera import Camera
from instlod.runtime.lod import frustum_visible

#: Not representable in float32 (spacing 1 there): a float32 round trip moves these by up to 0.5.
POSITION = np.array([1e7 + 0.37, -1e7 - 0.61, 1234.29])
LOOK = np.array([3.0, 4.0, -1.5])  # a tilted view direction
W, HGT = 7, 5


def frame(look=LOOK, up=(0.0, 0.0, 1.0)):
    """(f, u, r) of a look_at camera, from the definition (Gram-Schmidt, r = f x u)."""
    f = np.asarray(look, float) / np.linalg.norm(look)
    u = np.asarray(up, float) - f * (np.asarray(up, float) @ f)
    u /= np.linalg.norm(u)
    return f, u, np.cross(f, u)


def camera(**kw):
    kw.setdefault("width", W)
    kw.setdefault("height", HGT)
    return Camera.look_at(POSITION, POSITION + LOOK, **kw)


def screen_xy(i, j, ox, oy, w, h, t):
    aspect = w / h
    return (2.0 * (i + ox) / w - 1.0) * aspect * t, (1.0 - 2.0 * (j + oy) / h) * t


def test_the_frame_is_look_at_with_right_equal_forward_cross_up():
    cam = camera()
    f, u, r = frame()
    np.testing.assert_allclose(cam.forward, f, atol=1e-15)
    np.testing.assert_allclose(cam.up, u, atol=1e-15)
    np.testing.assert_allclose(cam.right, r, atol=1e-15)
    assert np.array_equal(cam.position, POSITION)  # float64, as given
    # Looking along +Y with +Z up, right is +X (a right-handed frame, image x to the right).
    c = Camera.look_at([0, 0, 0], [0, 5, 0])
    np.testing.assert_allclose(c.right, [1, 0, 0], atol=1e-15)


@pytest.mark.parametrize("fov", [1.0, 60.0, 120.0, 170.0])
def test_perspective_pixel_centre_rays_follow_the_formula(fov):
    cam = camera(fov_y_deg=fov)
    f, u, r = frame()
    t = math.tan(math.radians(fov) / 2.0)
    o, d = cam.rays()
    assert o.shape == d.shape == (W * HGT, 3) and o.dtype == d.dtype == np.float64
    assert (o == POSITION).all()
    j, i = np.divmod(np.arange(W * HGT), W)  # row-major
    x, y = screen_xy(i, j, 0.5, 0.5, W, HGT, t)
    v = f + x[:, None] * r + y[:, None] * u
    np.testing.assert_allclose(d, v / np.linalg.norm(v, axis=1, keepdims=True), atol=1e-13)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-15)
    # The centre pixel of an odd-sized image looks straight ahead.
    np.testing.assert_allclose(d[(HGT // 2) * W + W // 2], f, atol=1e-15)


def test_sample_offsets_and_pixel_subsets_are_pixel_major():
    cam = camera(fov_y_deg=50.0)
    f, u, r = frame()
    t = math.tan(math.radians(25.0))
    offsets = np.array([[0.0, 0.0], [0.25, 0.75], [0.999, 0.5]])
    pixels = np.array([0, 6, 17, 34])
    o, d = cam.rays(offsets, pixels)
    assert d.shape == (len(pixels) * len(offsets), 3)
    for p_i, p in enumerate(pixels):
        j, i = divmod(int(p), W)
        for s_i, (ox, oy) in enumerate(offsets):
            x, y = screen_xy(i, j, ox, oy, W, HGT, t)
            v = f + x * r + y * u
            np.testing.assert_allclose(d[p_i * len(offsets) + s_i], v / np.linalg.norm(v), atol=1e-13)
    # Offset (0, 0) of pixel 0 is the image's top-left corner.
    corner = f - (W / HGT) * t * r + t * u
    np.testing.assert_allclose(d[0], corner / np.linalg.norm(corner), atol=1e-13)
    # Per-pixel offsets (P, S, 2): pixel k uses its own set.
    per = np.stack([offsets + 0.0, offsets[::-1], offsets * 0.5, offsets[[1, 1, 1]]])
    _, d2 = cam.rays(per, pixels)
    for p_i, p in enumerate(pixels):
        j, i = divmod(int(p), W)
        for s_i, (ox, oy) in enumerate(per[p_i]):
            x, y = screen_xy(i, j, ox, oy, W, HGT, t)
            v = f + x * r + y * u
            np.testing.assert_allclose(d2[p_i * 3 + s_i], v / np.linalg.norm(v), atol=1e-13)


def test_orthographic_rays_start_on_the_image_plane_in_float64_far_from_the_origin():
    cam = camera(projection="orthographic", half_height=2.5)
    f, u, r = frame()
    o, d = cam.rays(np.array([[0.5, 0.5], [0.1, 0.9]]))
    j, i = np.divmod(np.repeat(np.arange(W * HGT), 2), W)
    ox = np.tile([0.5, 0.1], W * HGT)
    oy = np.tile([0.5, 0.9], W * HGT)
    x, y = screen_xy(i, j, ox, oy, W, HGT, 2.5)
    want = POSITION + x[:, None] * r + y[:, None] * u
    # float64 at 1e7 resolves ~2e-9; a float32 step anywhere would be off by up to 0.5.
    np.testing.assert_allclose(o, want, rtol=0, atol=1e-8)
    assert np.abs(o - want).max() < 1e-8
    np.testing.assert_allclose(d, np.broadcast_to(f, d.shape), atol=1e-15)
    # The image spans 2 half_height vertically and 2 half_height aspect horizontally.
    o_c, _ = cam.rays(np.array([[0.0, 0.0]]), np.array([0]))
    np.testing.assert_allclose(o_c[0] - POSITION, -(W / HGT) * 2.5 * r + 2.5 * u, atol=1e-8)


@pytest.mark.parametrize("projection", ["perspective", "orthographic"])
def test_project_inverts_rays_and_matches_the_formula(projection):
    cam = camera(fov_y_deg=70.0, projection=projection, half_height=3.0)
    f, u, r = frame()
    rng = np.random.default_rng(3)
    pixels = rng.integers(0, W * HGT, 40)
    off = rng.random((40, 1, 2))
    o, d = cam.rays(off, pixels)
    s = rng.uniform(0.5, 300.0, 40)
    col, row, depth = cam.project(o + s[:, None] * d)
    j, i = np.divmod(pixels, W)
    np.testing.assert_allclose(col, i + off[:, 0, 0], atol=1e-6)
    np.testing.assert_allclose(row, j + off[:, 0, 1], atol=1e-6)
    np.testing.assert_allclose(depth, (o - POSITION + s[:, None] * d) @ f, rtol=1e-9, atol=1e-7)
    # A point straight ahead projects to the image centre, at its distance.
    c, rr, z = cam.project((POSITION + 10.0 * f)[None])
    np.testing.assert_allclose([c[0], rr[0], z[0]], [W / 2, HGT / 2, 10.0], atol=1e-7)
    # The formula, for a point off-axis: col = (X / (Z t) / aspect + 1) W / 2 (perspective).
    q = POSITION + 20.0 * f + 3.0 * r - 1.0 * u
    c, rr, z = cam.project(q[None])
    t = math.tan(math.radians(35.0)) if projection == "perspective" else 3.0
    zz = 20.0 if projection == "perspective" else 1.0
    np.testing.assert_allclose(c[0], (3.0 / (zz * t) / (W / HGT) + 1.0) * W / 2, rtol=1e-9)
    np.testing.assert_allclose(rr[0], (1.0 + 1.0 / (zz * t)) * HGT / 2, rtol=1e-9)


def plane_values_from_the_formula(cam, x):
    """Signed distances of camera-relative points ``x`` (N, 3) to the left, right, bottom, top and near
    planes, from their definition: with ``x = a r + b u + c f``, inside is ``|a| <= c t aspect``,
    ``|b| <= c t``, ``c >= 0`` (orthographic: ``|a| <= hh aspect``, ``|b| <= hh``)."""
    f, u, r = cam.forward, cam.up, cam.right
    a, b, c = x @ r, x @ u, x @ f
    if cam.orthographic:
        hh, hw = cam.half_height, cam.half_height * cam.aspect
        return np.stack([a + hw, hw - a, b + hh, hh - b, c], axis=1)
    t = math.tan(math.radians(cam.fov_y_deg) / 2.0)
    tw = t * cam.aspect
    return np.stack([(a + c * tw) / math.hypot(1, tw), (c * tw - a) / math.hypot(1, tw),
                     (b + c * t) / math.hypot(1, t), (c * t - b) / math.hypot(1, t), c], axis=1)


@pytest.mark.parametrize("projection, fov", [("perspective", 40.0), ("perspective", 150.0), ("orthographic", 60.0)])
def test_frustum_planes_are_the_image_edges(projection, fov):
    cam = camera(width=16, height=9, fov_y_deg=fov, projection=projection, half_height=2.0)
    planes = cam.frustum_planes()
    assert planes.shape == (5, 4)
    np.testing.assert_allclose(np.linalg.norm(planes[:, :3], axis=1), 1.0, atol=1e-15)
    rng = np.random.default_rng(5)
    x = rng.normal(size=(500, 3)) * 10.0
    np.testing.assert_allclose(x @ planes[:, :3].T + planes[:, 3], plane_values_from_the_formula(cam, x),
                               atol=1e-9)
    # Points along rays through the image are inside; just beyond each edge, outside that plane only.
    o, d = cam.rays(rng.random((1, 2)) * 0.98 + 0.01)
    inside = o - cam.position + 7.0 * d
    assert (inside @ planes[:, :3].T + planes[:, 3] >= -1e-9).all()
    w, h = cam.width, cam.height
    for name, px, off, plane in (("left", 4 * w, (-0.01, 0.5), 0), ("right", 5 * w - 1, (1.01, 0.5), 1),
                                 ("bottom", (h - 1) * w + 3, (0.5, 1.01), 2), ("top", 3, (0.5, -0.01), 3)):
        o, d = cam.rays(np.array([off]), np.array([px]))
        p = o[0] - cam.position + 7.0 * d[0]
        v = planes[:, :3] @ p + planes[:, 3]
        assert v[plane] < 0 and (np.delete(v, plane) > 0).all(), name


def test_frustum_culling_keeps_a_sphere_until_it_is_entirely_outside_a_plane():
    cam = camera(width=16, height=9, fov_y_deg=40.0)
    planes = cam.frustum_planes()
    f, u, r = cam.forward, cam.up, cam.right
    t = math.tan(math.radians(20.0))
    tw = t * 16 / 9
    # A point on the left edge at depth 50, then moved outward along the left plane's normal.
    edge = 50.0 * f - 50.0 * tw * r
    n_left = planes[0, :3]
    radius = 2.0
    for dist, visible in ((0.0, True), (0.99 * radius, True), (1.01 * radius, False), (-5.0, True)):
        c = edge - dist * n_left
        assert frustum_visible(c[None], np.array([radius]), planes).tolist() == [visible], dist
    # Behind the eye: culled unless it reaches the eye's plane.
    assert frustum_visible(np.array([-3.0 * f]), np.array([2.9]), planes).tolist() == [False]
    assert frustum_visible(np.array([-3.0 * f]), np.array([3.1]), planes).tolist() == [True]


def test_view_params_and_key_carry_the_lens_and_resolution():
    cam = camera(width=320, height=96, fov_y_deg=40.0)
    vp = cam.view_params()
    assert (vp.height_px, vp.fov_y_deg, vp.orthographic) == (96, 40.0, False)
    assert np.array_equal(vp.position, POSITION)
    # World units per pixel at distance d: d / k with k = H / (2 tan(fov / 2)).
    k = 96 / (2.0 * math.tan(math.radians(20.0)))
    np.testing.assert_allclose(vp.units_per_px(np.array([1.0, 250.0])), [1.0 / k, 250.0 / k], rtol=1e-14)
    ortho = camera(width=320, height=96, projection="orthographic", half_height=6.0).view_params()
    assert ortho.orthographic and ortho.half_height == 6.0
    np.testing.assert_allclose(ortho.units_per_px(np.array([1.0, 1e6])), [12.0 / 96, 12.0 / 96], rtol=1e-15)
    keys = {camera(width=w, height=h, fov_y_deg=fv).key() for w, h, fv in
            ((320, 96, 40.0), (321, 96, 40.0), (320, 97, 40.0), (320, 96, 41.0))}
    assert len(keys) == 4
    assert camera(projection="orthographic", half_height=1.0).key() != camera(projection="orthographic",
                                                                            half_height=2.0).key()
