"""Random miscalibrations, as in LCCNet's data protocol.

A miscalibration is parametrised by ``(tx, ty, tz, rx, ry, rz)`` (metres,
radians), the parameters of ``H_init = T(t) @ Rz(rz) @ Ry(ry) @ Rx(rx)``.
These six numbers are what the evaluation CSV files store. The transform that
is applied to the calibrated camera-frame cloud, and that the network
regresses, is its inverse ``G = inv(H_init)``: ``points_seen = G @ points_cam``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from lccnet_jax.geometry.se3 import se3_from_euler, se3_inverse

Array = jnp.ndarray


def sample_decalibration_params(
    key: Array,
    *,
    max_translation_m: float,
    max_rotation_deg: float,
    batch_shape: tuple[int, ...] = (),
    dtype=jnp.float32,
) -> Array:
    """Draws ``(tx, ty, tz, rx, ry, rz)`` per-axis uniformly.

    Each translation ~ U(-max_translation_m, max_translation_m) metres and
    each angle ~ U(-max_rotation_deg, max_rotation_deg) degrees (returned in
    radians), independently per axis, as the original training sampler does.

    Returns:
      ``batch_shape + (6,)`` parameters of ``H_init`` (metres, radians).
    """
    if max_translation_m < 0 or max_rotation_deg < 0:
        raise ValueError(
            f"max_translation_m and max_rotation_deg must be >= 0, got "
            f"{max_translation_m} and {max_rotation_deg}"
        )
    u = jax.random.uniform(key, tuple(batch_shape) + (6,), dtype, minval=-1.0, maxval=1.0)
    scale = jnp.asarray(
        [max_translation_m] * 3 + [jnp.deg2rad(max_rotation_deg)] * 3, dtype=dtype
    )
    return u * scale


def init_from_params(params: Array) -> Array:
    """``H_init = T(t) @ R_xyz(r)`` from ``(..., 6)`` parameters; ``(..., 4, 4)``."""
    return se3_from_euler(params[..., :3], params[..., 3:])


def decalibration_from_params(params: Array) -> Array:
    """The cloud transform ``G = inv(H_init)`` from ``(..., 6)`` parameters."""
    return se3_inverse(init_from_params(params))


def sample_decalibration(
    key: Array,
    *,
    max_translation_m: float,
    max_rotation_deg: float,
    batch_shape: tuple[int, ...] = (),
    dtype=jnp.float32,
) -> Array:
    """Random decalibration ``G`` (``batch_shape + (4, 4)``) to apply to a calibrated cloud.

    Composition of :func:`sample_decalibration_params` and
    :func:`decalibration_from_params`.
    """
    params = sample_decalibration_params(
        key,
        max_translation_m=max_translation_m,
        max_rotation_deg=max_rotation_deg,
        batch_shape=batch_shape,
        dtype=dtype,
    )
    return decalibration_from_params(params)
