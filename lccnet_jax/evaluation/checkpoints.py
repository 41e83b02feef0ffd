"""Loading the stage models for refinement, and the stacked export.

A stage checkpoint may be

- a training workdir, its ``checkpoints/`` folder or one step folder
  (:func:`lccnet_jax.train.checkpoint.load_variables`; the best validated step
  by default, see ``step``);
- a converted original checkpoint (``python -m lccnet_jax.convert lccnet
  kitti_iterK.tar OUT``: a folder with ``meta/`` and ``variables/``);
- an original ``.tar`` file (needs torch; converted on the fly).

All stages must share one model configuration. A *stacked export*
(:func:`save_stacked`) holds the stacked variables of all stages (leading axis
= stage) with the model configuration and the sources, in one orbax folder
(``meta/`` with ``{"format": "lccnet_jax.stacked_stages", ...}`` and
``variables/``), so that evaluation and calibration load a single path.
"""

from __future__ import annotations

import os
import pathlib
from typing import Any, Sequence

import jax

from lccnet_jax.models import LCCNet, saved
from lccnet_jax.refine import num_stages, stack_variables

PathLike = str | os.PathLike

STACKED_FORMAT = "lccnet_jax.stacked_stages"
STACKED_VERSION = 1


model_config = saved.lccnet_config  # LCCNet -> JSON-able constructor arguments
model_from_config = saved.lccnet_from_config


def is_stacked_export(path: PathLike) -> bool:
    """True for a folder written by :func:`save_stacked`."""
    meta = saved.peek_meta(path)
    return meta is not None and meta.get("format") == STACKED_FORMAT


def load_stage(path: PathLike, *, step: int | str | None = None) -> tuple[LCCNet, dict]:
    """One stage's ``(model, variables)`` from any supported checkpoint (see the module docstring).

    Raises:
      FileNotFoundError: ``path`` does not exist or holds no checkpoint.
    """
    path = pathlib.Path(path).expanduser()
    if not path.exists():
        raise FileNotFoundError(f"stage checkpoint not found: {path}")
    if path.is_file():
        if path.suffix not in (".tar", ".pth", ".pt"):
            raise ValueError(f"stage checkpoint {path}: a file must be an original LCCNet .tar (got {path.suffix!r})")
        from lccnet_jax.models import lccnet_from_checkpoint

        model, variables = lccnet_from_checkpoint(path)
        return model, variables
    if saved.is_saved_folder(path) and not is_stacked_export(path):
        from lccnet_jax.models import load_converted_model

        model, variables = load_converted_model(path)
        if not isinstance(model, LCCNet):
            raise ValueError(f"stage checkpoint {path} holds a {type(model).__name__}, not an LCCNet")
        return model, variables
    if is_stacked_export(path):
        raise ValueError(f"{path} is a stacked export of several stages; pass it as the only checkpoint (--stacked)")
    from lccnet_jax.train.checkpoint import load_variables
    from lccnet_jax.train.state import build_model

    variables, cfg = load_variables(path, step=step)
    return build_model(cfg), variables


def load_stages(
    paths: Sequence[PathLike], *, repeat: int | None = None, step: int | str | None = None
) -> tuple[LCCNet, dict, list[str]]:
    """Loads and stacks the stage models.

    Args:
      paths: one checkpoint per stage, in order (largest range first); or a
        single stacked export.
      repeat: with a single (non-stacked) checkpoint, use it for this many
        stages (the original's single-range mode).
      step: which training step to load (see :func:`load_stage`).

    Returns:
      ``(model, stacked_variables, sources)``.

    Raises:
      ValueError: no path, configurations that differ between stages, or
        ``repeat`` with several paths.
    """
    paths = [pathlib.Path(p).expanduser() for p in paths]
    if not paths:
        raise ValueError("need at least one stage checkpoint")
    if len(paths) == 1 and is_stacked_export(paths[0]):
        model, stacked, sources = load_stacked(paths[0])
        if repeat not in (None, 1):
            raise ValueError(f"repeat={repeat} does not apply to a stacked export ({paths[0]})")
        return model, stacked, sources
    if repeat is not None and len(paths) != 1:
        raise ValueError(f"repeat={repeat} needs exactly one checkpoint, got {len(paths)}")
    loaded = [load_stage(p, step=step) for p in paths]
    model = loaded[0][0]
    for p, (m, _) in zip(paths[1:], loaded[1:]):
        if model_config(m) != model_config(model):
            raise ValueError(
                f"stage checkpoint {p} has model config {model_config(m)}, stage 1 ({paths[0]}) has {model_config(model)}"
            )
    variables = [v for _, v in loaded]
    if repeat is not None:
        variables = variables * int(repeat)
    sources = [str(p) for p in paths] * (int(repeat) if repeat else 1)
    return model, stack_variables(variables), sources


def save_stacked(out_dir: PathLike, model: LCCNet, stacked_variables: dict, *, sources: Sequence[str] = (),
                 force: bool = False) -> pathlib.Path:
    """Writes the stacked stage variables and the model config as one orbax folder."""
    meta = {"format": STACKED_FORMAT, "version": STACKED_VERSION, "num_stages": num_stages(stacked_variables),
            "model": model_config(model), "sources": [str(s) for s in sources]}
    return saved.save_with_meta(out_dir, stacked_variables, meta, force=force)


def load_stacked(path: PathLike) -> tuple[LCCNet, dict, list[str]]:
    """Reads :func:`save_stacked`'s folder: ``(model, stacked_variables, sources)``."""
    path = pathlib.Path(path).expanduser().absolute()
    if not is_stacked_export(path):
        raise FileNotFoundError(f"not a stacked export (no meta/ with format {STACKED_FORMAT!r}): {path}")
    meta = saved.peek_meta(path)
    if meta.get("version") != STACKED_VERSION:
        raise ValueError(f"{path}: unsupported stacked export version {meta.get('version')}")
    model = model_from_config(meta["model"])
    k = int(meta["num_stages"])
    abstract = jax.tree_util.tree_map(lambda s: jax.ShapeDtypeStruct((k,) + s.shape, s.dtype),
                                      saved.lccnet_abstract_variables(model))
    return model, saved.restore_variables(path, abstract), list(meta.get("sources", []))
