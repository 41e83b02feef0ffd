"""Pinhole projection and the sparse LiDAR depth image (a Z-buffer).

Frame: points are in the camera frame (x right, y down, z forward, metres),
``K`` is the ``(3, 3)`` pinhole intrinsic matrix in pixels. A point ``p``
lands on pixel ``(floor(u), floor(v))`` with ``(u, v, 1) ~ K p``; ``u`` is the
column and ``v`` the row, pixel centres at half-integers.

The depth image is built on device with a scatter-min: every pixel keeps the
nearest point that lands on it (the Z-buffer of LCCNet's paper; the public
code let the last write win instead). Gradients reach the depth value of the
winning point, so a pose that moves ``z`` receives a gradient.

The visibility rule lives here and only here (:func:`visible_mask`): a point
is seen when it lies beyond the near plane (``z > NEAR_PLANE_M``) and its pixel
``(floor(u), floor(v))`` is inside the image. :func:`project_points` and
:func:`visible_mask` take numpy or jax arrays and return the same kind (numpy
inputs stay numpy, float64 stays float64), so host-side code (overlays, the
calibration CLI, the edge-alignment score) and the jitted depth image share
one rule.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

Array = jnp.ndarray

NEAR_PLANE_M = 1e-6  # metres; points at or nearer than this depth are not seen.


def _namespace(*arrays):
    """numpy when every input is a numpy array (host code), jax.numpy otherwise (traced / device)."""
    return np if all(isinstance(a, np.ndarray) for a in arrays) else jnp


def project_points(points_cam: Array, K: Array) -> tuple[Array, Array]:
    """Projects camera-frame points to continuous pixel coordinates.

    Args:
      points_cam: ``(..., N, 3)`` points in the camera frame, metres.
      K: ``(..., 3, 3)`` intrinsics, broadcast against the points' batch axes.

    Returns:
      ``uv``: ``(..., N, 2)`` pixel coordinates ``(u, v)`` (column, row);
      meaningless where ``z <= NEAR_PLANE_M``.
      ``z``: ``(..., N)`` depth along the optical axis, metres.
      numpy arrays (input dtype) when both inputs are numpy arrays, jax
      arrays otherwise.
    """
    xp = _namespace(points_cam, K)
    # Written out per coefficient: XLA's CPU dot for (N, 3) x (3, 3) is several
    # times slower than these fused elementwise ops (benchmarks/bench_depth.py).
    x, y, z = points_cam[..., 0], points_cam[..., 1], points_cam[..., 2]
    k = lambda i, j: K[..., i, j, None]  # noqa: E731
    with np.errstate(invalid="ignore", over="ignore"):  # numpy only: non-finite points give NaN
        pz = k(2, 0) * x + k(2, 1) * y + k(2, 2) * z
        inv_z = 1.0 / xp.where(pz > NEAR_PLANE_M, pz, 1.0)
        u = (k(0, 0) * x + k(0, 1) * y + k(0, 2) * z) * inv_z
        v = (k(1, 0) * x + k(1, 1) * y + k(1, 2) * z) * inv_z
    return xp.stack([u, v], axis=-1), z


def visible_mask(uv: Array, z: Array, *, image_hw) -> Array:
    """The visibility rule: beyond the near plane and on a pixel of the image.

    A point is visible when ``z > NEAR_PLANE_M`` and its pixel ``(floor(u),
    floor(v))`` lies in ``[0, W) x [0, H)``; non-finite coordinates are not
    visible. Comparisons only, so numpy inputs give a numpy mask.

    Args:
      uv: ``(..., N, 2)`` continuous pixel coordinates from
        :func:`project_points`.
      z: ``(..., N)`` depths, metres.
      image_hw: ``(height, width)`` in pixels, or a ``(..., 2)`` array of
        per-image sizes broadcast against the leading axes.

    Returns:
      ``(..., N)`` bool.
    """
    if isinstance(image_hw, (tuple, list)):
        H, W = image_hw
    else:
        H, W = image_hw[..., 0:1], image_hw[..., 1:2]
    u, v = uv[..., 0], uv[..., 1]
    # floor(u) >= 0 <=> u >= 0 and floor(u) < W <=> u < W for an integer W.
    return (z > NEAR_PLANE_M) & (u >= 0) & (u < W) & (v >= 0) & (v < H)


def _depth_image_single(points_cam, K, valid, image_hw):
    H, W = image_hw
    uv, z = project_points(points_cam, K)
    keep = valid & visible_mask(uv, z, image_hw=(H, W))
    # Clamp before the integer cast so that far-off points cannot overflow.
    uv = jnp.clip(jnp.floor(uv), -1.0, float(max(H, W)) + 1.0)
    u = uv[..., 0].astype(jnp.int32)
    v = uv[..., 1].astype(jnp.int32)
    flat = jnp.where(keep, v * W + u, H * W)  # out of range: dropped by the scatter
    dtype = jnp.promote_types(points_cam.dtype, jnp.float32)
    z_keep = jnp.where(keep, z, jnp.inf).astype(dtype)
    buf = jnp.full((H * W,), jnp.inf, dtype=dtype)
    depth = buf.at[flat].min(z_keep, mode="drop").reshape(H, W)
    return jnp.where(jnp.isinf(depth), 0.0, depth)


def depth_image(
    points_cam: Array,
    K: Array,
    *,
    image_hw: tuple[int, int],
    valid: Array | None = None,
) -> Array:
    """Sparse depth image of a point cloud with a Z-buffer (nearest point wins).

    Args:
      points_cam: ``(..., N, 3)`` points in the camera frame, metres.
      K: ``(..., 3, 3)`` intrinsics in pixels; leading axes broadcast against
        the points' leading axes.
      image_hw: static ``(height, width)`` of the output in pixels.
      valid: optional ``(..., N)`` bool mask; ``False`` marks padding points,
        which are ignored.

    Returns:
      ``(..., H, W)`` depth in metres (float32; float64 for float64 points); 0 where no point lands. Points
      that are not visible (:func:`visible_mask`) are dropped.
    """
    points_cam = jnp.asarray(points_cam)
    if not jnp.issubdtype(points_cam.dtype, jnp.floating):
        points_cam = points_cam.astype(jnp.float32)
    K = jnp.asarray(K, dtype=points_cam.dtype)
    if points_cam.ndim < 2 or points_cam.shape[-1] != 3:
        raise ValueError(f"points_cam must have shape (..., N, 3), got {points_cam.shape}")
    if K.shape[-2:] != (3, 3):
        raise ValueError(f"K must have shape (..., 3, 3), got {K.shape}")
    if len(image_hw) != 2 or min(image_hw) <= 0:
        raise ValueError(f"image_hw must be a positive (height, width), got {image_hw}")
    image_hw = (int(image_hw[0]), int(image_hw[1]))
    batch = jnp.broadcast_shapes(points_cam.shape[:-2], K.shape[:-2])
    n = points_cam.shape[-2]
    if valid is None:
        valid = jnp.ones(batch + (n,), dtype=bool)
    else:
        valid = jnp.asarray(valid, dtype=bool)
        if valid.shape[-1] != n:
            raise ValueError(f"valid must have shape (..., {n}), got {valid.shape}")
        batch = jnp.broadcast_shapes(batch, valid.shape[:-1])
    points_cam = jnp.broadcast_to(points_cam, batch + (n, 3)).reshape((-1, n, 3))
    K = jnp.broadcast_to(K, batch + (3, 3)).reshape((-1, 3, 3))
    valid = jnp.broadcast_to(valid, batch + (n,)).reshape((-1, n))
    fn = jax.vmap(lambda p, k, m: _depth_image_single(p, k, m, image_hw))
    return fn(points_cam, K, valid).reshape(batch + image_hw)
