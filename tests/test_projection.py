"""depth_image against a numpy ``np.minimum.at`` Z-buffer and cv2.projectPoints.

Pixel assignment is exact except for points whose float32 and float64
projections straddle a pixel border; the references exclude points within
1e-3 px of a border (they are marked invalid for both implementations).
"""

from __future__ import annotations

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from lccnet_jax import geometry as g

K = np.array([[120.0, 0.0, 63.3], [0.0, 118.0, 30.7], [0.0, 0.0, 1.0]])
HW = (60, 128)


def _cloud(n, seed):
    rng = np.random.default_rng(seed)
    pts = np.stack(
        [rng.uniform(-40, 40, n), rng.uniform(-10, 10, n), rng.uniform(-5, 60, n)], axis=-1
    )
    # Many collisions on purpose: quantise x/y so several points share a pixel.
    pts[: n // 2, :2] = np.round(pts[: n // 2, :2] * 2) / 2
    return pts


def _numpy_zbuffer(pts, K, hw, valid):
    H, W = hw
    z = pts[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = (K[0, 0] * pts[:, 0] + K[0, 1] * pts[:, 1]) / z + K[0, 2]
        v = (K[1, 1] * pts[:, 1]) / z + K[1, 2]
    ok = valid & (z > 0) & np.isfinite(u) & np.isfinite(v)
    ok &= (u >= 0) & (u < W) & (v >= 0) & (v < H)
    ui, vi = np.floor(u[ok]).astype(int), np.floor(v[ok]).astype(int)
    buf = np.full(H * W, np.inf)
    np.minimum.at(buf, vi * W + ui, z[ok])
    buf[np.isinf(buf)] = 0.0
    return buf.reshape(H, W)


def _border_safe(pts, K):
    z = pts[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = (K[0, 0] * pts[:, 0] + K[0, 1] * pts[:, 1]) / z + K[0, 2]
        v = (K[1, 1] * pts[:, 1]) / z + K[1, 2]
    frac_ok = lambda x: np.abs(x - np.round(x)) > 1e-3  # noqa: E731
    return (z > 1e-3) & frac_ok(u) & frac_ok(v) | (z <= 0)


def test_depth_image_matches_numpy_zbuffer():
    pts = _cloud(5000, 0)
    valid = _border_safe(pts, K)
    valid[::7] = False  # padding points must be ignored
    got = np.asarray(g.depth_image(jnp.asarray(pts, jnp.float32), jnp.asarray(K, jnp.float32), image_hw=HW, valid=valid))
    ref = _numpy_zbuffer(pts, K, HW, valid)
    assert got.dtype == np.float32 and got.shape == HW
    assert (ref > 0).sum() > 300, "test cloud should fill many pixels"
    np.testing.assert_array_equal(got > 0, ref > 0)
    np.testing.assert_allclose(got, ref, rtol=1e-6)


def test_depth_image_nearest_point_wins_and_drops_behind_and_outside():
    K1 = np.array([[10.0, 0, 5.0], [0, 10.0, 5.0], [0, 0, 1.0]], np.float32)
    pts = np.array(
        [
            [0.0, 0.0, 9.0],   # pixel (5, 5), far
            [0.0, 0.0, 4.0],   # same pixel, near: wins
            [0.0, 0.0, 6.0],   # same pixel, middle
            [0.0, 0.0, -4.0],  # behind the camera
            [10.0, 0.0, 1.0],  # u = 105: outside
            [-0.6, -0.6, 1.0], # u = v = -1: outside
            [0.45, 0.0, 1.0],  # u = 9.5 -> column 9 (last)
        ],
        np.float32,
    )
    d = np.asarray(g.depth_image(pts, K1, image_hw=(10, 10)))
    assert d[5, 5] == 4.0
    assert d[5, 9] == 1.0
    assert np.count_nonzero(d) == 2


def test_depth_image_pixels_match_cv2_projectpoints():
    rng = np.random.default_rng(3)
    pts = np.stack([rng.uniform(-20, 20, 3000), rng.uniform(-5, 5, 3000), rng.uniform(2, 50, 3000)], -1)
    uv_cv, _ = cv2.projectPoints(pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, None)
    uv_cv = uv_cv.reshape(-1, 2)
    uv, z = g.project_points(jnp.asarray(pts, jnp.float32), jnp.asarray(K, jnp.float32))
    np.testing.assert_allclose(np.asarray(uv), uv_cv, atol=2e-3)
    np.testing.assert_allclose(np.asarray(z), pts[:, 2], rtol=1e-6)
    # The depth image puts each winning depth at cv2's floored pixel.
    inside = (uv_cv[:, 0] >= 0) & (uv_cv[:, 0] < HW[1]) & (uv_cv[:, 1] >= 0) & (uv_cv[:, 1] < HW[0])
    valid = _border_safe(pts, K)
    d = np.asarray(g.depth_image(jnp.asarray(pts, jnp.float32), jnp.asarray(K, jnp.float32), image_hw=HW, valid=valid))
    cols = np.floor(uv_cv[inside & valid, 0]).astype(int)
    rows = np.floor(uv_cv[inside & valid, 1]).astype(int)
    assert np.all(d[rows, cols] > 0)
    assert np.all(d[rows, cols] <= pts[inside & valid, 2] + 1e-5)


def test_depth_image_batched_and_broadcast_intrinsics():
    clouds = np.stack([_cloud(800, s) for s in range(3)])
    valid = np.stack([_border_safe(c, K) for c in clouds])
    got = np.asarray(g.depth_image(clouds.astype(np.float32), K.astype(np.float32), image_hw=HW, valid=valid))
    assert got.shape == (3,) + HW
    for b in range(3):
        np.testing.assert_allclose(got[b], _numpy_zbuffer(clouds[b], K, HW, valid[b]), rtol=1e-6)
    jitted = jax.jit(lambda p, m: g.depth_image(p, jnp.asarray(K, jnp.float32), image_hw=HW, valid=m))
    np.testing.assert_array_equal(np.asarray(jitted(clouds.astype(np.float32), valid)), got)


def test_depth_image_gradient_reaches_winning_depth():
    pts = jnp.asarray([[0.13, 0.13, 4.0], [0.13, 0.13, 8.0], [0.53, 0.27, 5.0]], jnp.float32)
    K1 = jnp.asarray([[10.0, 0, 5.0], [0, 10.0, 5.0], [0, 0, 1.0]], jnp.float32)
    weights = jnp.arange(100, dtype=jnp.float32).reshape(10, 10)
    f = lambda z: jnp.sum(weights * g.depth_image(pts.at[:, 2].set(z), K1, image_hw=(10, 10)))  # noqa: E731
    grad = np.asarray(jax.grad(f)(pts[:, 2]))
    # Changing z also moves (u, v) but the pixel index is piecewise constant, so
    # d/dz = weight of the pixel the point wins, 0 for the occluded point.
    u2 = int(np.floor(10 * 0.53 / 5.0 + 5)), int(np.floor(10 * 0.27 / 5.0 + 5))
    np.testing.assert_allclose(grad, [weights[5, 5], 0.0, weights[u2[1], u2[0]]])
    with jax.enable_x64(True):  # finite differences need float64 here
        pts64, K64 = jnp.asarray(pts, jnp.float64), jnp.asarray(K1, jnp.float64)
        w64 = jnp.asarray(weights, jnp.float64)
        f64 = lambda z: jnp.sum(w64 * g.depth_image(pts64.at[:, 2].set(z), K64, image_hw=(10, 10)))  # noqa: E731
        check_grads(f64, (pts64[:, 2] + 0.01,), order=1, modes=["rev"], eps=1e-4, atol=1e-3, rtol=1e-3)
    # A pose that moves z gets a finite, non-zero gradient.
    def pose_loss(tz):
        T = jnp.eye(4).at[2, 3].set(tz)
        return jnp.sum(g.depth_image(g.transform_points(T, pts), K1, image_hw=(10, 10)))
    gz = jax.grad(pose_loss)(0.0)
    assert np.isfinite(gz) and gz == pytest.approx(2.0)


def test_depth_image_rejects_bad_shapes():
    with pytest.raises(ValueError, match="points_cam"):
        g.depth_image(jnp.zeros((10, 4)), jnp.eye(3), image_hw=(4, 4))
    with pytest.raises(ValueError, match="K must"):
        g.depth_image(jnp.zeros((10, 3)), jnp.eye(4), image_hw=(4, 4))
    with pytest.raises(ValueError, match="valid"):
        g.depth_image(jnp.zeros((10, 3)), jnp.eye(3), image_hw=(4, 4), valid=jnp.ones(9, bool))
    with pytest.raises(ValueError, match="image_hw"):
        g.depth_image(jnp.zeros((10, 3)), jnp.eye(3), image_hw=(0, 4))


def _loop_visible(pts, K, hw):
    """The visibility rule spelled out per point: z beyond 1e-6 m, floored pixel inside (math.floor, float64)."""
    import math

    H, W = hw
    out = []
    for x, y, z in pts:
        if not (np.isfinite([x, y, z]).all() and z > 1e-6):
            out.append(False)
            continue
        u = math.floor((K[0, 0] * x + K[0, 1] * y + K[0, 2] * z) / z)
        v = math.floor((K[1, 1] * y + K[1, 2] * z) / z)
        out.append(0 <= u < W and 0 <= v < H)
    return np.array(out)


def test_visible_mask_matches_a_per_point_loop_in_numpy_and_jax():
    """numpy float64 in -> numpy out, exact vs the loop; jax float32 (jit, batched sizes) exact off pixel borders."""
    pts = _cloud(4000, 5)
    pts[:6] = [[0, 0, 1e-7], [0, 0, 2e-6], [0, 0, 0.0], [np.nan, 0, 5], [0, np.inf, 5], [0, 0, np.inf]]
    expected = _loop_visible(pts, K, HW)
    assert expected.sum() > 300 and (~expected).sum() > 300
    assert expected[1] and not expected[0] and not expected[2:6].any()  # near plane, non-finite
    uv, z = g.project_points(pts, K)
    got = g.visible_mask(uv, z, image_hw=HW)
    assert isinstance(got, np.ndarray) and uv.dtype == np.float64
    np.testing.assert_array_equal(got, expected)
    # Device path: per-image sizes (B, 2) broadcast; the second image is cropped to 40x100.
    with np.errstate(invalid="ignore"):
        safe = _border_safe(pts, K) & np.isfinite(pts).all(axis=1)
    sizes = np.array([HW, (40, 100)], np.int32)
    fn = jax.jit(lambda p, k, hw: g.visible_mask(*g.project_points(p, k), image_hw=hw))
    got = np.asarray(fn(jnp.asarray(np.stack([pts, pts]), jnp.float32), jnp.asarray(K, jnp.float32), sizes))
    for b, hw in enumerate(sizes):
        np.testing.assert_array_equal(got[b][safe], _loop_visible(pts, K, tuple(hw))[safe])
