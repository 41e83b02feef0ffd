"""Calibrate a camera-LiDAR rig: refine an initial extrinsic from image + scan pairs.

Usage::

    # explicit files (any number of pairs, in matching order)
    python -m lccnet_jax.calibrate --images=a.png --images=b.png --scans=a.bin --scans=b.bin \\
        --calib=rig.json --checkpoints=stages_export --out_dir=calib_out
    # a KITTI-layout folder (velodyne/*.bin + image_2/*.png, calib.txt)
    python -m lccnet_jax.calibrate --kitti_dir=~/kitti/odometry/sequences/00 --frames=0,10,20 \\
        --checkpoints=runs/synthetic_range_{1,2,3,4,5}
    # the network chain, then the targetless edge alignment (lccnet_jax.align)
    python -m lccnet_jax.calibrate ... --checkpoints=... --refine
    # the edge alignment alone, from the initial extrinsic in --calib
    python -m lccnet_jax.calibrate --kitti_dir=... --frames=0,1,2,3,4,5,6,7,8,9 --refine

Inputs (readers: :mod:`lccnet_jax.data.rig`): scans as KITTI ``.bin`` or
``.npy``; images anything OpenCV reads, at most the canvas; ``--calib`` a JSON
``{"K", "T_cam_lidar"}`` or a KITTI calib file (default with ``--kitti_dir``:
its ``calib.txt``); ``--checkpoints`` the stage models, in any form
:func:`lccnet_jax.checkpoints.load` reads. Points per cloud and the canvas are
the checkpoints' training values unless ``--num_points`` / ``--canvas_hw``
override them (logged). ``--refine`` polishes the result (the network's, or
without ``--checkpoints`` the initial extrinsic) by edge alignment over all
frames; the scans must then be in scan order, as KITTI's ``.bin`` files are.
``--deskew`` (KITTI raw drives) first moves every scan to the instant the
scanner faced forward, by the frame's OXTS ego motion.
Writes ``calibration.json`` and ``overlay_<frame>.png`` (see
:mod:`lccnet_jax.evaluation.calibration`).
"""

from __future__ import annotations

import pathlib
import sys

import numpy as np
from absl import flags

from lccnet_jax import cli
from lccnet_jax.errors import ConfigError

PROG = "python -m lccnet_jax.calibrate"


def _flags() -> flags.FlagValues:
    fv = cli.new_flags()
    cli.define_rig_flags(fv, calib_help="JSON {K, T_cam_lidar} or KITTI calib file: K and the initial extrinsic")
    cli.define_chain_flags(fv, required=False)
    flags.DEFINE_bool("refine", False, "after the network chain (or from --calib's extrinsic alone, without "
                      "--checkpoints), refine by targetless edge alignment over all frames", flag_values=fv)
    flags.DEFINE_float("search_deg", 0.0, "with --refine: first search the rotation over +-this many degrees per axis "
                       "(a tape-measure guess: 12), then align at the fine levels (align.search)", flag_values=fv)
    flags.DEFINE_float("translation_starts_m", 0.0, "with --search_deg: also align from the searched pose shifted "
                       "by +-this along each camera axis and keep the best (a translation guess off by tens of cm: "
                       "0.25)", flag_values=fv)
    flags.DEFINE_bool("deskew", False, "move each scan's points to the instant the scanner faced forward by the "
                      "frame's ego motion (KITTI raw drives: <drive>/oxts/data/ and <date>/calib_imu_to_velo.txt; "
                      "lccnet_jax.geometry.deskew_points)", flag_values=fv)
    flags.DEFINE_integer("batch_size", 4, "frames per compiled call", flag_values=fv)
    flags.DEFINE_integer("num_overlays", 10, "overlay images written", flag_values=fv)
    flags.DEFINE_string("out_dir", "calib_out", "output folder", flag_values=fv)
    return fv


def _main(argv) -> int:
    fv = _flags()
    if cli.parse(fv, argv, prog=PROG, doc=__doc__) is None:
        return 0
    from lccnet_jax.align import HOLD_WEAK_AFTER_NETWORK
    from lccnet_jax.data.kitti import deskew_scan, raw_scan_motion, read_image_rgb
    from lccnet_jax.data.rig import read_calibration, read_scan
    from lccnet_jax.evaluation.calibration import (calibrate, convergence_line, initial_result, refine_geometrically,
                                                   write_calibration)

    if not fv.checkpoints and not fv.refine:
        raise ConfigError("pass --checkpoints (the stage models), or --refine to refine the initial extrinsic by "
                          "edge alignment alone")
    image_paths, scan_paths, calib = cli.rig_pairs(fv, calib_from_kitti_dir=True)
    K, T_init = read_calibration(calib)
    images, scans = [read_image_rgb(p) for p in image_paths], [read_scan(p) for p in scan_paths]
    if fv.deskew:
        scans = [deskew_scan(s, raw_scan_motion(p)) for s, p in zip(scans, scan_paths)]
    names = [p.stem for p in image_paths]
    np.set_printoptions(precision=6, suppress=True)
    if fv.checkpoints:
        chain, inputs, _ = cli.load_chain(fv)
        result = calibrate(chain.model, chain.variables, images, scans, K, T_init, names=names,
                           num_points=inputs.num_points, canvas_hw=inputs.canvas_hw, resample=inputs.resample,
                           batch_size=fv.batch_size)
        _print_network(result)
        T_start = np.asarray(result["calibrated"]["T_cam_lidar"])
    else:
        result = initial_result(images, scans, K, T_init, names=names)
        T_start = T_init
    if fv.refine:
        geo = result["geometric_refinement"] = refine_geometrically(
            images, scans, K, T_start, names=names, progress=lambda line: print(line, file=sys.stderr, flush=True),
            search_deg=fv.search_deg, translation_starts_m=fv.translation_starts_m,
            hold_weak_below=HOLD_WEAK_AFTER_NETWORK if fv.checkpoints else 0.0)
        _print_pose("refined T_cam_lidar (edge alignment)", geo["refined"])
        change = geo["change_from_start"]
        print(f"refinement moved it {change['translation_cm']:.2f} cm, {change['rotation_deg']:.3f} deg; "
              f"unused frames: {[u['frame'] for u in geo['unused_frames']] or 'none'}; Hessian eigenvalues "
              f"(m, rad): {np.round(geo['observability']['eigenvalues'], 3).tolist()}")
        line = convergence_line(geo)
        if line:
            print(line)
    paths = write_calibration(pathlib.Path(fv.out_dir).expanduser(), result, num_overlays=fv.num_overlays)
    print(f"wrote {', '.join(p.name for p in paths)} to {fv.out_dir}")
    return 0


def _print_pose(title: str, pose: dict) -> None:
    print(f"{title}:\n" + str(np.asarray(pose["T_cam_lidar"])))
    print(f"translation (m): {np.round(pose['translation_m'], 4).tolist()}  quaternion (w,x,y,z): "
          f"{np.round(pose['quaternion_wxyz'], 6).tolist()}  roll/pitch/yaw (deg): "
          f"{np.round(pose['roll_pitch_yaw_deg'], 3).tolist()}")


def _print_network(result: dict) -> None:
    spread, change = result["spread"], result["change_from_initial"]
    _print_pose("calibrated T_cam_lidar", result["calibrated"])
    print(f"change from initial: {change['translation_cm']:.2f} cm, {change['rotation_deg']:.3f} deg; spread over "
          f"{spread['num_frames']} frames: median deviation {spread['deviation_cm']['median']:.2f} cm / "
          f"{spread['deviation_deg']['median']:.3f} deg")


main = cli.entry_point(PROG, _main)


if __name__ == "__main__":
    sys.exit(main())
