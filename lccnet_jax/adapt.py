"""Adapt the stage chain to one rig from its own frames, without ground truth.

Usage::

    python -m lccnet_jax.adapt --checkpoints=runs/synthetic_range_{1,2,3,4,5} --calib=guess.json \\
        --kitti_dir=~/kitti/odometry/sequences/90 --frames=0,1,2,3,4,5 --out_dir=adapt_out
    python -m lccnet_jax.adapt ... --images=a.png --images=b.png --scans=a.bin --scans=b.bin
    # then, like any chain:
    python -m lccnet_jax.calibrate --checkpoints=adapt_out/chain --kitti_dir=... --refine
    python eval.py --checkpoints=adapt_out/chain ...

Inputs are :mod:`lccnet_jax.calibrate`'s: the rig's image + scan pairs, ``--calib``
(``K`` and an initial extrinsic, e.g. from a tape measure: a JSON ``{K,
T_cam_lidar}`` or a KITTI calib file) and a trained chain. No ground-truth
extrinsic is read.

Method (self-training with the edge alignment as the teacher; docs/ADAPTATION.md):

1. **Teacher.** A rotation search around the guess (``--search_deg``, 12:
   :func:`lccnet_jax.align.search.rotation_search`, scored by the
   silhouette-vs-surface gradient contrast, which clutter does not reward),
   then the targetless edge alignment (:mod:`lccnet_jax.align`) at its fine
   blur levels, over all frames.
2. **Fine-tuning.** Every stage is trained on the rig's frames, labelled
   with the teacher's extrinsic (``data.dataset = "rig"``), from its own
   weights, on its own range, for its ``--steps``; it is validated on the
   same frames with fixed draws around the teacher (a label-free curve:
   the error against the teacher). Each stage is a train.py workdir under
   ``OUT/stages``: step-defined and resumable exactly; re-running the
   command resumes where it stopped.
3. **Result.** The adapted chain runs from the initial extrinsic, the
   teacher's route (search, alignment) polishes its median, and the better
   of that and the teacher by the label-free score
   (:func:`label_free_score`) is the extrinsic found. Only when its score
   beats the initial extrinsic's is ``OUT/chain`` written (a stacked export
   that ``--checkpoints=OUT/chain`` loads); otherwise the command says so,
   exits with 3 and writes no chain.

Writes ``OUT/adaptation.json`` (the extrinsic found, the scores before and
after, the teacher's candidates), ``OUT/adaptation_curve.png`` (each
stage's validation error against the teacher per step), overlays before /
after (``OUT/overlay_<frame>.png``) and ``OUT/chain``.
"""

from __future__ import annotations

import json
import pathlib
import sys
import time

import numpy as np
from absl import flags

from lccnet_jax import cli
from lccnet_jax.errors import ConfigError, DataError
from lccnet_jax.interruption import write_text_atomic

PROG = "python -m lccnet_jax.adapt"
MIN_FRAMES = 3


def _flags() -> flags.FlagValues:
    fv = cli.new_flags()
    cli.define_rig_flags(fv, calib_help="JSON {K, T_cam_lidar} or KITTI calib file: K and the initial extrinsic "
                         "(required; with --kitti_dir its calib.txt is NOT read as a guess)")
    cli.define_chain_flags(fv, required=True)
    flags.DEFINE_list("steps", ["600", "300", "150", "150", "150"], "fine-tuning steps of each stage (one value: "
                      "every stage)", flag_values=fv)
    flags.DEFINE_integer("batch_size", 8, "fine-tuning batch size", flag_values=fv)
    flags.DEFINE_float("learning_rate", 3e-4, "fine-tuning learning rate (constant)", flag_values=fv)
    flags.DEFINE_float("search_deg", 12.0, "teacher: search the rotation of the guess over +-this many degrees per "
                       "axis before the edge alignment (align.search; 0 = align from the guess)", flag_values=fv)
    flags.DEFINE_integer("seed", 0, "fine-tuning seed (decalibration draws, shuffling)", flag_values=fv)
    flags.DEFINE_string("out_dir", "adapt_out", "output folder (re-running resumes it)", flag_values=fv)
    return fv


# ----------------------------------------------------------------------------- label-free score


def label_free_score(images, clouds, K, T_cam_lidar, *, T_ref=None) -> float:
    """:func:`lccnet_jax.align.search.contrast_score` of ``T_cam_lidar`` over the frames (higher = better aligned).

    Args:
      images: ``(H, W, 3)`` uint8 per frame; clouds: ``(N_i, 3)`` LiDAR-frame scans in scan order.
      K: ``(3, 3)``; T_cam_lidar: ``(4, 4)`` the extrinsic scored.
      T_ref: the pose whose visible silhouettes a scored pose must keep (default: ``T_cam_lidar``).
    """
    from lccnet_jax.align.search import score_inputs, score_poses

    inputs = score_inputs(images, clouds, K, T_cam_lidar if T_ref is None else T_ref)
    return float(score_poses(np.asarray(T_cam_lidar)[None], inputs, K)[0])


def teacher(images, clouds, K, T_init, *, search_deg: float, score, log=print) -> dict:
    """The teacher's extrinsic: the rotation search around ``T_init``, then the edge alignment from its result.

    With ``search_deg > 0``: :func:`lccnet_jax.align.search.rotation_search`
    (``+-search_deg`` per axis), then :func:`lccnet_jax.align.refine_extrinsic`
    at the fine blur levels ``(8, 4, 2)`` px only (the coarse ones reward
    clutter on real images). With ``search_deg == 0``: the alignment from
    ``T_init`` with its default levels.

    ``score``: ``(4, 4) -> float``, the label-free score of a pose (the command's scores all share the
    guess's visible silhouettes as their reference set).

    Returns:
      ``{"T_cam_lidar", "score", "search": {...} | None, "converged", "reasons"}``.
    """
    from lccnet_jax.align.search import refine_from_guess

    t0 = time.time()
    res, found = refine_from_guess(list(images), list(clouds), K, T_init, search_deg=search_deg)
    search = None
    if found is not None:
        search = {"offset_deg": np.asarray(found.offset_deg).tolist(), "score": found.score,
                  "score_init": found.score_init, "poses_scored": found.poses_scored}
        log(f"teacher: rotation search over +-{search_deg:g} deg ({found.poses_scored} poses): contrast score "
            f"{found.score_init:.4f} -> {found.score:.4f} at {np.round(found.offset_deg, 2).tolist()} deg")
    T = np.asarray(res.T_cam_lidar, np.float64)
    value = score(T)
    log(f"teacher: edge alignment {'converged' if res.convergence.converged else 'did not converge'}, label-free "
        f"score {value:.4f} ({time.time() - t0:.0f} s)")
    return {"T_cam_lidar": T.tolist(), "score": value, "search": search, "converged": bool(res.convergence.converged),
            "reasons": list(res.convergence.reasons)}


# ----------------------------------------------------------------------------- stage configs


def stage_config(chain, k: int, *, out_dir: pathlib.Path, steps: int, batch_size: int, learning_rate: float,
                 seed: int):
    """The train.py config that fine-tunes stage ``k`` of ``chain`` on ``OUT/rig`` (range: the stage's own)."""
    from configs import common
    from lccnet_jax.checkpoints import workdir as wd
    from lccnet_jax.models.lccnet import lccnet_config
    from lccnet_jax.train.config import RANGES

    c = common.get_config()
    index = k + 1 if k + 1 in RANGES else 5
    source = pathlib.Path(chain.sources[k]) if k < len(chain.sources) else None
    if source is not None and wd.is_workdir(source):
        saved = wd.read_config(wd.resolve_step(source, None)).get("range", {})
        index = int(saved.get("index", index)) or index
        t, r = saved.get("max_translation_m"), saved.get("max_rotation_deg")
    if index in RANGES:
        common.set_range(c, index)
    if source is not None and wd.is_workdir(source) and index == 0:
        c.range.index, c.range.max_translation_m, c.range.max_rotation_deg = 0, float(t), float(r)
    model = lccnet_config(chain.model)
    c.model.input_hw = tuple(model["input_hw"])
    c.model.width = float(model["width"])
    c.model.max_displacement = int(model["max_displacement"])
    c.model.feature_stride = int(model.get("feature_stride", 32))
    c.data.dataset, c.data.data_dir, c.data.builder_config = "rig", str(out_dir / "rig"), ""
    c.data.num_points, c.data.canvas_hw = int(chain.inputs.num_points), tuple(chain.inputs.canvas_hw)
    c.data.resample = chain.inputs.resample
    c.name = f"adapt_stage_{k + 1}"
    c.workdir = str(out_dir / "stages" / f"stage_{k + 1}")
    c.init_from = str(out_dir / "base" / f"stage_{k + 1}")
    c.seed = seed + k
    c.range.rotation_warmup_steps = 0
    c.optim.learning_rate, c.optim.schedule = float(learning_rate), "constant"
    c.train.steps, c.train.batch_size = int(steps), int(batch_size)
    c.train.checkpoint_every = max(1, min(50, steps))
    c.train.log_every = max(1, min(10, steps))
    c.train.time_limit_min = 0.0
    c.val.every = max(1, steps // 4)
    c.val.num_examples, c.val.batch_size = 0, 8
    c.val.num_overlays = 0
    return c


# ----------------------------------------------------------------------------- the command


def _pairs(fv):
    images, scans, calib = cli.rig_pairs(fv, calib_from_kitti_dir=False)
    if len(images) < MIN_FRAMES:
        raise ConfigError(f"got {len(images)} frame(s); adaptation needs at least {MIN_FRAMES} image + scan pairs")
    for p in list(images) + list(scans):
        if not pathlib.Path(p).expanduser().is_file():
            raise FileNotFoundError(f"file not found: {p}")
    return images, scans, calib


def _load_json(path: pathlib.Path):
    return json.loads(path.read_text()) if path.is_file() else None


def _write_json(path: pathlib.Path, data) -> None:
    write_text_atomic(path, json.dumps(data, indent=1))


def _main(argv) -> int:
    fv = _flags()
    if cli.parse(fv, argv, prog=PROG, doc=__doc__) is None:
        return 0
    try:
        steps = [int(v) for v in fv.steps]
    except ValueError:
        raise ConfigError(f"--steps must be integers (one per stage, or one for all), got {','.join(fv.steps)!r}") from None
    if not steps or min(steps) < 1 or fv.batch_size < 1:
        raise ConfigError(f"--steps and --batch_size must be >= 1, got {','.join(fv.steps)!r}, {fv.batch_size}")
    from lccnet_jax import checkpoints
    from lccnet_jax.data.kitti import read_image_rgb
    from lccnet_jax.data.rig import read_calibration, read_scan, write_rig_folder
    from lccnet_jax.evaluation.calibration import calibrate, check_in_view
    from lccnet_jax.models.lccnet import lccnet_config
    from lccnet_jax.refine import num_stages as stage_count
    from lccnet_jax.refine import stage_variables

    image_paths, scan_paths, calib = _pairs(fv)
    K, T_init = read_calibration(calib)
    images, scans = [read_image_rgb(p) for p in image_paths], [read_scan(p) for p in scan_paths]
    names = [pathlib.Path(p).stem for p in image_paths]
    check_in_view(names, images, scans, K, T_init)
    out = pathlib.Path(fv.out_dir).expanduser()
    out.mkdir(parents=True, exist_ok=True)
    log = lambda line: print(line, file=sys.stderr, flush=True)  # noqa: E731
    t_start = time.time()
    chain, inputs, _ = cli.load_chain(fv)
    prep = dict(num_points=inputs.num_points, canvas_hw=inputs.canvas_hw, resample=inputs.resample)
    num_stages = stage_count(chain.variables)
    if len(steps) not in (1, num_stages):
        raise ConfigError(f"--steps has {len(steps)} values for a chain of {num_stages} stages; give one or {num_stages}")
    steps = steps * num_stages if len(steps) == 1 else steps

    # 1. The teacher (kept in OUT/teacher.json: a resumed run does not redo it).
    teacher_json = out / "teacher.json"
    found = _load_json(teacher_json)
    from lccnet_jax.align.search import score_inputs, score_poses

    reference = score_inputs(images, scans, K, T_init)  # once: every score below keeps the guess's silhouettes
    score = lambda T: float(score_poses(np.asarray(T)[None], reference, K)[0])  # noqa: E731
    score_init = score(T_init)
    log(f"label-free score of the initial extrinsic: {score_init:.4f}")
    if found is not None and not (np.allclose(found.get("T_initial", np.nan), T_init, atol=1e-9)
                                  and found.get("frames") == names):
        raise ConfigError(f"{out} holds an adaptation from another guess or other frames ({teacher_json}); "
                          "pass another --out_dir")
    if found is None:
        found = dict(teacher(images, scans, K, T_init, search_deg=fv.search_deg, score=score, log=log), T_initial=T_init.tolist(),
                     frames=names)
        _write_json(teacher_json, found)
    T_teacher = np.asarray(found["T_cam_lidar"])

    # 2. The stages, fine-tuned on the rig's frames labelled with the teacher.
    write_rig_folder(out / "rig", K=K, T_cam_lidar=T_teacher, images=image_paths, scans=scan_paths,
                     note="the edge alignment's extrinsic (lccnet_jax.adapt teacher), not a ground truth")
    from lccnet_jax.train.loop import train_and_evaluate

    stage_dirs = []
    for k in range(num_stages):
        base = out / "base" / f"stage_{k + 1}"
        if not base.exists():
            checkpoints.save_converted(base, stage_variables(chain.variables, k), kind="lccnet",
                                       config=lccnet_config(chain.model), source=chain.sources[k] if k < len(chain.sources) else "")
        c = stage_config(chain, k, out_dir=out, steps=steps[k], batch_size=fv.batch_size,
                         learning_rate=fv.learning_rate, seed=fv.seed)
        log(f"stage {k + 1}/{num_stages}: fine-tuning for {steps[k]} steps at +-{c.range.max_translation_m} m / "
            f"+-{c.range.max_rotation_deg} deg around the teacher ({c.workdir})")
        train_and_evaluate(c)
        stage_dirs.append(c.workdir)

    # 3. The adapted chain from the initial extrinsic, then the teacher's route from its estimate; scored without labels.
    adapted = checkpoints.load_chain(stage_dirs, step="latest")
    net = calibrate(adapted.model, adapted.variables, images, scans, K, T_init, names=names, **prep)
    T_net = np.asarray(net["calibrated"]["T_cam_lidar"])
    score_net = score(T_net)
    try:
        polished = teacher(images, scans, K, T_net, search_deg=fv.search_deg, score=score, log=log)
        score_polished = polished["score"]
    except DataError as err:  # e.g. the adapted chain's estimate leaves too few edge points in view
        log(f"the edge alignment from the adapted chain's estimate failed: {err}; keeping the teacher")
        polished, score_polished = {"T_cam_lidar": T_teacher.tolist(), "error": str(err)}, -np.inf
    use_teacher = found["score"] > score_polished
    T_found = T_teacher if use_teacher else np.asarray(polished["T_cam_lidar"])
    score_found = max(found["score"], score_polished)
    improved = bool(score_found > score_init)
    result = {
        "T_cam_lidar": T_found.tolist(), "T_cam_lidar_network": T_net.tolist(), "T_initial": T_init.tolist(),
        "T_teacher": T_teacher.tolist(), "K": np.asarray(K).tolist(), "frames": names,
        "found_by": "teacher" if use_teacher else "adapted chain, then rotation search and edge alignment",
        "label_free_score": {"initial": score_init, "teacher": found["score"], "adapted_network": score_net,
                             "adapted_network_aligned": score_polished if np.isfinite(score_polished) else None,
                             "found": score_found,
                             "definition": "align.search.contrast_score: mean over frames of the image gradient at "
                                           "LiDAR silhouettes over that at the scan's points (1 = no contrast)"},
        "improved": improved,
        "teacher": {k: v for k, v in found.items() if k not in ("T_cam_lidar", "T_initial", "frames")},
        "polish": {k: v for k, v in polished.items() if k != "T_cam_lidar"}, "stages": stage_dirs,
        "steps_per_stage": steps, "wall_s": time.time() - t_start,
    }
    curve = _plot_curve(stage_dirs, out / "adaptation_curve.png")
    _write_overlays(out, names, images, scans, K, T_init, T_found, found_by=result["found_by"])
    if improved:
        chain_dir = out / "chain"
        checkpoints.save_stacked(chain_dir, checkpoints.Chain(adapted.model, adapted.variables, stage_dirs,
                                                              adapted.inputs), force=True)
        result["chain"] = str(chain_dir)
    _write_json(out / "adaptation.json", result)
    print(f"label-free score: initial {score_init:.4f} -> {score_found:.4f} (teacher {found['score']:.4f}, adapted "
          f"chain {score_net:.4f}, adapted chain + search + alignment {score_polished:.4f})")
    print("T_cam_lidar found:\n" + str(np.round(T_found, 6)))
    if improved:
        print(f"wrote {out / 'chain'} (load it with --checkpoints={out / 'chain'}), {out / 'adaptation.json'}, {curve}")
        return 0
    print(f"the adaptation did not improve the label-free score ({score_init:.4f} -> {score_found:.4f}); no chain "
          f"written. See {out / 'adaptation.json'}")
    return 3


def _plot_curve(stage_dirs, out_png: pathlib.Path) -> pathlib.Path:
    """Each stage's validation median error against the teacher (cm, deg) per fine-tuning step."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from lccnet_jax.train.logging import read_metrics

    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    for k, d in enumerate(stage_dirs):
        val = [r for r in read_metrics(pathlib.Path(d) / "metrics.jsonl") if r["kind"] == "val"]
        for ax, key in ((axes[0], "err_t_cm_median"), (axes[1], "err_r_deg_median")):
            ax.plot([r["step"] for r in val], [r[key] for r in val], "o-", label=f"stage {k + 1}")
    for ax, label in ((axes[0], "translation (cm)"), (axes[1], "rotation (deg)")):
        ax.set_xlabel("fine-tuning step")
        ax.set_ylabel(f"median error vs the teacher, {label}")
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("adaptation: one stage's error against the teacher's extrinsic on the rig's frames (label-free)")
    fig.tight_layout()
    fig.savefig(out_png, dpi=100)
    plt.close(fig)
    return out_png


def _write_overlays(out, names, images, scans, K, T_init, T_found, *, found_by: str, limit: int = 3) -> None:
    """``OUT/overlay_<frame>.png``: the cloud under the initial and the found extrinsic (first ``limit`` frames)."""
    from lccnet_jax.visualize import clouds_under, save_overlay_panel

    for name, image, scan in list(zip(names, images, scans))[:limit]:
        save_overlay_panel(out / f"overlay_{name}.png", image, K, clouds_under(np.asarray(scan)[:, :3], [T_init, T_found]),
                           ["initial extrinsic (the guess)", f"found: {found_by}"])


main = cli.entry_point(PROG, _main)


if __name__ == "__main__":
    sys.exit(main())
