"""Variables with JSON metadata in one orbax folder, and LCCNet's JSON config.

The folder holds ``variables/`` (an orbax ``StandardSave`` of the variable
tree) and ``meta/`` (a ``JsonSave`` dict saying what the tree is). Both the
converted original checkpoints (``models.convert.save_converted``) and the
stacked export of the stage models (``evaluation.checkpoints.save_stacked``)
are such folders; only their metadata differ. Orbax writes into a temporary
folder and renames it at the end, so a folder that exists is complete.
"""

from __future__ import annotations

import json
import os
import pathlib
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from lccnet_jax.models.lccnet import LCCNet

PathLike = str | os.PathLike

# The constructor arguments that define an LCCNet's variables (dtype and fused_bn do not).
LCCNET_CONFIG_KEYS = ("input_hw", "width", "max_displacement", "dense_features", "fc_features", "head_features")


def lccnet_config(model: LCCNet) -> dict[str, Any]:
    """The JSON-able constructor arguments of an ``LCCNet`` (tuples as lists)."""
    cfg = {k: getattr(model, k) for k in LCCNET_CONFIG_KEYS}
    return {k: list(v) if isinstance(v, tuple) else v for k, v in cfg.items()}


def lccnet_from_config(config: Mapping[str, Any]) -> LCCNet:
    """``LCCNet`` from :func:`lccnet_config`'s dict (lists back to tuples; missing keys take the defaults).

    Raises:
      ValueError: a key that is not one of ``LCCNET_CONFIG_KEYS``.
    """
    unknown = sorted(set(config) - set(LCCNET_CONFIG_KEYS))
    if unknown:
        raise ValueError(f"unknown model config keys {unknown}; known: {list(LCCNET_CONFIG_KEYS)}")
    return LCCNet(**{k: tuple(v) if isinstance(v, list) else v for k, v in config.items()})


def abstract_variables(model, *inputs) -> dict[str, Any]:
    """Shapes and dtypes of ``model.init(key, *inputs, train=False)``, without computing it."""
    return dict(jax.eval_shape(lambda: model.init(jax.random.key(0), *inputs, train=False)))


def lccnet_abstract_variables(model: LCCNet) -> dict[str, Any]:
    """:func:`abstract_variables` of an LCCNet at its own input size."""
    h, w = model.input_hw
    return abstract_variables(model, jnp.zeros((1, h, w, 3)), jnp.zeros((1, h, w, 1)))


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


def is_saved_folder(path: PathLike) -> bool:
    """True when ``path`` has the ``meta/`` and ``variables/`` of :func:`save_with_meta`."""
    path = pathlib.Path(path)
    return (path / "meta").is_dir() and (path / "variables").is_dir()


def peek_meta(path: PathLike) -> dict[str, Any] | None:
    """The metadata dict of a saved folder, read as plain JSON (``None`` if absent or unreadable)."""
    try:
        meta = json.loads((pathlib.Path(path) / "meta" / "metadata").read_text())
    except (ValueError, OSError):
        return None
    return meta if isinstance(meta, dict) else None


def restore_variables(path: PathLike, abstract: Any) -> dict[str, Any]:
    """The variable tree of a saved folder, restored to the shapes and dtypes of ``abstract``."""
    import orbax.checkpoint as ocp

    path = pathlib.Path(path).expanduser().absolute()
    with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as ckptr:
        restored = ckptr.restore(path, args=ocp.args.Composite(variables=ocp.args.StandardRestore(abstract)))
    return dict(restored["variables"])
