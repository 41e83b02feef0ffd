"""Pinhole projection and the sparse LiDAR depth image (a Z-buffer).

Frame: points are in the camera frame (x right, y down, z forward, metres),
``K`` is the ``(3, 3)`` pinhole intrinsic matrix in pixels. A point ``p``
lands on pixel ``(floor(u), floor(v))`` with ``(u, v, 1) ~ K p``; ``u`` is the
column and ``v`` the row, pixel centres at half-integers.

The depth image is built on device with a scatter-min: every pixel keeps the
nearest point that lands on it (the Z-buffer of LCCNet's paper; the public
code let the last write win instead). Gradients reach the depth value of the
winning point, so a pose that moves ``z`` receives a gradient.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

Array = jnp.ndarray

_MIN_Z = 1e-6  # metres; points at or behind this depth are dropped.


def project_points(points_cam: Array, K: Array) -> tuple[Array, Array]:
    """Projects camera-frame points to continuous pixel coordinates.

    Args:
      points_cam: ``(..., N, 3)`` points in the camera frame, metres.
      K: ``(..., 3, 3)`` intrinsics, broadcast against the points' batch axes.

    Returns:
      ``uv``: ``(..., N, 2)`` pixel coordinates ``(u, v)`` (column, row);
      meaningless where ``z <= 0``.
      ``z``: ``(..., N)`` depth along the optical axis, metres.
    """
    # Written out per coefficient: XLA's CPU dot for (N, 3) x (3, 3) is several
    # times slower than these fused elementwise ops (benchmarks/bench_depth.py).
    x, y, z = points_cam[..., 0], points_cam[..., 1], points_cam[..., 2]
    k = lambda i, j: K[..., i, j, None]  # noqa: E731
    pz = k(2, 0) * x + k(2, 1) * y + k(2, 2) * z
    inv_z = 1.0 / jnp.where(pz > _MIN_Z, pz, 1.0)
    u = (k(0, 0) * x + k(0, 1) * y + k(0, 2) * z) * inv_z
    v = (k(1, 0) * x + k(1, 1) * y + k(1, 2) * z) * inv_z
    return jnp.stack([u, v], axis=-1), z


def in_image(uv: Array, z: Array, image_hw) -> Array:
    """The visibility rule: in front of the camera and inside the image.

    A point counts when ``z > 1e-6`` m and its pixel ``(floor(u), floor(v))``
    lies in the image, i.e. ``0 <= u < W`` and ``0 <= v < H``. This is the rule
    :func:`depth_image` drops points by.

    Args:
      uv: ``(..., N, 2)`` pixel coordinates from :func:`project_points`.
      z: ``(..., N)`` depths, metres.
      image_hw: ``(H, W)`` ints, or a ``(..., 2)`` array broadcast against the
        points' batch axes (traced values allowed).

    Returns:
      ``(..., N)`` bool.
    """
    hw = jnp.asarray(image_hw)
    h, w = hw[..., 0, None], hw[..., 1, None]
    u, v = uv[..., 0], uv[..., 1]
    return (z > _MIN_Z) & (u >= 0) & (u < w) & (v >= 0) & (v < h)


def _depth_image_single(points_cam, K, valid, image_hw):
    H, W = image_hw
    uv, z = project_points(points_cam, K)
    keep = valid & in_image(uv, z, (H, W))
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
      with ``z <= 0`` or whose pixel ``(floor(u), floor(v))`` falls outside
      the image are dropped.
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
