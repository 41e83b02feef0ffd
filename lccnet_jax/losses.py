"""LCCNet's training loss: translation, rotation and point-cloud terms.

Contract: the network predicts the decalibration ``G`` that was applied to the
calibrated camera-frame cloud (``points_seen = G @ points_cam``) as a
translation ``t_pred (B, 3)`` in metres and a unit quaternion
``q_pred (B, 4)`` (w, x, y, z). The ground truth is ``G_gt (B, 4, 4)``. Clouds
are padded to a fixed size ``P``; ``valid (B, P)`` marks the real points. All
functions are pure ``jnp``, jit-safe and differentiable with finite gradients
at zero error.

Terms (docs/REFERENCE.md, "Loss"):

- ``L_t = mean_b sum_xyz SmoothL1(t_pred - t_gt)`` with beta 1 (metres),
- ``L_R = mean_b angle(q_pred, q_gt)`` (radians, sign-invariant),
- ``L_P = mean_b mean_{i valid} || inv(G_pred) @ G_gt @ P_i - P_i ||`` (metres),
- ``L = (1 - w_P) * (s_t * L_t + s_R * L_R) + w_P * L_P`` with
  ``s_t = 2``, ``s_R = 1``, ``w_P = 0.5``.

An optional auxiliary term, not in the original, :func:`feature_match_loss`:
the two towers' features of the *calibrated* pair must match cell by cell
(an InfoNCE loss over the cells of each image, as in contrastive
representation learning: A. van den Oord, Y. Li, O. Vinyals, "Representation
Learning with Contrastive Predictive Coding", arXiv 1807.03748). It asks the
RGB tower for what the cost volume compares it with, so that the
decalibration is read from the match between the modalities rather than
from the depth image alone.

References:
  X. Lv, B. Wang, Z. Dou, D. Ye, S. Wang, "LCCNet: LiDAR and Camera
  Self-Calibration using Cost Volume Network", CVPR Workshops 2021, Eqs. 5-8.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from lccnet_jax.geometry import quat_angle, se3_from_tq, se3_inverse, se3_to_tq, transform_points
from lccnet_jax.geometry.quaternion import safe_norm

Array = jnp.ndarray

TRANSLATION_SCALE = 2.0
ROTATION_SCALE = 1.0
POINT_CLOUD_WEIGHT = 0.5


def smooth_l1(x: Array, *, beta: float = 1.0) -> Array:
    """Elementwise Huber-like SmoothL1 (``torch.nn.SmoothL1Loss`` without reduction).

    ``0.5 * x**2 / beta`` where ``|x| < beta``, else ``|x| - 0.5 * beta``.
    """
    ax = jnp.abs(x)
    return jnp.where(ax < beta, 0.5 * x * x / beta, ax - 0.5 * beta)


def translation_loss(t_pred: Array, t_gt: Array, *, beta: float = 1.0) -> Array:
    """``mean_b sum_xyz SmoothL1(t_pred - t_gt)``.

    Args:
      t_pred: ``(B, 3)`` predicted translation, metres.
      t_gt: ``(B, 3)`` true translation, metres.
      beta: SmoothL1 transition point, metres.

    Returns:
      Scalar, metres.
    """
    return jnp.mean(jnp.sum(smooth_l1(t_pred - t_gt, beta=beta), axis=-1))


def rotation_loss(q_pred: Array, q_gt: Array) -> Array:
    """Mean quaternion angular distance ``2 atan2(|vec(q_p q_g*)|, |w(q_p q_g*)|)``.

    Args:
      q_pred: ``(B, 4)`` unit quaternions (w, x, y, z).
      q_gt: ``(B, 4)`` unit quaternions.

    Returns:
      Scalar, radians.
    """
    return jnp.mean(quat_angle(q_pred, q_gt))


def point_cloud_loss(t_pred: Array, q_pred: Array, G_gt: Array, points_cam: Array, valid: Array | None = None) -> Array:
    """Mean distance a point moves under the residual ``inv(G_pred) @ G_gt``.

    Args:
      t_pred: ``(B, 3)`` predicted translation of ``G``, metres.
      q_pred: ``(B, 4)`` predicted rotation of ``G``, unit quaternion.
      G_gt: ``(B, 4, 4)`` true decalibration.
      points_cam: ``(B, P, 3)`` calibrated camera-frame cloud, metres.
      valid: ``(B, P)`` bool, False on padding rows (None: all valid). Every
        cloud needs at least one valid point.

    Returns:
      Scalar ``mean_b mean_{i valid} ||inv(G_pred) G_gt P_i - P_i||``, metres.
    """
    if valid is None:
        valid = jnp.ones(points_cam.shape[:-1], dtype=bool)
    valid = jnp.asarray(valid, dtype=bool)
    G_pred = se3_from_tq(t_pred, q_pred)
    residual = jnp.matmul(se3_inverse(G_pred), G_gt.astype(G_pred.dtype))
    # Padding rows may hold anything; zero them so that they cannot poison gradients.
    points = jnp.where(valid[..., None], points_cam, 0.0).astype(G_pred.dtype)
    dist = safe_norm(transform_points(residual, points) - points)
    count = jnp.sum(valid, axis=-1)
    per_cloud = jnp.sum(jnp.where(valid, dist, 0.0), axis=-1) / jnp.maximum(count, 1)
    return jnp.mean(per_cloud)


def lccnet_loss(
    t_pred: Array,
    q_pred: Array,
    G_gt: Array,
    points_cam: Array,
    valid: Array | None = None,
    *,
    translation_scale: float = TRANSLATION_SCALE,
    rotation_scale: float = ROTATION_SCALE,
    point_cloud_weight: float = POINT_CLOUD_WEIGHT,
) -> tuple[Array, dict[str, Array]]:
    """LCCNet's total loss and its terms.

    ``L = (1 - point_cloud_weight) * (translation_scale * L_t + rotation_scale * L_R)
    + point_cloud_weight * L_P``; the defaults give ``0.5 * (2 L_t + L_R) + 0.5 L_P``.

    Args:
      t_pred: ``(B, 3)`` predicted translation of ``G``, metres.
      q_pred: ``(B, 4)`` predicted unit quaternion of ``G``.
      G_gt: ``(B, 4, 4)`` true decalibration applied to the cloud.
      points_cam: ``(B, P, 3)`` calibrated camera-frame cloud, metres.
      valid: ``(B, P)`` bool mask of real points (None: all).
      translation_scale: weight of ``L_t`` inside the pose term.
      rotation_scale: weight of ``L_R`` inside the pose term.
      point_cloud_weight: share of ``L_P``; the pose term gets the rest.

    Returns:
      ``(total, {"loss", "loss_translation", "loss_rotation", "loss_point_cloud"})``,
      scalars.
    """
    t_gt, q_gt = se3_to_tq(G_gt)
    l_t = translation_loss(t_pred, t_gt.astype(t_pred.dtype))
    l_r = rotation_loss(q_pred, q_gt.astype(q_pred.dtype))
    l_p = point_cloud_loss(t_pred, q_pred, G_gt, points_cam, valid)
    total = (1.0 - point_cloud_weight) * (translation_scale * l_t + rotation_scale * l_r) + point_cloud_weight * l_p
    return total, {"loss": total, "loss_translation": l_t, "loss_rotation": l_r, "loss_point_cloud": l_p}


def feature_match_loss(f_rgb: Array, f_depth: Array, occupied: Array, *, temperature: float = 0.1) -> Array:
    """Symmetric InfoNCE between the two towers' features of a calibrated pair, over the cells of each image.

    For image ``b`` and cell ``i`` (of ``N = h * w``), the logits are
    ``<f_rgb[b, i], f_depth[b, j]> / temperature`` over the cells ``j`` of the
    same image (features L2-normalised over channels); the target is ``j = i``,
    and the loss is the cross-entropy averaged over both directions (RGB ->
    depth over ``j``, depth -> RGB over ``i``) and over the cells with
    ``occupied`` true (cells where the depth image has points; an image
    without any counts zero).

    Args:
      f_rgb: ``(B, h, w, C)`` RGB tower output.
      f_depth: ``(B, h, w, C)`` depth tower output for the calibrated depth image.
      occupied: ``(B, h, w)`` bool or {0, 1} weights.
      temperature: softmax temperature.

    Returns:
      The scalar loss (nats).
    """
    B, h, w, C = f_rgb.shape
    a = f_rgb.reshape(B, h * w, C).astype(jnp.float32)
    b = f_depth.reshape(B, h * w, C).astype(jnp.float32)
    a = a / jnp.maximum(safe_norm(a)[..., None], 1e-6)
    b = b / jnp.maximum(safe_norm(b)[..., None], 1e-6)
    logits = jnp.einsum("bic,bjc->bij", a, b) / temperature
    diag = jnp.diagonal(logits, axis1=1, axis2=2)
    ce = 0.5 * (jax.nn.logsumexp(logits, axis=2) + jax.nn.logsumexp(logits, axis=1)) - diag  # (B, N)
    weight = occupied.reshape(B, h * w).astype(jnp.float32)
    return jnp.sum(ce * weight) / jnp.maximum(jnp.sum(weight), 1.0)
