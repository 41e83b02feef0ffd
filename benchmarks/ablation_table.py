"""Prints one markdown row per training run: speed, train vs validation error, and eval.py's test figures.

Each run is a training workdir (its ``metrics.jsonl``) and the ``eval.py``
output folder of the same checkpoint (its ``summary.json`` and
``per_frame.json``)::

    python benchmarks/ablation_table.py runs/a=runs/eval_a runs/b=runs/eval_b

Columns:
- steps, median samples/s of the logged training windows;
- train Et: mean translation error of the training batches over the last
  10 % of the logged steps (their own random decalibrations);
- val Et / ER: median validation error at the last validation;
- test Et / ER, X, Y, Z: eval.py medians after the last stage;
- slopes tx..rz: eval.py's correction per axis after the last stage
  (1 = the axis is left as it was, 0 = fully corrected);
- basin: share of test frames within 30 cm and 3 deg on every axis.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import statistics

from lccnet_jax.evaluation import metrics as M


def _metrics(workdir: pathlib.Path) -> tuple[list[dict], list[dict]]:
    train, val = [], []
    for line in (workdir / "metrics.jsonl").read_text().splitlines():
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue  # a line cut by a kill
        (train if record.get("kind") == "train" else val if record.get("kind") == "val" else []).append(record)
    return train, val


def row(name: str, workdir: pathlib.Path, eval_dir: pathlib.Path) -> str:
    train, val = _metrics(workdir)
    steps = max(r["step"] for r in train)
    tail = [r for r in train if r["step"] > 0.9 * steps]
    speed = statistics.median(r["samples_per_s"] for r in train if "samples_per_s" in r)
    train_t = statistics.mean(r["train_err_t_m"] for r in tail) * 100
    last_val = max(val, key=lambda r: r["step"])
    summary = json.loads((eval_dir / "summary.json").read_text())
    final = summary["single_frame"][-1]["metrics"]
    slopes = summary["correction_slopes"][-1]["slopes"]
    frames = [f for f in json.loads((eval_dir / "per_frame.json").read_text()) if not f["skipped"]]
    inside = int(M.in_basin([[f["errors"][-1][k] for k in M.METRICS] for f in frames]).sum())
    cells = [
        name, f"{steps}", f"{speed:.2f}", f"{train_t:.1f}",
        f"{last_val['err_t_cm_median']:.1f} / {last_val['err_r_deg_median']:.2f}",
        f"{final['Et_cm']['median']:.1f} / {final['ER_deg']['median']:.2f}",
        *(f"{final[k]['median']:.1f}" for k in ("X_cm", "Y_cm", "Z_cm")),
        *(f"{slopes[a]:.2f}" for a in ("tx", "ty", "tz", "rx", "ry", "rz")),
        f"{100 * inside / len(frames):.0f} %",
    ]
    return "| " + " | ".join(cells) + " |"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", help="WORKDIR=EVAL_DIR, optionally NAME:WORKDIR=EVAL_DIR")
    args = parser.parse_args()
    print("| run | steps | samples/s | train Et (cm) | val Et / ER | test Et / ER | X | Y | Z "
          "| tx | ty | tz | rx | ry | rz | in 30 cm / 3 deg |")
    print("|---|---:|---:|---:|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for spec in args.runs:
        name, _, paths = spec.rpartition(":") if ":" in spec.split("=")[0] else ("", "", spec)
        workdir, _, eval_dir = paths.partition("=")
        workdir, eval_dir = pathlib.Path(workdir).expanduser(), pathlib.Path(eval_dir).expanduser()
        print(row(name or workdir.name, workdir, eval_dir))


if __name__ == "__main__":
    main()
