"""Evaluation pieces: error metrics and tables, report files, figures, stage checkpoints.

The driver that runs the chain over a split is :mod:`lccnet_jax.evaluate`;
the command lines are ``eval.py`` and ``python -m lccnet_jax.calibrate``.
"""

from lccnet_jax.evaluation.metrics import (
    METRICS,
    MIN_VISIBLE_POINTS,
    STATISTICS,
    error_metrics,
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
    "residual_from_extrinsics",
    "stage_names",
    "stage_table",
    "summarize",
]
