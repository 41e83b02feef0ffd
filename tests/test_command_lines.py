"""The four command lines end a user's mistake in one line, ``<prog>: error: ...`` on stderr, exit status 1.

Reference: the argument or file each bad command line names; a bug (an error
outside :data:`lccnet_jax.errors.USER_ERRORS`) keeps its traceback. train.py
runs once as a user runs it (a subprocess); the other cases call its ``main``
in-process with the training itself replaced, so nothing is compiled.
"""

from __future__ import annotations

import importlib.util
import os
import pathlib
import subprocess
import sys

import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs"

pytestmark = pytest.mark.filterwarnings("ignore:the load_module:DeprecationWarning")  # ml_collections


def _entry(filename: str):
    spec = importlib.util.spec_from_file_location(f"lccnet_entry_{pathlib.Path(filename).stem}", REPO / filename)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _one_error_line(err: str, prog: str) -> str:
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"{prog}: error: "), err[-3000:]
    return lines[0]


@pytest.fixture
def trained(monkeypatch):
    """train.py's main with the training replaced: the configs it was given, in order."""
    from lccnet_jax.train import loop

    seen = []
    # ml_collections loads every config file as the module "config_config"; a fresh process has none yet.
    monkeypatch.delitem(sys.modules, "config_config", raising=False)
    monkeypatch.setattr(loop, "train_and_evaluate", lambda config: seen.append(config) or {})
    monkeypatch.setattr(loop, "enable_compilation_cache", lambda path: None)
    return _entry("train.py").main, seen


def test_train_py_bad_flag_value_is_one_line(tmp_path):
    proc = subprocess.run([sys.executable, str(REPO / "train.py"), "--config.train.steps=abc"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=300, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    assert proc.returncode == 1
    line = _one_error_line(proc.stderr, "train.py")
    assert "--config.train.steps=abc" in line and "invalid literal for int()" in line
    assert proc.stdout == ""


@pytest.mark.parametrize("argv,named", [
    (["--config.train.stepz=3"], "--config.train.stepz: train has no field 'stepz'; did you mean train.steps?"),
    ([f"--config={CONFIGS / 'smoke.py'}", "--config.trian.steps=3"], "--config.trian.steps: the config has no field"),
    ([f"--config={CONFIGS / 'nope.py'}"], f"--config: [Errno 2] No such file or directory: '{CONFIGS / 'nope.py'}'"),
    ([f"--config={REPO / 'README.md'}"], f"--config: {REPO / 'README.md'} is not a Python config file"),
    ([f"--config={REPO / 'eval.py'}"], f"--config: {REPO / 'eval.py'} defines no get_config()"),
    ([f"--config={CONFIGS / 'kitti.py'}:9"], "ValueError: range index must be one of [1, 2, 3, 4, 5], got 9"),
    (["--bogus=1"], "Unknown command line flag 'bogus'"),
    (["runs/x"], "unexpected arguments: runs/x"),
])
def test_train_py_mistakes_are_one_line(trained, capsys, argv, named):
    main, seen = trained
    assert main(argv) == 1
    assert named in _one_error_line(capsys.readouterr().err, "train.py")
    assert seen == []


def test_train_py_runs_the_default_config_and_takes_overrides(trained):
    main, seen = trained
    spec = importlib.util.spec_from_file_location("common_reference", CONFIGS / "common.py")
    common = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(common)
    assert main([]) == 0
    assert seen[-1].to_dict() == common.get_config().to_dict()
    assert main(["--config", str(CONFIGS / "synthetic.py:2"), "--config.train.steps=7", "--noconfig.train.progress_bar"]) == 0
    c = seen[-1]
    assert (c.range.index, c.train.steps, c.train.progress_bar, c.init_from) == (2, 7, False, "runs/synthetic_range_1")
    assert (c.range.max_translation_m, c.range.max_rotation_deg) == (1.0, 10.0)  # the paper's range 2


def test_train_py_missing_kitti_sequence_is_one_line_and_a_bug_keeps_its_traceback(tmp_path, capsys, monkeypatch):
    from lccnet_jax.train import loop

    monkeypatch.setattr(loop, "enable_compilation_cache", lambda path: None)
    main = _entry("train.py").main
    (tmp_path / "kitti" / "sequences").mkdir(parents=True)
    argv = [f"--config={CONFIGS / 'kitti.py'}:1", f"--config.data.manual_dir={tmp_path / 'kitti'}",
            f"--config.data.data_dir={tmp_path / 'tfds'}", f"--config.workdir={tmp_path / 'run'}"]
    assert main(argv) == 1
    line = _one_error_line(capsys.readouterr().err, "train.py")
    assert f"KITTI odometry sequence folder not found: {tmp_path / 'kitti' / 'sequences'}" in line

    def bug(config):
        raise RuntimeError("a bug")

    monkeypatch.setattr(loop, "train_and_evaluate", bug)
    with pytest.raises(RuntimeError, match="a bug"):
        main([f"--config={CONFIGS / 'smoke.py'}"])


def test_eval_py_bad_flag_value_is_one_line(capsys):
    assert _entry("eval.py").main(["--checkpoints=runs/x", "--batch_size=eight"]) == 1
    line = _one_error_line(capsys.readouterr().err, "eval.py")
    assert "--batch_size=eight" in line and "invalid literal for int()" in line


def test_calibrate_bad_flag_value_is_one_line(capsys):
    from lccnet_jax import calibrate

    assert calibrate.main(["--images=a.png", "--scans=a.bin", "--num_overlays=-x"]) == 1
    line = _one_error_line(capsys.readouterr().err, "python -m lccnet_jax.calibrate")
    assert "--num_overlays=-x" in line


def test_convert_bad_flag_value_is_one_line(capsys):
    from lccnet_jax import convert

    assert convert.main(["lccnet", "a.tar", "out", "--trust_pickle=maybe"]) == 1
    line = _one_error_line(capsys.readouterr().err, "python -m lccnet_jax.convert")
    assert "--trust_pickle=maybe" in line


@pytest.mark.parametrize("entry,prog", [("eval.py", "eval.py"), ("calibrate", "python -m lccnet_jax.calibrate")])
def test_a_list_flag_written_with_spaces_is_one_line_not_a_silent_first_value(capsys, entry, prog):
    """``--checkpoints a b c``: absl reads ``a`` and leaves ``b c`` as words; the command names them instead of
    running a one-stage chain."""
    if entry == "calibrate":
        from lccnet_jax import calibrate

        main = calibrate.main
    else:
        main = _entry(entry).main
    assert main(["--checkpoints", "runs/range_1", "runs/range_2", "runs/range_3"]) == 1
    line = _one_error_line(capsys.readouterr().err, prog)
    assert "unexpected argument(s) 'runs/range_2 runs/range_3'" in line and "--flag=a --flag=b" in line
