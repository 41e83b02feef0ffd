"""Calibration error metrics, as in LCCNet's tables (docs/REFERENCE.md, "Inference and evaluation").

For a residual error transform ``E`` (identity = perfectly calibrated):

- ``Et_cm``: translation error ``||E[:3, 3]||`` in centimetres;
- ``X_cm``, ``Y_cm``, ``Z_cm``: ``|E[0, 3]|``, ``|E[1, 3]|``, ``|E[2, 3]|``, cm;
- ``ER_deg``: rotation angle of ``E`` (the quaternion angle,
  :func:`lccnet_jax.geometry.quat_rotation_angle`), degrees;
- ``roll_deg``, ``pitch_deg``, ``yaw_deg``: absolute values of
  ``atan2(-E12, E22)``, ``asin(E02)``, ``atan2(-E01, E00)``, degrees
  (:func:`lccnet_jax.geometry.roll_pitch_yaw`).

Statistics over frames are the mean, the median and the population standard
deviation (``ddof = 0``) of each metric, over every evaluated frame and every
axis (the public script's per-axis figures used frame 0 only; not here).
Frames are evaluated when their initial projection has more than
``MIN_VISIBLE_POINTS`` points.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from lccnet_jax.geometry import matrix_to_quat, quat_rotation_angle, roll_pitch_yaw, so3_log

METRICS = ("Et_cm", "X_cm", "Y_cm", "Z_cm", "ER_deg", "roll_deg", "pitch_deg", "yaw_deg")
METRIC_LABELS = {
    "Et_cm": "Et (cm)", "X_cm": "X (cm)", "Y_cm": "Y (cm)", "Z_cm": "Z (cm)",
    "ER_deg": "ER (deg)", "roll_deg": "roll (deg)", "pitch_deg": "pitch (deg)", "yaw_deg": "yaw (deg)",
}
STATISTICS = ("mean", "median", "std")
# Signed residual components of the per-axis correction slopes: translation (m), rotation vector (rad).
AXES = ("tx", "ty", "tz", "rx", "ry", "rz")
MIN_VISIBLE_POINTS = 10  # frames with this many initially visible points or fewer are skipped
BASIN_CM, BASIN_DEG = 30.0, 3.0  # the edge alignment's basin, per axis (:func:`in_basin`)
SUCCESS_CM, SUCCESS_DEG = 5.0, 0.3  # an end-to-end calibration that succeeded (network + alignment), Et and ER


@jax.jit
def _rotation_terms(E):
    return quat_rotation_angle(matrix_to_quat(E[..., :3, :3])), roll_pitch_yaw(E)


_rotation_vector = jax.jit(so3_log)


def error_metrics(E: np.ndarray) -> np.ndarray:
    """Per-transform errors in the order of :data:`METRICS`.

    Args:
      E: ``(..., 4, 4)`` residual error transforms.

    Returns:
      ``(..., 8)`` float64: Et, |X|, |Y|, |Z| in cm; ER, |roll|, |pitch|, |yaw| in degrees.
    """
    E = np.asarray(E)
    if E.shape[-2:] != (4, 4):
        raise ValueError(f"error_metrics expects (..., 4, 4) transforms, got {E.shape}")
    t = E[..., :3, 3].astype(np.float64)
    angle, rpy = (np.asarray(x, np.float64) for x in _rotation_terms(jnp.asarray(E, jnp.float32)))
    rpy = np.abs(rpy)
    return np.concatenate(
        [np.linalg.norm(t, axis=-1, keepdims=True) * 100.0, np.abs(t) * 100.0,
         np.rad2deg(angle)[..., None], np.rad2deg(rpy)],
        axis=-1,
    )


def in_basin(errors: np.ndarray, *, max_cm: float = BASIN_CM, max_deg: float = BASIN_DEG) -> np.ndarray:
    """``(...)`` bool: every axis of :func:`error_metrics` rows ``(..., 8)`` inside the basin.

    |X|, |Y|, |Z| at most ``max_cm`` and |roll|, |pitch|, |yaw| at most
    ``max_deg`` (Et and ER are not looked at).
    """
    e = np.asarray(errors)
    return (e[..., 1:4] <= max_cm).all(axis=-1) & (e[..., 5:8] <= max_deg).all(axis=-1)


def summarize(errors: np.ndarray) -> dict[str, dict[str, float]]:
    """Mean, median and std (ddof 0) over frames of each metric.

    Args:
      errors: ``(N, 8)`` per-frame metrics (:func:`error_metrics`), N >= 1.

    Returns:
      ``{metric: {"mean", "median", "std"}}`` (floats; NaN when N = 0).
    """
    errors = np.asarray(errors, np.float64).reshape(-1, len(METRICS))
    out = {}
    for i, name in enumerate(METRICS):
        col = errors[:, i]
        if col.size == 0:
            out[name] = {s: float("nan") for s in STATISTICS}
        else:
            out[name] = {"mean": float(np.mean(col)), "median": float(np.median(col)), "std": float(np.std(col))}
    return out


def stage_names(num_stages: int) -> list[str]:
    """Row labels: ``initial`` then ``stage 1`` .. ``stage K``."""
    return ["initial"] + [f"stage {k}" for k in range(1, num_stages + 1)]


def stage_table(per_stage_errors: np.ndarray, *, names: Sequence[str] | None = None) -> list[dict]:
    """One row per stage (the initial error first).

    Args:
      per_stage_errors: ``(K + 1, N, 8)``: the initial errors, then after each stage.
      names: row labels (default :func:`stage_names`).

    Returns:
      ``[{"stage": int, "name": str, "num_frames": N, "metrics": summarize(...)}]``.
    """
    per_stage_errors = np.asarray(per_stage_errors, np.float64)
    if per_stage_errors.ndim != 3 or per_stage_errors.shape[-1] != len(METRICS):
        raise ValueError(f"per_stage_errors must be (K + 1, N, {len(METRICS)}), got {per_stage_errors.shape}")
    names = list(names) if names is not None else stage_names(per_stage_errors.shape[0] - 1)
    return [
        {"stage": k, "name": names[k], "num_frames": int(per_stage_errors.shape[1]), "metrics": summarize(e)}
        for k, e in enumerate(per_stage_errors)
    ]


def residual_components(E: np.ndarray) -> np.ndarray:
    """Signed ``(..., 6)``: the translation ``E[:3, 3]`` (m) and the rotation vector of ``E[:3, :3]`` (rad)."""
    E = np.asarray(E, np.float64)
    rotvec = np.asarray(_rotation_vector(jnp.asarray(E[..., :3, :3], jnp.float32)), np.float64)
    return np.concatenate([E[..., :3, 3], rotvec], axis=-1)


def correction_slopes(residuals: np.ndarray) -> np.ndarray:
    """How much of each axis's initial error every stage leaves, as a regression slope.

    For each stage and each of :data:`AXES`, the least-squares slope (with an
    intercept) of the signed residual component over the frames against the
    initial one: 1 = that axis is left as it was, 0 = fully corrected, and
    in between the share that remains. Row 0 (the initial error against
    itself) is 1. A single number per axis that the error tables, which
    mix the axes (Et, ER) or drop the sign (|X|), do not give.

    Args:
      residuals: ``(K + 1, N, 4, 4)`` error transforms: the initial one, then after each stage; N >= 2.

    Returns:
      ``(K + 1, 6)``; NaN for an axis whose initial component does not vary over the frames.
    """
    residuals = np.asarray(residuals, np.float64)
    if residuals.ndim != 4 or residuals.shape[-2:] != (4, 4) or residuals.shape[1] < 2:
        raise ValueError(f"residuals must be (K + 1, N >= 2, 4, 4), got {residuals.shape}")
    comps = residual_components(residuals)  # (K + 1, N, 6)
    x = comps[0] - comps[0].mean(axis=0)
    y = comps - comps.mean(axis=1, keepdims=True)
    var = np.sum(x * x, axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(var > 0, np.sum(x[None] * y, axis=1) / var, np.nan)


def residual_from_extrinsics(T_cam_lidar_true: np.ndarray, T_cam_lidar_hat: np.ndarray) -> np.ndarray:
    """Error transform ``E = T_true @ inv(T_hat)``; equals the chain's ``RT`` for one frame.

    (With ``T_hat = inv(G_hat) @ G @ T_true``, ``T_true @ inv(T_hat) = inv(G) @ G_hat = RT``.)
    """
    T_true = np.asarray(T_cam_lidar_true, np.float64)
    T_hat = np.asarray(T_cam_lidar_hat, np.float64)
    return T_true @ np.linalg.inv(T_hat)


def extrinsic_error(T_cam_lidar_true: np.ndarray, T_cam_lidar_hat: np.ndarray) -> np.ndarray:
    """``(..., 2)``: Et (cm) and ER (deg) of the residual ``T_true @ inv(T_hat)`` (the project's error rule; axes broadcast)."""
    errors = error_metrics(residual_from_extrinsics(T_cam_lidar_true, T_cam_lidar_hat))
    return np.stack([errors[..., METRICS.index("Et_cm")], errors[..., METRICS.index("ER_deg")]], axis=-1)


def metrics_dict(row: np.ndarray) -> dict[str, float]:
    """``(8,)`` metrics -> ``{name: value}``."""
    return {name: float(v) for name, v in zip(METRICS, np.asarray(row).reshape(-1))}
