"""Two JAX processes on localhost train as one: same result as one process.

Two children start ``jax.distributed`` through
:func:`lccnet_jax.train.distributed.initialize` (gloo CPU collectives,
coordinator on a free localhost port), build the 2-device mesh, and each
feeds its half of every global batch with
``jax.make_array_from_process_local_data``. A third child runs the same two
steps alone, on the whole batches. Reference: the single-process run.
Tolerance: the two processes end bit-identical (one replicated state);
against the single process, losses 1e-5 relative and every parameter and
BatchNorm statistic within 1 % of how far the steps moved it (Frobenius) and
under one step's update (lr 3e-4) everywhere (summation order differs; see
test_sharding.py).
"""

from __future__ import annotations

import os
import pathlib
import socket
import subprocess
import sys
import tempfile

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]
GLOBAL_BATCH = 4
STEPS = 2


def _child(process_id: int, num_processes: int, port: int, out_path: str) -> None:
    import jax
    import ml_collections

    from lccnet_jax.models import lccnet_from_config
    from lccnet_jax.train import distributed, state as state_lib, step as step_lib
    from lccnet_jax.data.random_data import random_batch

    if num_processes > 1:
        assert distributed.initialize(coordinator_address=f"127.0.0.1:{port}", num_processes=num_processes,
                                      process_id=process_id)
    assert jax.process_count() == num_processes and jax.device_count() == num_processes
    canvas = (64, 208)
    model = lccnet_from_config({"input_hw": (64, 128), "width": 0.25, "max_displacement": 4})
    optim = ml_collections.ConfigDict(dict(learning_rate=3e-4, weight_decay=5e-6, b1=0.9, b2=0.999, eps=1e-3,
                                           schedule="constant", boundaries=(), decay_factor=0.5, warmup_steps=0))
    tx, _ = state_lib.make_optimizer(optim, total_steps=STEPS)
    train_step = step_lib.make_train_step(model, tx, max_translation_m=1.5, max_rotation_deg=20.0, canvas_hw=canvas)
    with jax.default_device(jax.local_devices()[0]):  # the same initial state, computed in every process
        host_state = jax.device_get(jax.jit(lambda: state_lib.create_train_state(jax.random.PRNGKey(0), model, tx))())
    mesh = distributed.make_mesh()
    state = distributed.replicate(host_state, mesh)
    step = distributed.jit_train_step(train_step, mesh, state)
    rng = np.random.default_rng(0)
    per_process = distributed.local_batch_size(GLOBAL_BATCH, mesh)
    losses = []
    for _ in range(STEPS):
        full = random_batch(rng, batch_size=GLOBAL_BATCH, num_points=1024, canvas_hw=canvas)
        rows = slice(process_id * per_process, (process_id + 1) * per_process)
        batch = distributed.global_batch({k: full[k][rows] for k in step_lib.TRAIN_KEYS}, mesh)
        assert batch["image"].shape[0] == GLOBAL_BATCH
        if num_processes > 1 and not losses:
            # Compile first, then meet at a coordinator barrier: under load one
            # process can finish compiling long after the other, and gloo's
            # context set-up inside the first collective waits only 30 s.
            step = step.lower(state, batch, np.float32(3e-4)).compile()
            from jax._src import distributed as jax_distributed

            jax_distributed.global_state.client.wait_at_barrier("lccnet_compiled", 600_000)
        state, metrics = step(state, batch, np.float32(3e-4))
        losses.append(float(metrics["loss"]))
    local = lambda x: np.asarray(x.addressable_data(0))
    trees = {"params": state.params, "batch_stats": state.batch_stats}
    out = {f"final/{jax.tree_util.keystr(p)}": local(v) for p, v in jax.tree_util.tree_leaves_with_path(trees)}
    init = {"params": host_state.params, "batch_stats": host_state.batch_stats}
    out.update({f"init/{jax.tree_util.keystr(p)}": np.asarray(v) for p, v in jax.tree_util.tree_leaves_with_path(init)})
    np.savez(out_path, losses=np.array(losses), **out)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_processes_equal_one_process(tmp_path):
    port = _free_port()
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               JAX_COMPILATION_CACHE_DIR=str(pathlib.Path(tempfile.gettempdir()) / "lccnet_jax_test_xla_cache"))
    env.pop("XLA_FLAGS", None)
    runs = [(0, 2), (1, 2), (0, 1)]
    procs = [
        subprocess.Popen([sys.executable, __file__, str(pid), str(n), str(port), str(tmp_path / f"{pid}_of_{n}.npz")],
                         env=env, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        for pid, n in runs
    ]
    try:
        logs = [p.communicate(timeout=600)[0] for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    for p, log in zip(procs, logs):
        assert p.returncode == 0, log[-3000:]
    a, b, single = (np.load(tmp_path / f"{pid}_of_{n}.npz") for pid, n in runs)
    names = [k for k in single.files if k.startswith("final/")]
    assert len(names) > 50
    for name in names:  # one replicated state on both processes
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    np.testing.assert_allclose(a["losses"], single["losses"], rtol=1e-5)
    for name in names:
        init = single["init/" + name[len("final/"):]]
        moved = np.linalg.norm(single[name] - init)
        assert moved > 0, name
        assert np.linalg.norm(a[name] - single[name]) <= 1e-2 * moved, name
        assert np.abs(a[name] - single[name]).max() <= 3e-4, name


if __name__ == "__main__":
    _child(int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), sys.argv[4])
