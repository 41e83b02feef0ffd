"""Evaluate the stage chain on a split with fixed decalibrations (see docs/EVALUATION.md).

    python eval.py --checkpoints=runs/synthetic_range_{1,2,3,4,5} --out_dir=eval_out
    python eval.py --checkpoints=stages_export --dataset=kitti_odometry --manual_dir=~/kitti/odometry
    python eval.py --checkpoints=runs/synthetic_range_1 --single_range=3 --num_frames=50
    python eval.py --checkpoints=kitti_iter{1,2,3,4,5}.tar --kitti_root=~/kitti/odometry --sequence=00

Points per cloud and the canvas default to the checkpoints' training values
(a training workdir's config, a stacked export's metadata, the original's
KITTI preparation for a ``.tar``); ``--num_points`` / ``--canvas_hw`` override
them, and the override is logged and recorded in summary.json.
"""

from __future__ import annotations

import pathlib
import sys

from absl import flags

from lccnet_jax import cli
from lccnet_jax.errors import ConfigError

PROG = "eval.py"


def _flags() -> flags.FlagValues:
    fv = cli.new_flags()
    cli.define_chain_flags(fv)
    cli.define_source_flags(fv)
    for name, default, help_ in (
        ("export_stacked", None, "also write the stacked stage variables to this folder"),
        ("decalibration_csv", None, "id,tx,ty,tz,rx,ry,rz file (created with --seed when absent)"),
        ("out_dir", "eval_out", "output folder"),
    ):
        flags.DEFINE_string(name, default, help_, flag_values=fv)
    for name, default, help_ in (
        ("seed", 0, "seed of a generated decalibration file, of point crops and of --rig_rotation_deg"),
        ("multi_frame_trials", 10, "fixed miscalibrations for the multi-frame median (0 = off)"),
        ("multi_frame_frames", 100, "frames per multi-frame trial"),
        ("num_overlays", 3, "overlay images written"),
        ("timing_repeats", 5, "calls per latency median (0: compile time only)"),
        ("refine_frames", 10, "with --refine: frames of each multi-frame trial given to the edge alignment"),
    ):
        flags.DEFINE_integer(name, default, help_, flag_values=fv)
    flags.DEFINE_bool("refine", False, "add a 'refined' row: the targetless edge alignment (lccnet_jax.align) after "
                      "the last stage, each frame alone and over each multi-frame trial's first --refine_frames "
                      "frames", flag_values=fv)
    flags.DEFINE_enum("refine_start", "chain", ["chain", "initial"], "with --refine: start the alignment from the "
                      "chain's estimate (row 'refined') or from the initial decalibrated extrinsic, the network unused "
                      "(row 'aligned': the alignment alone from the same starts)", flag_values=fv)
    flags.DEFINE_enum("image_source", "own", ["own", "shifted", "blank"], "the image each frame carries: its own, "
                      "another frame's (--image_shift) or a blank one; the cloud and decalibration stay the frame's "
                      "(the image-reliance check, docs/EVALUATION.md)", flag_values=fv)
    flags.DEFINE_float("max_translation_m", 1.5, "range of a generated decalibration file", flag_values=fv)
    flags.DEFINE_float("max_rotation_deg", 20.0, "range of a generated decalibration file", flag_values=fv)
    return fv


def _main(argv) -> int:
    fv = _flags()
    if cli.parse(fv, argv, prog=PROG, doc=__doc__) is None:
        return 0
    from lccnet_jax import checkpoints
    from lccnet_jax.data import decal_csv
    from lccnet_jax.evaluation import run as ev

    if fv.refine and fv.refine_frames < 1:
        raise ConfigError(f"--refine_frames must be >= 1, got {fv.refine_frames}")
    out_dir = pathlib.Path(fv.out_dir).expanduser()
    chain, inputs, overrides = cli.load_chain(fv)
    if fv.export_stacked:
        checkpoints.save_stacked(fv.export_stacked, chain, force=True)
    n, batches = cli.open_batches(fv, inputs, seed=fv.seed, image_source=fv.image_source)
    csv_path = pathlib.Path(fv.decalibration_csv) if fv.decalibration_csv else out_dir / decal_csv.decalibration_filename(
        max_rotation_deg=fv.max_rotation_deg, max_translation_m=fv.max_translation_m)
    params = decal_csv.load_or_create_decalibrations(
        csv_path, n, max_translation_m=fv.max_translation_m, max_rotation_deg=fv.max_rotation_deg, seed=fv.seed,
        allow_extra_rows=True)
    run = ev.evaluate(chain.model, chain.variables, batches, params, ev.EvalOptions(
        batch_size=fv.batch_size, max_frames=fv.num_frames, multi_frame_trials=fv.multi_frame_trials,
        multi_frame_frames=fv.multi_frame_frames, num_overlays=fv.num_overlays, timing_repeats=fv.timing_repeats,
        resample=inputs.resample, refine={} if fv.refine else None, refine_frames=fv.refine_frames,
        refine_start=fv.refine_start))
    config = dict(fv.flag_values_dict(), builder_config=cli.builder_config(fv.dataset, fv.builder_config), stage_sources=chain.sources,
                  inputs=dict(inputs.to_json(), origin=inputs.origin), input_overrides=overrides,
                  decalibration_csv=str(csv_path), num_records=n)
    paths = ev.write_outputs(out_dir, run, config=config)
    print(paths["table_md"].read_text(), end="")
    print(f"wrote {', '.join(sorted(p.name for p in paths.values()))} to {out_dir}")
    return 0


main = cli.entry_point(PROG, _main)


if __name__ == "__main__":
    sys.exit(main())
