"""Evaluate the stage chain on a split with fixed decalibrations (see docs/EVALUATION.md).

    python eval.py --checkpoints runs/synthetic_range_{1,2,3,4,5} --out_dir eval_out
    python eval.py --checkpoints stages_export --dataset kitti_odometry --manual_dir ~/kitti/odometry
    python eval.py --checkpoints runs/synthetic_range_1 --single_range 3 --num_frames 50
    python eval.py --checkpoints kitti_iter1.tar ... kitti_iter5.tar --kitti_root ~/kitti/odometry --sequence 00
"""

from __future__ import annotations

import argparse
import pathlib
import sys


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    a = p.add_argument
    a("--checkpoints", nargs="+", required=True, help="one checkpoint per stage (largest range first), or one stacked export")
    a("--single_range", type=int, default=None, metavar="K", help="use the single checkpoint for K stages")
    a("--step", default=None, help="training step to load: an int, 'best' or 'latest' (default: best if validated)")
    a("--export_stacked", default=None, help="also write the stacked stage variables to this folder")
    a("--dataset", default="lccnet_synthetic",
      help="TFDS builder lccnet_synthetic (default) or kitti_odometry; or 'random' (noise frames, smoke tests)")
    a("--builder_config", default=None,
      help="TFDS builder config (default: 'cpu' for lccnet_synthetic, the one train.py's default trains on; "
           "the builder's default otherwise)")
    a("--data_dir", default="~/tensorflow_datasets", help="TFDS data folder")
    a("--manual_dir", default=None, help="kitti_odometry: the folder holding sequences/ (to build)")
    a("--split", default="test")
    a("--kitti_root", default=None, help="read a KITTI odometry folder directly instead of a TFDS dataset")
    a("--sequence", default="00", help="with --kitti_root: the sequence")
    a("--num_frames", type=int, default=0, help="evaluate the first N records only (0 = all)")
    a("--decalibration_csv", default=None, help="id,tx,ty,tz,rx,ry,rz file (created with --seed when absent)")
    a("--max_translation_m", type=float, default=1.5)
    a("--max_rotation_deg", type=float, default=20.0)
    a("--seed", type=int, default=0, help="seed of a generated decalibration file and of point crops")
    a("--batch_size", type=int, default=8)
    a("--num_points", type=int, default=131072, help="points per cloud after padding / cropping")
    a("--canvas_hw", type=int, nargs=2, default=(384, 1280), metavar=("H", "W"))
    a("--multi_frame_trials", type=int, default=10, help="fixed miscalibrations for the multi-frame median (0 = off)")
    a("--multi_frame_frames", type=int, default=100, help="frames per multi-frame trial")
    a("--num_overlays", type=int, default=3)
    a("--timing_repeats", type=int, default=5)
    a("--out_dir", default="eval_out")
    args = p.parse_args(argv)
    if args.builder_config is None and args.dataset == "lccnet_synthetic":
        args.builder_config = "cpu"  # what train.py's default trains on
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    from lccnet_jax import evaluate as ev
    from lccnet_jax.data import decal_csv
    from lccnet_jax.evaluation.checkpoints import load_stages, save_stacked

    step = int(args.step) if args.step and args.step.isdigit() else args.step
    out_dir = pathlib.Path(args.out_dir).expanduser()
    try:
        model, stacked, sources = load_stages(args.checkpoints, repeat=args.single_range, step=step)
        if args.export_stacked:
            save_stacked(args.export_stacked, model, stacked, sources=sources, force=True)
        n, batches = ev.open_batches(
            dataset=args.dataset, split=args.split, batch_size=args.batch_size, num_points=args.num_points,
            canvas_hw=tuple(args.canvas_hw), seed=args.seed, data_dir=args.data_dir, builder_config=args.builder_config,
            manual_dir=args.manual_dir, kitti_root=args.kitti_root, sequence=args.sequence, num_frames=args.num_frames)
        csv_path = pathlib.Path(args.decalibration_csv) if args.decalibration_csv else out_dir / \
            decal_csv.decalibration_filename(max_rotation_deg=args.max_rotation_deg, max_translation_m=args.max_translation_m)
        params = decal_csv.load_or_create_decalibrations(
            csv_path, n, max_translation_m=args.max_translation_m, max_rotation_deg=args.max_rotation_deg,
            seed=args.seed, allow_extra_rows=True)
        run = ev.evaluate(model, stacked, batches, params, batch_size=args.batch_size, max_frames=args.num_frames,
                          multi_frame_trials=args.multi_frame_trials, multi_frame_frames=args.multi_frame_frames,
                          num_overlays=args.num_overlays, timing_repeats=args.timing_repeats)
    except (FileNotFoundError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    config = dict(vars(args), stage_sources=sources, decalibration_csv=str(csv_path), num_records=n)
    paths = ev.write_outputs(out_dir, run, config=config)
    print(paths["table_md"].read_text(), end="")
    print(f"wrote {', '.join(sorted(p.name for p in paths.values()))} to {out_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
