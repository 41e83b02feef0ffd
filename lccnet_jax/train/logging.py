"""Run outputs: TensorBoard summaries, a JSON-lines metrics log, the progress bar.

Host code: files, TensorBoard and matplotlib.

Only process 0 writes (every process may call these). Files in the workdir:

- ``events.out.tfevents.*``: TensorBoard (tensorboardX) scalars and images;
- ``metrics.jsonl``: one JSON object per logged step, ``{"step", "kind",
  ...metrics}`` with ``kind`` ``"train"`` or ``"val"`` (what the learning
  curve plot reads).
"""

from __future__ import annotations

import json
import math
import os
import pathlib
import sys
import time
from typing import Mapping

import jax
import numpy as np

PathLike = str | os.PathLike


def _summary_writer_class():
    """tensorboardX's SummaryWriter, imported without torch.

    tensorboardX imports torch when it is installed (only to accept torch
    tensors, which this project never passes), which costs seconds per run;
    it is hidden during the import when nobody has imported it yet.
    """
    if "tensorboardX" in sys.modules or "torch" in sys.modules:
        from tensorboardX import SummaryWriter

        return SummaryWriter
    sys.modules["torch"] = None  # makes `import torch` raise ImportError
    try:
        from tensorboardX import SummaryWriter
    finally:
        del sys.modules["torch"]
    return SummaryWriter


def _drop_partial_line(path: pathlib.Path) -> None:
    """Cuts a last line without its newline (a run killed mid-write) so that appended rows stay parseable."""
    if not path.exists() or path.stat().st_size == 0:
        return
    data = path.read_bytes()
    if not data.endswith(b"\n"):
        with open(path, "r+b") as f:
            f.truncate(data.rfind(b"\n") + 1)


class MetricWriter:
    """Scalars and images to TensorBoard and ``metrics.jsonl`` (process 0 only)."""

    def __init__(self, workdir: PathLike, *, tensorboard: bool = True):
        self.active = jax.process_index() == 0
        self.workdir = pathlib.Path(workdir)
        self._tb = None
        self._jsonl = None
        if self.active:
            self.workdir.mkdir(parents=True, exist_ok=True)
            _drop_partial_line(self.workdir / "metrics.jsonl")
            self._jsonl = open(self.workdir / "metrics.jsonl", "a", buffering=1)
            if tensorboard:
                self._tb = _summary_writer_class()(os.fspath(self.workdir), flush_secs=30)

    def scalars(self, step: int, values: Mapping[str, float], *, kind: str) -> None:
        if not self.active:
            return
        clean = {k: float(v) for k, v in values.items()}
        self._jsonl.write(json.dumps({"step": int(step), "kind": kind, "time": time.time(), **clean}) + "\n")
        if self._tb is not None:
            for k, v in clean.items():
                if math.isfinite(v):
                    self._tb.add_scalar(f"{kind}/{k}", v, int(step))

    def images(self, step: int, images: Mapping[str, np.ndarray]) -> None:
        """``(H, W, 3)`` uint8 RGB images."""
        if not self.active or self._tb is None:
            return
        for name, image in images.items():
            self._tb.add_image(name, np.asarray(image), int(step), dataformats="HWC")

    def flush(self) -> None:
        if self._tb is not None:
            self._tb.flush()

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()
            self._tb = None
        if self._jsonl is not None:
            self._jsonl.close()
            self._jsonl = None


class Progress:
    """A tqdm bar over the train steps (process 0 only), showing loss and samples/s."""

    def __init__(self, *, total: int, initial: int, enabled: bool):
        self._bar = None
        if enabled and jax.process_index() == 0:
            from tqdm import tqdm

            self._bar = tqdm(total=total, initial=initial, unit="step", dynamic_ncols=True, smoothing=0.1)

    def update(self, n: int, **postfix) -> None:
        if self._bar is not None:
            self._bar.update(n)
            if postfix:
                self._bar.set_postfix({k: (f"{v:.4g}" if isinstance(v, float) else v) for k, v in postfix.items()})

    def write(self, message: str) -> None:
        if self._bar is not None:
            self._bar.write(message)
        elif jax.process_index() == 0:
            print(message, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()


def read_metrics(path: PathLike) -> list[dict]:
    """The rows of a ``metrics.jsonl`` file (a resumed run appends; later rows of a step win)."""
    rows: dict[tuple[str, int], dict] = {}
    for line in pathlib.Path(path).read_text().splitlines():
        if line.strip():
            row = json.loads(line)
            rows[(row["kind"], row["step"])] = row
    return sorted(rows.values(), key=lambda r: (r["kind"], r["step"]))


def plot_learning_curve(metrics_jsonl: PathLike, out_png: PathLike, *, title: str = "") -> pathlib.Path:
    """Validation median translation (cm) and rotation (deg) errors vs step, with the initial spread,
    and the median translation error per axis (X lateral, Y vertical, Z forward; camera frame).

    Args:
      metrics_jsonl: a run's ``metrics.jsonl``.
      out_png: the figure to write.
      title: figure title.

    Returns:
      The written path.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    val = [r for r in read_metrics(metrics_jsonl) if r["kind"] == "val"]
    if not val:
        raise ValueError(f"{metrics_jsonl}: no validation rows to plot")
    steps = [r["step"] for r in val]
    fig, axes = plt.subplots(1, 3, figsize=(15, 3.8))
    for ax, key, unit in ((axes[0], "err_t", "cm"), (axes[1], "err_r", "deg")):
        init = key.replace("err", "init")
        ax.plot(steps, [r[f"{key}_{unit}_median"] for r in val], "o-", label="median after one stage")
        ax.plot(steps, [r[f"{key}_{unit}_mean"] for r in val], "s--", alpha=0.6, label="mean")
        ax.plot(steps, [r[f"{init}_{unit}_median"] for r in val], ":", color="grey", label="median before (initial)")
        ax.set_xlabel("train step")
        ax.set_ylabel(f"{'translation' if key == 'err_t' else 'rotation'} error ({unit})")
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    for axis, colour in (("X", "C0"), ("Y", "C1"), ("Z", "C2")):
        rows = [r for r in val if f"err_{axis}_cm_median" in r]  # runs logged before the per-axis rows have none
        if rows:
            axes[2].plot([r["step"] for r in rows], [r[f"err_{axis}_cm_median"] for r in rows], "o-", color=colour,
                         label=f"{axis} after")
            axes[2].plot([r["step"] for r in rows], [r[f"init_{axis}_cm_median"] for r in rows], ":", color=colour,
                         label=f"{axis} before")
    axes[2].set_xlabel("train step")
    axes[2].set_ylabel("translation error per axis, median (cm)")
    axes[2].set_ylim(bottom=0)
    axes[2].grid(alpha=0.3)
    axes[2].legend(fontsize=8, ncol=3)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    out_png = pathlib.Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=120)
    plt.close(fig)
    return out_png
