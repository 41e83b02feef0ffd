"""Rigid transforms as ``(..., 4, 4)`` homogeneous matrices.

Naming follows the frames: ``T_a_b`` maps points expressed in frame ``b`` into
frame ``a``, so ``T_a_c = T_a_b @ T_b_c``. Translations are metres, angles
radians. Points are ``(..., N, 3)``. All functions are pure ``jnp`` and
broadcast over leading batch axes.
"""

from __future__ import annotations

import jax.numpy as jnp

from lccnet_jax.geometry.quaternion import matrix_to_quat, quat_to_matrix

Array = jnp.ndarray


def se3_from_rt(R: Array, t: Array) -> Array:
    """Builds ``[[R, t], [0, 1]]`` from ``(..., 3, 3)`` and ``(..., 3)``."""
    R, t = jnp.broadcast_arrays(R, t[..., None])
    top = jnp.concatenate([R, t[..., :1]], axis=-1)  # (..., 3, 4)
    bottom = jnp.broadcast_to(
        jnp.asarray([0.0, 0.0, 0.0, 1.0], dtype=top.dtype), top.shape[:-2] + (1, 4)
    )
    return jnp.concatenate([top, bottom], axis=-2)


def se3_from_tq(t: Array, q: Array) -> Array:
    """Transform with translation ``t`` (``(..., 3)``, m) and rotation ``q``.

    Equals ``T(t) @ R(q)``: rotate first, then translate. This is how the
    network's (translation, quaternion) output is turned into a matrix.
    """
    return se3_from_rt(quat_to_matrix(q), t)


def se3_to_tq(T: Array) -> tuple[Array, Array]:
    """Splits ``(..., 4, 4)`` into translation ``(..., 3)`` and unit quaternion ``(..., 4)``, ``w >= 0``."""
    return T[..., :3, 3], matrix_to_quat(T[..., :3, :3])


def se3_inverse(T: Array) -> Array:
    """Inverse of a rigid transform: ``[[R^T, -R^T t], [0, 1]]``."""
    Rt = jnp.swapaxes(T[..., :3, :3], -1, -2)
    t = T[..., :3, 3]
    return se3_from_rt(Rt, -jnp.einsum("...ij,...j->...i", Rt, t))


def se3_compose(T_a_b: Array, T_b_c: Array) -> Array:
    """``T_a_c = T_a_b @ T_b_c`` (leading axes broadcast)."""
    return jnp.matmul(T_a_b, T_b_c)


def transform_points(T_a_b: Array, points_b: Array) -> Array:
    """Applies ``T_a_b`` to points.

    Args:
      T_a_b: ``(..., 4, 4)`` transform.
      points_b: ``(..., N, 3)`` points in frame ``b``.

    Returns:
      ``(..., N, 3)`` the same points in frame ``a``: ``R @ p + t``.
    """
    R = T_a_b[..., :3, :3]
    t = T_a_b[..., None, :3, 3]
    return jnp.matmul(points_b, jnp.swapaxes(R, -1, -2)) + t


def _axis_rotation(angle: Array, axis: int) -> Array:
    c, s = jnp.cos(angle), jnp.sin(angle)
    one, zero = jnp.ones_like(angle), jnp.zeros_like(angle)
    if axis == 0:
        rows = [[one, zero, zero], [zero, c, -s], [zero, s, c]]
    elif axis == 1:
        rows = [[c, zero, s], [zero, one, zero], [-s, zero, c]]
    else:
        rows = [[c, -s, zero], [s, c, zero], [zero, zero, one]]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def euler_xyz_to_matrix(angles: Array) -> Array:
    """Rotation from Euler angles ``(rx, ry, rz)`` in radians, order 'XYZ'.

    ``R = Rz(rz) @ Ry(ry) @ Rx(rx)``: rotate about x first, then y, then z,
    all about the fixed axes (scipy's ``Rotation.from_euler("xyz", ...)``).
    This is the parametrisation of the decalibrations in the original
    LCCNet data protocol.

    Args:
      angles: ``(..., 3)`` radians.

    Returns:
      ``(..., 3, 3)``.
    """
    Rx = _axis_rotation(angles[..., 0], 0)
    Ry = _axis_rotation(angles[..., 1], 1)
    Rz = _axis_rotation(angles[..., 2], 2)
    return Rz @ Ry @ Rx


def se3_from_euler(t: Array, angles: Array) -> Array:
    """``T(t) @ R`` with ``R = euler_xyz_to_matrix(angles)``; ``(..., 4, 4)``."""
    return se3_from_rt(euler_xyz_to_matrix(angles), t)


def roll_pitch_yaw(E: Array) -> Array:
    """Per-axis rotation errors of an error transform, in radians.

    The evaluation protocol of LCCNet's paper tables: ``roll = atan2(-E12,
    E22)``, ``pitch = asin(E02)``, ``yaw = atan2(-E01, E00)`` (the angles of
    ``E = Rx(roll) @ Ry(pitch) @ Rz(yaw)``).

    Args:
      E: ``(..., 4, 4)`` or ``(..., 3, 3)``.

    Returns:
      ``(..., 3)`` ``(roll, pitch, yaw)`` in radians.
    """
    roll = jnp.arctan2(-E[..., 1, 2], E[..., 2, 2])
    pitch = jnp.arcsin(jnp.clip(E[..., 0, 2], -1.0, 1.0))
    yaw = jnp.arctan2(-E[..., 0, 1], E[..., 0, 0])
    return jnp.stack([roll, pitch, yaw], axis=-1)


def _taylor_threshold(dtype) -> float:
    """``angle**2`` below which the series replace the closed forms (jaxlie's rule)."""
    return 1e-10 if jnp.dtype(dtype) == jnp.float64 else 1e-5


def so3_log(R: Array) -> Array:
    """Rotation vector of ``(..., 3, 3)`` rotations: ``(..., 3)``, axis * angle.

    Radians, angle in ``[0, pi]``; through the unit quaternion with ``w >= 0``.
    Near the identity a series replaces ``atan2(s, w) / s`` and the square root
    is only taken of values away from zero, so value and gradient are finite
    there (both branches of every ``where`` are finite; cf. brentyi/jaxlie
    ``SO3.log``). Exactly at an angle of pi the axis sign is arbitrary.
    """
    q = matrix_to_quat(R)  # w >= 0
    w, v = q[..., 0], q[..., 1:]
    s_sq = jnp.sum(v * v, axis=-1)
    small = s_sq < _taylor_threshold(s_sq.dtype)
    s_safe = jnp.sqrt(jnp.where(small, 1.0, s_sq))
    w_safe = jnp.where(small, w, 1.0)  # ~1 on the small branch (unit q)
    # 2 atan2(s, w) / s = 2/w - 2 s^2 / (3 w^3) + O(s^4).
    scale = jnp.where(
        small,
        2.0 / w_safe - 2.0 * s_sq / (3.0 * w_safe**3),
        2.0 * jnp.arctan2(s_safe, w) / s_safe,
    )
    return v * scale[..., None]


def so3_exp(w: Array) -> Array:
    """Rotation matrix ``(..., 3, 3)`` of a rotation vector ``(..., 3)`` (radians; Rodrigues).

    Through the unit quaternion ``(cos(a/2), sin(a/2) w / a)``; below a tiny
    angle the series of ``cos(a/2)`` and ``sin(a/2)/a`` in ``a**2`` are used,
    so the gradient is finite (not NaN) at the zero vector.
    """
    a_sq = jnp.sum(w * w, axis=-1)
    small = a_sq < _taylor_threshold(a_sq.dtype)
    a_safe = jnp.sqrt(jnp.where(small, 1.0, a_sq))
    real = jnp.where(small, 1.0 - a_sq / 8.0 + a_sq**2 / 384.0, jnp.cos(0.5 * a_safe))
    half_sinc = jnp.where(small, 0.5 - a_sq / 48.0 + a_sq**2 / 3840.0, jnp.sin(0.5 * a_safe) / a_safe)
    q = jnp.concatenate([real[..., None], w * half_sinc[..., None]], axis=-1)
    return quat_to_matrix(q)
