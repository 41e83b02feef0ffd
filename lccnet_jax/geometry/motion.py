"""Ego motion during a spinning LiDAR's sweep: each point's time and its de-skewing (pure ``jnp``).

A spinning scanner (KITTI's Velodyne HDL-64E: one turn in 0.1 s) measures
its points over a whole turn while the vehicle moves, and KITTI's raw scans
are not motion-compensated. The camera fires when the scanner faces forward
(its ``+x`` axis), so a point's time from that instant follows from its
azimuth. Seen from above the scanner turns clockwise: a point at azimuth
``phi = atan2(y, x)`` (counter-clockwise from forward, in ``(-pi, pi]``) was
measured ``t = -phi / (2 pi spin_hz)`` seconds from the forward instant,
so the left half of the image (``phi > 0``) was scanned before the trigger
and the right half after it. (The storage order of KITTI's ``.bin`` rings is
not time order; the time model is checked against the edge alignment on real
drives in docs/ALIGN.md.)

With the sensor's velocity ``v`` and angular velocity ``w`` constant over the
sweep, both in the LiDAR frame at the forward instant, the sensor at time
``t`` stands at ``[exp(w t) | J(w t) v t]`` of its pose at the trigger
(``J`` the left Jacobian of SO(3): the exact integral of the turning
velocity, ``int_0^t exp(w s) v ds``), and a point measured then is, in the
trigger-time frame, ``p' = exp(w t) p + J(w t) v t``. (Dropping ``J``,
``p + v t``, errs by ``|w x v| t^2 / 2``: 4 mm at 0.3 rad/s, 10 m/s and
``t = 0.05 s``.)
"""

from __future__ import annotations

import jax.numpy as jnp

from lccnet_jax.geometry.se3 import so3_exp

Array = jnp.ndarray

SPIN_HZ = 10.0  # KITTI's Velodyne HDL-64E: one turn per scan


def sweep_time(points_lidar: Array, *, spin_hz: float = SPIN_HZ) -> Array:
    """Seconds from the instant the scanner faced forward at which each point was measured.

    Args:
      points_lidar: ``(..., N, 3)`` points in the LiDAR frame (``x`` forward,
        ``y`` left, ``z`` up), metres.
      spin_hz: turns per second (clockwise seen from above).

    Returns:
      ``(..., N)`` times in ``(-1 / (2 spin_hz), 1 / (2 spin_hz)]``:
      negative for points left of forward (measured before the trigger).
    """
    points_lidar = jnp.asarray(points_lidar)
    return -jnp.arctan2(points_lidar[..., 1], points_lidar[..., 0]) / (2.0 * jnp.pi * spin_hz)


def deskew_points(points_lidar: Array, velocity_m_s: Array, angular_velocity_rad_s: Array, *,
                  spin_hz: float = SPIN_HZ) -> Array:
    """Points of one sweep moved into the LiDAR frame at the forward instant.

    ``p' = exp(w t) p + J(w t) v t`` with ``t`` = :func:`sweep_time`
    (module docstring). Differentiable in every argument except at the azimuth's
    wrap behind the sensor.

    Args:
      points_lidar: ``(..., N, 3)`` LiDAR-frame points, metres.
      velocity_m_s: ``(..., 3)`` the sensor's velocity, LiDAR frame, m/s.
      angular_velocity_rad_s: ``(..., 3)`` its angular velocity, LiDAR frame, rad/s.
      spin_hz: turns per second.

    Returns:
      ``(..., N, 3)`` de-skewed points, the dtype of ``points_lidar``.
    """
    p = jnp.asarray(points_lidar)
    t = sweep_time(p, spin_hz=spin_hz)[..., None]  # (..., N, 1)
    v = jnp.asarray(velocity_m_s, p.dtype)[..., None, :]
    w = jnp.asarray(angular_velocity_rad_s, p.dtype)[..., None, :]
    phi = w * t  # (..., N, 3)
    travel = _left_jacobian_times(phi, v * t)
    return jnp.einsum("...ij,...j->...i", so3_exp(phi), p) + travel


def _left_jacobian_times(phi: Array, x: Array) -> Array:
    """``J(phi) @ x`` for ``(..., 3)`` rotation vectors and vectors: ``J = I + a [phi]x + b [phi]x^2`` with
    ``a = (1 - cos th) / th^2``, ``b = (th - sin th) / th^3`` (Taylor series below 1e-2 rad)."""
    th2 = jnp.sum(phi * phi, axis=-1, keepdims=True)
    small = th2 < 1e-4
    th2_safe = jnp.where(small, 1.0, th2)
    th = jnp.sqrt(th2_safe)
    a = jnp.where(small, 0.5 - th2 / 24.0, (1.0 - jnp.cos(th)) / th2_safe)
    b = jnp.where(small, 1.0 / 6.0 - th2 / 120.0, (th - jnp.sin(th)) / (th2_safe * th))
    cross = jnp.cross(phi, x)
    return x + a * cross + b * jnp.cross(phi, cross)
