"""Model variables for tests that need a network but not a trained one."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def random_variables(model, seed, *, head_scale=0.01):
    """Random LCCNet variables without running Flax's init (eval_shape + numpy; fast).

    Kernels ~ N(0, 2 / fan_in) (He), biases and BN shifts/means 0, BN scales and
    variances 1. The last layers of both heads are scaled by ``head_scale`` and
    the quaternion bias gets +1 on w, so each stage predicts a motion of a few
    centimetres / degrees instead of a random rotation.
    """
    h, w = model.input_hw
    shapes = jax.eval_shape(lambda: model.init(jax.random.key(0), jnp.zeros((1, h, w, 3)),
                                               jnp.zeros((1, h, w, 1)), train=False))
    rng = np.random.default_rng(seed)

    def leaf(path, x):
        name = jax.tree_util.keystr(path)
        if "kernel" in name:
            fan_in = int(np.prod(x.shape[:-1]))
            a = rng.normal(scale=np.sqrt(2.0 / fan_in), size=x.shape)
            if "fc2_" in name:
                a *= head_scale
        elif "scale" in name or "var" in name:
            a = np.ones(x.shape)
        else:
            a = np.zeros(x.shape)
        if "fc2_rot" in name and "bias" in name:
            a[0] = 1.0
        return jnp.asarray(a, x.dtype)

    return jax.tree_util.tree_map_with_path(leaf, dict(shapes))


def write_training_workdir(workdir, model, variables, *, num_points, canvas_hw, step=1, val_score=None,
                           train_range=None):
    """A training workdir as train.py leaves it (the smoke config, ``model`` and ``variables``), without training.

    The checkpoint is written by the training Checkpointer itself, so loading it
    exercises the real on-disk layout; ``data.num_points`` / ``data.canvas_hw``
    are the preparation the checkpoint claims it was trained with; ``train_range``
    ``(index, max_translation_m, max_rotation_deg)`` the range it claims (default: the smoke config's).
    """
    import json

    from configs import smoke
    from lccnet_jax.models import lccnet_config
    from lccnet_jax.train.checkpoint import Checkpointer
    from lccnet_jax.train.state import create_train_state, make_optimizer

    config = smoke.get_config()
    config.workdir = str(workdir)
    config.data.num_points = int(num_points)
    config.data.canvas_hw = tuple(canvas_hw)
    for k, v in lccnet_config(model).items():
        config.model[k] = tuple(v) if isinstance(v, list) else v
    if train_range is not None:
        config.range.index, config.range.max_translation_m, config.range.max_rotation_deg = train_range
    tx, _ = make_optimizer(config.optim, total_steps=10)
    state = create_train_state(jax.random.key(0), model, tx, variables=variables)
    ckpt = Checkpointer(workdir, keep=2, config=json.loads(config.to_json()))
    ckpt.save(step, state, data_state=None, metrics=None if val_score is None else {"val_score": val_score})
    ckpt.close()
    return workdir
