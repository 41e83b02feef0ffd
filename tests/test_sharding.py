"""Data parallelism: the same steps on 4 devices and on 1 device give the same state.

The child process fakes 4 CPU devices (``--xla_force_host_platform_device_count=4``
must be set before JAX starts, hence the subprocess) and runs three train
steps of the tiny model twice from the same initial state and batches: on a
mesh of all 4 devices (batch sharded 2 per device, state replicated) and on a
mesh of device 0 alone. Reference: the 1-device run. Tolerance: losses 1e-5
relative; for every parameter and BatchNorm statistic, the difference is
under 3 % of how far the three steps moved it (Frobenius norms; up to 1.2 %
measured, on the RGB stem's BatchNorm shift, which the steps barely move) and under
two steps' updates (lr 3e-4) everywhere (one entry seen 1.2 updates off: a
summation-order sign flip in Adam). The sums are reduced in another
order: inputs and decalibrations agree exactly and gradients to about 4e-6
relative, but a few entries (channels behind a BatchNorm of tiny variance)
amplify that noise; Adam's eps is raised to 1e-3 so that its update depends
smoothly on the gradient. If BatchNorm used per-device statistics, or a device
drew other decalibrations, the states would differ far more.

Validation (the one-stage chain over the fixed decalibrations, batch 4
sharded one row per device, 6 records: the last batch padded) gives the same
summary on both meshes (1e-5 relative) from the same variables.
"""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys
import tempfile

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]


def _child(out_path: str) -> None:
    import jax
    import ml_collections

    from lccnet_jax.models import lccnet_from_config
    from lccnet_jax.train import distributed, state as state_lib, step as step_lib
    from lccnet_jax.data.random_data import random_batch

    assert jax.device_count() == 4, jax.devices()
    canvas = (96, 320)
    model = lccnet_from_config({"input_hw": (64, 128), "width": 0.25, "max_displacement": 4})
    # Adam's eps raised from 1e-8 to 1e-3: its update lr * g / (|g| + eps) then depends smoothly on the
    # gradient, so summation-order noise is not amplified into sign flips of near-zero gradients.
    optim = ml_collections.ConfigDict(dict(learning_rate=3e-4, weight_decay=5e-6, b1=0.9, b2=0.999, eps=1e-3,
                                           schedule="constant", boundaries=(), decay_factor=0.5, warmup_steps=0))
    tx, _ = state_lib.make_optimizer(optim, total_steps=3)
    train_step = step_lib.make_train_step(model, tx, max_translation_m=1.5, max_rotation_deg=20.0, canvas_hw=canvas)
    host_state = jax.device_get(jax.jit(lambda: state_lib.create_train_state(jax.random.PRNGKey(0), model, tx))())
    rng = np.random.default_rng(0)
    batches = [random_batch(rng, batch_size=8, num_points=1500, canvas_hw=canvas, image_hw=(90, 300)) for _ in range(3)]
    flat0 = jax.tree_util.tree_leaves_with_path({"params": host_state.params, "batch_stats": host_state.batch_stats})
    results = {f"init/{jax.tree_util.keystr(p)}": np.asarray(v) for p, v in flat0}
    for name, devices in (("four", jax.devices()), ("one", jax.devices()[:1])):
        mesh = distributed.make_mesh(devices)
        state = distributed.replicate(host_state, mesh)
        step = distributed.jit_train_step(train_step, mesh, state)
        losses = []
        for b in batches:
            batch = distributed.global_batch({k: b[k] for k in step_lib.TRAIN_KEYS}, mesh)
            assert len(batch["image"].sharding.device_set) == len(devices)
            state, metrics = step(state, batch, np.float32(3e-4))
            losses.append(float(metrics["loss"]))
        assert state.params["fc1"]["kernel"].sharding.is_fully_replicated
        flat = jax.tree_util.tree_leaves_with_path({"params": state.params, "batch_stats": state.batch_stats})
        results.update({f"{name}/{jax.tree_util.keystr(p)}": np.asarray(v) for p, v in flat})
        results[f"{name}/losses"] = np.array(losses)
        summary, _ = _validator(model, canvas, mesh).run(distributed.replicate(
            {"params": host_state.params, "batch_stats": host_state.batch_stats}, mesh))
        results[f"{name}/val"] = np.array([summary[k] for k in sorted(summary)])
    np.savez(out_path, **results)


def _validator(model, canvas, mesh):
    import ml_collections

    from lccnet_jax.data import decal_csv
    from lccnet_jax.data.random_data import RandomFrames
    from lccnet_jax.train.loop import Validator

    config = ml_collections.ConfigDict(dict(
        seed=0, val=dict(num_examples=6, batch_size=4, num_overlays=0),
        data=dict(val_split="validation", num_points=1500, canvas_hw=canvas, read_threads=1, resample="original"),
    ))
    source = RandomFrames(6, image_hw=(90, 300), num_points=1500, seed=5, name="random/validation")
    params = decal_csv.generate_decalibrations(6, max_translation_m=1.5, max_rotation_deg=20.0, seed=1)
    return Validator(config, source, decalibrations=params, mesh=mesh, model=model)


def test_four_devices_equal_one_device(tmp_path):
    out = tmp_path / "states.npz"
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu",
               JAX_COMPILATION_CACHE_DIR=str(pathlib.Path(tempfile.gettempdir()) / "lccnet_jax_test_xla_cache"),
               # the child imports this checkout's code
               PYTHONPATH=os.pathsep.join([str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])]))
    proc = subprocess.run([sys.executable, __file__, str(out)], env=env, cwd=REPO, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    data = np.load(out)
    names = sorted(k[len("one/"):] for k in data.files if k.startswith("one/") and k not in ("one/losses", "one/val"))
    assert len(names) > 50
    np.testing.assert_allclose(data["four/losses"], data["one/losses"], rtol=1e-5)
    for name in names:
        four, one, init = data[f"four/{name}"], data[f"one/{name}"], data[f"init/{name}"]
        moved = np.linalg.norm(one - init)
        assert moved > 0, name
        assert np.linalg.norm(four - one) <= 3e-2 * moved, (name, np.linalg.norm(four - one), moved)
        assert np.abs(four - one).max() <= 6e-4, name  # below two steps' updates everywhere
    np.testing.assert_allclose(data["four/val"], data["one/val"], rtol=1e-5)
    assert data["one/val"].min() > 0 and np.isfinite(data["one/val"]).all()
    # The steps did move the state (a test on a frozen state could not fail).
    assert not np.allclose(data["one/losses"][0], data["one/losses"][1:])


if __name__ == "__main__":
    _child(sys.argv[1])
