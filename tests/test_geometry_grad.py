"""Gradients of the public rotation / SE(3) functions against float64 finite differences.

Every Jacobian is computed three ways: ``jax.jacfwd``, ``jax.jacrev`` and
central differences in numpy float64 (step 1e-6, so truncation ~1e-12 and
rounding ~1e-10); they must agree to 1e-7 absolute. Points: the identity,
tiny angles, random rotations and angles 1e-2 rad short of pi, over the batch
shapes () and (2, 3). Functions of a rotation matrix are differentiated
along the manifold, ``f(exp(d) @ R0)`` at ``d = 0``, because a free 3x3
perturbation leaves SO(3). A float32 regression test checks that the
gradient at the identity is finite (it was NaN for ``so3_exp`` / ``so3_log``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lccnet_jax import geometry as g

BATCH_SHAPES = [(), (2, 3)]
NEAR_PI = np.pi - 1e-2
_H = 1e-6
_ATOL = 1e-7


@pytest.fixture(autouse=True)
def x64():
    with jax.enable_x64(True):
        yield


def _rotvecs() -> np.ndarray:
    """Identity, tiny, random and near-pi rotation vectors, (6, 3)."""
    rng = np.random.default_rng(0)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return np.stack([
        np.zeros(3), np.array([1e-9, 0.0, 0.0]), rng.normal(size=3) * 0.7,
        np.array([NEAR_PI, 0.0, 0.0]), NEAR_PI * axis, np.array([0.0, 0.0, -NEAR_PI]),
    ])


def _batch(points: np.ndarray, shape: tuple[int, ...], *, start: int = 0) -> np.ndarray:
    """``shape + points.shape[1:]``, cycling through ``points`` from ``start``."""
    n = int(np.prod(shape)) if shape else 1
    idx = (start + np.arange(n)) % len(points)
    return points[idx].reshape(shape + points.shape[1:])


def _numeric_jacobian(f, x: np.ndarray) -> np.ndarray:
    """Central differences of ``f`` at ``x`` in float64: ``out.shape + x.shape``.

    All ``2 * x.size`` perturbed inputs go through one vmapped call.
    """
    x = np.asarray(x, dtype=np.float64)
    steps = (np.eye(x.size) * _H).reshape((x.size,) + x.shape)
    outs = np.asarray(jax.jit(jax.vmap(f))(jnp.asarray(np.concatenate([x + steps, x - steps]))))
    diff = (outs[: x.size] - outs[x.size:]) / (2 * _H)  # (n,) + out.shape
    return np.moveaxis(diff, 0, -1).reshape(diff.shape[1:] + x.shape)


def _check(f, x: np.ndarray) -> None:
    want = _numeric_jacobian(f, x)
    for mode in (jax.jacfwd, jax.jacrev):
        got = np.asarray(jax.jit(mode(f))(jnp.asarray(x)))
        assert np.all(np.isfinite(got)), f"{mode.__name__}: non-finite Jacobian at {x}"
        np.testing.assert_allclose(got, want, atol=_ATOL, err_msg=mode.__name__)


def _on_manifold(f, R0: np.ndarray):
    """``d -> f(exp(d) @ R0)``; ``d`` has ``R0``'s batch shape + (3,)."""
    R0 = jnp.asarray(R0)
    return lambda d: f(g.so3_exp(d) @ R0)


def _quats(shape):
    q = np.asarray(g.matrix_to_quat(g.so3_exp(jnp.asarray(_batch(_rotvecs(), shape)))))
    return q


@pytest.mark.parametrize("shape", BATCH_SHAPES)
def test_so3_exp(shape):
    _check(g.so3_exp, _batch(_rotvecs(), shape))


@pytest.mark.parametrize("shape", BATCH_SHAPES)
def test_so3_log(shape):
    R0 = np.asarray(g.so3_exp(jnp.asarray(_batch(_rotvecs(), shape))))
    _check(_on_manifold(g.so3_log, R0), np.zeros(shape + (3,)))


@pytest.mark.parametrize("shape", BATCH_SHAPES)
def test_matrix_to_quat(shape):
    R0 = np.asarray(g.so3_exp(jnp.asarray(_batch(_rotvecs(), shape, start=1))))
    _check(_on_manifold(g.matrix_to_quat, R0), np.zeros(shape + (3,)))


@pytest.mark.parametrize("shape", BATCH_SHAPES)
def test_quat_functions(shape):
    q1, q2 = _quats(shape), np.roll(_quats(shape), 1, axis=-1) * 0.9
    _check(g.quat_to_matrix, q1)
    _check(g.quat_normalize, q2)
    _check(g.quat_conjugate, q1)
    _check(lambda a: g.quat_multiply(a, jnp.asarray(q2)), q1)
    _check(lambda b: g.quat_multiply(jnp.asarray(q1), b), q2)


@pytest.mark.parametrize("shape", BATCH_SHAPES)
def test_quat_angle_away_from_zero(shape):
    """The angle is a cone at zero distance (no derivative); checked elsewhere, incl. near pi."""
    q1 = _quats(shape)
    q_ref = np.asarray(g.matrix_to_quat(g.so3_exp(jnp.asarray([0.3, -0.2, 0.1]))))
    _check(lambda a: g.quat_angle(a, jnp.asarray(q_ref)), q1)
    # Rotation angle of a fixed-offset quaternion: away from 0, includes ~pi - 0.3.
    _check(lambda a: g.quat_rotation_angle(g.quat_multiply(a, jnp.asarray(q_ref))), q1)


@pytest.mark.parametrize("shape", BATCH_SHAPES)
def test_euler_and_decalibration(shape):
    angles = _batch(np.concatenate([_rotvecs(), [[NEAR_PI, 0.3, -0.2]]]), shape)
    params = np.concatenate([_batch(np.linspace(-0.2, 0.2, 21).reshape(7, 3), shape), angles], axis=-1)
    _check(g.euler_xyz_to_matrix, angles)
    _check(g.init_from_params, params)
    _check(g.decalibration_from_params, params)
    _check(lambda p: g.se3_from_euler(p[..., :3], p[..., 3:]), params)


@pytest.mark.parametrize("shape", BATCH_SHAPES)
def test_se3_functions(shape):
    rng = np.random.default_rng(1)
    t = rng.normal(size=shape + (3,))
    R0 = np.asarray(g.so3_exp(jnp.asarray(_batch(_rotvecs(), shape, start=2))))
    q = _quats(shape)
    pts = rng.normal(size=shape + (4, 3))
    T_of = lambda d: g.se3_from_rt(g.so3_exp(d) @ jnp.asarray(R0), jnp.asarray(t))  # noqa: E731
    zero = np.zeros(shape + (3,))
    _check(lambda x: g.se3_from_tq(x[..., :3], x[..., 3:]), np.concatenate([t, q], axis=-1))
    _check(lambda d: g.se3_to_tq(T_of(d))[1], zero)
    _check(lambda d: g.se3_to_tq(T_of(d))[0], zero)
    _check(lambda d: g.se3_inverse(T_of(d)), zero)
    _check(lambda d: g.se3_compose(T_of(d), g.se3_inverse(T_of(0.5 * d))), zero)
    _check(lambda d: g.transform_points(T_of(d), jnp.asarray(pts)), zero)
    _check(lambda p: g.transform_points(T_of(jnp.asarray(zero)), p), pts)


@pytest.mark.parametrize("shape", BATCH_SHAPES)
def test_roll_pitch_yaw(shape):
    """Identity, random and a roll 1e-2 short of pi (no wrap within the step)."""
    R0 = np.asarray(g.so3_exp(jnp.asarray(_batch(_rotvecs()[[0, 2, 3, 1]], shape))))
    _check(_on_manifold(g.roll_pitch_yaw, R0), np.zeros(shape + (3,)))


def test_float32_gradients_finite_at_identity():
    """Regression: ``grad`` through ``so3_exp`` / ``so3_log`` at the identity was NaN."""
    with jax.enable_x64(False):
        zero6 = jnp.zeros(6, dtype=jnp.float32)
        pose = lambda x: g.se3_from_rt(g.so3_exp(x[3:]), x[:3])  # noqa: E731
        p = jnp.ones((5, 3), dtype=jnp.float32)
        fns = {
            "so3_exp": lambda x: jnp.sum(g.so3_exp(x[3:]) ** 2 * jnp.arange(9.0).reshape(3, 3)),
            "so3_log": lambda x: jnp.sum(g.so3_log(g.so3_exp(x[3:])) * jnp.array([1.0, 2.0, 3.0])),
            "pose": lambda x: jnp.sum(g.transform_points(pose(x), p)),
            "log_of_eye": lambda x: jnp.sum(g.so3_log(jnp.eye(3) + 0.0 * x[0])),
            "quat_angle": lambda x: g.quat_angle(g.matrix_to_quat(g.so3_exp(x[3:])), jnp.array([1.0, 0, 0, 0])),
            "quat_rotation_angle": lambda x: g.quat_rotation_angle(g.matrix_to_quat(g.so3_exp(x[3:]))),
            "decalibration": lambda x: jnp.sum(g.decalibration_from_params(x)),
        }
        for name, f in fns.items():
            grad = np.asarray(jax.grad(f)(zero6))
            assert np.all(np.isfinite(grad)), f"{name}: gradient at the identity is {grad}"
        # d/dw sum(log(exp(w)) * c) = c at w = 0.
        np.testing.assert_allclose(np.asarray(jax.grad(fns["so3_log"])(zero6))[3:], [1.0, 2.0, 3.0], rtol=1e-5)
