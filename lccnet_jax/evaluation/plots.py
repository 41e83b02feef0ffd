"""Figures of an evaluation: error distributions per stage and LiDAR overlays.

- :func:`plot_error_distributions`: box plots (with the individual frames as
  dots) of the translation error Et and the rotation error ER after every
  stage, log scale, like the per-stage figures of LCCNet's paper. matplotlib
  with the Agg backend (no display needed).
- :func:`overlay_panel`: the LiDAR cloud drawn on the RGB image (coloured by
  depth, :func:`lccnet_jax.visualize.overlay_points`) under the initial, the
  estimated and the ground-truth extrinsic, stacked top to bottom with a label
  on each.
"""

from __future__ import annotations

import os
import pathlib
from typing import Sequence

import cv2
import numpy as np

from lccnet_jax.visualize import overlay_points, save_png

PathLike = str | os.PathLike


def plot_error_distributions(
    path: PathLike,
    per_stage_errors: np.ndarray,
    *,
    stage_labels: Sequence[str],
    title: str = "",
) -> pathlib.Path:
    """Writes a PNG with two panels: Et (cm) and ER (deg) per stage.

    Args:
      path: output ``.png``.
      per_stage_errors: ``(K + 1, N, 8)`` metrics (``Et`` at index 0, ``ER`` at 4).
      stage_labels: ``K + 1`` x-axis labels.
      title: figure title.
    """
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    errors = np.asarray(per_stage_errors, np.float64)
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, 2, figsize=(4 + 1.2 * errors.shape[0], 4), constrained_layout=True)
    rng = np.random.default_rng(0)
    for ax, col, label in ((axes[0], 0, "translation error Et (cm)"), (axes[1], 4, "rotation error ER (deg)")):
        data = [np.maximum(errors[k, :, col], 1e-4) for k in range(errors.shape[0])]
        if errors.shape[1]:
            ax.boxplot(data, showfliers=False, widths=0.5)
            for k, d in enumerate(data, start=1):
                ax.scatter(k + rng.uniform(-0.15, 0.15, d.size), d, s=4, alpha=0.4, color="tab:blue")
        ax.set_xticks(range(1, len(stage_labels) + 1), list(stage_labels), rotation=30)
        ax.set_yscale("log")
        ax.set_ylabel(label)
        ax.grid(True, which="both", axis="y", alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _label(image: np.ndarray, text: str) -> np.ndarray:
    out = image.copy()
    scale = max(0.4, image.shape[1] / 1600.0)
    thickness = max(1, int(round(2 * scale)))
    (w, h), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thickness)
    org = (6, h + 6)
    cv2.rectangle(out, (0, 0), (w + 12, h + base + 10), (0, 0, 0), thickness=-1)
    cv2.putText(out, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), thickness, cv2.LINE_AA)
    return out


def overlay_panel(
    image_rgb: np.ndarray,
    K: np.ndarray,
    clouds: Sequence[np.ndarray],
    labels: Sequence[str],
    *,
    max_depth_m: float = 80.0,
    radius: int = 1,
) -> np.ndarray:
    """The same image with different clouds drawn on it, stacked vertically.

    Args:
      image_rgb: ``(H, W, 3)`` uint8 RGB at native size.
      K: ``(3, 3)`` intrinsics.
      clouds: camera-frame clouds ``(N_i, 3)`` (e.g. under the initial,
        estimated and true extrinsics).
      labels: one caption per cloud.
      max_depth_m, radius: as :func:`lccnet_jax.visualize.overlay_points`.

    Returns:
      ``(len(clouds) * H, W, 3)`` uint8.
    """
    if len(clouds) != len(labels) or not clouds:
        raise ValueError(f"overlay_panel: need one label per cloud, got {len(clouds)} clouds and {len(labels)} labels")
    rows = [
        _label(overlay_points(image_rgb, np.asarray(c), np.asarray(K), max_depth_m=max_depth_m, radius=radius), text)
        for c, text in zip(clouds, labels)
    ]
    return np.concatenate(rows, axis=0)


def save_overlay_panel(path: PathLike, *args, **kwargs) -> pathlib.Path:
    """:func:`overlay_panel` written as a PNG."""
    return save_png(path, overlay_panel(*args, **kwargs))
