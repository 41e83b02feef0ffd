"""Peak memory of an evaluation with the edge alignment, against the number of frames.

Usage:
  python benchmarks/bench_eval_memory.py --checkpoints ~/lccnet_runs/chain/synthetic_range_1 \\
      [--frames 50 500] [--builder_config cpu_randomized] [--split train]

Each size runs in its own process (``evaluation.run.evaluate`` with
``refine``, as ``eval.py --refine``), and prints its peak resident memory
(``ru_maxrss``), the wall time, and what the frames' images and clouds
alone would take if the evaluation kept them all until the end. The
alignment runs as frames come and keeps only the multi-frame trials'
frames (record index < ``--multi_frame_frames``), so the peak should not grow
with the split. The alignment is cut to one round of a few steps here
(``--adam_steps``): its memory does not depend on the step count, and the
figure of interest is the growth with frames.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time


def _child(args) -> None:
    import numpy as np

    from lccnet_jax import checkpoints
    from lccnet_jax.data import decal_csv
    from lccnet_jax.evaluation import run as ev

    chain = checkpoints.load_chain(args.checkpoints)
    n, batches = ev.open_batches(
        dataset="lccnet_synthetic", split=args.split, batch_size=args.batch_size,
        num_points=chain.inputs.num_points, canvas_hw=chain.inputs.canvas_hw, seed=0,
        data_dir=args.data_dir, builder_config=args.builder_config, num_frames=args.frames)
    params = decal_csv.generate_decalibrations(n, max_translation_m=1.5, max_rotation_deg=20.0, seed=0)
    frame_bytes = []

    def counted(it):
        for batch in it:
            h, w = batch["native_hw"][0]
            frame_bytes.append(int(h) * int(w) * 3 + int(batch["valid"][0].sum()) * 3 * 4)
            yield batch

    t0 = time.perf_counter()
    run = ev.evaluate(chain.model, chain.variables, counted(batches), params, ev.EvalOptions(
        batch_size=args.batch_size, max_frames=args.frames, multi_frame_trials=1,
        multi_frame_frames=args.multi_frame_frames, num_overlays=1, timing_repeats=0, resample=chain.inputs.resample,
        refine={"rounds": 1, "adam_steps": args.adam_steps, "lbfgs_steps": 1}, refine_frames=2))
    wall = time.perf_counter() - t0
    rss_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(json.dumps({"frames": int(run.indices.size), "peak_rss_mib": round(rss_mib, 1), "wall_s": round(wall, 1),
                      "kept_frames_would_take_mib": round(float(np.mean(frame_bytes)) * run.indices.size / 2**20, 1)}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoints", nargs="+", required=True)
    ap.add_argument("--frames", type=int, nargs="+", default=[50, 500])
    ap.add_argument("--builder_config", default="cpu_randomized")
    ap.add_argument("--split", default="train")
    ap.add_argument("--data_dir", default="~/tensorflow_datasets")
    ap.add_argument("--batch_size", type=int, default=8)
    ap.add_argument("--multi_frame_frames", type=int, default=10)
    ap.add_argument("--adam_steps", type=int, default=3)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        args.frames = args.frames[0]
        _child(args)
        return
    print("frames  peak RSS (MiB)  wall (s)  images+clouds if kept (MiB)")
    for frames in args.frames:
        cmd = [sys.executable, __file__, "--child", "--frames", str(frames), "--checkpoints", *args.checkpoints,
               "--builder_config", args.builder_config, "--split", args.split, "--data_dir", args.data_dir,
               "--batch_size", str(args.batch_size), "--multi_frame_frames", str(args.multi_frame_frames),
               "--adam_steps", str(args.adam_steps)]
        out = subprocess.run(cmd, check=True, capture_output=True, text=True, env=dict(os.environ))
        r = json.loads(out.stdout.strip().splitlines()[-1])
        print(f"{r['frames']:6d}  {r['peak_rss_mib']:14.1f}  {r['wall_s']:8.1f}  {r['kept_frames_would_take_mib']:27.1f}",
              flush=True)


if __name__ == "__main__":
    main()
