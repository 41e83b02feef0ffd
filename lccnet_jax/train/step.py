"""The train step (everything after the host batch is on device).

One train step, for a batch of calibrated clouds::

    key   = fold_in(state.key, state.step)
    G     = sample_decalibration(key, range, batch_shape=(B,))   # global batch B (angles ramped by
                                                                 # rotation_warmup_steps, if set)
    depth_in = depth_input(G @ points_cam, K, canvas, valid)     # Z-buffer at the input size
    rgb_in = prepare_rgb(image)                                  # canvas -> network input
    t, q  = model.apply(..., train=True)                         # BN in train mode
    loss  = lccnet_loss(t, q, G, points_cam, valid)
    grads -> optax update

The decalibrations are drawn for the *global* batch from a replicated key,
so one device and N devices (or N processes) see the same ``G``. The step is
written for the global batch: under ``jax.jit`` with the batch sharded over
a ``data`` mesh axis (see :mod:`lccnet_jax.train.distributed`), XLA inserts
the gradient all-reduce, and BatchNorm's mean and variance over the batch
axis are already statistics of the global batch (no ``axis_name`` needed).

:func:`network_inputs` prepares one stage's inputs from ``G @ points_cam``.
The stage chain (:func:`lccnet_jax.refine.refine_scan`) does not call it:
it prepares the RGB input once and, inside its ``lax.scan``, the depth
input of each stage's re-projected cloud, with the same two functions
(:func:`lccnet_jax.geometry.prepare_rgb`,
:func:`lccnet_jax.geometry.depth_input`) and the same ``resample``, so a
stage sees at inference what it saw in training. Validation runs that chain
with one stage (:class:`lccnet_jax.train.loop.Validator`).
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import optax

from lccnet_jax.geometry import (
    decalibration_from_params,
    depth_input,
    matrix_to_quat,
    prepare_rgb,
    quat_rotation_angle,
    sample_decalibration_params,
    se3_from_tq,
    se3_inverse,
    transform_points,
)
from lccnet_jax.losses import feature_match_loss, lccnet_loss
from lccnet_jax.train.state import TrainState, set_learning_rate

Batch = dict[str, jax.Array]

# The batch fields the train step reads (the host batch has more: index, T_cam_lidar). An optional
# "index" (int32 record indices) comes back in the metrics as record_index.
TRAIN_KEYS = ("image", "native_hw", "points_cam", "valid", "K")


def network_inputs(batch: Batch, G: jax.Array, *, canvas_hw: tuple[int, int], input_hw: tuple[int, int],
                   resample: str = "original"):
    """Miscalibrated depth image and RGB image at the network's input size.

    Args:
      batch: host batch with ``image (B, Hc, Wc, 3) uint8``, ``native_hw (B, 2)``,
        ``points_cam (B, P, 3)``, ``valid (B, P)``, ``K (B, 3, 3)``.
      G: ``(B, 4, 4)`` decalibration applied to the calibrated cloud.
      canvas_hw: the canvas the images sit on (static).
      input_hw: the network input size (static).
      resample: how the canvas becomes the input (:data:`lccnet_jax.geometry.RESAMPLE_MODES`).

    Returns:
      ``rgb_in (B, h, w, 3)`` float32 ImageNet-normalised and ``depth_in (B, h, w, 1)`` depth / 80.
    """
    points_seen = transform_points(G, batch["points_cam"])
    native_hw = batch["native_hw"]
    rgb_in = prepare_rgb(batch["image"], native_hw=native_hw, canvas_hw=canvas_hw, out_hw=input_hw, resample=resample)
    depth_in = depth_input(points_seen, batch["K"], canvas_hw=canvas_hw, out_hw=input_hw, valid=batch["valid"],
                           native_hw=native_hw, resample=resample)
    return rgb_in, depth_in


def _occupied_cells(depth_in: jax.Array, feature_hw: tuple[int, int]) -> jax.Array:
    """``(B, h, w)``: the feature cells whose patch of the depth input holds at least 2 % filled pixels."""
    B, H, W, _ = depth_in.shape
    h, w = feature_hw
    filled = (depth_in[..., 0] > 0).astype(jnp.float32)
    pad = ((0, 0), (0, h * (-(-H // h)) - H), (0, w * (-(-W // w)) - W))
    filled = jnp.pad(filled, pad)
    share = filled.reshape(B, h, filled.shape[1] // h, w, filled.shape[2] // w).mean(axis=(2, 4))
    return share > 0.02


def calibration_errors(G: jax.Array, t_pred: jax.Array, q_pred: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Errors of one correction stage.

    Args:
      G: ``(B, 4, 4)`` true decalibration.
      t_pred, q_pred: ``(B, 3)``, ``(B, 4)`` predicted decalibration.

    Returns:
      ``(translation_m (B,), rotation_rad (B,))`` of ``E = inv(G) @ G_pred``.
    """
    E = jnp.matmul(se3_inverse(G), se3_from_tq(t_pred, q_pred))
    rot = quat_rotation_angle(matrix_to_quat(E[..., :3, :3]))
    return jnp.linalg.norm(E[..., :3, 3], axis=-1), rot


def make_train_step(
    model,
    tx: optax.GradientTransformation,
    *,
    max_translation_m: float,
    max_rotation_deg: float,
    canvas_hw: tuple[int, int],
    loss_weights: dict[str, float] | None = None,
    resample: str = "original",
    rotation_warmup_steps: int = 0,
) -> Callable[[TrainState, Batch, jax.Array], tuple[TrainState, dict[str, jax.Array]]]:
    """The (unjitted) train step ``(state, batch, learning_rate) -> (state, metrics)``.

    ``learning_rate`` is a float32 scalar, the schedule's value for this update
    (computed on the host: one compiled step serves every schedule).

    Args:
      model: the :class:`LCCNet` (its ``input_hw`` is the network input size).
      tx: optimiser from :func:`lccnet_jax.train.state.make_optimizer`.
      max_translation_m, max_rotation_deg: the range of the sampled decalibrations.
      canvas_hw: canvas of the batch images.
      loss_weights: keyword options of :func:`lccnet_jax.losses.lccnet_loss`.
      resample: input preparation (:func:`network_inputs`).
      rotation_warmup_steps: a curriculum: the sampled angles are scaled by
        ``min(1, (step + 1) / rotation_warmup_steps)``, so that translation is
        learned first (0 = the full range from the first step).
        ``loss_weights`` may also hold ``match_weight`` (0 = off, the original)
        and ``match_temperature``: the weight and temperature of
        :func:`lccnet_jax.losses.feature_match_loss` between the RGB features
        and the depth features of the calibrated depth image, added to the loss.

    Returns:
      A function to wrap with :func:`lccnet_jax.train.distributed.jit_train_step`.
      Metrics (scalars): the loss terms, ``grad_norm``, ``learning_rate``,
      ``train_err_t_m`` / ``train_err_r_deg`` (batch means) and ``finite``
      (the clouds, the loss and the gradients finite); ``finite_inputs``
      ``(B,)``: each example's cloud finite. A step that is not finite applies
      no update (parameters, batch statistics and optimiser state stay as
      they were; ``step`` advances, so the next step draws what it would have).
    """
    loss_weights = dict(loss_weights or {})
    match_weight = float(loss_weights.pop("match_weight", 0.0))
    match_temperature = float(loss_weights.pop("match_temperature", 0.1))
    canvas_hw = tuple(canvas_hw)
    input_hw = tuple(model.input_hw)

    def train_step(state: TrainState, batch: Batch, learning_rate: jax.Array):
        batch_size = batch["points_cam"].shape[0]
        key = jax.random.fold_in(state.key, state.step)
        params = sample_decalibration_params(
            key, max_translation_m=max_translation_m, max_rotation_deg=max_rotation_deg, batch_shape=(batch_size,)
        )
        if rotation_warmup_steps:
            ramp = jnp.minimum(1.0, (state.step + 1).astype(jnp.float32) / rotation_warmup_steps)
            params = params.at[..., 3:].multiply(ramp)
        G = decalibration_from_params(params)
        rgb_in, depth_in = network_inputs(batch, G, canvas_hw=canvas_hw, input_hw=input_hw, resample=resample)
        extra = {}
        if match_weight:
            eye = jnp.broadcast_to(jnp.eye(4, dtype=G.dtype), G.shape)
            extra["depth_match"] = network_inputs(batch, eye, canvas_hw=canvas_hw, input_hw=input_hw,
                                                  resample=resample)[1]

        def loss_fn(params):
            variables = {"params": params, "batch_stats": state.batch_stats}
            mutable = ["batch_stats", "features"] if match_weight else ["batch_stats"]
            (t, q), updates = model.apply(variables, rgb_in, depth_in, train=True, mutable=mutable, **extra)
            loss, terms = lccnet_loss(t, q, G, batch["points_cam"], batch["valid"], **loss_weights)
            if match_weight:
                f_rgb, = updates["features"]["f_rgb"]
                f_match, = updates["features"]["f_depth_match"]
                occupied = _occupied_cells(extra["depth_match"], f_match.shape[1:3])
                l_match = feature_match_loss(f_rgb, f_match, occupied, temperature=match_temperature)
                loss = loss + match_weight * l_match
                terms = dict(terms, loss=loss, loss_match=l_match)
            return loss, (terms, updates["batch_stats"], t, q)

        (loss, (terms, batch_stats, t, q)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
        opt_state = set_learning_rate(state.opt_state, learning_rate)
        updates, opt_state = tx.update(grads, opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        grad_norm = optax.tree.norm(grads)
        finite_inputs = jnp.all(jnp.isfinite(batch["points_cam"]) | ~batch["valid"][..., None], axis=(1, 2))
        finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm) & jnp.all(finite_inputs)
        keep = lambda new, old: jax.tree_util.tree_map(lambda n, o: jnp.where(finite, n, o), new, old)
        err_t, err_r = calibration_errors(G, t, q)
        metrics = dict(terms)
        metrics.update(
            grad_norm=grad_norm,
            learning_rate=jnp.asarray(learning_rate, jnp.float32),
            train_err_t_m=jnp.mean(err_t),
            train_err_r_deg=jnp.rad2deg(jnp.mean(err_r)),
            finite=finite,
            finite_inputs=finite_inputs,
        )
        if "index" in batch:  # the record of each row, to name the ones with a non-finite cloud
            metrics["record_index"] = batch["index"]
        new_state = state.replace(
            step=state.step + 1, params=keep(params, state.params), batch_stats=keep(batch_stats, state.batch_stats),
            opt_state=keep(opt_state, state.opt_state),
        )
        return new_state, metrics

    return train_step
