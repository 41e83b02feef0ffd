"""Calibrating a rig: the stage chain on the rig's own image + scan pairs, combined over frames.

Each frame is refined by the stage chain from the initial extrinsic; the
result is the multi-frame median (:func:`lccnet_jax.refine.se3_median`) of the
per-frame estimates after the last stage. :func:`calibrate` returns the 4x4,
translation, quaternion (w, x, y, z), roll/pitch/yaw, the per-stage medians,
every frame's estimate and its deviation from the median, and the spread;
:func:`write_calibration` writes them to ``calibration.json`` with
``overlay_<frame>.png`` (points under the initial and the refined extrinsic,
stacked). :func:`refine_geometrically` polishes an extrinsic (the network's,
or a user's initial one) with the targetless edge alignment of
:mod:`lccnet_jax.align`. The command line is ``python -m lccnet_jax.calibrate``.

Scans lose the ego box ``|x|, |y| <= 3 m`` as in training; each frame becomes
an example of :mod:`lccnet_jax.data.batch` with the chain's training inputs
(points per cloud, canvas).
"""

from __future__ import annotations

import os
import pathlib
import warnings
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from lccnet_jax.data.batch import as_rgb, make_example, pad_batch, stack_examples
from lccnet_jax.data.kitti import EGO_HALF_EXTENT_M, outside_ego_box
from lccnet_jax.errors import DataError
from lccnet_jax.evaluation import report
from lccnet_jax.evaluation.metrics import MIN_VISIBLE_POINTS, extrinsic_error
from lccnet_jax.geometry import (
    NEAR_PLANE_M,
    check_extrinsic,
    check_intrinsics,
    matrix_to_quat,
    project_points,
    roll_pitch_yaw,
    transform_points_np,
    visible_mask,
)
from lccnet_jax.refine import multi_frame_median, refine
from lccnet_jax.visualize import clouds_under, save_overlay_panel

PathLike = str | os.PathLike


def _rotation_summary(T: np.ndarray) -> dict:
    q = np.asarray(matrix_to_quat(jnp.asarray(T[:3, :3], jnp.float32)), np.float64)
    rpy = np.rad2deg(np.asarray(roll_pitch_yaw(jnp.asarray(T, jnp.float32)), np.float64))
    return {"T_cam_lidar": T.tolist(), "translation_m": T[:3, 3].tolist(), "quaternion_wxyz": q.tolist(),
            "roll_pitch_yaw_deg": rpy.tolist()}


def _check_frames(images, scans, K, T_init, names) -> tuple[list[str], np.ndarray, np.ndarray]:
    """Frame names, checked ``K`` and rigid ``T_init``; DataError on mismatched or empty lists."""
    if len(images) != len(scans):
        raise DataError(f"got {len(images)} images but {len(scans)} scans; pass one scan per image")
    if not images:
        raise DataError("no image + scan pair given")
    names = list(names) if names is not None else [str(i) for i in range(len(images))]
    return names, check_intrinsics(K, "intrinsics"), check_extrinsic(T_init, "initial extrinsic")


def _frame_points(name, image, scan, T_init, canvas_hw) -> tuple[np.ndarray, np.ndarray]:
    """Checks one frame; returns its LiDAR points outside the ego box and the same points under ``T_init``."""
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise DataError(f"frame {name}: image must be (H, W, 3) or (H, W) uint8, got {image.shape} {image.dtype}")
    if image.shape[0] > canvas_hw[0] or image.shape[1] > canvas_hw[1]:
        raise DataError(f"frame {name}: image {image.shape[1]}x{image.shape[0]} is larger than the "
                         f"{canvas_hw[1]}x{canvas_hw[0]} canvas (resize it, or pass --canvas_hw)")
    pts = np.asarray(scan, np.float64)[:, :3]
    pts = pts[outside_ego_box(pts)]
    cam = transform_points_np(T_init, pts)
    if cam.shape[0] == 0 or not (cam[:, 2] > NEAR_PLANE_M).any():
        raise DataError(f"frame {name}: all {cam.shape[0]} points (outside the {EGO_HALF_EXTENT_M} m ego box) are "
                         "behind the camera under the initial extrinsic; check T_cam_lidar's direction "
                         "(LiDAR -> camera) and units")
    return pts, cam


def check_in_view(names, images, scans, K, T_init, *, canvas_hw=(1 << 30, 1 << 30)) -> list[int]:
    """The visible points of every frame under ``T_init``; DataError when no frame has more than ``MIN_VISIBLE_POINTS``.

    Each frame is checked as :func:`calibrate` checks it (an image, a scan with points in front of the camera).
    """
    names, K, T_init = _check_frames(images, scans, K, T_init, names)
    counts = []
    for name, image, scan in zip(names, images, scans):
        _, cam = _frame_points(name, np.asarray(image), scan, T_init, canvas_hw)
        counts.append(int(visible_mask(*project_points(cam, K), image_hw=np.asarray(image).shape[:2]).sum()))
    if max(counts) <= MIN_VISIBLE_POINTS:
        raise DataError(f"no frame has more than {MIN_VISIBLE_POINTS} points in the image under the initial extrinsic "
                        f"(visible points per frame: {counts}); check the guess's direction (LiDAR -> camera) and units")
    return counts


def _frame_examples(names, images, scans, K, T_init, *, num_points, canvas_hw, seed):
    """The frames with more than ``MIN_VISIBLE_POINTS`` visible points as batch examples.

    Returns ``(kept, skipped, examples)``: ``(name, image, points_lidar,
    visible)`` per kept frame, ``{"frame", "visible_points"}`` per skipped
    one (with a warning), and the kept frames' examples.
    """
    kept, skipped, examples = [], [], []
    for name, image, scan in zip(names, images, scans):
        image = np.asarray(image)
        pts, cam = _frame_points(name, image, scan, T_init, canvas_hw)
        visible = int(visible_mask(*project_points(cam, K), image_hw=image.shape[:2]).sum())
        if visible <= MIN_VISIBLE_POINTS:
            skipped.append({"frame": name, "visible_points": visible})
            warnings.warn(f"frame {name}: only {visible} points project into the image under the initial extrinsic; skipped")
            continue
        examples.append(make_example(image, cam, K=K, T_cam_lidar=T_init, index=len(kept), num_points=num_points,
                                     canvas_hw=canvas_hw, rng=np.random.default_rng([seed, len(kept)])))
        kept.append((name, image, pts, visible))
    if not kept:
        raise DataError(f"no frame has more than {MIN_VISIBLE_POINTS} points in the image under the initial extrinsic")
    return kept, skipped, examples


def _run_chain(model, stacked_variables, examples, *, batch_size, resample) -> np.ndarray:
    """``(K, F, 4, 4)`` float64: every stage's estimate of ``T_cam_lidar`` for every example, in fixed-size batches."""
    T_hat = []
    for chunk in stack_examples(examples, batch_size=batch_size):
        batch, mask = pad_batch(chunk, batch_size)  # one compiled batch shape
        out = refine(model, stacked_variables, image=jnp.asarray(batch["image"]),
                     points_seen=jnp.asarray(batch["points_cam"]), K=jnp.asarray(batch["K"]),
                     valid=jnp.asarray(batch["valid"]), native_hw=jnp.asarray(batch["native_hw"]),
                     T_init=jnp.asarray(batch["T_cam_lidar"]), resample=resample)
        T_hat.append(np.asarray(jax.device_get(out.T_cam_lidar), np.float64)[:, mask])
    return np.concatenate(T_hat, axis=1)


def _frames_and_spread(T_last: np.ndarray, final: np.ndarray, kept) -> tuple[list[dict], dict]:
    """Per-frame rows (estimate, deviation from the median) and the spread of the last stage's ``(F, 4, 4)`` estimates."""
    dev = extrinsic_error(T_last, final)  # (F, 2)
    frames = [
        {"frame": name, "visible_points": vis, **_rotation_summary(T_last[i]),
         "deviation_from_median_cm": dev[i, 0], "deviation_from_median_deg": dev[i, 1]}
        for i, (name, _, _, vis) in enumerate(kept)
    ]
    spread = {
        "num_frames": len(kept),
        "translation_std_m": np.std(T_last[:, :3, 3], axis=0).tolist(),
        "deviation_cm": {"mean": float(dev[:, 0].mean()), "median": float(np.median(dev[:, 0])), "max": float(dev[:, 0].max())},
        "deviation_deg": {"mean": float(dev[:, 1].mean()), "median": float(np.median(dev[:, 1])), "max": float(dev[:, 1].max())},
    }
    return frames, spread


def calibrate(
    model,
    stacked_variables: dict,
    images: Sequence[np.ndarray],
    scans: Sequence[np.ndarray],
    K: np.ndarray,
    T_init: np.ndarray,
    *,
    num_points: int,
    canvas_hw: tuple[int, int],
    resample: str = "original",
    names: Sequence[str] | None = None,
    batch_size: int = 4,
    seed: int = 0,
) -> dict:
    """Refines ``T_init`` on every frame and combines the estimates.

    Args:
      model, stacked_variables: the stage chain.
      images: ``(H, W, 3)`` uint8 RGB per frame, or ``(H, W)`` uint8 grey (given to the network as three equal
        channels).
      scans: ``(N_i, 3)`` LiDAR points per frame, metres.
      K: ``(3, 3)`` intrinsics; T_init: ``(4, 4)`` initial ``T_cam_lidar``.
      num_points, canvas_hw, resample: the input preparation (the chain's
        training inputs, :attr:`lccnet_jax.checkpoints.Chain.inputs`).
      names: frame names for messages and the result.
      batch_size: frames per compiled call.
      seed: draws the kept points of clouds larger than ``num_points``.

    Returns:
      A JSON-able dict (see the module docstring) plus ``"_frames"``: the
      kept frames' ``(name, image, points_lidar)`` for overlays.

    Raises:
      DataError: mismatched counts, a bad K / extrinsic, an image larger than
        the canvas, a scan with every point behind the camera, or no frame with
        more than 10 visible points.
    """
    names, K, T_init = _check_frames(images, scans, K, T_init, names)
    images = [as_rgb(image) for image in images]
    kept, skipped, examples = _frame_examples(names, images, scans, K, T_init, num_points=num_points,
                                              canvas_hw=canvas_hw, seed=seed)
    T_hat = _run_chain(model, stacked_variables, examples, batch_size=batch_size, resample=resample)  # (K, F, 4, 4)
    per_stage = np.asarray(multi_frame_median(jnp.asarray(T_hat, jnp.float32)), np.float64)
    final = per_stage[-1]  # the last stage's multi-frame median
    frames, spread = _frames_and_spread(T_hat[-1], final, kept)
    change_cm, change_deg = map(float, extrinsic_error(final, T_init))
    return {
        "calibrated": _rotation_summary(final),
        "initial": _rotation_summary(T_init),
        "change_from_initial": {"translation_cm": change_cm, "rotation_deg": change_deg},
        "K": K.tolist(),
        "inputs": {"num_points": int(num_points), "canvas_hw": [int(v) for v in canvas_hw], "resample": resample},
        "per_stage_median": [_rotation_summary(T) for T in per_stage],
        "spread": spread,
        "frames": frames,
        "skipped_frames": skipped,
        "_frames": [(name, image, pts) for name, image, pts, _ in kept],
    }


def initial_result(images: Sequence[np.ndarray], scans: Sequence[np.ndarray], K: np.ndarray, T_init: np.ndarray,
                   *, names: Sequence[str] | None = None) -> dict:
    """The result of a calibration without the network: the initial extrinsic and the frames for overlays.

    Args and checks as :func:`calibrate` (counts, ``K``, a rigid ``T_init``);
    returns ``{"initial", "K", "_frames"}``, to which
    :func:`refine_geometrically`'s output is added by the caller.
    """
    names, K, T_init = _check_frames(images, scans, K, T_init, names)
    frames = [(n, np.asarray(im), np.asarray(sc, np.float64)[:, :3]) for n, im, sc in zip(names, images, scans)]
    return {"initial": _rotation_summary(T_init), "K": K.tolist(), "_frames": frames}


def refine_geometrically(images: Sequence[np.ndarray], scans: Sequence[np.ndarray], K: np.ndarray,
                         T_start: np.ndarray, *, names: Sequence[str] | None = None, progress=None,
                         search_deg: float = 0.0, translation_starts_m: float = 0.0,
                         hold_weak_below: float = 0.0) -> dict:
    """Refines ``T_start`` by edge alignment over all frames (:func:`lccnet_jax.align.refine_extrinsic`).

    Args:
      images: ``(H, W, 3)`` or ``(H, W)`` uint8 per frame, one camera.
      scans: ``(N_i, 3 | 4)`` LiDAR-frame points per frame, metres, in scan order.
      K: ``(3, 3)`` intrinsics; T_start: ``(4, 4)`` ``T_cam_lidar`` to start from.
      names: frame names for the per-frame residuals and the unused frames.
      progress: called with one line per optimisation round (None: silent).
      search_deg: > 0: first search the rotation over ``+-search_deg`` per axis
        (:func:`lccnet_jax.align.search.refine_from_guess`), then align at the fine levels only.
      translation_starts_m: with ``search_deg``: also align from the searched pose shifted by this along each
        camera axis and keep the best (``refine_from_guess``; for a translation guess off by tens of cm).
      hold_weak_below: > 0: keep ``T_start`` along the directions the frames pin down weakly
        (``refine_extrinsic``'s option; ``align.HOLD_WEAK_AFTER_NETWORK`` for a network's estimate).

    Returns:
      A JSON-able dict: ``"refined"`` (4x4, translation, quaternion,
      roll/pitch/yaw), ``"change_from_start"`` (cm, deg), per-frame median
      edge distance (px) and active edge points, ``"unused_frames"`` with
      their reasons, ``"observability"`` (the Hessian's eigenvalues and its
      weakest direction, in metres / radians) and ``"convergence"``
      (:class:`lccnet_jax.align.Convergence`'s checks, and ``kept``:
      ``"result"`` or ``"start"``; ``"refined"`` is the better of the two by
      the alignment objective, and when the start is kept the alignment's
      own result is in ``"alignment_result"``).

    Raises:
      DataError: see :func:`lccnet_jax.align.refine_extrinsic`.
    """
    from lccnet_jax import align

    names = list(names) if names is not None else [str(i) for i in range(len(images))]
    T_start = check_extrinsic(T_start, "starting extrinsic")
    from lccnet_jax.align.search import refine_from_guess

    res, found = refine_from_guess(list(images), [np.asarray(s, np.float32) for s in scans],
                                   check_intrinsics(K, "intrinsics"), T_start, search_deg=search_deg,
                                   translation_starts_m=translation_starts_m, progress=progress,
                                   hold_weak_below=hold_weak_below)
    conv = res.convergence
    T_result = np.asarray(res.T_cam_lidar, np.float64)
    # The better of start and result by the objective (each over the edge points active at its own pose).
    keep_start = bool(np.isfinite(conv.objective_start) and conv.objective_end > conv.objective_start)
    T_begin = T_start if found is None else np.asarray(found.alignment_start, np.float64)  # where the alignment began
    T = T_begin if keep_start else T_result
    change_cm, change_deg = map(float, extrinsic_error(T, T_start))
    out = {
        "refined": _rotation_summary(T),
        "change_from_start": {"translation_cm": change_cm, "rotation_deg": change_deg},
        "convergence": {"converged": conv.converged, "reasons": list(conv.reasons),
                        "objective_start": conv.objective_start, "objective_end": conv.objective_end,
                        "matched_share": conv.matched_share, "at_bound": list(conv.at_bound),
                        "kept": "start" if keep_start else "result"},
        "frames": [{"frame": n, "median_edge_distance_px": float(px), "edge_points": int(c)}
                   for n, px, c in zip(names, res.frame_median_px, res.frame_points)],
        "unused_frames": [{"frame": names[i], "reason": reason} for i, reason in res.unused_frames],
        "observability": {"eigenvalues": np.asarray(res.observability.eigenvalues).tolist(),
                          "weakest_direction": {k: float(v) for k, v in res.observability.weakest_direction.items()},
                          "held_at_start": [dict(zip(align.AXES, map(float, d)))
                                            for d in res.observability.held_directions]},
    }
    if keep_start:
        out["alignment_result"] = _rotation_summary(T_result)
    if found is not None:
        out["rotation_search"] = {"half_deg": float(search_deg), "offset_deg": np.asarray(found.offset_deg).tolist(),
                                  "contrast_score": found.score, "contrast_score_start": found.score_init,
                                  "poses_scored": int(found.poses_scored)}
    return out


def convergence_line(geo: dict) -> str | None:
    """One console line when the alignment of :func:`refine_geometrically` did not converge (None when it did)."""
    conv = geo["convergence"]
    if conv["converged"]:
        return None
    kept = ("kept the start (the objective rose)" if conv["kept"] == "start"
            else "kept its result (the objective fell)")
    return f"edge alignment did not converge: {'; '.join(conv['reasons'])}; {kept}"


def write_calibration(out_dir: PathLike, result: dict, *, num_overlays: int = 10) -> list[pathlib.Path]:
    """Writes ``calibration.json`` and overlay PNGs (initial, network, refined: those present); returns the paths."""
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = [report.write_json(out_dir / "calibration.json", {k: v for k, v in result.items() if not k.startswith("_")})]
    K = np.asarray(result["K"])
    panels = [("initial extrinsic", result["initial"])]
    if "calibrated" in result:
        panels.append(("calibrated extrinsic (multi-frame median)", result["calibrated"]))
    if "geometric_refinement" in result:
        panels.append(("refined extrinsic (edge alignment)", result["geometric_refinement"]["refined"]))
    T_cam_lidar = [np.asarray(p["T_cam_lidar"]) for _, p in panels]
    for name, image, points_lidar in result["_frames"][:num_overlays]:
        safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in str(name))
        paths.append(save_overlay_panel(out_dir / f"overlay_{safe}.png", image, K,
                                        clouds_under(points_lidar, T_cam_lidar), [label for label, _ in panels]))
    return paths
