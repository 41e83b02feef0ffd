"""Faults a long training job meets on disk: a damaged checkpoint, a NaN record, a full disk.

- Damaged checkpoints: a step saved by the training Checkpointer, then one of
  its files truncated, zeroed or deleted (the largest array file, the state's
  ``_METADATA``, ``meta/``): the next resume reports it in one warning line,
  moves it to ``checkpoints/.damaged/`` (kept) and restores the step before,
  equal to what was saved there (reference: the states saved, exact
  equality). ``checkpoints.load`` picks the next step the same way;
  ``load(path, step=N)`` of a damaged step is one ``DamagedCheckpointError``.
  End to end: ``train.py`` on a workdir whose newest step is damaged ends
  bit-identical to an uninterrupted run (reference: that run's saved arrays).
- A NaN record fed through the real pipeline (grain, batching, the jitted
  step): its step applies no update, the record is named and counted, and
  training goes on; the parameters equal a run in which that step's update is
  skipped by hand (reference: the train step without the NaN batch).
- A full disk (a tmpfs of fixed size): the failed save is one error line
  naming the folder, the previous step stays readable, and after space is
  freed the run resumes and ends bit-identical to an uninterrupted one.
"""

from __future__ import annotations

import json
import logging
import os
import pathlib
import shutil
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lccnet_jax import checkpoints
from lccnet_jax.errors import CheckpointError, DamagedCheckpointError
from lccnet_jax.models import LCCNetTiny
from lccnet_jax.train.checkpoint import Checkpointer
from model_fixtures import random_variables, write_training_workdir  # noqa: E402
from test_checkpoint_resume import REPO, STEPS, cache_dir, command, restore_all, run  # noqa: F401

DAMAGE = ("truncate", "zero", "delete")


def _largest_array_file(step_dir: pathlib.Path) -> pathlib.Path:
    files = [p for p in (step_dir / "state").rglob("*") if p.is_file() and p.parent.name == "d"]
    return max(files, key=lambda p: p.stat().st_size)


def damage(path: pathlib.Path, how: str) -> None:
    if how == "truncate":
        os.truncate(path, path.stat().st_size // 2)
    elif how == "zero":
        path.write_bytes(bytes(path.stat().st_size))
    else:
        path.unlink()


def _target(step_dir: pathlib.Path, which: str) -> pathlib.Path:
    return {"array": _largest_array_file(step_dir), "state metadata": step_dir / "state" / "_METADATA",
            "meta": step_dir / "meta" / "metadata"}[which]


# ----------------------------------------------------------------------------- the Checkpointer


def _state(model, seed):
    from lccnet_jax.train.state import create_train_state, make_optimizer
    from configs import smoke

    tx, _ = make_optimizer(smoke.get_config().optim, total_steps=10)
    return create_train_state(jax.random.PRNGKey(seed), model, tx, variables=random_variables(model, seed))


@pytest.fixture(scope="module")
def two_saved_steps(tmp_path_factory):
    """A workdir with steps 1 and 2 saved by the training Checkpointer (different states), and the states."""
    model = LCCNetTiny()
    states = {1: _state(model, 1), 2: _state(model, 2)}
    root = tmp_path_factory.mktemp("saved")
    ckpt = Checkpointer(root, keep=3, config={"model": {}})
    for step, state in states.items():
        ckpt.save(step, state, data_state=json.dumps({"at": step}).encode(), counts={"nonfinite_steps": step})
    ckpt.close()
    return root, model, {s: jax.device_get(v) for s, v in states.items()}


@pytest.mark.parametrize("how", DAMAGE)
@pytest.mark.parametrize("which", ["array", "state metadata", "meta"])
def test_resume_skips_a_damaged_newest_step(two_saved_steps, tmp_path, which, how):
    root, model, states = two_saved_steps
    workdir = tmp_path / "w"
    shutil.copytree(root, workdir)
    damage(_target(workdir / "checkpoints" / "2", which), how)
    lines = []
    ckpt = Checkpointer(workdir, keep=3, config={}, log=lines.append)
    abstract = jax.eval_shape(lambda: _state(model, 0))
    try:
        state, data_state, step = ckpt.restore(abstract)
    finally:
        ckpt.close()
    assert step == 1 and json.loads(data_state) == {"at": 1}
    for got, want in zip(jax.tree_util.tree_leaves(state), jax.tree_util.tree_leaves(states[1])):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    warnings = [line for line in lines if "is damaged" in line]
    assert len(warnings) == 1 and str(workdir / "checkpoints" / "2") in warnings[0], lines
    assert (workdir / "checkpoints" / ".damaged" / "2").is_dir()  # kept, not deleted
    assert not (workdir / "checkpoints" / "2").exists()


@pytest.mark.parametrize("error,named", [
    (MemoryError(), "MemoryError"), (PermissionError(13, "Permission denied", "/x/state/d/abc"), "Permission denied"),
    (OSError(5, "Input/output error"), "Input/output error"), (ValueError("sharding does not fit"), "does not fit")])
def test_an_error_that_is_not_damage_moves_nothing(two_saved_steps, tmp_path, monkeypatch, error, named):
    """Out of memory, a permission or transient I/O error, a mismatch orbax finds: the restore stops with one
    error naming it, and every step stays where it was (no .damaged/)."""
    import orbax.checkpoint as ocp

    root, model, _ = two_saved_steps
    workdir = tmp_path / "w"
    shutil.copytree(root, workdir)

    def fail(self, *args, **kwargs):
        raise error

    monkeypatch.setattr(ocp.CheckpointManager, "restore", fail)
    lines = []
    ckpt = Checkpointer(workdir, keep=3, config={}, log=lines.append)
    try:
        with pytest.raises(CheckpointError, match="does not read as damaged, so it was left in place") as info:
            ckpt.restore(jax.eval_shape(lambda: _state(model, 0)))
    finally:
        ckpt.close()
    assert not isinstance(info.value, DamagedCheckpointError)
    assert named in str(info.value) and "checkpoints/2" in str(info.value)
    assert sorted(p.name for p in (workdir / "checkpoints").iterdir()) == ["1", "2"]
    assert not [line for line in lines if "damaged" in line]


def test_a_value_changed_after_the_save_is_caught_by_the_digest(two_saved_steps, tmp_path):
    """Step 2's state files replaced by step 1's (well-formed files, other values): the digests say so."""
    root, model, _ = two_saved_steps
    workdir = tmp_path / "w"
    shutil.copytree(root, workdir)
    ckpts = workdir / "checkpoints"
    shutil.rmtree(ckpts / "2" / "state")
    shutil.copytree(ckpts / "1" / "state", ckpts / "2" / "state")
    with pytest.raises(DamagedCheckpointError, match=r"checkpoints/2 is damaged: the params read back differ"):
        checkpoints.workdir.read_variables(ckpts / "2")
    ckpt = Checkpointer(workdir, keep=3, config={})
    try:
        with pytest.raises(DamagedCheckpointError, match="differ from what was saved"):
            ckpt.restore(jax.eval_shape(lambda: _state(model, 0)), step=2)
    finally:
        ckpt.close()


def test_load_picks_the_next_step_and_names_an_asked_for_damaged_one(tmp_path, caplog):
    model = LCCNetTiny()
    workdir = tmp_path / "run"
    for step, score in ((1, 2.0), (2, 1.0)):  # step 2 validated best
        write_training_workdir(workdir, model, random_variables(model, step), num_points=300, canvas_hw=(64, 208),
                               step=step, val_score=score)
    damage(_largest_array_file(workdir / "checkpoints" / "2"), "truncate")
    with caplog.at_level(logging.WARNING):
        _, variables = checkpoints.load(workdir)
    want = random_variables(model, 1)
    np.testing.assert_array_equal(np.asarray(variables["params"]["fc1"]["kernel"]),
                                  np.asarray(want["params"]["fc1"]["kernel"]))
    warned = [r.getMessage() for r in caplog.records if "is damaged" in r.getMessage()]
    assert len(warned) == 1 and "reading the next step instead" in warned[0]
    with pytest.raises(DamagedCheckpointError) as err:
        checkpoints.load(workdir, step=2)
    assert "\n" not in str(err.value) and str(workdir / "checkpoints" / "2") in str(err.value)
    assert "cannot be read" in str(err.value)
    chain = checkpoints.load_chain([workdir])  # eval.py / calibrate: the same choice
    np.testing.assert_array_equal(np.asarray(chain.variables["params"]["fc1"]["kernel"][0]),
                                  np.asarray(want["params"]["fc1"]["kernel"]))


def test_loading_a_damaged_step_prints_nothing_but_its_error(tmp_path):
    """In a fresh process (as a user's script): the one DamagedCheckpointError, and nothing on stderr (tensorstore's
    read threads would print 'Event loop is closed' tracebacks after orbax's failed read)."""
    model = LCCNetTiny()
    workdir = tmp_path / "run"
    write_training_workdir(workdir, model, random_variables(model, 1), num_points=300, canvas_hw=(64, 208), step=1)
    damage(_largest_array_file(workdir / "checkpoints" / "1"), "truncate")
    script = ("import sys\nfrom lccnet_jax import checkpoints\nfrom lccnet_jax.errors import DamagedCheckpointError\n"
              f"try:\n    checkpoints.load({str(workdir)!r}, step=1)\n"
              "except DamagedCheckpointError as err:\n    print('raised:', err)\n")
    proc = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.stdout.startswith("raised: checkpoint ") and "is damaged" in proc.stdout, proc.stdout + proc.stderr
    assert proc.stderr == "", proc.stderr[-3000:]


# ----------------------------------------------------------------------------- train.py end to end


@pytest.fixture(scope="module")
def kept_run(tmp_path_factory, cache_dir):
    """The smoke run of test_checkpoint_resume, every checkpoint kept (steps 3, 6, 9, 12)."""
    workdir = tmp_path_factory.mktemp("kept") / "run"
    proc = run(workdir, cache_dir, "--config.train.keep_checkpoints=5")
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return workdir


def _as_after(source: pathlib.Path, workdir: pathlib.Path, step: int) -> pathlib.Path:
    """``workdir``: a copy of the run ``source`` as it stood after ``step`` (later checkpoints left out)."""
    shutil.copytree(source, workdir, ignore=lambda d, names: [
        n for n in names if pathlib.Path(d).name == "checkpoints" and n.isdigit() and int(n) > step])
    return workdir / "checkpoints"


def test_train_resumes_past_a_damaged_step_and_ends_as_an_uninterrupted_run(tmp_path, cache_dir, kept_run):
    ckpts = _as_after(kept_run, tmp_path / "damaged", STEPS - 3)
    damage(_largest_array_file(ckpts / str(STEPS - 3)), "zero")  # the newest step, damaged on disk
    proc = subprocess.run(command(ckpts.parent, cache_dir, "--config.train.keep_checkpoints=5"), cwd=REPO,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    warnings = [line for line in proc.stdout.splitlines() if "is damaged" in line]
    assert len(warnings) == 1 and f"checkpoints/{STEPS - 3}" in warnings[0], proc.stdout[-3000:]
    assert f"resumed from {ckpts / str(STEPS - 6)}" in proc.stdout
    got, want = restore_all(ckpts / str(STEPS)), restore_all(kept_run / "checkpoints" / str(STEPS))
    assert got.keys() == want.keys()
    for key in want:
        np.testing.assert_array_equal(got[key], want[key], err_msg=key)


# ----------------------------------------------------------------------------- a NaN record


def test_a_nan_record_is_skipped_named_and_counted(tmp_path, monkeypatch):
    """Record 5 of the 64 train records has a NaN point; 16 steps of 4 are one shuffled epoch, so exactly one
    step holds it."""
    from configs import smoke
    from lccnet_jax.data.random_data import RandomFrames
    from lccnet_jax.train import loop

    class WithNan(RandomFrames):
        def __getitem__(self, index):
            record = super().__getitem__(index)
            if int(index) == 5:
                record["points_cam"] = record["points_cam"].copy()
                record["points_cam"][3] = np.nan
            return record

    real_open = loop.open_sources

    def open_sources(config):
        train, val = real_open(config)
        return WithNan(len(train), image_hw=tuple(config.data.canvas_hw), num_points=config.data.num_points,
                       seed=config.seed, name="random/train"), val

    monkeypatch.setattr(loop, "open_sources", open_sources)
    c = smoke.get_config()
    c.workdir = str(tmp_path / "nan_record")
    c.train.steps = 16
    c.train.progress_bar = False
    c.train.checkpoint_every = 0
    c.val.every = 0
    logged = []
    monkeypatch.setattr(loop.Progress, "write", lambda self, text: logged.append(text))
    loop.train_and_evaluate(c)
    skipped = [line for line in logged if "update skipped" in line]
    assert len(skipped) == 1 and "record(s) 5" in skipped[0], logged
    rows = [json.loads(line) for line in (tmp_path / "nan_record" / "metrics.jsonl").read_text().splitlines()]
    train_rows = [r for r in rows if r["kind"] == "train"]
    assert train_rows[-1]["nonfinite_steps"] == 1.0
    assert all(np.isfinite(r["loss"]) for r in train_rows if "loss" in r)  # the skipped step logs no loss
    _, variables = checkpoints.load(tmp_path / "nan_record", step="latest")
    assert all(np.isfinite(np.asarray(v)).all() for v in jax.tree_util.tree_leaves(variables))

    # The reference: the same run on clean records, the step that held record 5 skipped by hand (the state kept,
    # its step counter advanced) around the compiled step. The parameters must be the same, bit for bit.
    skip_at = int(skipped[0].split(":")[0].split()[1])
    monkeypatch.setattr(loop, "open_sources", real_open)
    real_jit = loop.distributed.jit_train_step

    def jit_skipping_by_hand(fn, mesh, state):
        compiled, calls = real_jit(fn, mesh, state), []

        def step(state, batch, lr):
            calls.append(1)
            if len(calls) == skip_at:
                kept = jax.tree_util.tree_map(jnp.copy, state)  # the compiled step donates its input
                _, metrics = compiled(state, batch, lr)
                return kept.replace(step=kept.step + 1), metrics
            return compiled(state, batch, lr)

        return step

    monkeypatch.setattr(loop.distributed, "jit_train_step", jit_skipping_by_hand)
    c.workdir = str(tmp_path / "by_hand")
    loop.train_and_evaluate(c)
    _, by_hand = checkpoints.load(tmp_path / "by_hand", step="latest")
    for got, want in zip(jax.tree_util.tree_leaves(variables), jax.tree_util.tree_leaves(by_hand)):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))


def test_the_step_of_a_nan_batch_applies_no_update():
    """The jitted step on a batch with one NaN point: state unchanged but for the step counter."""
    from configs import smoke
    from lccnet_jax.data.random_data import random_batch
    from lccnet_jax.train import distributed
    from lccnet_jax.train import state as state_lib
    from lccnet_jax.train import step as step_lib

    model = LCCNetTiny()
    tx, _ = state_lib.make_optimizer(smoke.get_config().optim, total_steps=10)
    mesh = distributed.make_mesh(jax.devices()[:1])
    fresh = lambda: distributed.jit_init(lambda: state_lib.create_train_state(jax.random.PRNGKey(0), model, tx), mesh)()
    step = distributed.jit_train_step(step_lib.make_train_step(model, tx, canvas_hw=(64, 208), max_translation_m=0.5,
                                                               max_rotation_deg=5.0), mesh, jax.eval_shape(fresh))
    batch = random_batch(np.random.default_rng(0), batch_size=4, num_points=1000, canvas_hw=(64, 208))
    batch["points_cam"][2, 7] = np.nan
    state = fresh()
    before = jax.tree_util.tree_map(lambda x: np.array(x, copy=True), state)
    device = {k: batch[k] for k in step_lib.TRAIN_KEYS}
    device["index"] = np.arange(10, 14, dtype=np.int32)
    state, metrics = step(state, distributed.global_batch(device, mesh), np.float32(3e-4))
    assert not bool(metrics["finite"]) and np.asarray(metrics["finite_inputs"]).tolist() == [True, True, False, True]
    assert np.asarray(metrics["record_index"]).tolist() == [10, 11, 12, 13]
    assert int(state.step) == 1
    for name in ("params", "batch_stats", "opt_state", "key"):
        for got, want in zip(jax.tree_util.tree_leaves(getattr(state, name)),
                             jax.tree_util.tree_leaves(getattr(before, name))):
            np.testing.assert_array_equal(np.asarray(got), np.asarray(want), err_msg=name)


# ----------------------------------------------------------------------------- a full disk


@pytest.fixture()
def small_disk(tmp_path):
    """A 256 MiB tmpfs mounted for the test (root; skipped only for a user who may not mount, never in CI)."""
    mount = tmp_path / "disk"
    mount.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256m", "tmpfs", str(mount)], capture_output=True)
    if done.returncode != 0:
        why = f"cannot mount a size-limited tmpfs: {done.stderr.decode().strip()[:200]}"
        if os.geteuid() == 0 or os.environ.get("CI"):  # CI runs as root: there the test must run, not skip
            pytest.fail(why)
        pytest.skip(why + " (not root)")
    try:
        yield mount
    finally:
        subprocess.run(["umount", str(mount)], capture_output=True)


def test_full_disk_is_one_line_and_a_restart_after_freeing_space_resumes_exactly(small_disk, cache_dir, kept_run):
    ckpts = _as_after(kept_run, small_disk / "run", STEPS - 6)
    step_size = sum(p.stat().st_size for p in (ckpts / str(STEPS - 6)).rglob("*") if p.is_file())
    filler = small_disk / "filler"
    filler.write_bytes(bytes(max(shutil.disk_usage(small_disk).free - step_size // 2, 0)))  # no room for a step
    proc = subprocess.run(command(ckpts.parent, cache_dir), cwd=REPO, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 1, proc.stdout[-3000:] + proc.stderr[-3000:]
    errors = [line for line in proc.stderr.splitlines() if line.startswith("train.py: error:")]
    assert len(errors) == 1 and f"in {ckpts}: No space left on device" in errors[0], proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr
    _, variables = checkpoints.load(ckpts.parent, step="latest")  # the previous step still reads back
    want = restore_all(kept_run / "checkpoints" / str(STEPS - 6))
    np.testing.assert_array_equal(np.asarray(variables["params"]["fc1"]["kernel"]), want["['params']['fc1']['kernel']"])
    filler.unlink()  # space freed: the same command resumes and ends as the uninterrupted run
    proc = subprocess.run(command(ckpts.parent, cache_dir), cwd=REPO, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    got, want = restore_all(ckpts / str(STEPS)), restore_all(kept_run / "checkpoints" / str(STEPS))
    for key in want:
        np.testing.assert_array_equal(got[key], want[key], err_msg=key)
