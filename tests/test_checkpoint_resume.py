"""Checkpoints, resume, NaN stop, failed writes and config errors of ``train.py`` (smoke config, subprocesses).

- Kills and resume: a run killed with SIGKILL three times (inside the save
  of step 6, found by watching for orbax's temporary folder; while compiling
  after a resume; inside the save of step 9) and started again after each
  kill ends bit-identical (every array of the saved state: parameters, Adam
  moments, BatchNorm statistics, step, RNG key; and the data iterator state)
  to an uninterrupted run of the same length, and logs the same losses.
  Reference: the uninterrupted run; tolerance: exact equality.
- A save interrupted mid-way (a partial ``<step>.orbax-checkpoint-tmp`` folder)
  is ignored: loading and resuming use the previous complete step.
- A checkpoint that cannot be written (files limited to 1 MiB by
  ``RLIMIT_FSIZE``: the kernel fails the write with EFBIG, as a full disk
  fails it with ENOSPC) stops the run with one error naming the folder; the
  previous checkpoint stays loadable and equal to what was saved.
- A learning rate blown up after step 4: each non-finite step is skipped and
  logged, and ``train.max_nonfinite_steps`` of them in a row stop the run with
  a message naming the step; the last checkpoint kept (step 4) holds finite,
  unexploded parameters.
- Bad configs fail with a clear message before anything is compiled; a saved
  data position that does not fit the input pipeline is one error line.

The runs share a persistent compilation cache, so only the first compiles.
"""

from __future__ import annotations

import json
import os
import pathlib
import resource
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np
import orbax.checkpoint as ocp
import pytest

from lccnet_jax import checkpoints
from lccnet_jax.checkpoints.workdir import resolve_step

REPO = pathlib.Path(__file__).resolve().parents[1]
STEPS = 12


@pytest.fixture(scope="module")
def cache_dir():
    """Shared by the runs of this file and kept between sessions (keyed by the compiled program)."""
    return pathlib.Path(tempfile.gettempdir()) / "lccnet_jax_test_xla_cache"


def command(workdir, cache_dir, *overrides):
    return [
        sys.executable, str(REPO / "train.py"), "--config", str(REPO / "configs" / "smoke.py"),
        f"--config.workdir={workdir}", f"--config.compilation_cache_dir={cache_dir}",
        f"--config.train.steps={STEPS}", "--config.train.checkpoint_every=3", "--config.val.every=0",
        "--config.train.progress_bar=False", *overrides,
    ]


def run(workdir, cache_dir, *overrides, timeout=600):
    proc = subprocess.run(command(workdir, cache_dir, *overrides), cwd=REPO, capture_output=True, text=True,
                          timeout=timeout, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    return proc


@pytest.mark.filterwarnings("ignore:Sharding info not provided")
def restore_all(step_dir: pathlib.Path) -> dict:
    """Every array of a saved train state, as numpy, keyed by path (independent of our loaders)."""
    import jax

    tree = ocp.PyTreeCheckpointer().restore(step_dir / "state")
    return {jax.tree_util.keystr(p): np.asarray(v) for p, v in jax.tree_util.tree_flatten_with_path(tree)[0]}


def train_losses(workdir: pathlib.Path) -> dict[int, float]:
    rows = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
    return {r["step"]: r["loss"] for r in rows if r["kind"] == "train"}


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory, cache_dir):
    workdir = tmp_path_factory.mktemp("full")
    proc = run(workdir, cache_dir)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return workdir


def run_and_kill(workdir, cache_dir, moment, *, timeout=600):
    """Starts the training command and SIGKILLs it once ``moment(lines, workdir)`` is true.

    ``lines``: its stdout lines so far. Returns ``(returncode, lines, what moment saw)``.
    """
    child = subprocess.Popen(command(workdir, cache_dir), cwd=REPO, stdout=subprocess.PIPE,
                             stderr=subprocess.STDOUT, text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    lines: list[str] = []
    reader = threading.Thread(target=lambda: [lines.append(line) for line in child.stdout], daemon=True)
    reader.start()
    seen, deadline = None, time.monotonic() + timeout
    try:
        while child.poll() is None and time.monotonic() < deadline:
            seen = moment(lines, workdir)
            if seen:
                child.send_signal(signal.SIGKILL)
                break
            time.sleep(0.01)
    finally:
        if child.poll() is None and not seen:
            child.kill()
        child.wait(timeout=60)
        reader.join(timeout=60)
    return child.returncode, lines, seen


def in_save_of(step):
    """A moment: orbax's temporary folder of checkpoint ``step`` exists (the save is under way)."""
    def moment(lines, workdir):
        tmp = list((workdir / "checkpoints").glob(f"{step}.orbax-checkpoint-tmp*"))
        return [p.name for p in tmp] if tmp else None
    return moment


def after_line(text):
    def moment(lines, workdir):
        return text if any(text in line for line in lines) else None
    return moment


def test_sigkill_at_three_moments_then_resume_is_bit_identical(tmp_path, cache_dir, uninterrupted):
    """Kills inside the save of step 6, while compiling after the resume, inside the save of step 9."""
    workdir = tmp_path / "killed"
    kills = [(in_save_of(6), None), (after_line("resumed from"), 3), (in_save_of(9), 3)]
    for moment, resumed_from in kills:
        code, lines, seen = run_and_kill(workdir, cache_dir, moment)
        assert code == -signal.SIGKILL and seen, "".join(lines[-30:])
        if resumed_from is not None:
            assert any(f"resumed from {workdir / 'checkpoints' / str(resumed_from)}" in line for line in lines), lines
    # The last kill left step 9's unfinished save behind; the restart removes it and saves 9 again.
    assert list((workdir / "checkpoints").glob("9.orbax-checkpoint-tmp*"))
    proc = run(workdir, cache_dir)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert f"resumed from {workdir / 'checkpoints' / '6'}" in proc.stdout
    want = restore_all(uninterrupted / "checkpoints" / str(STEPS))
    got = restore_all(workdir / "checkpoints" / str(STEPS))
    assert set(got) == set(want) and len(want) > 100
    for name in want:
        np.testing.assert_array_equal(got[name], want[name], err_msg=name)
    # Data position: the iterator state saved with the last step equals the uninterrupted run's.
    data = lambda w: json.loads((w / "checkpoints" / str(STEPS) / "data" / "metadata").read_text())
    assert data(workdir) == data(uninterrupted)
    # Every step logged exactly the loss of the uninterrupted run (the last row of a repeated step wins).
    full, resumed = train_losses(uninterrupted), train_losses(workdir)
    assert all(resumed[s] == full[s] for s in range(1, STEPS + 1)), (resumed, full)
    assert not list((workdir / "checkpoints").glob("*orbax-checkpoint-tmp*"))


def test_partial_save_is_ignored(tmp_path, uninterrupted):
    from lccnet_jax.train.checkpoint import Checkpointer

    workdir = tmp_path / "partial"
    shutil.copytree(uninterrupted, workdir)
    ckpts = workdir / "checkpoints"
    # A save of step 15 killed half-way: orbax's temporary folder, with truncated array files.
    partial = ckpts / "15.orbax-checkpoint-tmp"
    shutil.copytree(ckpts / str(STEPS), partial)
    (partial / "commit_success.txt").unlink(missing_ok=True)  # written only when a save completes
    for f in sorted(p for p in partial.rglob("*") if p.is_file())[:3]:
        f.write_bytes(f.read_bytes()[: len(f.read_bytes()) // 2])
    assert resolve_step(workdir, "latest").name == str(STEPS)
    model, variables = checkpoints.load(workdir, step="latest")
    assert model.width == 0.25 and tuple(model.input_hw) == (64, 128)
    want = restore_all(uninterrupted / "checkpoints" / str(STEPS))
    np.testing.assert_array_equal(variables["params"]["fc1"]["kernel"], want["['params']['fc1']['kernel']"])
    # What a resumed run opens: the last complete step; the partial folder is removed on opening.
    checkpointer = Checkpointer(workdir, keep=2, config={})
    assert checkpointer.latest_step() == STEPS
    assert not partial.exists()
    checkpointer.close()


def _limit_file_size():
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit then fails with EFBIG
    resource.setrlimit(resource.RLIMIT_FSIZE, (1 << 20, 1 << 20))


def test_failed_write_stops_with_one_error_and_keeps_the_last_checkpoint(tmp_path, cache_dir, uninterrupted):
    workdir = tmp_path / "full"
    shutil.copytree(uninterrupted, workdir)
    ckpts = workdir / "checkpoints"
    proc = subprocess.run(command(workdir, cache_dir, f"--config.train.steps={STEPS + 3}"), cwd=REPO,
                          capture_output=True, text=True, timeout=600, preexec_fn=_limit_file_size)
    assert proc.returncode == 1, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "resumed from" in proc.stdout
    errors = [line for line in proc.stderr.splitlines() if line.startswith("train.py: error:")]
    assert len(errors) == 1, proc.stderr[-3000:]
    assert f"checkpoint step {STEPS + 3} in {ckpts}: File too large" in errors[0]
    assert f"last complete checkpoint is {ckpts / str(STEPS)}" in errors[0]
    assert "CheckpointWriteError" not in proc.stderr  # reported, not a traceback
    assert not list(ckpts.glob("*orbax-checkpoint-tmp*"))  # the partial save is removed
    assert resolve_step(workdir, "latest").name == str(STEPS)
    _, variables = checkpoints.load(workdir, step="latest")
    want = restore_all(uninterrupted / "checkpoints" / str(STEPS))
    np.testing.assert_array_equal(variables["params"]["fc1"]["kernel"], want["['params']['fc1']['kernel']"])


def test_a_data_position_of_another_pipeline_is_one_error_line(tmp_path, cache_dir, uninterrupted):
    """Resuming with another seed: the saved iterator position belongs to another sample stream.

    train.py reports it as one ``train.py: error:`` line naming the checkpoint
    folder and grain's reason, without a traceback, before compiling; the
    checkpoints are untouched.
    """
    workdir = tmp_path / "other_seed"
    shutil.copytree(uninterrupted, workdir)
    proc = run(workdir, cache_dir, "--config.seed=1", f"--config.train.steps={STEPS + 3}")
    assert proc.returncode == 1, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "resumed from" in proc.stdout and "compile + first step" not in proc.stdout
    errors = [line for line in proc.stderr.splitlines() if line.startswith("train.py: error:")]
    assert len(errors) == 1, proc.stderr[-3000:]
    assert f"the data position saved in {workdir / 'checkpoints'} does not fit this input pipeline" in errors[0]
    assert "does not match" in errors[0] and "in checkpoint:" in errors[0]  # grain's reason, on the same line
    assert "Traceback" not in proc.stderr and not proc.stderr.split(errors[0], 1)[1].strip()  # nothing after it
    assert resolve_step(workdir, "latest").name == str(STEPS)


def test_checkpoint_folder_that_is_a_file_is_reported(tmp_path):
    from lccnet_jax.train.checkpoint import Checkpointer, CheckpointWriteError

    (tmp_path / "checkpoints").write_text("not a folder")
    with pytest.raises(CheckpointWriteError, match=f"checkpoint folder {tmp_path / 'checkpoints'}"):
        Checkpointer(tmp_path, keep=2, config={})
    Checkpointer(tmp_path / "other", keep=2, config={}).close()  # the lock of the failed one was released
    (tmp_path / "checkpoints").unlink()
    Checkpointer(tmp_path, keep=2, config={}).close()


def test_nan_loss_stops_and_keeps_last_good_checkpoint(tmp_path, cache_dir):
    """Every update after step 4 blows up: each such step is skipped and logged, and the third in a row
    (train.max_nonfinite_steps=3) stops the run naming the last good checkpoint."""
    workdir = tmp_path / "nan"
    proc = run(workdir, cache_dir, "--config.train.steps=10", "--config.train.checkpoint_every=4",
               "--config.optim.schedule=multistep", "--config.optim.boundaries=(4,)", "--config.optim.decay_factor=1e34",
               "--config.train.max_nonfinite_steps=3")
    assert proc.returncode == 1, proc.stdout[-3000:] + proc.stderr[-3000:]
    skipped = [line for line in proc.stdout.splitlines() if "update skipped" in line]
    assert len(skipped) == 3 and "non-finite loss" in skipped[0], proc.stdout[-3000:]
    errors = [line for line in proc.stderr.splitlines() if line.startswith("train.py: error:")]
    assert len(errors) == 1 and "3 non-finite steps in a row up to step" in errors[0], proc.stderr[-3000:]
    failed = int(errors[0].split("up to step ")[1].split()[0])
    skipped_steps = [int(line.split(":")[0].split()[1]) for line in skipped]
    assert skipped_steps == [failed - 2, failed - 1, failed] and failed <= 10  # three in a row, the last one stops it
    assert failed - 2 >= 5  # the first update with the blown-up rate is update 4 (step 5); no step before it skipped
    last = resolve_step(workdir, "latest")
    assert int(last.name) == 4 and str(last) in errors[0]
    _, variables = checkpoints.load(workdir, step="latest")
    import jax

    leaves = jax.tree_util.tree_leaves(variables["params"])
    assert all(np.isfinite(v).all() for v in leaves)
    assert max(float(np.abs(v).max()) for v in leaves) < 1e3  # saved before the blow-up


NAN_RUN = ("--config.train.checkpoint_every=1", "--config.optim.schedule=multistep", "--config.optim.boundaries=(4,)",
           "--config.optim.decay_factor=1e34", "--config.train.max_nonfinite_steps=3")


def test_a_resume_inside_a_nonfinite_streak_stops_where_the_uninterrupted_run_does(tmp_path, cache_dir):
    """The count of non-finite steps in a row is saved with each checkpoint: a run stopped two skipped steps into
    the streak and resumed stops at the same step as the run that was never stopped (not two steps later)."""
    def failed_step(proc):
        errors = [line for line in proc.stderr.splitlines() if line.startswith("train.py: error:")]
        assert proc.returncode == 1 and len(errors) == 1, proc.stdout[-2000:] + proc.stderr[-2000:]
        return int(errors[0].split("up to step ")[1].split()[0])

    whole = failed_step(run(tmp_path / "whole", cache_dir, "--config.train.steps=12", *NAN_RUN))
    stopped = run(tmp_path / "cut", cache_dir, f"--config.train.steps={whole - 1}", *NAN_RUN)
    assert stopped.returncode == 0 and stopped.stdout.count("update skipped") == 2, stopped.stdout[-2000:]
    resumed = run(tmp_path / "cut", cache_dir, "--config.train.steps=12", *NAN_RUN)
    assert failed_step(resumed) == whole
    assert resumed.stdout.count("update skipped") == 1


def test_unknown_field_is_an_error(tmp_path, cache_dir):
    proc = run(tmp_path / "bad", cache_dir, "--config.train.stepz=3")
    assert proc.returncode != 0
    assert "stepz" in proc.stderr, proc.stderr[-2000:]
    assert "compile + first step" not in proc.stdout


def test_bad_configs_fail_before_compiling(tmp_path, monkeypatch, uninterrupted):
    from configs import smoke
    from lccnet_jax.train import distributed, loop

    def no_compile(*args, **kwargs):
        raise AssertionError("compiled before reporting the config error")

    monkeypatch.setattr(distributed, "jit_train_step", no_compile)
    monkeypatch.setattr(distributed, "jit_init", no_compile)

    def config(**fields):
        c = smoke.get_config()
        c.workdir = str(tmp_path / "bad")
        c.compilation_cache_dir = ""
        for name, value in fields.items():
            section, key = name.split("__")
            c[section][key] = value
        return c

    cases = [
        (config(range__max_rotation_deg=15.0), ValueError, r"range 1 is \+-1.5 m / \+-20.0 deg"),
        (config(range__index=7), ValueError, "range.index"),
        (config(train__batch_size=0), ValueError, "train.batch_size"),
        (config(model__width=-1.0), ValueError, "model.width"),
        (config(data__dataset="kitti_odometry", data__data_dir=str(tmp_path / "tfds"),
                data__manual_dir=str(tmp_path / "no_kitti")), FileNotFoundError, "has no sequences/ folder"),
    ]
    missing_init = config()
    missing_init.init_from = str(tmp_path / "nope")
    cases.append((missing_init, FileNotFoundError, "no such checkpoint folder"))
    # A checkpoint of another model (half-width towers) in the workdir.
    other = config(model__width=0.5)
    other.workdir = str(tmp_path / "other")
    shutil.copytree(uninterrupted, other.workdir)
    cases.append((other, ValueError, "does not fit this config's model/optimiser"))
    for c, error, message in cases:
        with pytest.raises(error, match=message):
            loop.train_and_evaluate(c)
