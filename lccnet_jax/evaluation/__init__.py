"""Running the stage chain and scoring it: one package.

Host code throughout (numpy, files, matplotlib); the chain it runs is the
jitted :mod:`lccnet_jax.refine`.

- :mod:`~lccnet_jax.evaluation.metrics`: the one error rule (per-frame
  metrics of a residual ``E``, statistics, tables); training's validation
  uses it too;
- :mod:`~lccnet_jax.evaluation.run`: the chain over a split with fixed
  decalibrations (``eval.py``);
- :mod:`~lccnet_jax.evaluation.calibration`: the chain over a rig's own
  frames, combined into one extrinsic (``python -m lccnet_jax.calibrate``);
- :mod:`~lccnet_jax.evaluation.report`, :mod:`~lccnet_jax.evaluation.plots`:
  the written tables and figures.

The stage models come from :func:`lccnet_jax.checkpoints.load_chain`.
"""

from lccnet_jax.evaluation.metrics import (
    METRICS,
    MIN_VISIBLE_POINTS,
    STATISTICS,
    error_metrics,
    in_basin,
    residual_from_extrinsics,
    stage_names,
    stage_table,
    summarize,
)

__all__ = [
    "METRICS",
    "MIN_VISIBLE_POINTS",
    "STATISTICS",
    "error_metrics",
    "in_basin",
    "residual_from_extrinsics",
    "stage_names",
    "stage_table",
    "summarize",
]
