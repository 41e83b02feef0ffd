"""Calibrate a camera-LiDAR rig: refine an initial extrinsic from image + scan pairs.

Usage::

    # explicit files (any number of pairs, in matching order)
    python -m lccnet_jax.calibrate --images a.png b.png --scans a.bin b.bin \\
        --calib rig.json --checkpoints stages_export --out_dir calib_out
    # a KITTI-layout folder (velodyne/*.bin + image_2/*.png, calib.txt)
    python -m lccnet_jax.calibrate --kitti_dir ~/kitti/odometry/sequences/00 --frames 0 10 20 \\
        --checkpoints runs/synthetic_range_{1,2,3,4,5}

Inputs:

- scans: KITTI ``.bin`` (float32 x, y, z, reflectance) or ``.npy`` ``(N, >=3)``,
  LiDAR frame, metres; the ego box ``|x|, |y| <= 3 m`` is dropped as in
  training;
- images: anything OpenCV reads, native size, at most the canvas
  (384x1280 by default);
- ``--calib``: a JSON file ``{"K": 3x3, "T_cam_lidar": 4x4}`` (pixels, metres;
  ``T_cam_lidar`` maps LiDAR points into the camera) or a KITTI calib file
  (odometry ``calib.txt`` with ``P2`` and ``Tr``, or an object calib file);
  with ``--kitti_dir`` the folder's ``calib.txt`` is the default;
- ``--checkpoints``: the stage models (see :mod:`lccnet_jax.evaluation.checkpoints`).

Each frame is refined by the stage chain from the initial extrinsic; the
result is the multi-frame median (:func:`lccnet_jax.refine.se3_median`) of the
per-frame estimates after the last stage. Written to ``out_dir``:
``calibration.json`` (the 4x4, translation, quaternion (w, x, y, z),
roll/pitch/yaw, the per-stage medians, every frame's estimate and its
deviation from the median, and the spread), and ``overlay_<frame>.png``
(points under the initial and the refined extrinsic, stacked).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import warnings
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from lccnet_jax.data.kitti import EGO_HALF_EXTENT_M, outside_ego_box, read_image_rgb, read_velodyne_bin
from lccnet_jax.evaluation import report
from lccnet_jax.evaluation.metrics import METRICS, MIN_VISIBLE_POINTS, error_metrics
from lccnet_jax.geometry import CANVAS_HW, NEAR_PLANE_M, matrix_to_quat, project_points, roll_pitch_yaw, visible_mask
from lccnet_jax.refine import multi_frame_median, refine
from lccnet_jax.visualize import save_overlay_panel

PathLike = str | os.PathLike


# ----------------------------------------------------------------------------- inputs


def _check_K(K, where: str) -> np.ndarray:
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"{where}: K must be a 3x3 matrix, got shape {K.shape}")
    if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]):
        raise ValueError(f"{where}: K must be finite with positive focal lengths and last row [0, 0, 1], got {K.tolist()}")
    return K


def _check_extrinsic(T, where: str) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape == (3, 4):
        T = np.vstack([T, [0.0, 0.0, 0.0, 1.0]])
    if T.shape != (4, 4):
        raise ValueError(f"{where}: T_cam_lidar must be 4x4 (or 3x4), got shape {T.shape}")
    R = T[:3, :3]
    if not np.isfinite(T).all() or not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0 \
            or not np.allclose(T[3], [0, 0, 0, 1]):
        raise ValueError(f"{where}: T_cam_lidar is not a rigid transform (rotation not orthonormal, or bad last row)")
    return T


def read_calibration(path: PathLike) -> tuple[np.ndarray, np.ndarray]:
    """``(K (3, 3), T_cam_lidar (4, 4))`` float64 from a JSON or KITTI calib file.

    Raises:
      FileNotFoundError: no such file.
      ValueError: missing keys, wrong shapes, a non-rigid extrinsic.
    """
    path = pathlib.Path(path).expanduser()
    if not path.is_file():
        raise FileNotFoundError(f"calibration file not found: {path}")
    if path.suffix.lower() == ".json":
        try:
            data = json.loads(path.read_text())
        except ValueError as err:
            raise ValueError(f"calibration file {path}: not valid JSON ({err})") from None
        missing = [k for k in ("K", "T_cam_lidar") if not isinstance(data, dict) or k not in data]
        if missing:
            raise ValueError(f"calibration file {path}: missing keys {missing} (expected {{\"K\": 3x3, \"T_cam_lidar\": 4x4}})")
        try:
            K, T = np.asarray(data["K"], np.float64), np.asarray(data["T_cam_lidar"], np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"calibration file {path}: K and T_cam_lidar must be numeric nested lists") from None
    else:
        from lccnet_jax.data.kitti_calib import object_calibration, odometry_calibration, read_calib_file

        keys = read_calib_file(path)
        K, T = (odometry_calibration(path) if "Tr" in keys else object_calibration(path))
    return _check_K(K, f"calibration file {path}"), _check_extrinsic(T, f"calibration file {path}")


def read_scan(path: PathLike) -> np.ndarray:
    """``(N, 3)`` float32 LiDAR points from a KITTI ``.bin`` or a ``.npy`` file."""
    path = pathlib.Path(path).expanduser()
    if path.suffix.lower() == ".npy":
        if not path.is_file():
            raise FileNotFoundError(f"scan not found: {path}")
        pts = np.load(path, allow_pickle=False)
        if pts.ndim != 2 or pts.shape[1] < 3 or pts.shape[0] == 0:
            raise ValueError(f"scan {path}: expected an (N, 3) or (N, 4) array, got shape {pts.shape}")
        pts = pts[:, :3].astype(np.float32)
        return pts[np.isfinite(pts).all(axis=1)]
    return read_velodyne_bin(path)[:, :3]


def kitti_dir_pairs(folder: PathLike, frames: Sequence[str] = ()) -> tuple[list[pathlib.Path], list[pathlib.Path]]:
    """Image and scan paths of a KITTI-layout folder (``image_2/*.png``, ``velodyne/*.bin``).

    Args:
      folder: e.g. ``sequences/00`` or an object ``training`` folder.
      frames: frame names (``"000042"``) or numbers; default every frame with both files.
    """
    folder = pathlib.Path(folder).expanduser()
    image_dir, scan_dir = folder / "image_2", folder / "velodyne"
    for d in (image_dir, scan_dir):
        if not d.is_dir():
            raise FileNotFoundError(f"KITTI-layout folder {folder}: {d.name}/ not found")
    if frames:
        names = [f"{int(f):06d}" if str(f).isdigit() and len(str(f)) < 6 else str(f) for f in frames]
    else:
        names = sorted({p.stem for p in scan_dir.glob("*.bin")} & {p.stem for p in image_dir.glob("*.png")})
        if not names:
            raise FileNotFoundError(f"KITTI-layout folder {folder}: no frame has both velodyne/*.bin and image_2/*.png")
    return [image_dir / f"{n}.png" for n in names], [scan_dir / f"{n}.bin" for n in names]


# ----------------------------------------------------------------------------- calibration


def _rotation_summary(T: np.ndarray) -> dict:
    q = np.asarray(matrix_to_quat(jnp.asarray(T[:3, :3], jnp.float32)), np.float64)
    rpy = np.rad2deg(np.asarray(roll_pitch_yaw(jnp.asarray(T, jnp.float32)), np.float64))
    return {"T_cam_lidar": T.tolist(), "translation_m": T[:3, 3].tolist(), "quaternion_wxyz": q.tolist(),
            "roll_pitch_yaw_deg": rpy.tolist()}


def _deviation(T_a: np.ndarray, T_b: np.ndarray) -> np.ndarray:
    """``(..., 2)``: translation difference (cm) and rotation angle (deg) between extrinsics (axes broadcast)."""
    angle_deg = error_metrics(T_a @ np.linalg.inv(T_b))[..., METRICS.index("ER_deg")]
    return np.stack([np.linalg.norm(T_a[..., :3, 3] - T_b[..., :3, 3], axis=-1) * 100.0, angle_deg], axis=-1)


def calibrate(
    model,
    stacked_variables: dict,
    images: Sequence[np.ndarray],
    scans: Sequence[np.ndarray],
    K: np.ndarray,
    T_init: np.ndarray,
    *,
    names: Sequence[str] | None = None,
    num_points: int = 131072,
    canvas_hw: tuple[int, int] = CANVAS_HW,
    batch_size: int = 4,
    seed: int = 0,
) -> dict:
    """Refines ``T_init`` on every frame and combines the estimates.

    Args:
      model, stacked_variables: the stage chain.
      images: ``(H, W, 3)`` uint8 RGB per frame.
      scans: ``(N_i, 3)`` LiDAR points per frame, metres.
      K: ``(3, 3)`` intrinsics; T_init: ``(4, 4)`` initial ``T_cam_lidar``.
      names: frame names for messages and the result.

    Returns:
      A JSON-able dict (see the module docstring) plus ``"_frames"``: the
      kept frames' ``(name, image, points_lidar)`` for overlays.

    Raises:
      ValueError: mismatched counts, a bad K / extrinsic, an image larger than
        the canvas, a scan with every point behind the camera, or no frame with
        more than 10 visible points.
    """
    from lccnet_jax.data.pipeline import fit_points, place_on_canvas

    if len(images) != len(scans):
        raise ValueError(f"got {len(images)} images but {len(scans)} scans; pass one scan per image")
    if not images:
        raise ValueError("no image + scan pair given")
    names = list(names) if names is not None else [str(i) for i in range(len(images))]
    K = _check_K(K, "intrinsics")
    T_init = _check_extrinsic(T_init, "initial extrinsic")
    kept, skipped, examples = [], [], []
    for name, image, scan in zip(names, images, scans):
        image = np.asarray(image)
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(f"frame {name}: image must be (H, W, 3) uint8, got {image.shape} {image.dtype}")
        if image.shape[0] > canvas_hw[0] or image.shape[1] > canvas_hw[1]:
            raise ValueError(f"frame {name}: image {image.shape[1]}x{image.shape[0]} is larger than the "
                             f"{canvas_hw[1]}x{canvas_hw[0]} canvas (resize it, or pass --canvas_hw)")
        pts = np.asarray(scan, np.float64)[:, :3]
        pts = pts[outside_ego_box(pts)]
        cam = pts @ T_init[:3, :3].T + T_init[:3, 3]
        if cam.shape[0] == 0 or not (cam[:, 2] > NEAR_PLANE_M).any():
            raise ValueError(f"frame {name}: all {cam.shape[0]} points (outside the {EGO_HALF_EXTENT_M} m ego box) are "
                             "behind the camera under the initial extrinsic; check T_cam_lidar's direction "
                             "(LiDAR -> camera) and units")
        visible = int(visible_mask(*project_points(cam, K), image_hw=image.shape[:2]).sum())
        if visible <= MIN_VISIBLE_POINTS:
            skipped.append({"frame": name, "visible_points": visible})
            warnings.warn(f"frame {name}: only {visible} points project into the image under the initial extrinsic; skipped")
            continue
        points, valid = fit_points(cam.astype(np.float32), np.random.default_rng([seed, len(kept)]), num_points=num_points)
        examples.append({"image": place_on_canvas(image, canvas_hw=canvas_hw), "native_hw": np.array(image.shape[:2], np.int32),
                         "points_seen": points, "valid": valid})
        kept.append((name, image, pts, visible))
    if not kept:
        raise ValueError(f"no frame has more than {MIN_VISIBLE_POINTS} points in the image under the initial extrinsic")

    T_hat = []
    for start in range(0, len(examples), batch_size):
        chunk = examples[start:start + batch_size]
        n = len(chunk)
        chunk = chunk + [chunk[-1]] * (batch_size - n)  # one compiled batch shape
        batch = {k: np.stack([e[k] for e in chunk]) for k in chunk[0]}
        out = refine(model, stacked_variables, image=jnp.asarray(batch["image"]),
                     points_seen=jnp.asarray(batch["points_seen"]), K=jnp.asarray(np.broadcast_to(K, (batch_size, 3, 3)), jnp.float32),
                     valid=jnp.asarray(batch["valid"]), native_hw=jnp.asarray(batch["native_hw"]),
                     T_init=jnp.asarray(np.broadcast_to(T_init, (batch_size, 4, 4)), jnp.float32))
        T_hat.append(np.asarray(jax.device_get(out.T_cam_lidar), np.float64)[:, :n])
    T_hat = np.concatenate(T_hat, axis=1)  # (K, F, 4, 4)
    per_stage = np.asarray(multi_frame_median(jnp.asarray(T_hat, jnp.float32)), np.float64)
    final = per_stage[-1]  # the last stage's multi-frame median
    dev = _deviation(T_hat[-1], final)  # (F, 2)
    frames = [
        {"frame": name, "visible_points": vis, **_rotation_summary(T_hat[-1, i]),
         "deviation_from_median_cm": dev[i, 0], "deviation_from_median_deg": dev[i, 1]}
        for i, (name, _, _, vis) in enumerate(kept)
    ]
    spread = {
        "num_frames": len(kept),
        "translation_std_m": np.std(T_hat[-1, :, :3, 3], axis=0).tolist(),
        "deviation_cm": {"mean": float(dev[:, 0].mean()), "median": float(np.median(dev[:, 0])), "max": float(dev[:, 0].max())},
        "deviation_deg": {"mean": float(dev[:, 1].mean()), "median": float(np.median(dev[:, 1])), "max": float(dev[:, 1].max())},
    }
    change_cm, change_deg = map(float, _deviation(final, T_init))
    return {
        "calibrated": _rotation_summary(final),
        "initial": _rotation_summary(T_init),
        "change_from_initial": {"translation_cm": change_cm, "rotation_deg": change_deg},
        "K": K.tolist(),
        "per_stage_median": [_rotation_summary(T) for T in per_stage],
        "spread": spread,
        "frames": frames,
        "skipped_frames": skipped,
        "_frames": [(name, image, pts) for name, image, pts, _ in kept],
    }


def write_calibration(out_dir: PathLike, result: dict, *, num_overlays: int = 10) -> list[pathlib.Path]:
    """Writes ``calibration.json`` and before/after overlay PNGs; returns the paths."""
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = [report.write_json(out_dir / "calibration.json", {k: v for k, v in result.items() if not k.startswith("_")})]
    K = np.asarray(result["K"])
    T0, T1 = np.asarray(result["initial"]["T_cam_lidar"]), np.asarray(result["calibrated"]["T_cam_lidar"])
    for name, image, pts in result["_frames"][:num_overlays]:
        clouds = [pts @ T[:3, :3].T + T[:3, 3] for T in (T0, T1)]
        safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in str(name))
        paths.append(save_overlay_panel(out_dir / f"overlay_{safe}.png", image, K, clouds,
                                        ["initial extrinsic", "calibrated extrinsic (multi-frame median)"]))
    return paths


# ----------------------------------------------------------------------------- command line


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m lccnet_jax.calibrate", description=__doc__.split("\n\n")[0])
    p.add_argument("--images", nargs="+", default=None, help="image files (one per scan, same order)")
    p.add_argument("--scans", nargs="+", default=None, help="scan files: KITTI .bin or .npy (N, 3|4)")
    p.add_argument("--kitti_dir", default=None, help="folder with image_2/*.png, velodyne/*.bin (and calib.txt)")
    p.add_argument("--frames", nargs="*", default=(), help="with --kitti_dir: frame names or numbers")
    p.add_argument("--calib", default=None, help="JSON {K, T_cam_lidar} or KITTI calib file: K and the initial extrinsic")
    p.add_argument("--checkpoints", nargs="+", required=True, help="stage checkpoints or one stacked export")
    p.add_argument("--single_range", type=int, default=None, metavar="K")
    p.add_argument("--step", default=None, help="training step: an int, 'best' or 'latest'")
    p.add_argument("--num_points", type=int, default=131072)
    p.add_argument("--canvas_hw", type=int, nargs=2, default=CANVAS_HW, metavar=("H", "W"))
    p.add_argument("--batch_size", type=int, default=4)
    p.add_argument("--num_overlays", type=int, default=10)
    p.add_argument("--out_dir", default="calib_out")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    from lccnet_jax.evaluation.checkpoints import load_stages

    try:
        if args.kitti_dir:
            if args.images or args.scans:
                raise ValueError("pass either --kitti_dir or --images/--scans, not both")
            image_paths, scan_paths = kitti_dir_pairs(args.kitti_dir, args.frames)
            calib = args.calib or pathlib.Path(args.kitti_dir).expanduser() / "calib.txt"
        else:
            if not args.images or not args.scans:
                raise ValueError("pass --images and --scans (or --kitti_dir)")
            if len(args.images) != len(args.scans):
                raise ValueError(f"got {len(args.images)} images but {len(args.scans)} scans; pass one scan per image")
            image_paths, scan_paths = [pathlib.Path(p) for p in args.images], [pathlib.Path(p) for p in args.scans]
            if not args.calib:
                raise ValueError("pass --calib (JSON {K, T_cam_lidar} or a KITTI calib file)")
            calib = args.calib
        K, T_init = read_calibration(calib)
        images = [read_image_rgb(p) for p in image_paths]
        scans = [read_scan(p) for p in scan_paths]
        step = int(args.step) if args.step and args.step.isdigit() else args.step
        model, stacked, _ = load_stages(args.checkpoints, repeat=args.single_range, step=step)
        result = calibrate(model, stacked, images, scans, K, T_init, names=[p.stem for p in image_paths],
                           num_points=args.num_points, canvas_hw=tuple(args.canvas_hw), batch_size=args.batch_size)
    except (FileNotFoundError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    paths = write_calibration(args.out_dir, result, num_overlays=args.num_overlays)
    cal, spread = result["calibrated"], result["spread"]
    np.set_printoptions(precision=6, suppress=True)
    print("calibrated T_cam_lidar:\n" + str(np.asarray(cal["T_cam_lidar"])))
    print(f"translation (m): {np.round(cal['translation_m'], 4).tolist()}  quaternion (w,x,y,z): "
          f"{np.round(cal['quaternion_wxyz'], 6).tolist()}  roll/pitch/yaw (deg): {np.round(cal['roll_pitch_yaw_deg'], 3).tolist()}")
    print(f"change from initial: {result['change_from_initial']['translation_cm']:.2f} cm, "
          f"{result['change_from_initial']['rotation_deg']:.3f} deg; spread over {spread['num_frames']} frames: "
          f"median deviation {spread['deviation_cm']['median']:.2f} cm / {spread['deviation_deg']['median']:.3f} deg")
    print(f"wrote {', '.join(p.name for p in paths)} to {args.out_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
