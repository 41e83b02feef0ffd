"""Exported folders: variables with JSON metadata in one orbax folder.

A folder holds ``variables/`` (an orbax ``StandardSave`` of the variable
tree) and ``meta/`` (a ``JsonSave`` dict saying what the tree is). Two kinds:

- a *converted* original checkpoint (``python -m lccnet_jax.convert``):
  ``{"format_version": 1, "kind": "lccnet" | "resnet18", "source", "config"}``;
- a *stacked export* of the stage models (``eval.py --export_stacked``):
  ``{"format": "lccnet_jax.stacked_stages", "version": 1, "num_stages",
  "model", "sources", "inputs"}``, the variables with a leading stage axis.

Orbax writes into a temporary folder and renames it at the end, so a folder
that exists is complete.
"""

from __future__ import annotations

import json
import os
import pathlib
from typing import Any, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from lccnet_jax.errors import CheckpointError
from lccnet_jax.models.lccnet import (
    LCCNet,
    abstract_variables,
    lccnet_abstract_variables,
    lccnet_config,
    lccnet_from_config,
)
from lccnet_jax.models.resnet import ResNet18

PathLike = str | os.PathLike

CONVERTED_VERSION = 1
CONVERTED_KINDS = ("lccnet", "resnet18")
STACKED_FORMAT = "lccnet_jax.stacked_stages"
STACKED_VERSION = 1


def save_with_meta(out_dir: PathLike, variables: Mapping[str, Any], meta: Mapping[str, Any], *,
                   force: bool = False) -> pathlib.Path:
    """Writes ``variables`` (as numpy) and ``meta`` (JSON) to ``out_dir``, atomically.

    Raises:
      FileExistsError: ``out_dir`` exists and ``force`` is false.
    """
    import orbax.checkpoint as ocp

    out_dir = pathlib.Path(out_dir).expanduser().absolute()
    if out_dir.exists() and not force:
        raise FileExistsError(f"output directory exists: {out_dir} (use force=True / --force to overwrite)")
    tree = jax.tree_util.tree_map(np.asarray, dict(variables))
    with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as ckptr:
        ckptr.save(out_dir, args=ocp.args.Composite(variables=ocp.args.StandardSave(tree),
                                                    meta=ocp.args.JsonSave(dict(meta))), force=force)
    return out_dir


def is_folder(path: PathLike) -> bool:
    """True when ``path`` has the ``meta/`` and ``variables/`` of :func:`save_with_meta`."""
    path = pathlib.Path(path)
    return (path / "meta").is_dir() and (path / "variables").is_dir()


def peek_meta(path: PathLike) -> dict[str, Any] | None:
    """The metadata dict of a folder, read as plain JSON (``None`` if absent or unreadable)."""
    try:
        meta = json.loads((pathlib.Path(path) / "meta" / "metadata").read_text())
    except (ValueError, OSError):
        return None
    return meta if isinstance(meta, dict) else None


def is_stacked(path: PathLike) -> bool:
    """True for a folder written by :func:`save_stacked`."""
    meta = peek_meta(path)
    return meta is not None and meta.get("format") == STACKED_FORMAT


def restore_variables(path: PathLike, abstract: Any) -> dict[str, Any]:
    """The variable tree of a folder, restored to the shapes and dtypes of ``abstract``."""
    import orbax.checkpoint as ocp

    path = pathlib.Path(path).expanduser().absolute()
    with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as ckptr:
        restored = ckptr.restore(path, args=ocp.args.Composite(variables=ocp.args.StandardRestore(abstract)))
    return dict(restored["variables"])


# ----------------------------------------------------------------------------- converted originals


def save_converted(out_dir: PathLike, variables: Mapping[str, Any], *, kind: str,
                   config: Mapping[str, Any], source: str = "", force: bool = False) -> pathlib.Path:
    """Writes converted variables and their model config (``kind`` ``"lccnet"`` or ``"resnet18"``), atomically."""
    if kind not in CONVERTED_KINDS:
        raise CheckpointError(f"kind must be one of {CONVERTED_KINDS}, got {kind!r}")
    meta = {"format_version": CONVERTED_VERSION, "kind": kind, "source": str(source),
            "config": {k: list(v) if isinstance(v, tuple) else v for k, v in config.items()}}
    return save_with_meta(out_dir, variables, meta, force=force)


def read_converted(path: PathLike) -> tuple[Any, dict[str, Any]]:
    """``(model, variables)`` of a converted folder: an ``LCCNet`` or a ``ResNet18(stem="rgb")``."""
    meta = peek_meta(path)
    if meta is None or meta.get("format_version") != CONVERTED_VERSION or meta.get("kind") not in CONVERTED_KINDS:
        raise CheckpointError(f"{path}: unsupported converted checkpoint metadata {meta}")
    if meta["kind"] == "lccnet":
        try:
            model = lccnet_from_config(meta["config"])
        except (TypeError, ValueError) as err:
            raise CheckpointError(f"{path}: bad model config {meta['config']}: {err}") from None
        abstract = lccnet_abstract_variables(model)
    else:
        model = ResNet18(stem="rgb", **meta["config"])
        abstract = abstract_variables(model, jnp.zeros((1, 64, 64, 3)))
    return model, restore_variables(path, abstract)


# ----------------------------------------------------------------------------- stacked export


def save_stacked(out_dir: PathLike, model: LCCNet, stacked_variables: Mapping[str, Any], *,
                 inputs: Mapping[str, Any], sources: Sequence[str] = (), ranges: Sequence[Any] = (),
                 force: bool = False) -> pathlib.Path:
    """Writes the stacked stage variables (leading axis = stage), the model config, the input preparation and
    each stage's training range (``(max_translation_m, max_rotation_deg)`` or None)."""
    k = {int(np.shape(x)[0]) for x in jax.tree_util.tree_leaves(stacked_variables)}
    if len(k) != 1:
        raise CheckpointError(f"stacked variables need one leading stage axis, got sizes {sorted(k)}")
    meta = {"format": STACKED_FORMAT, "version": STACKED_VERSION, "num_stages": k.pop(),
            "model": lccnet_config(model), "sources": [str(s) for s in sources], "inputs": dict(inputs),
            "ranges": [list(map(float, r)) if r is not None else None for r in ranges]}
    return save_with_meta(out_dir, stacked_variables, meta, force=force)


def read_stacked(path: PathLike) -> tuple[LCCNet, dict[str, Any], dict[str, Any]]:
    """``(model, stacked variables, meta)`` of a :func:`save_stacked` folder."""
    meta = peek_meta(path)
    if meta is None or meta.get("format") != STACKED_FORMAT:
        raise CheckpointError(f"{path}: not a stacked export (no meta/ with format {STACKED_FORMAT!r})")
    if meta.get("version") != STACKED_VERSION:
        raise CheckpointError(f"{path}: unsupported stacked export version {meta.get('version')}")
    try:
        model = lccnet_from_config(meta["model"])
    except (TypeError, ValueError, KeyError) as err:
        raise CheckpointError(f"{path}: bad model config in the stacked export: {err}") from None
    k = int(meta["num_stages"])
    abstract = jax.tree_util.tree_map(lambda s: jax.ShapeDtypeStruct((k,) + s.shape, s.dtype),
                                      lccnet_abstract_variables(model))
    return model, restore_variables(path, abstract), meta
