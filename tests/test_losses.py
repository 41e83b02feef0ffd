"""LCCNet loss vs a plain-torch transcription of the original formulas.

The reference below follows the formulas of the original training code as
docs/REFERENCE.md describes them ("Loss"): per-sample SmoothL1 summed over xyz,
the quaternion distance ``2 atan2(|vec(q r*)|, |w(q r*)|)``, and the point-cloud
term computed one variable-length cloud at a time (a Python list, 4xN
homogeneous points, ``torch.inverse`` of the 4x4 matrices), combined with the
original's weights (rescale_trans, rescale_rot, weight_point_cloud). Torch runs in
float64; the JAX code in float32. Tolerance 1e-5 (absolute + relative).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch

from lccnet_jax import losses

TOL = 1e-5


# ---------------------------------------------------------------- torch reference


def torch_quat_mul(q, r):
    w1, x1, y1, z1 = q.unbind(-1)
    w2, x2, y2, z2 = r.unbind(-1)
    return torch.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        -1,
    )


def torch_quat_to_mat4(q):
    q = q / torch.norm(q)
    w, x, y, z = q
    m = torch.eye(4, dtype=q.dtype)
    m = m.clone()
    m[0, 0] = 1 - 2 * y * y - 2 * z * z
    m[0, 1] = 2 * x * y - 2 * z * w
    m[0, 2] = 2 * x * z + 2 * y * w
    m[1, 0] = 2 * x * y + 2 * z * w
    m[1, 1] = 1 - 2 * x * x - 2 * z * z
    m[1, 2] = 2 * y * z - 2 * x * w
    m[2, 0] = 2 * x * z - 2 * y * w
    m[2, 1] = 2 * y * z + 2 * x * w
    m[2, 2] = 1 - 2 * x * x - 2 * y * y
    return m


def torch_translation_mat4(t):
    m = torch.eye(4, dtype=t.dtype).clone()
    m[0, 3], m[1, 3], m[2, 3] = t[0], t[1], t[2]
    return m


def torch_reference_loss(clouds, t_gt, q_gt, t_pred, q_pred, *, rescale_trans=2.0, rescale_rot=1.0,
                         weight_point_cloud=0.5):
    """Returns (total, L_t, L_R, L_P) as the original computes them.

    The original's combination: ``pose = rescale_trans * L_t + rescale_rot * L_R`` and
    ``total = (1 - weight_point_cloud) * pose + weight_point_cloud * L_P`` (defaults 2.0, 1.0, 0.5).
    """
    l_t = torch.nn.functional.smooth_l1_loss(t_pred, t_gt, reduction="none", beta=1.0).sum(1).mean()
    q_conj = q_gt * torch.tensor([1.0, -1.0, -1.0, -1.0], dtype=q_gt.dtype)
    d = torch_quat_mul(q_pred, q_conj)
    l_r = (2 * torch.atan2(torch.norm(d[:, 1:], dim=1), torch.abs(d[:, 0]))).mean()
    l_p = 0.0
    for i, cloud in enumerate(clouds):  # cloud: (4, N) homogeneous
        RT_target = torch_translation_mat4(t_gt[i]) @ torch_quat_to_mat4(q_gt[i])
        RT_pred = torch_translation_mat4(t_pred[i]) @ torch_quat_to_mat4(q_pred[i])
        RT_total = torch.inverse(RT_target) @ RT_pred
        moved = torch.inverse(RT_total) @ cloud  # = inv(G_pred) @ G_gt @ P
        l_p = l_p + (moved[:3] - cloud[:3]).norm(dim=0).mean()
    l_p = l_p / len(clouds)
    pose = rescale_trans * l_t + rescale_rot * l_r
    total = (1.0 - weight_point_cloud) * pose + weight_point_cloud * l_p
    return total, l_t, l_r, l_p


# ---------------------------------------------------------------- inputs


def random_unit_quats(rng, n, max_angle_rad):
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angle = rng.uniform(-max_angle_rad, max_angle_rad, size=(n, 1))
    return np.concatenate([np.cos(angle / 2), np.sin(angle / 2) * axis], axis=1)


def make_case(seed, *, batch=4, max_points=300):
    rng = np.random.default_rng(seed)
    counts = rng.integers(5, max_points + 1, size=batch)
    counts[0] = max_points  # one full cloud, the others padded
    clouds = [np.concatenate([rng.uniform(-20, 20, (n, 2)), rng.uniform(1, 60, (n, 1))], axis=1) for n in counts]
    points = np.zeros((batch, max_points, 3))
    valid = np.zeros((batch, max_points), dtype=bool)
    for i, c in enumerate(clouds):
        points[i, : len(c)] = c
        valid[i, : len(c)] = True
        points[i, len(c) :] = rng.uniform(-1e3, 1e3, (max_points - len(c), 3))  # garbage padding
    t_gt = rng.uniform(-1.5, 1.5, (batch, 3))
    q_gt = random_unit_quats(rng, batch, np.deg2rad(20))
    # Predictions: some near, some far (both SmoothL1 branches), some with the sign-flipped quaternion.
    t_pred = t_gt + rng.normal(scale=[[0.3], [2.0], [0.05], [1.2]][:batch] * np.ones((batch, 3)))
    q_pred = random_unit_quats(rng, batch, np.deg2rad(25))
    q_pred[1] *= -1
    return clouds, points, valid, t_gt, q_gt, t_pred, q_pred


def G_from_tq_numpy(t, q):
    """Independent (numpy) T(t) @ R(q), used to hand G_gt to the JAX loss."""
    G = np.tile(np.eye(4), (len(t), 1, 1))
    for i in range(len(t)):
        G[i] = torch_translation_mat4(torch.tensor(t[i])).numpy() @ torch_quat_to_mat4(torch.tensor(q[i])).numpy()
    return G


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_torch_transcription(seed):
    clouds, points, valid, t_gt, q_gt, t_pred, q_pred = make_case(seed)
    G_gt = G_from_tq_numpy(t_gt, q_gt)
    f32 = lambda a: jnp.asarray(a, jnp.float32)
    total, terms = jax.jit(losses.lccnet_loss)(f32(t_pred), f32(q_pred), f32(G_gt), f32(points), jnp.asarray(valid))

    tt = lambda a: torch.tensor(a, dtype=torch.float64)
    hom = [torch.cat([tt(c).T, torch.ones(1, len(c), dtype=torch.float64)], 0) for c in clouds]
    ref = torch_reference_loss(hom, tt(t_gt), tt(q_gt), tt(t_pred), tt(q_pred))
    got = (total, terms["loss_translation"], terms["loss_rotation"], terms["loss_point_cloud"])
    for name, g, r in zip(("total", "L_t", "L_R", "L_P"), got, ref):
        np.testing.assert_allclose(float(g), float(r), rtol=TOL, atol=TOL, err_msg=name)
    np.testing.assert_allclose(float(terms["loss"]), float(total))


def test_gradients_match_torch():
    clouds, points, valid, t_gt, q_gt, t_pred, q_pred = make_case(3)
    G_gt = G_from_tq_numpy(t_gt, q_gt)
    f32 = lambda a: jnp.asarray(a, jnp.float32)

    def f(t, q):
        q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
        return losses.lccnet_loss(t, q, f32(G_gt), f32(points), jnp.asarray(valid))[0]

    g_t, g_q = jax.grad(f, argnums=(0, 1))(f32(t_pred), f32(q_pred))

    tt = lambda a: torch.tensor(a, dtype=torch.float64)
    tp = tt(t_pred).requires_grad_()
    qp = tt(q_pred).requires_grad_()
    hom = [torch.cat([tt(c).T, torch.ones(1, len(c), dtype=torch.float64)], 0) for c in clouds]
    qn = qp / qp.norm(dim=1, keepdim=True)
    torch_reference_loss(hom, tt(t_gt), tt(q_gt), tp, qn)[0].backward()
    np.testing.assert_allclose(np.asarray(g_t), tp.grad.numpy(), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np.asarray(g_q), qp.grad.numpy(), rtol=1e-4, atol=1e-5)


def test_zero_error_gives_zero_loss_and_finite_gradients():
    clouds, points, valid, t_gt, q_gt, _, _ = make_case(4)
    G_gt = jnp.asarray(G_from_tq_numpy(t_gt, q_gt), jnp.float32)
    t = jnp.asarray(t_gt, jnp.float32)
    q = jnp.asarray(q_gt, jnp.float32)

    def f(t, q):
        return losses.lccnet_loss(t, q, G_gt, jnp.asarray(points, jnp.float32), jnp.asarray(valid))[0]

    value, (g_t, g_q) = jax.value_and_grad(f, argnums=(0, 1))(t, q)
    assert abs(float(value)) < 1e-4  # float32 round-off of the 4x4 products at 60 m
    assert np.isfinite(np.asarray(g_t)).all() and np.isfinite(np.asarray(g_q)).all()
    # Exactly zero error: the identity prediction of the identity decalibration.
    eye = jnp.tile(jnp.eye(4), (4, 1, 1))
    ident_q = jnp.tile(jnp.asarray([1.0, 0, 0, 0]), (4, 1))
    g = jax.grad(lambda t, q: losses.lccnet_loss(t, q, eye, jnp.asarray(points, jnp.float32), jnp.asarray(valid))[0],
                 argnums=(0, 1))(jnp.zeros((4, 3)), ident_q)
    for a in g:
        assert np.isfinite(np.asarray(a)).all()
        np.testing.assert_array_equal(np.asarray(a), 0.0)


def test_padding_is_ignored_and_weights_apply():
    clouds, points, valid, t_gt, q_gt, t_pred, q_pred = make_case(5)
    G_gt = jnp.asarray(G_from_tq_numpy(t_gt, q_gt), jnp.float32)
    args = (jnp.asarray(t_pred, jnp.float32), jnp.asarray(q_pred, jnp.float32), G_gt)
    base = losses.lccnet_loss(*args, jnp.asarray(points, jnp.float32), jnp.asarray(valid))[1]
    other = np.where(valid[..., None], points, np.nan)  # NaN padding must not leak in
    moved = losses.lccnet_loss(*args, jnp.asarray(other, jnp.float32), jnp.asarray(valid))[1]
    for k in base:
        np.testing.assert_allclose(float(moved[k]), float(base[k]), rtol=1e-6)
    total, _ = losses.lccnet_loss(
        *args, jnp.asarray(points, jnp.float32), jnp.asarray(valid),
        translation_scale=3.0, rotation_scale=0.25, point_cloud_weight=0.2,
    )
    tt = lambda a: torch.tensor(a, dtype=torch.float64)  # noqa: E731
    hom = [torch.cat([tt(c).T, torch.ones(1, len(c), dtype=torch.float64)], 0) for c in clouds]
    expect = torch_reference_loss(hom, tt(t_gt), tt(q_gt), tt(t_pred), tt(q_pred), rescale_trans=3.0,
                                  rescale_rot=0.25, weight_point_cloud=0.2)[0]
    np.testing.assert_allclose(float(total), float(expect), rtol=TOL, atol=TOL)


def _match_reference(f_rgb, f_depth, occupied, temperature):
    """float64 loops: per image and cell, the two cross-entropies of the normalised dot products."""
    B, h, w, C = f_rgb.shape
    total, count = 0.0, 0.0
    for b in range(B):
        a = f_rgb[b].reshape(-1, C).astype(np.float64)
        d = f_depth[b].reshape(-1, C).astype(np.float64)
        a = a / np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-6)
        d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-6)
        S = a @ d.T / temperature
        occ = occupied[b].reshape(-1)
        for i in range(h * w):
            if not occ[i]:
                continue
            row = -S[i, i] + np.log(np.sum(np.exp(S[i])))
            col = -S[i, i] + np.log(np.sum(np.exp(S[:, i])))
            total += 0.5 * (row + col)
            count += 1
    return total / max(count, 1.0)


def test_feature_match_loss_against_loops():
    rng = np.random.default_rng(4)
    f_rgb = rng.normal(size=(3, 2, 4, 8)).astype(np.float32)
    f_depth = rng.normal(size=(3, 2, 4, 8)).astype(np.float32)
    occupied = rng.uniform(size=(3, 2, 4)) > 0.3
    occupied[2] = False  # an image without points counts zero
    got = losses.feature_match_loss(jnp.asarray(f_rgb), jnp.asarray(f_depth), jnp.asarray(occupied), temperature=0.2)
    assert float(got) == pytest.approx(_match_reference(f_rgb, f_depth, occupied, 0.2), rel=1e-5)
    # Matched features give a low loss, mismatched ones about log(cells); zero vectors stay finite.
    same = losses.feature_match_loss(jnp.asarray(f_rgb), jnp.asarray(f_rgb), jnp.ones((3, 2, 4)), temperature=0.05)
    assert float(same) < 0.05
    zero = losses.feature_match_loss(jnp.zeros((1, 2, 4, 8)), jnp.asarray(f_depth[:1]), jnp.ones((1, 2, 4)))
    assert float(zero) == pytest.approx(np.log(8.0), rel=1e-5)
    grads = jax.grad(lambda x: losses.feature_match_loss(x, jnp.asarray(f_depth), jnp.ones((3, 2, 4))))(
        jnp.zeros_like(jnp.asarray(f_rgb)))
    assert np.all(np.isfinite(np.asarray(grads)))
