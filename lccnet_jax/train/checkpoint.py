"""Training checkpoints (orbax) and loading trained variables for inference.

Layout of a workdir::

    workdir/config.json              the run's config (JSON)
    workdir/checkpoints/<step>/      one orbax checkpoint per saved step:
        state/   TrainState (params, batch_stats, opt_state, step, key)
        data/    {"iterator": grain iterator state}   (JSON)
        config/  the config (JSON), so a checkpoint folder is self-describing
        meta/    {"step", "val_score", validation metrics}  (JSON)

Saves are atomic: orbax writes ``<step>.orbax-checkpoint-tmp-*`` and renames it
when complete, so a run killed mid-save leaves the previous checkpoint
intact (leftover temporary folders are ignored and removed on the next
start). Kept: the last ``keep`` checkpoints plus the one with the lowest
validation score (``val_score``, see :mod:`lccnet_jax.train.loop`).
"""

from __future__ import annotations

import json
import logging
import os
import pathlib
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp
from orbax.checkpoint.checkpoint_managers import preservation_policy as pp

PathLike = str | os.PathLike

CHECKPOINTS = "checkpoints"
CONFIG_JSON = "config.json"


class _QuietOrbax(logging.Filter):
    """Drops orbax's expected warnings: saves without validation metrics, read-only loading."""

    _EXPECTED = ("did not provide metrics", "read_only=True", "is read only")

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        return not any(e in message for e in self._EXPECTED)


logging.getLogger("absl").addFilter(_QuietOrbax())


def _score(metrics: dict) -> float:
    return float(metrics["val_score"])


def _manager(directory: PathLike, *, keep: int = 3, read_only: bool = False) -> ocp.CheckpointManager:
    policy = pp.AnyPreservationPolicy(
        [pp.LatestN(n=max(int(keep), 1)), pp.BestN(get_metric_fn=_score, reverse=True, n=1, keep_checkpoints_without_metrics=False)]
    )
    options = ocp.CheckpointManagerOptions(
        preservation_policy=policy,
        best_fn=_score,
        best_mode="min",
        create=not read_only,
        read_only=read_only,
        cleanup_tmp_directories=not read_only,
    )
    handlers = {
        "state": ocp.StandardCheckpointHandler(),
        **{name: ocp.JsonCheckpointHandler() for name in ("data", "config", "meta")},
    }
    return ocp.CheckpointManager(os.fspath(directory), options=options, item_handlers=handlers)


class Checkpointer:
    """Saves and restores the training state of one workdir.

    Args:
      workdir: the run's folder.
      keep: how many of the latest checkpoints to keep (the best is kept too).
      config: the run's config as a JSON-able dict (saved in every checkpoint).
    """

    def __init__(self, workdir: PathLike, *, keep: int, config: dict):
        self.workdir = pathlib.Path(workdir).expanduser().resolve()  # orbax wants absolute paths
        self.config = config
        self.manager = _manager(self.workdir / CHECKPOINTS, keep=keep)

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def save(self, step: int, state: Any, *, data_state: bytes | None, metrics: dict | None = None) -> None:
        """Saves ``state`` (and where the data iterator is) as checkpoint ``step``.

        ``metrics`` (with ``val_score``) marks a validated checkpoint, a candidate
        for the best one.
        """
        meta = {"step": int(step), **({k: float(v) for k, v in metrics.items()} if metrics else {})}
        iterator = data_state.decode("utf-8") if isinstance(data_state, bytes) else data_state
        self.manager.save(
            int(step),
            args=ocp.args.Composite(
                state=ocp.args.StandardSave(state),
                data=ocp.args.JsonSave({"iterator": iterator}),
                config=ocp.args.JsonSave(self.config),
                meta=ocp.args.JsonSave(meta),
            ),
            metrics=meta if metrics else None,
            force=True,
        )

    def restore(self, abstract_state: Any, step: int | None = None) -> tuple[Any, bytes | None, int]:
        """Restores checkpoint ``step`` (default the latest) onto ``abstract_state``'s shapes and shardings.

        Returns:
          ``(state, data_state, step)``.

        Raises:
          FileNotFoundError: no checkpoint.
          ValueError: the checkpoint does not fit the model / optimiser of this config.
        """
        step = self.latest_step() if step is None else int(step)
        if step is None:
            raise FileNotFoundError(f"no checkpoint in {self.workdir / CHECKPOINTS}")
        where = self.workdir / CHECKPOINTS / str(step)
        check_compatible(self.manager, step, abstract_state, where=where)
        try:
            restored = self.manager.restore(
                step,
                args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract_state), data=ocp.args.JsonRestore()),
            )
        except (ValueError, KeyError, TypeError) as err:
            raise ValueError(f"checkpoint {where} does not fit this config's model/optimiser: {err}") from err
        iterator = restored["data"]["iterator"]
        return restored["state"], (iterator.encode("utf-8") if isinstance(iterator, str) else iterator), step

    def close(self) -> None:
        self.manager.wait_until_finished()
        self.manager.close()


def check_compatible(manager: ocp.CheckpointManager, step: int, abstract_state: Any, *, where: PathLike) -> None:
    """Raises ValueError naming every model variable whose saved shape differs from ``abstract_state``'s."""
    from lccnet_jax.train.state import shape_mismatches

    saved = _strip_metadata(manager.item_metadata(step)["state"])
    expected = {"params": abstract_state.params, "batch_stats": abstract_state.batch_stats}
    problems = shape_mismatches(expected, {k: saved.get(k, {}) for k in expected})
    if problems:
        shown = "; ".join(problems[:8]) + (f"; ... ({len(problems)} in all)" if len(problems) > 8 else "")
        raise ValueError(
            f"checkpoint {where} does not fit this config's model/optimiser: {shown}. "
            "Use another workdir, or set resume=False / a matching config."
        )


def _strip_metadata(tree: Any) -> Any:
    """orbax metadata tree -> nested dicts / lists of leaves with ``.shape``."""
    if hasattr(tree, "shape") and not hasattr(tree, "items"):
        return tree
    if hasattr(tree, "items"):
        return {k: _strip_metadata(v) for k, v in tree.items()}
    if isinstance(tree, (list, tuple)):
        return [_strip_metadata(v) for v in tree]
    return tree


# --------------------------------------------------------------------------
# Inference-side loading.


def _resolve(ckpt_dir: PathLike) -> pathlib.Path:
    path = pathlib.Path(ckpt_dir).expanduser().resolve()
    if not path.exists():
        raise FileNotFoundError(f"checkpoint folder {path} does not exist")
    if (path / CHECKPOINTS).is_dir():
        return path / CHECKPOINTS
    if (path / "state").is_dir() and path.name.isdigit():  # one step folder
        return path
    return path


def resolve_step(ckpt_dir: PathLike, step: int | str | None = None) -> pathlib.Path:
    """The folder of one saved step.

    Args:
      ckpt_dir: a workdir, its ``checkpoints/`` folder, or one step's folder.
      step: an int, ``"latest"``, ``"best"`` (lowest validation score), or
        None (best if any checkpoint was validated, else latest).

    Raises:
      FileNotFoundError: nothing saved there, or the requested step is missing.
      ValueError: a bad ``step``.
    """
    root = _resolve(ckpt_dir)
    if (root / "state").is_dir() and root.name.isdigit():
        return root
    manager = _manager(root, read_only=True)
    steps = manager.all_steps()
    if not steps:
        raise FileNotFoundError(f"no complete checkpoint in {root}")
    if step is None:
        chosen = manager.best_step() if _has_validated(root, steps) else manager.latest_step()
    elif step == "latest":
        chosen = manager.latest_step()
    elif step == "best":
        if not _has_validated(root, steps):
            raise FileNotFoundError(f"no validated checkpoint in {root} (steps {list(steps)}); use step='latest'")
        chosen = manager.best_step()
    elif isinstance(step, (int, np.integer)) and not isinstance(step, bool):
        if int(step) not in steps:
            raise FileNotFoundError(f"no checkpoint for step {step} in {root}; saved steps: {list(steps)}")
        chosen = int(step)
    else:
        raise ValueError(f"step must be an int, 'latest', 'best' or None, got {step!r}")
    return root / str(chosen)


def _has_validated(root: pathlib.Path, steps) -> bool:
    for s in steps:
        meta = root / str(s) / "meta" / "metadata"
        if meta.exists() and "val_score" in json.loads(meta.read_text()):
            return True
    return False


def read_checkpoint_config(step_dir: PathLike) -> dict:
    """The config saved with a checkpoint step (a dict)."""
    path = pathlib.Path(step_dir) / "config" / "metadata"
    if not path.exists():
        raise FileNotFoundError(f"{step_dir} has no saved config ({path} missing)")
    return json.loads(path.read_text())


def load_variables(ckpt_dir: PathLike, *, step: int | str | None = None) -> tuple[dict, dict]:
    """Trained variables for inference, as host numpy arrays.

    Args:
      ckpt_dir: a training workdir, its ``checkpoints/`` folder, or one step's folder.
      step: an int, ``"latest"``, ``"best"``, or None (best if validated, else latest).

    Returns:
      ``({"params", "batch_stats"}, model_config)``; ``model_config`` is the
      config's ``model`` section (``input_hw``, ``width``, ``max_displacement``,
      ...), ready for :func:`lccnet_jax.train.state.build_model`.
    """
    step_dir = resolve_step(ckpt_dir, step)
    config = read_checkpoint_config(step_dir)
    handler = ocp.PyTreeCheckpointer()
    metadata = handler.metadata(step_dir / "state")
    tree = getattr(metadata, "item_metadata", metadata)
    tree = getattr(tree, "tree", tree)
    subset = {k: _strip_metadata(tree[k]) for k in ("params", "batch_stats")}
    restore_args = jax.tree_util.tree_map(lambda _: ocp.RestoreArgs(restore_type=np.ndarray), subset)
    restored = handler.restore(
        step_dir / "state",
        args=ocp.args.PyTreeRestore(item=subset, restore_args=restore_args, partial_restore=True),
    )
    variables = {"params": restored["params"], "batch_stats": restored["batch_stats"]}
    model_config = dict(config["model"])
    model_config["input_hw"] = tuple(model_config["input_hw"])
    return variables, model_config


def load_model(ckpt_dir: PathLike, *, step: int | str | None = None):
    """``(model, variables)`` of a checkpoint: :func:`load_variables` plus the matching :class:`LCCNet`."""
    from lccnet_jax.train.state import build_model

    variables, model_config = load_variables(ckpt_dir, step=step)
    return build_model(model_config), variables
