"""Host-side numpy for a user's camera and extrinsic: the one check of ``K`` and ``T``, and ``T`` applied to points.

The checks raise :class:`lccnet_jax.errors.DataError` naming the argument
(and where it came from, e.g. a calibration file) and return float64
copies. :func:`transform_points_np` is the one host rigid transform of a
numpy cloud (the on-device one is :func:`lccnet_jax.geometry.transform_points`).
"""

from __future__ import annotations

import numpy as np

from lccnet_jax.errors import DataError


def _prefix(where: str | None) -> str:
    return f"{where}: " if where else ""


def check_intrinsics(K, where: str | None = None, *, name: str = "K") -> np.ndarray:
    """``K`` as a ``(3, 3)`` float64 pinhole matrix: finite, positive focal lengths, last row ``[0, 0, 1]``.

    Args:
      K: the matrix (anything ``np.asarray`` takes).
      where: what it came from, for the message (e.g. ``"calibration file rig.json"``); None: nothing.
      name: the argument's name in the message.

    Raises:
      DataError: another shape or a matrix that is not a pinhole camera's.
    """
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise DataError(f"{_prefix(where)}{name} must be a 3x3 matrix, got shape {K.shape}")
    if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]):
        raise DataError(f"{_prefix(where)}{name} must be finite with positive focal lengths and last row [0, 0, 1], "
                        f"got {K.tolist()}")
    return K


def check_extrinsic(T, where: str | None = None, *, name: str = "T_cam_lidar") -> np.ndarray:
    """``T`` as a ``(4, 4)`` float64 rigid transform ``[[R, t], [0, 0, 0, 1]]`` (a 3x4 gets its last row).

    ``R`` must be a rotation: ``R R^T = I`` to ``1e-4`` and ``det R > 0``.

    Args:
      T: the matrix (anything ``np.asarray`` takes).
      where: what it came from, for the message; None: nothing.
      name: the argument's name in the message.

    Raises:
      DataError: another shape, non-finite entries, or a transform that is not rigid.
    """
    T = np.asarray(T, dtype=np.float64)
    if T.shape == (3, 4):
        T = np.vstack([T, [0.0, 0.0, 0.0, 1.0]])
    if T.shape != (4, 4):
        raise DataError(f"{_prefix(where)}{name} must be 4x4 (or 3x4), got shape {T.shape}")
    R = T[:3, :3]
    if not np.isfinite(T).all():
        raise DataError(f"{_prefix(where)}{name} is not a rigid transform: it has non-finite entries")
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0 or not np.allclose(T[3], [0, 0, 0, 1]):
        raise DataError(
            f"{_prefix(where)}{name} is not a rigid transform ([[R, t], [0, 0, 0, 1]], R a rotation): "
            f"|R R^T - I| = {np.abs(R @ R.T - np.eye(3)).max():.2e}, det R = {np.linalg.det(R):.4f}, "
            f"last row {T[3].tolist()}"
        )
    return T


def transform_points_np(T, points, *, inverse: bool = False) -> np.ndarray:
    """``T @ p`` (or ``inv(T) @ p``) for a numpy cloud, in float64.

    Column-wise sums instead of a ``(N, 3) @ (3, 3)`` product, which numpy
    runs several times slower for tall matrices.

    Args:
      T: ``(4, 4)`` rigid transform (only ``R = T[:3, :3]`` and ``t = T[:3, 3]`` are read).
      points: ``(N, >= 3)`` points; columns past the third are ignored.
      inverse: apply ``inv(T)``: ``R^T (p - t)``.

    Returns:
      ``(N, 3)`` float64.
    """
    T = np.asarray(T, dtype=np.float64)
    x = np.asarray(points, dtype=np.float64)[:, :3]
    R, t = T[:3, :3], T[:3, 3]
    if inverse:
        x = x - t
        return x[:, 0:1] * R[0] + x[:, 1:2] * R[1] + x[:, 2:3] * R[2]
    return x[:, 0:1] * R[:, 0] + x[:, 1:2] * R[:, 1] + x[:, 2:3] * R[:, 2] + t
