"""Multi-process training as train.py runs it, and what happens when a process is killed.

The end-to-end test starts ``train.py`` itself (smoke config, 4 steps, random
frames through the real grain pipeline, gloo CPU collectives over localhost,
the ``JAX_COORDINATOR_ADDRESS`` / ``JAX_NUM_PROCESSES`` / ``JAX_PROCESS_ID``
environment of a user's launch) on two processes, kills process 1 with
SIGKILL during step 3 (after the step-2 checkpoint is complete), checks that
process 0 ends by itself within a liveness bound (generous: 120 s for a
10 s ``peer_timeout_s``) with exit code ``EXIT_PEER_LOST`` and a message
naming process 1, restarts both with the same command and reads the final
checkpoint.

Reference: one ``train.py`` process with the same global batch, uninterrupted.
Tolerance: the data position (iterator state) equal; every parameter and
BatchNorm statistic within 1 % of how far the run moved it from its initial
value (Frobenius) and within one step's update (lr 3e-4) everywhere. Only
the summation order differs (gloo's all-reduce against one process's
reduction; see test_sharding.py): Adam's ``eps`` is 1e-3 in these runs so
that a gradient summed in another order cannot flip the sign of a near-zero
update (with 1e-8 every update has size lr whatever the gradient's size).
Processes that see other rows than one process (the strided layout this
replaced) end 3.5e-3 and 0.49 (parameters, BatchNorm statistics) away after
6 steps (docs/MULTIHOST.md).

The watchdog tests use an in-memory stand-in for the coordination service's
key-value store.
"""

from __future__ import annotations

import json
import os
import pathlib
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np
import pytest

from lccnet_jax.train.distributed import EXIT_PEER_LOST, PeerWatchdog

REPO = pathlib.Path(__file__).resolve().parents[1]
STEPS = 4
LIVENESS_BOUND_S = 120.0  # generous: process 0 notices the loss after peer_timeout_s = 10 s


# --------------------------------------------------------------------------
# The watchdog on an in-memory key-value store.


class FakeStore:
    """The two key-value calls of the coordination client the watchdog uses; ``down`` = service gone."""

    def __init__(self):
        self.values: dict[str, str] = {}
        self.lock = threading.Lock()
        self.down = False

    def key_value_set(self, key, value, allow_overwrite=False):
        if self.down:
            raise RuntimeError("UNAVAILABLE: Failed to send RPC to coordination service")
        with self.lock:
            assert allow_overwrite or key not in self.values
            self.values[key] = value

    def key_value_dir_get(self, prefix):
        if self.down:
            raise RuntimeError("UNAVAILABLE: Failed to send RPC to coordination service")
        with self.lock:
            return [(k, v) for k, v in self.values.items() if k.startswith(prefix)]


def _beat(store, process, seconds, *, then=None):
    """Beats for ``process`` every 0.1 s for ``seconds``, then writes ``then`` (None: just stops, as a kill)."""
    for i in range(int(seconds / 0.1)):
        store.key_value_set(f"{PeerWatchdog.PREFIX}{process}", str(i), allow_overwrite=True)
        time.sleep(0.1)
    if then is not None:
        store.key_value_set(f"{PeerWatchdog.PREFIX}{process}", then, allow_overwrite=True)


def test_watchdog_names_the_process_that_stopped_beating_not_the_one_that_finished():
    store, lost = FakeStore(), []
    watchdog = PeerWatchdog(store, process_id=0, num_processes=3, timeout_s=3.0, interval_s=0.1,
                            on_lost=lambda m: lost.append((time.monotonic(), m)))
    with watchdog:
        beats = [threading.Thread(target=_beat, args=(store, 1, 4.0)),  # then killed
                 threading.Thread(target=_beat, args=(store, 2, 1.0), kwargs=dict(then=PeerWatchdog.DONE))]
        for t in beats:
            t.start()
        for t in beats:
            t.join()
        stopped = time.monotonic()
        deadline = stopped + 30.0  # liveness bound
        while not lost and time.monotonic() < deadline:
            time.sleep(0.1)
    assert len(lost) == 1
    when, message = lost[0]
    assert when >= stopped + 2.0  # not while process 1 was beating
    assert "process 0 of 3: lost process 1: sent no heartbeat" in message and "process 2" not in message
    assert store.values[f"{PeerWatchdog.PREFIX}0"] != PeerWatchdog.DONE  # it did not finish cleanly


def test_watchdog_names_process_0_when_the_coordination_service_is_gone():
    store, lost = FakeStore(), []
    watchdog = PeerWatchdog(store, process_id=1, num_processes=2, timeout_s=30.0, interval_s=0.05, on_lost=lost.append)
    with watchdog:
        time.sleep(0.3)
        store.down = True
        deadline = time.monotonic() + 30.0
        while not lost and time.monotonic() < deadline:
            time.sleep(0.05)
    assert lost and "process 1 of 2: lost process 0: its coordination service stopped answering" in lost[0]


def test_watchdog_holds_a_failed_collective_until_it_names_the_lost_process():
    import jax

    store, lost = FakeStore(), []
    watchdog = PeerWatchdog(store, process_id=0, num_processes=2, timeout_s=1.0, interval_s=0.05, on_lost=lost.append)
    with pytest.raises(jax.errors.JaxRuntimeError, match="Gloo all-reduce failed"):
        with watchdog:
            _beat(store, 1, 0.5)  # then killed: the next all-reduce fails at once
            raise jax.errors.JaxRuntimeError("UNKNOWN: Gloo all-reduce failed: Connection reset by peer")
    assert lost and "lost process 1" in lost[0]  # reported before the error left the block


def test_watchdog_marks_a_clean_finish():
    store = FakeStore()
    with PeerWatchdog(store, process_id=1, num_processes=2, timeout_s=30.0, interval_s=0.05, on_lost=pytest.fail):
        time.sleep(0.2)
    assert store.values[f"{PeerWatchdog.PREFIX}1"] == PeerWatchdog.DONE


# --------------------------------------------------------------------------
# train.py on two processes against one.


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _train_py(workdir, *, port=None, process_id=0, num_processes=1, log):
    """Starts ``train.py`` (smoke config, 4 steps) as one process of a job; output to ``log``."""
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONUNBUFFERED="1")
    env.pop("XLA_FLAGS", None)
    if num_processes > 1:
        env.update(JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}", JAX_NUM_PROCESSES=str(num_processes),
                   JAX_PROCESS_ID=str(process_id))
    cache = pathlib.Path(tempfile.gettempdir()) / "lccnet_jax_test_xla_cache"
    command = [
        sys.executable, "train.py", "--config", "configs/smoke.py", f"--config.workdir={workdir}",
        f"--config.train.steps={STEPS}", "--config.train.checkpoint_every=2", "--config.train.keep_checkpoints=10",
        "--config.val.every=0", "--config.optim.eps=1e-3", "--config.train.progress_bar=False",
        "--config.distributed.peer_timeout_s=10", f"--config.compilation_cache_dir={cache}",
    ]
    return subprocess.Popen(command, env=env, cwd=REPO, stdout=open(log, "w"), stderr=subprocess.STDOUT)


def _wait(procs, logs_glob, *, timeout=600):
    try:
        for p in procs:
            p.wait(timeout=timeout)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    text = "\n".join(f.read_text()[-3000:] for f in sorted(logs_glob))
    assert all(p.returncode == 0 for p in procs), text


def _final(workdir):
    """The last checkpoint's parameters and BatchNorm statistics (numpy) and data position (JSON)."""
    from lccnet_jax import checkpoints

    _, variables = checkpoints.load(workdir, step=STEPS)
    data = json.loads((workdir / "checkpoints" / str(STEPS) / "data" / "metadata").read_text())
    return _leaves(variables), data


def _leaves(tree, prefix=""):
    if isinstance(tree, dict):
        return {k: v for key, sub in tree.items() for k, v in _leaves(sub, f"{prefix}/{key}").items()}
    if isinstance(tree, (list, tuple)):
        return {k: v for i, sub in enumerate(tree) for k, v in _leaves(sub, f"{prefix}/{i}").items()}
    return {prefix: np.asarray(tree)}


def _initial_variables():
    """The runs' initial parameters and statistics (config seed), as the scale of how far training moved them."""
    import jax

    from configs import smoke
    from lccnet_jax.models import lccnet_from_config
    from lccnet_jax.train.state import create_train_state, make_optimizer

    config = smoke.get_config()
    model = lccnet_from_config(config.model)
    tx, _ = make_optimizer(config.optim, total_steps=STEPS)
    state = jax.jit(lambda: create_train_state(jax.random.PRNGKey(config.seed), model, tx))()
    return _leaves(jax.device_get({"params": state.params, "batch_stats": state.batch_stats}))


def _assert_same_run(got, want, init, *, what):
    (leaves, data), (ref_leaves, ref_data) = got, want
    assert data == ref_data, f"{what}: data position differs"
    assert leaves.keys() == ref_leaves.keys() == init.keys() and len(init) > 50
    for name, ref in ref_leaves.items():
        moved = np.linalg.norm(ref - init[name])
        assert moved > 0, name
        diff = leaves[name] - ref
        assert np.linalg.norm(diff) <= 1e-2 * moved, f"{what}: {name} off by {np.linalg.norm(diff)} of {moved}"
        assert np.abs(diff).max() <= 3e-4, f"{what}: {name} off by {np.abs(diff).max()}"


def test_train_py_on_two_processes_killed_and_restarted_ends_as_one_process(tmp_path):
    logs = tmp_path / "logs"
    logs.mkdir()
    one, two = tmp_path / "one", tmp_path / "two"
    # Phase 1: the one-process reference beside a two-process job whose process 1 is killed after the
    # first checkpoint is complete (its folder renamed from the temporary one), during step 3.
    reference = [_train_py(one, log=logs / "one_0.log")]
    port = _free_port()
    job = [_train_py(two, port=port, process_id=i, num_processes=2, log=logs / f"two_{i}.log") for i in range(2)]
    try:
        deadline = time.monotonic() + 600
        while not (two / "checkpoints" / "2").is_dir():
            assert job[0].poll() is None and job[1].poll() is None, (logs / "two_0.log").read_text()[-3000:]
            assert time.monotonic() < deadline, "the job saved no checkpoint in 600 s"
            time.sleep(0.2)
        job[1].send_signal(signal.SIGKILL)
        killed_at = time.monotonic()
        rc = job[0].wait(timeout=LIVENESS_BOUND_S)  # raises TimeoutExpired: process 0 hangs
        waited = time.monotonic() - killed_at
    finally:
        for p in job:
            if p.poll() is None:
                p.kill()
    survivor = (logs / "two_0.log").read_text()
    assert rc == EXIT_PEER_LOST, survivor[-3000:]
    assert "process 0 of 2: lost process 1: sent no heartbeat" in survivor, survivor[-3000:]
    assert waited <= LIVENESS_BOUND_S
    # Phase 2: both processes restarted with the same command (and address).
    restart = [_train_py(two, port=port, process_id=i, num_processes=2, log=logs / f"restart_{i}.log")
               for i in range(2)]
    _wait(reference + restart, logs.glob("*.log"))
    resumed = [line for line in (logs / "restart_0.log").read_text().splitlines() if "resumed from" in line]
    assert resumed and int(resumed[0].rsplit("/", 1)[-1]) in range(2, STEPS), resumed
    _assert_same_run(_final(two), _final(one), _initial_variables(), what="two processes, killed and restarted")
