"""Training checkpoints (orbax): saving and resuming a run.

The layout of a workdir is described (and read for inference) in
:mod:`lccnet_jax.checkpoints.workdir`; loading a trained model is
:func:`lccnet_jax.checkpoints.load`.

Saves are atomic: orbax writes ``<step>.orbax-checkpoint-tmp-*`` and renames it
when complete, so a run killed mid-save leaves the previous checkpoint
intact (leftover temporary folders are ignored and removed on the next
start). Kept: the last ``keep`` checkpoints plus the one with the lowest
validation score (``val_score``, see :mod:`lccnet_jax.train.loop`).
"""

from __future__ import annotations

import os
import pathlib
from typing import Any

import orbax.checkpoint as ocp
from orbax.checkpoint.checkpoint_managers import preservation_policy as pp

from lccnet_jax.checkpoints.workdir import CHECKPOINTS, CONFIG_JSON, strip_metadata
from lccnet_jax.errors import CheckpointError

PathLike = str | os.PathLike

__all__ = ["CHECKPOINTS", "CONFIG_JSON", "Checkpointer", "check_compatible"]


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
          CheckpointError: the checkpoint does not fit the model / optimiser of this config.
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
            raise CheckpointError(f"checkpoint {where} does not fit this config's model/optimiser: {err}") from err
        iterator = restored["data"]["iterator"]
        return restored["state"], (iterator.encode("utf-8") if isinstance(iterator, str) else iterator), step

    def close(self) -> None:
        self.manager.wait_until_finished()
        self.manager.close()


def check_compatible(manager: ocp.CheckpointManager, step: int, abstract_state: Any, *, where: PathLike) -> None:
    """Raises CheckpointError naming every model variable whose saved shape differs from ``abstract_state``'s."""
    from lccnet_jax.train.state import shape_mismatches

    saved = strip_metadata(manager.item_metadata(step)["state"])
    expected = {"params": abstract_state.params, "batch_stats": abstract_state.batch_stats}
    problems = shape_mismatches(expected, {k: saved.get(k, {}) for k in expected})
    if problems:
        shown = "; ".join(problems[:8]) + (f"; ... ({len(problems)} in all)" if len(problems) > 8 else "")
        raise CheckpointError(
            f"checkpoint {where} does not fit this config's model/optimiser: {shown}. "
            "Use another workdir, or set resume=False / a matching config."
        )
