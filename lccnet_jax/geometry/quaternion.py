"""Unit quaternions ``(w, x, y, z)`` and their rotation matrices.

All functions are pure ``jnp``, jit- and vmap-safe, and broadcast over leading
batch axes: ``q`` has shape ``(..., 4)``, rotation matrices ``(..., 3, 3)``.
Quaternions use the Hamilton convention (``i*j = k``); a unit quaternion ``q``
rotates a vector ``v`` as ``q * (0, v) * conj(q)``, the same rotation as
``quat_to_matrix(q) @ v``.

Gradients are kept finite everywhere that matters for training: the angular
distance has a finite (zero) gradient at zero distance, and the matrix ->
quaternion conversion selects its branch without ever evaluating ``sqrt`` of
a negative number.
"""

from __future__ import annotations

import jax.numpy as jnp

Array = jnp.ndarray


def safe_norm(x: Array, axis: int = -1) -> Array:
    """Euclidean norm whose gradient is 0 (not NaN) at the zero vector."""
    sq = jnp.sum(x * x, axis=axis)
    nonzero = sq > 0.0
    return jnp.where(nonzero, jnp.sqrt(jnp.where(nonzero, sq, 1.0)), 0.0)


def quat_multiply(q1: Array, q2: Array) -> Array:
    """Hamilton product ``q1 * q2``.

    Args:
      q1: ``(..., 4)`` quaternion(s) ``(w, x, y, z)``.
      q2: ``(..., 4)`` quaternion(s); leading axes broadcast against ``q1``.

    Returns:
      ``(..., 4)`` product; as rotations, ``q2`` is applied first.
    """
    w1, x1, y1, z1 = jnp.moveaxis(q1, -1, 0)
    w2, x2, y2, z2 = jnp.moveaxis(q2, -1, 0)
    return jnp.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        axis=-1,
    )


def quat_conjugate(q: Array) -> Array:
    """Conjugate ``(w, -x, -y, -z)``; the inverse of a unit quaternion."""
    return q * jnp.asarray([1.0, -1.0, -1.0, -1.0], dtype=q.dtype)


def quat_normalize(q: Array, *, eps: float = 1e-12) -> Array:
    """Scales ``q`` to unit norm, dividing by ``max(|q|, eps)``.

    Matches ``torch.nn.functional.normalize(q, dim=-1, eps=eps)``, which is
    what the network's rotation head applies.
    """
    return q / jnp.maximum(safe_norm(q)[..., None], eps)


def quat_to_matrix(q: Array) -> Array:
    """Rotation matrix of a quaternion.

    Args:
      q: ``(..., 4)`` quaternion ``(w, x, y, z)``; need not be unit (it is
        normalised first), must not be zero.

    Returns:
      ``(..., 3, 3)`` rotation matrix ``R`` with ``R @ v`` rotating ``v``.
    """
    w, x, y, z = jnp.moveaxis(quat_normalize(q), -1, 0)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    rows = [
        [1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy)],
        [2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx)],
        [2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy)],
    ]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def matrix_to_quat(R: Array) -> Array:
    """Quaternion of a rotation matrix, robust for every rotation.

    Uses the largest of ``(trace, R00, R11, R22)`` to pick the numerically
    stable formula (Shepperd's method), so 180 degree turns are exact.

    Args:
      R: ``(..., 3, 3)`` rotation matrix.

    Returns:
      ``(..., 4)`` unit quaternion ``(w, x, y, z)`` with ``w >= 0``.
    """
    r00, r01, r02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    r10, r11, r12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    r20, r21, r22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    trace = r00 + r11 + r22
    # Four candidates, each proportional to q and scaled by 4*q_k for one k.
    cand_w = jnp.stack([1.0 + trace, r21 - r12, r02 - r20, r10 - r01], axis=-1)
    cand_x = jnp.stack([r21 - r12, 1.0 + r00 - r11 - r22, r01 + r10, r02 + r20], axis=-1)
    cand_y = jnp.stack([r02 - r20, r01 + r10, 1.0 - r00 + r11 - r22, r12 + r21], axis=-1)
    cand_z = jnp.stack([r10 - r01, r02 + r20, r12 + r21, 1.0 - r00 - r11 + r22], axis=-1)
    cands = jnp.stack([cand_w, cand_x, cand_y, cand_z], axis=-2)  # (..., 4, 4)
    pivots = jnp.stack([trace, r00, r11, r22], axis=-1)
    best = jnp.argmax(pivots, axis=-1)
    q = jnp.take_along_axis(cands, best[..., None, None], axis=-2)[..., 0, :]
    # The chosen candidate's pivot entry is >= 1 for a proper rotation, so the
    # norm is bounded away from zero.
    q = q / safe_norm(q)[..., None]
    return jnp.where(q[..., :1] < 0.0, -q, q)


def quat_rotation_angle(q: Array) -> Array:
    """Rotation angle of a unit quaternion, in radians: the one angle rule.

    ``2 * atan2(|vec(q)|, |w(q)|)``: sign-invariant (``q`` and ``-q`` give the
    same angle), in ``[0, pi]``, accurate for small angles (``w = cos(angle /
    2)`` is not), with a finite gradient (zero) at the identity. The angle of
    a rotation matrix ``R`` is ``quat_rotation_angle(matrix_to_quat(R))``.

    Args:
      q: ``(..., 4)`` unit quaternion(s) ``(w, x, y, z)``.

    Returns:
      ``(...)`` angles in radians.
    """
    return 2.0 * jnp.arctan2(safe_norm(q[..., 1:]), jnp.abs(q[..., 0]))


def quat_angle(q1: Array, q2: Array) -> Array:
    """Rotation angle between two unit quaternions, in radians.

    :func:`quat_rotation_angle` of ``q1 * conj(q2)``: sign-invariant, in
    ``[0, pi]``, with a finite gradient (zero) when the two rotations are
    equal. This is the rotation loss of LCCNet (Lv et al., CVPR Workshops
    2021, Eq. 6).

    Args:
      q1: ``(..., 4)`` unit quaternion(s).
      q2: ``(..., 4)`` unit quaternion(s), broadcast against ``q1``.

    Returns:
      ``(...)`` angles in radians.
    """
    return quat_rotation_angle(quat_multiply(q1, quat_conjugate(q2)))
