"""The train step, the optimiser and the schedules, against independent references.

- Optimiser: ``torch.optim.Adam(lr, weight_decay=wd)`` (coupled L2) on the same
  gradients; a large ``wd`` so that decoupled decay (AdamW) would fail. 1e-6.
- Schedules: torch's ``MultiStepLR`` / ``CosineAnnealingLR`` and the closed-form
  warm-up. 1e-7 relative.
- Network inputs: numpy transform + ``np.minimum.at`` Z-buffer + torch
  ``F.interpolate(bilinear, align_corners=False)``; 99.5 % of the pixels
  within 1e-5 (a point on a pixel border may land on the neighbour in one
  of the two float32 computations).
- One jitted step on the tiny model: decalibration from
  ``fold_in(key, step)``, inputs from the numpy reference, loss and gradients
  by a direct ``jax.grad``, update by torch Adam. Loss 1e-5, gradient norm and
  BatchNorm statistics 1e-4, parameters 1e-6 absolute where the gradient
  is clearly non-zero (> 1e-5) and on 99.99 % of all entries (Adam's first
  step is lr * sign(g) and amplifies float32 noise in near-zero gradients).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from lccnet_jax.geometry import (IMAGENET_MEAN, IMAGENET_STD, decalibration_from_params, sample_decalibration,
                                 sample_decalibration_params)
from lccnet_jax.losses import lccnet_loss
from lccnet_jax.models import lccnet_from_config
from lccnet_jax.train import distributed, state as state_lib, step as step_lib
from lccnet_jax.data.random_data import random_batch

CANVAS = (96, 320)
IMAGE_HW = (90, 300)
INPUT_HW = (64, 128)
RANGE = dict(max_translation_m=1.5, max_rotation_deg=20.0)
LR = np.float32(3e-4)


def optim_config(**kw):
    c = ml_collections.ConfigDict(
        dict(learning_rate=3e-4, weight_decay=5e-6, b1=0.9, b2=0.999, eps=1e-8, schedule="constant",
             boundaries=(), decay_factor=0.5, warmup_steps=0)
    )
    c.update(kw)
    return c


# ---------------------------------------------------------------- optimiser and schedules


def test_optimizer_is_torch_adam_with_coupled_weight_decay():
    rng = np.random.default_rng(0)
    shapes = {"a": (5, 3), "b": (7,)}
    params = {k: rng.normal(size=s).astype(np.float32) for k, s in shapes.items()}
    grads = [{k: rng.normal(size=s).astype(np.float32) for k, s in shapes.items()} for _ in range(4)]
    tx, _ = state_lib.make_optimizer(optim_config(learning_rate=1e-2, weight_decay=0.5), total_steps=10)
    p = jax.tree_util.tree_map(jnp.asarray, params)
    opt = tx.init(p)
    tp = {k: torch.tensor(v, requires_grad=True) for k, v in params.items()}
    topt = torch.optim.Adam(list(tp.values()), lr=1e-2, betas=(0.9, 0.999), eps=1e-8, weight_decay=0.5)
    for g in grads:
        updates, opt = tx.update(jax.tree_util.tree_map(jnp.asarray, g), opt, p)
        p = jax.tree_util.tree_map(lambda a, u: a + u, p, updates)
        for k in tp:
            tp[k].grad = torch.tensor(g[k])
        topt.step()
    for k in tp:
        np.testing.assert_allclose(np.asarray(p[k]), tp[k].detach().numpy(), rtol=1e-6, atol=1e-6)


def test_schedules_match_torch():
    steps = 20
    w = torch.nn.Parameter(torch.zeros(1))

    def torch_lrs(make):
        opt = torch.optim.SGD([w], lr=3e-4)
        sched = make(opt)
        out = []
        for _ in range(steps):
            out.append(opt.param_groups[0]["lr"])
            opt.step()
            sched.step()
        return np.array(out)

    multistep = state_lib.learning_rate_schedule(
        optim_config(schedule="multistep", boundaries=(5, 12), decay_factor=0.1), total_steps=steps)
    ref = torch_lrs(lambda o: torch.optim.lr_scheduler.MultiStepLR(o, milestones=[5, 12], gamma=0.1))
    np.testing.assert_allclose([float(multistep(s)) for s in range(steps)], ref, rtol=1e-6)
    cosine = state_lib.learning_rate_schedule(optim_config(schedule="cosine"), total_steps=steps)
    ref = torch_lrs(lambda o: torch.optim.lr_scheduler.CosineAnnealingLR(o, T_max=steps))
    np.testing.assert_allclose([float(cosine(s)) for s in range(steps)], ref, rtol=1e-5, atol=1e-10)
    constant = state_lib.learning_rate_schedule(optim_config(warmup_steps=4), total_steps=steps)
    np.testing.assert_allclose([float(constant(s)) for s in range(6)], [0, 0.75e-4, 1.5e-4, 2.25e-4, 3e-4, 3e-4], rtol=1e-6)
    with pytest.raises(ValueError, match="optim.schedule"):
        state_lib.learning_rate_schedule(optim_config(schedule="step"), total_steps=steps)


# ---------------------------------------------------------------- network inputs


def reference_inputs(batch, G):
    """numpy / torch reference of the on-device input construction."""
    B = len(batch["image"])
    Hc, Wc = CANVAS
    depth = np.zeros((B, Hc, Wc))
    for b in range(B):
        P = batch["points_cam"][b][batch["valid"][b]].astype(np.float64)
        Q = P @ G[b, :3, :3].T + G[b, :3, 3]
        K = batch["K"][b].astype(np.float64)
        z = Q[:, 2]
        front = z > 1e-6
        u = np.floor(K[0, 0] * Q[front, 0] / z[front] + K[0, 2]).astype(int)
        v = np.floor(K[1, 1] * Q[front, 1] / z[front] + K[1, 2]).astype(int)
        zf = z[front]
        inside = (u >= 0) & (u < Wc) & (v >= 0) & (v < Hc)
        buf = np.full((Hc, Wc), np.inf)
        np.minimum.at(buf, (v[inside], u[inside]), zf[inside])
        depth[b] = np.where(np.isinf(buf), 0.0, buf)
    rgb = (batch["image"].astype(np.float64) / 255.0 - np.array(IMAGENET_MEAN)) / np.array(IMAGENET_STD)
    rows = np.arange(Hc)[None, :, None] < batch["native_hw"][:, 0, None, None]
    cols = np.arange(Wc)[None, None, :] < batch["native_hw"][:, 1, None, None]
    inside = rows & cols
    rgb = np.where(inside[..., None], rgb, 0.0)
    depth = np.where(inside, depth / 80.0, 0.0)
    resize = lambda x: F.interpolate(torch.tensor(x).permute(0, 3, 1, 2), size=INPUT_HW, mode="bilinear",
                                     align_corners=False).permute(0, 2, 3, 1).numpy()
    return resize(rgb), resize(depth[..., None])


def test_network_inputs_match_numpy_reference():
    batch = random_batch(np.random.default_rng(1), batch_size=3, num_points=3000, canvas_hw=CANVAS, image_hw=IMAGE_HW)
    batch["native_hw"][1] = (70, 250)  # a smaller image on the canvas
    G = sample_decalibration(jax.random.PRNGKey(3), batch_shape=(3,), **RANGE)
    rgb, depth = jax.jit(step_lib.network_inputs, static_argnames=("canvas_hw", "input_hw"))(
        {k: batch[k] for k in step_lib.TRAIN_KEYS}, G, canvas_hw=CANVAS, input_hw=INPUT_HW)
    ref_rgb, ref_depth = reference_inputs(batch, np.asarray(G, np.float64))
    np.testing.assert_allclose(np.asarray(rgb), ref_rgb, atol=1e-5)
    close = np.abs(np.asarray(depth) - ref_depth) <= 1e-5
    assert close.mean() >= 0.995, f"only {close.mean():.4f} of the depth input pixels match"
    assert (ref_depth > 0).mean() > 0.05  # the test sees real points (about 10 % of the pixels)


# ---------------------------------------------------------------- one step of the tiny model


@pytest.fixture(scope="module")
def tiny():
    model = lccnet_from_config({"input_hw": INPUT_HW, "width": 0.25, "max_displacement": 4})
    tx, _ = state_lib.make_optimizer(optim_config(), total_steps=10)
    mesh = distributed.make_mesh(jax.devices()[:1])
    fresh = lambda: distributed.jit_init(lambda: state_lib.create_train_state(jax.random.PRNGKey(0), model, tx), mesh)()
    step = distributed.jit_train_step(
        step_lib.make_train_step(model, tx, canvas_hw=CANVAS, **RANGE), mesh, jax.eval_shape(fresh))
    batch = random_batch(np.random.default_rng(2), batch_size=4, num_points=2000, canvas_hw=CANVAS, image_hw=IMAGE_HW)
    return model, tx, mesh, fresh, step, batch


def test_train_step_against_direct_computation(tiny):
    model, tx, mesh, fresh, step, batch = tiny
    state0 = fresh()
    # Host copies first: the step donates its input state.
    copy = lambda tree: jax.tree_util.tree_map(lambda x: np.array(x, copy=True), tree)  # no views into buffers
    params0, stats0, key0 = copy(state0.params), copy(state0.batch_stats), copy(state0.key)
    state1, metrics = step(state0, distributed.global_batch({k: batch[k] for k in step_lib.TRAIN_KEYS}, mesh), LR)
    assert int(state1.step) == 1
    assert jax.tree_util.tree_leaves(state0.params)[0].is_deleted()  # donated

    # Reference: the decided decalibration key, inputs from numpy, loss/grad directly, torch Adam.
    G = sample_decalibration(jax.random.fold_in(jnp.asarray(key0), 0), batch_shape=(4,), **RANGE)
    rgb, depth = reference_inputs(batch, np.asarray(G, np.float64))

    def loss_fn(params):
        (t, q), upd = model.apply({"params": params, "batch_stats": stats0}, jnp.asarray(rgb, jnp.float32),
                                  jnp.asarray(depth, jnp.float32), train=True, mutable=["batch_stats"])
        return lccnet_loss(t, q, G, jnp.asarray(batch["points_cam"]), jnp.asarray(batch["valid"]))[0], upd

    (loss, upd), grads = jax.jit(jax.value_and_grad(loss_fn, has_aux=True))(params0)
    np.testing.assert_allclose(float(metrics["loss"]), float(loss), rtol=1e-5)
    gnorm = np.sqrt(sum(np.sum(np.square(np.asarray(g, np.float64))) for g in jax.tree_util.tree_leaves(grads)))
    np.testing.assert_allclose(float(metrics["grad_norm"]), gnorm, rtol=1e-4)
    for got, want in zip(jax.tree_util.tree_leaves(state1.batch_stats), jax.tree_util.tree_leaves(upd["batch_stats"])):
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-4, atol=1e-5)
    flat_p = jax.tree_util.tree_leaves(params0)
    flat_g = jax.tree_util.tree_leaves(grads)
    tp = [torch.tensor(np.asarray(p), requires_grad=True) for p in flat_p]
    topt = torch.optim.Adam(tp, lr=3e-4, weight_decay=5e-6)
    for t, g in zip(tp, flat_g):
        t.grad = torch.tensor(np.asarray(g))
    topt.step()
    # Adam's first update is lr * g / (|g| + eps): where |g| is tiny, float32 noise in the gradient can move
    # it by up to 2 lr (a sign flip). Entries with a clear gradient must agree to 1e-6, and 99.99 % of all.
    diffs, clear = [], []
    for got, want, g in zip(jax.tree_util.tree_leaves(state1.params), tp, flat_g):
        diffs.append(np.abs(np.asarray(got) - want.detach().numpy()).ravel())
        clear.append(np.abs(np.asarray(g)).ravel() > 1e-5)
    diffs, clear = np.concatenate(diffs), np.concatenate(clear)
    assert clear.mean() > 0.5
    assert diffs[clear].max() <= 1e-6, diffs[clear].max()
    assert np.mean(diffs <= 1e-6) >= 0.9999, np.sort(diffs)[-10:]
    assert float(metrics["learning_rate"]) == pytest.approx(3e-4)
    assert bool(metrics["finite"])

    # The next step draws a different decalibration (fold_in(key, 1)) from the same base key.
    state2, metrics2 = step(state1, distributed.global_batch({k: batch[k] for k in step_lib.TRAIN_KEYS}, mesh), LR)
    assert int(state2.step) == 2 and np.array_equal(np.asarray(state2.key), key0)
    assert float(metrics2["loss"]) != float(metrics["loss"])
    # The learning rate argument is the one applied: 0 leaves the parameters as they were.
    params2 = copy(state2.params)
    state3, metrics3 = step(state2, distributed.global_batch({k: batch[k] for k in step_lib.TRAIN_KEYS}, mesh),
                            np.float32(0.0))
    assert float(metrics3["learning_rate"]) == 0.0
    for got, want in zip(jax.tree_util.tree_leaves(state3.params), jax.tree_util.tree_leaves(params2)):
        np.testing.assert_array_equal(np.asarray(got), want)


def test_rotation_warmup_scales_the_sampled_angles(tiny):
    """``rotation_warmup_steps=N``: at step ``s`` the decalibration is the step's draw with its three angles
    times ``min(1, (s + 1) / N)`` and its translation untouched; the loss is the direct loss on that
    decalibration (numpy inputs, 1e-5), and from step ``N - 1`` on the draw is used as it is."""
    model, tx, mesh, fresh, _, batch = tiny
    warm = distributed.jit_train_step(
        step_lib.make_train_step(model, tx, canvas_hw=CANVAS, rotation_warmup_steps=4, **RANGE), mesh,
        jax.eval_shape(fresh))
    b = distributed.global_batch({k: batch[k] for k in step_lib.TRAIN_KEYS}, mesh)
    state = fresh()
    for s in range(5):
        params0 = jax.tree_util.tree_map(lambda x: np.array(x, copy=True), state.params)
        stats0 = jax.tree_util.tree_map(lambda x: np.array(x, copy=True), state.batch_stats)
        draw = np.asarray(sample_decalibration_params(jax.random.fold_in(state.key, s), batch_shape=(4,), **RANGE))
        ramped = draw.copy()
        ramped[:, 3:] *= min(1.0, (s + 1) / 4)
        G = decalibration_from_params(jnp.asarray(ramped, jnp.float32))
        rgb, depth = reference_inputs(batch, np.asarray(G, np.float64))
        (t, q), _ = model.apply({"params": params0, "batch_stats": stats0}, jnp.asarray(rgb, jnp.float32),
                                jnp.asarray(depth, jnp.float32), train=True, mutable=["batch_stats"])
        want = float(lccnet_loss(t, q, G, jnp.asarray(batch["points_cam"]), jnp.asarray(batch["valid"]))[0])
        state, metrics = warm(state, b, LR)
        np.testing.assert_allclose(float(metrics["loss"]), want, rtol=1e-5, err_msg=f"step {s}")


def test_bfloat16_compute_keeps_float32_params(tiny):
    _, tx, mesh, fresh, step, batch = tiny
    model16 = lccnet_from_config({"input_hw": INPUT_HW, "width": 0.25, "max_displacement": 4}, compute_dtype="bfloat16")
    step16 = distributed.jit_train_step(
        step_lib.make_train_step(model16, tx, canvas_hw=CANVAS, **RANGE), mesh, jax.eval_shape(fresh))
    b = distributed.global_batch({k: batch[k] for k in step_lib.TRAIN_KEYS}, mesh)
    _, m32 = step(fresh(), b, LR)
    s16, m16 = step16(fresh(), b, LR)
    assert all(leaf.dtype == jnp.float32 for leaf in jax.tree_util.tree_leaves(s16.params))
    assert np.isfinite(float(m16["loss"]))
    np.testing.assert_allclose(float(m16["loss"]), float(m32["loss"]), rtol=5e-2)
    with pytest.raises(ValueError, match="compute_dtype"):
        lccnet_from_config({"input_hw": INPUT_HW}, compute_dtype="float16")


def test_calibration_errors_match_scipy():
    """Train-metric errors of E = inv(G) @ T(t, q): ||t_E|| vs numpy, angle vs Rotation.magnitude (float32, 1e-5)."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(4)
    r_g, r_p = Rotation.random(6, random_state=1), Rotation.random(6, random_state=2)
    G = np.tile(np.eye(4), (6, 1, 1))
    G[:, :3, :3], G[:, :3, 3] = r_g.as_matrix(), rng.uniform(-1, 1, (6, 3))
    t_pred = rng.uniform(-1, 1, (6, 3))
    q_pred = r_p.as_quat()[:, [3, 0, 1, 2]]  # scipy is (x, y, z, w)
    q_pred[::2] *= -1.0  # either sign is the same rotation
    q_pred[1] = [1.0, 0.0, 0.0, 0.0]
    G[1, :3, :3] = np.eye(3)  # a zero rotation error
    trans, rot = step_lib.calibration_errors(*(jnp.asarray(x, jnp.float32) for x in (G, t_pred, q_pred)))
    T_pred = np.tile(np.eye(4), (6, 1, 1))
    T_pred[:, :3, :3] = Rotation.from_quat(q_pred[:, [1, 2, 3, 0]]).as_matrix()
    T_pred[:, :3, 3] = t_pred
    E = np.linalg.inv(G) @ T_pred
    np.testing.assert_allclose(np.asarray(trans), np.linalg.norm(E[:, :3, 3], axis=-1), rtol=0, atol=1e-5)
    np.testing.assert_allclose(np.asarray(rot), Rotation.from_matrix(E[:, :3, :3]).magnitude(), rtol=0, atol=1e-5)


def test_feature_match_term_is_added_and_does_not_change_the_prediction(tiny):
    """``match_weight``: loss = the pose loss on the step's decalibration + weight x the InfoNCE of the RGB
    features against the depth tower's features of the calibrated depth image (numpy inputs, 1e-5); in
    eval mode the second depth image does not change the prediction."""
    model, tx, mesh, fresh, _, batch = tiny
    matched = distributed.jit_train_step(
        step_lib.make_train_step(model, tx, canvas_hw=CANVAS, loss_weights={"match_weight": 0.7}, **RANGE), mesh,
        jax.eval_shape(fresh))
    state = fresh()
    params0 = jax.tree_util.tree_map(lambda x: np.array(x, copy=True), state.params)
    stats0 = jax.tree_util.tree_map(lambda x: np.array(x, copy=True), state.batch_stats)
    G = sample_decalibration(jax.random.fold_in(state.key, 0), batch_shape=(4,), **RANGE)
    rgb, depth = reference_inputs(batch, np.asarray(G, np.float64))
    _, depth_true = reference_inputs(batch, np.tile(np.eye(4), (4, 1, 1)))
    rgb, depth, depth_true = (jnp.asarray(x, jnp.float32) for x in (rgb, depth, depth_true))
    variables = {"params": params0, "batch_stats": stats0}
    (t, q), upd = model.apply(variables, rgb, depth, train=True, depth_match=depth_true,
                              mutable=["batch_stats", "features"])
    pose = float(lccnet_loss(t, q, G, jnp.asarray(batch["points_cam"]), jnp.asarray(batch["valid"]))[0])
    f_rgb, f_match = upd["features"]["f_rgb"][0], upd["features"]["f_depth_match"][0]
    # Occupied cells from numpy: the share of filled depth pixels in each cell's block of the input.
    h, w = f_match.shape[1:3]
    filled = np.asarray(depth_true[..., 0]) > 0
    share = filled.reshape(4, h, filled.shape[1] // h, w, filled.shape[2] // w).mean(axis=(2, 4))
    match = _match_reference_np(np.asarray(f_rgb), np.asarray(f_match), share > 0.02, 0.1)
    _, metrics = matched(state, distributed.global_batch({k: batch[k] for k in step_lib.TRAIN_KEYS}, mesh), LR)
    np.testing.assert_allclose(float(metrics["loss_match"]), match, rtol=1e-4)
    np.testing.assert_allclose(float(metrics["loss"]), pose + 0.7 * match, rtol=1e-4)
    # In train mode the main path's prediction and its BatchNorm update are those of the model without matching.
    (t_plain, q_plain), upd_plain = model.apply(variables, rgb, depth, train=True, mutable=["batch_stats"])
    np.testing.assert_allclose(np.asarray(t), np.asarray(t_plain), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(q), np.asarray(q_plain), rtol=1e-5, atol=1e-6)
    for a, b in zip(jax.tree_util.tree_leaves(upd["batch_stats"]), jax.tree_util.tree_leaves(upd_plain["batch_stats"])):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    eval_plain = model.apply(variables, rgb, depth, train=False)
    eval_matched, _ = model.apply(variables, rgb, depth, train=False, depth_match=depth_true, mutable=["features"])
    for a, b in zip(eval_plain, eval_matched):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)


def _match_reference_np(f_rgb, f_depth, occupied, temperature):
    from test_losses import _match_reference

    return _match_reference(f_rgb, f_depth, occupied, temperature)
