"""Tests of calibration: the rig readers (data.rig), the library (evaluation.calibration), the command.

References: numpy/scipy for the expected composition (a tiny LCCNet whose
last layers are zero predicts its biases exactly, so the refined extrinsic
must be ``inv(T_a @ T_b) @ T_init``), scipy for quaternion / Euler
consistency, numpy for the spread, the KITTI calib readers for calib files.
"""

from __future__ import annotations

import json
import shutil

import cv2
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lccnet_jax import calibrate as cli
from lccnet_jax import checkpoints
from lccnet_jax.data import kitti_calib, rig
from lccnet_jax.data.kitti import read_image_rgb
from lccnet_jax.evaluation import calibration as cal
from lccnet_jax.models import LCCNetTiny
from lccnet_jax.refine import stack_variables
from model_fixtures import random_variables, write_training_workdir  # noqa: E402  (tests/ is on sys.path)

SEQ = "odometry/sequences/90"
PREP = {"num_points": 20000, "canvas_hw": (384, 1280)}  # KITTI images are 375 x 1242


def _constant_variables(model, t, q_wxyz):
    """Tiny LCCNet variables whose output is exactly (t, q / |q|) whatever the input."""
    v = random_variables(model, 0)
    p = dict(v["params"])
    p["fc2_trasl"] = {"kernel": jnp.zeros_like(p["fc2_trasl"]["kernel"]), "bias": jnp.asarray(t, jnp.float32)}
    p["fc2_rot"] = {"kernel": jnp.zeros_like(p["fc2_rot"]["kernel"]), "bias": jnp.asarray(q_wxyz, jnp.float32)}
    return {"params": p, "batch_stats": v["batch_stats"]}


def _T(t, q_wxyz):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(q_wxyz, scalar_first=True).as_matrix()
    T[:3, 3] = t
    return T


@pytest.fixture(scope="module")
def kitti_pairs(kitti_dir):
    images, scans = rig.kitti_dir_pairs(kitti_dir / SEQ, ["0", "1"])
    K, T = rig.read_calibration(kitti_dir / SEQ / "calib.txt")
    return [read_image_rgb(p) for p in images], [rig.read_scan(p) for p in scans], K, T


# ----------------------------------------------------------------------------- inputs


def test_read_calibration_kitti_files(kitti_dir):
    """KITTI odometry calib.txt and object calib give the readers' values."""
    np.testing.assert_array_equal(rig.read_calibration(kitti_dir / SEQ / "calib.txt")[1],
                                  kitti_calib.odometry_calibration(kitti_dir / SEQ / "calib.txt")[1])
    obj = kitti_dir / "object/training/calib/000001.txt"
    np.testing.assert_array_equal(rig.read_calibration(obj)[0], kitti_calib.object_calibration(obj)[0])


def test_kitti_dir_pairs_reads_a_raw_drive(tmp_path):
    """A raw drive's folder (``image_02/data``, ``velodyne_points/data``, ten-digit names): every frame with
    both files, in order, or the frames asked for by number; a missing part is named."""
    drive = tmp_path / "2011_09_26_drive_0005_sync"
    for part, ext, names in (("image_02/data", "png", (0, 1, 2, 3)), ("velodyne_points/data", "bin", (0, 1, 3))):
        (drive / part).mkdir(parents=True)
        for n in names:
            (drive / part / f"{n:010d}.{ext}").write_bytes(b"")
    images, scans = rig.kitti_dir_pairs(drive)
    assert [p.name for p in images] == ["0000000000.png", "0000000001.png", "0000000003.png"]
    assert scans == [drive / "velodyne_points" / "data" / f"{n:010d}.bin" for n in (0, 1, 3)]
    images, scans = rig.kitti_dir_pairs(drive, ["3", "0000000001"])
    assert [p.stem for p in images] == ["0000000003", "0000000001"] == [p.stem for p in scans]
    shutil.rmtree(drive / "velodyne_points")
    with pytest.raises(FileNotFoundError, match="velodyne_points/data/ not found"):
        rig.kitti_dir_pairs(drive)


def test_read_calibration_json(tmp_path):
    K = [[700.0, 0, 600], [0, 700, 180], [0, 0, 1]]
    T = np.eye(4)
    T[:3, 3] = [0.1, -0.2, 0.3]
    good = tmp_path / "rig.json"
    good.write_text(json.dumps({"K": K, "T_cam_lidar": T.tolist()}))
    K2, T2 = rig.read_calibration(good)
    np.testing.assert_array_equal(K2, K)
    np.testing.assert_array_equal(T2, T)

    bad_k = tmp_path / "bad_k.json"
    bad_k.write_text(json.dumps({"K": [[700.0, 0, 600], [0, 700, 180]], "T_cam_lidar": T.tolist()}))
    with pytest.raises(ValueError, match=r"K must be a 3x3 matrix, got shape \(2, 3\)"):
        rig.read_calibration(bad_k)
    missing = tmp_path / "missing.json"
    missing.write_text(json.dumps({"K": K}))
    with pytest.raises(ValueError, match=r"missing keys \['T_cam_lidar'\]"):
        rig.read_calibration(missing)
    skew = tmp_path / "skew.json"
    S = T.copy()
    S[0, 1] = 0.5
    skew.write_text(json.dumps({"K": K, "T_cam_lidar": S.tolist()}))
    with pytest.raises(ValueError, match="not a rigid transform"):
        rig.read_calibration(skew)
    with pytest.raises(FileNotFoundError, match="calibration file not found"):
        rig.read_calibration(tmp_path / "nope.json")


def test_read_scan_npy_and_bin(tmp_path):
    pts = np.random.default_rng(0).normal(size=(50, 4)).astype(np.float32)
    np.save(tmp_path / "s.npy", pts)
    np.testing.assert_array_equal(rig.read_scan(tmp_path / "s.npy"), pts[:, :3])
    np.save(tmp_path / "bad.npy", pts[:, :2])
    with pytest.raises(ValueError, match="expected an \\(N, 3\\) or \\(N, 4\\) array"):
        rig.read_scan(tmp_path / "bad.npy")
    pts.astype("<f4").tofile(tmp_path / "s.bin")  # a KITTI velodyne file: float32 x, y, z, reflectance
    scan = rig.read_scan(tmp_path / "s.bin")
    assert scan.dtype == np.float32
    np.testing.assert_array_equal(scan, pts[:, :3])
    np.testing.assert_array_equal(rig.read_scan(tmp_path / "s.bin", with_reflectance=True), pts)
    np.testing.assert_array_equal(rig.read_scan(tmp_path / "s.npy", with_reflectance=True), pts)
    np.save(tmp_path / "xyz.npy", pts[:, :3])
    np.testing.assert_array_equal(rig.read_scan(tmp_path / "xyz.npy", with_reflectance=True),
                                  np.c_[pts[:, :3], np.zeros(50, np.float32)])


def test_calibrate_input_errors(kitti_pairs):
    images, scans, K, T = kitti_pairs
    model = LCCNetTiny()
    stacked = stack_variables([random_variables(model, 0)])
    with pytest.raises(ValueError, match="got 2 images but 1 scans"):
        cal.calibrate(model, stacked, images, scans[:1], K, T, **PREP)
    with pytest.raises(ValueError, match=r"K must be a 3x3 matrix, got shape \(3, 4\)"):
        cal.calibrate(model, stacked, images, scans, np.zeros((3, 4)), T, **PREP)
    flip = np.diag([1.0, 1.0, -1.0, 1.0]) @ np.diag([-1.0, 1.0, 1.0, 1.0]) @ T  # camera turned around (rigid)
    with pytest.raises(ValueError, match="behind the camera under the initial extrinsic"):
        cal.calibrate(model, stacked, images, [scans[0][scans[0][:, 0] > 1.0]] * 2, K, flip, **PREP)


def test_cli_mismatched_counts_message(tmp_path, capsys):
    rc = cli.main(["--images=a.png", "--images=b.png", "--scans=a.bin", "--calib=x.json",
                   f"--checkpoints={tmp_path}", f"--out_dir={tmp_path / 'o'}"])
    assert rc == 1
    assert "got 2 images but 1 scans" in capsys.readouterr().err


# ----------------------------------------------------------------------------- composition


def test_calibrate_composes_stage_predictions(kitti_pairs, tmp_path):
    """Two constant stages T_a, T_b: every frame's estimate and the median are inv(T_a T_b) @ T_init (1e-5)."""
    images, scans, K, T_init = kitti_pairs
    model = LCCNetTiny()
    qa, qb = np.array([0.99, 0.05, -0.03, 0.02]), np.array([0.98, -0.02, 0.06, 0.01])
    ta, tb = np.array([0.1, -0.05, 0.2]), np.array([-0.03, 0.04, 0.01])
    stacked = stack_variables([_constant_variables(model, ta, qa), _constant_variables(model, tb, qb)])
    result = cal.calibrate(model, stacked, images, scans, K, T_init, names=["a", "b"], batch_size=2, **PREP)
    T_a, T_b = _T(ta, qa / np.linalg.norm(qa)), _T(tb, qb / np.linalg.norm(qb))
    expected = np.linalg.inv(T_a @ T_b) @ T_init
    np.testing.assert_allclose(result["calibrated"]["T_cam_lidar"], expected, atol=1e-5)
    for f in result["frames"]:
        np.testing.assert_allclose(f["T_cam_lidar"], expected, atol=1e-5)
        assert f["deviation_from_median_cm"] < 1e-3
    np.testing.assert_allclose(result["per_stage_median"][0]["T_cam_lidar"], np.linalg.inv(T_a) @ T_init, atol=1e-5)
    np.testing.assert_allclose(result["initial"]["T_cam_lidar"], T_init)
    assert [f["frame"] for f in result["frames"]] == ["a", "b"] and result["skipped_frames"] == []


def test_cli_on_kitti_sample_writes_outputs(kitti_dir, tmp_path, capsys):
    """The command on two real KITTI frames with a random tiny model: files, and self-consistent numbers."""
    model = LCCNetTiny()
    chain = checkpoints.Chain(model, stack_variables([random_variables(model, 0), random_variables(model, 1)]),
                              ["s0", "s1"], checkpoints.Inputs(20000, (384, 1280), "test"))
    export = checkpoints.save_stacked(tmp_path / "export", chain)
    out = tmp_path / "out"
    rc = cli.main([f"--kitti_dir={kitti_dir / SEQ}", "--frames=0,1", f"--checkpoints={export}",
                   "--batch_size=2", f"--out_dir={out}"])
    assert rc == 0, capsys.readouterr().err
    assert "calibrated T_cam_lidar" in capsys.readouterr().out
    data = json.loads((out / "calibration.json").read_text())
    T = np.asarray(data["calibrated"]["T_cam_lidar"])
    R = Rotation.from_matrix(T[:3, :3])
    q = np.asarray(data["calibrated"]["quaternion_wxyz"])
    assert abs(abs(np.dot(q, R.as_quat(scalar_first=True))) - 1) < 1e-6
    # Signed: KITTI's extrinsic (about -90, 0, -90 deg) is far from gimbal lock.
    np.testing.assert_allclose(data["calibrated"]["roll_pitch_yaw_deg"], R.as_euler("XYZ", degrees=True), atol=1e-3)
    np.testing.assert_allclose(data["calibrated"]["translation_m"], T[:3, 3])
    # Spread recomputed from the per-frame estimates (numpy): the translation of the residual Tf @ inv(T),
    # the project's error rule, and its rotation angle (scipy).
    dev = []
    for f in data["frames"]:
        Tf = np.asarray(f["T_cam_lidar"])
        E = Tf @ np.linalg.inv(T)
        dev.append(np.linalg.norm(E[:3, 3]) * 100)
        assert f["deviation_from_median_cm"] == pytest.approx(dev[-1], abs=1e-6)
        assert f["deviation_from_median_deg"] == pytest.approx(np.degrees(Rotation.from_matrix(E[:3, :3]).magnitude()),
                                                               abs=1e-4)
    assert data["spread"]["deviation_cm"]["max"] == pytest.approx(max(dev), abs=1e-6)
    # Two frames: the per-axis median translation is their mean.
    np.testing.assert_allclose(T[:3, 3], np.mean([np.asarray(f["T_cam_lidar"])[:3, 3] for f in data["frames"]], 0),
                               atol=1e-6)
    for name in ("overlay_000000.png", "overlay_000001.png"):
        img = cv2.imread(str(out / name))
        assert img is not None and img.shape == (2 * 375, 1242, 3)


# ----------------------------------------------------------------------------- inputs as trained


def _visible(scan, K, T, hw):
    """Points in front of the camera inside the image (numpy pinhole projection)."""
    cam = scan[np.abs(scan[:, :2]).max(axis=1) > 3.0] @ T[:3, :3].T + T[:3, 3]  # ego box dropped, as in training
    uv = cam @ K.T
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = uv[:, 0] / z, uv[:, 1] / z
    return int(np.sum((z > 0) & (u >= 0) & (u < hw[1]) & (v >= 0) & (v < hw[0])))


def test_cli_takes_the_checkpoints_training_inputs_and_logs_an_override(kitti_dir, tmp_path, capsys, caplog):
    """A workdir trained with 2048 points: calibrate uses 2048 by default; --num_points=3000 is used and logged."""
    model = LCCNetTiny()
    workdir = write_training_workdir(tmp_path / "run", model, random_variables(model, 0), num_points=2048,
                                     canvas_hw=(384, 1280))
    argv = [f"--kitti_dir={kitti_dir / SEQ}", "--frames=0", f"--checkpoints={workdir}", "--batch_size=1"]
    assert cli.main([*argv, f"--out_dir={tmp_path / 'a'}"]) == 0, capsys.readouterr().err
    data = json.loads((tmp_path / "a" / "calibration.json").read_text())
    assert data["inputs"] == {"num_points": 2048, "canvas_hw": [384, 1280], "resample": "original"}
    assert not [r for r in caplog.records if "overrides" in r.getMessage()]
    with caplog.at_level("WARNING"):
        assert cli.main([*argv, "--num_points=3000", f"--out_dir={tmp_path / 'b'}"]) == 0, capsys.readouterr().err
    data = json.loads((tmp_path / "b" / "calibration.json").read_text())
    assert data["inputs"] == {"num_points": 3000, "canvas_hw": [384, 1280], "resample": "original"}
    logged = [r.getMessage() for r in caplog.records if "overrides" in r.getMessage()]
    assert len(logged) == 1 and "num_points 3000 overrides 2048 from the training config of" in logged[0]


def test_cli_error_names_the_bad_checkpoint(kitti_dir, tmp_path, capsys):
    """A checkpoint path that does not exist, or is not a checkpoint: exit 1 and one line naming it."""
    base = [f"--kitti_dir={kitti_dir / SEQ}", "--frames=0", f"--out_dir={tmp_path / 'o'}"]
    assert cli.main([*base, f"--checkpoints={tmp_path / 'missing'}"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"checkpoint not found: {tmp_path / 'missing'}" in err
    (tmp_path / "empty").mkdir()
    assert cli.main([*base, f"--checkpoints={tmp_path / 'empty'}"]) == 1
    err = capsys.readouterr().err
    assert f"checkpoint {tmp_path / 'empty'}: not a checkpoint" in err and "Traceback" not in err
    assert cli.main([*base, "--checkpoints=x", "--canvas_hw=384"]) == 1
    assert "--canvas_hw must be two positive ints" in capsys.readouterr().err
    assert cli.main([*base, "--checkpoints=x", "--bogus=1"]) == 1
    assert "bogus" in capsys.readouterr().err


def test_cli_refine_alone_recovers_a_known_extrinsic(tmp_path, capsys):
    """``--refine`` without ``--checkpoints``: the edge alignment from ``--calib``'s extrinsic.

    Reference: the hand-built six-box scenes of tests/test_align.py, whose true
    extrinsic is known; the start is 7 cm / 1.1 deg off it. Tolerance as that
    file's recovery test (< 4 cm / 0.25 deg: two small frames pin depth to
    about 3 cm). The overlays carry the initial and the refined extrinsic.
    """
    from test_align import K as K_SCENE, T_CAM_LIDAR, _scene  # noqa: E402  (tests/ is on sys.path)

    args = []
    for seed in (2, 3):
        image, cloud = _scene(seed)
        cv2.imwrite(str(tmp_path / f"f{seed}.png"), image)
        np.save(tmp_path / f"f{seed}.npy", cloud)
        args += [f"--images={tmp_path / f'f{seed}.png'}", f"--scans={tmp_path / f'f{seed}.npy'}"]
    H = Rotation.from_rotvec(np.deg2rad([0.8, -0.6, 0.5])).as_matrix()
    T_start = np.eye(4)
    T_start[:3, :3], T_start[:3, 3] = H, [0.04, -0.03, 0.05]
    T_start = T_start @ T_CAM_LIDAR
    (tmp_path / "rig.json").write_text(json.dumps({"K": K_SCENE.tolist(), "T_cam_lidar": T_start.tolist()}))
    out = tmp_path / "out"
    assert cli.main([*args, f"--calib={tmp_path / 'rig.json'}", "--refine", f"--out_dir={out}"]) == 0
    result = json.loads((out / "calibration.json").read_text())
    assert "calibrated" not in result  # no network ran

    def error(T):
        E = np.asarray(T) @ np.linalg.inv(T_CAM_LIDAR)
        return np.linalg.norm(E[:3, 3]) * 100, np.rad2deg(Rotation.from_matrix(E[:3, :3]).magnitude())

    start, end = error(T_start), error(result["geometric_refinement"]["refined"]["T_cam_lidar"])
    assert start[0] > 7.0 and start[1] > 1.0
    assert end[0] < 4.0 and end[1] < 0.25, (start, end)
    assert len(result["geometric_refinement"]["observability"]["eigenvalues"]) == 6
    assert sorted(p.name for p in out.glob("overlay_*.png")) == ["overlay_f2.png", "overlay_f3.png"]
    assert "refined T_cam_lidar (edge alignment)" in capsys.readouterr().out


def test_cli_without_checkpoints_or_refine_is_one_error(tmp_path, capsys):
    assert cli.main([f"--kitti_dir={tmp_path}", "--frames=0"]) == 1
    assert "pass --checkpoints (the stage models), or --refine" in capsys.readouterr().err


def test_refinement_keeps_the_start_when_the_objective_rises_and_says_why(monkeypatch):
    """``refine_geometrically`` takes the better of start and result by the alignment objective.

    The alignment is replaced by one that moves the pose 1 m and reports an objective that rose (0.2 -> 0.4) with a
    reason: the start is kept (``refined`` equals it, ``alignment_result`` holds the move), the reason is in
    ``convergence`` and in the one console line. With the objective falling instead, the result is kept.
    """
    from lccnet_jax import align
    from lccnet_jax.evaluation import calibration as C

    T_start = np.eye(4)
    T_start[:3, 3] = [0.1, 0.2, 0.3]
    moved = T_start.copy()
    moved[0, 3] += 1.0

    def fake(end):
        def refine_extrinsic(images, clouds, K, T_init, **_):
            conv = align.Convergence(end < 0.2, () if end < 0.2 else ("at the trust region's wall on tx",), 0.2, end,
                                     0.9, ())
            obs = align.Observability(np.eye(6), np.ones(6), np.eye(6), {}, {a: 0.0 for a in align.AXES})
            return align.AlignResult(moved, np.zeros(6), np.zeros(1), np.zeros(1), np.ones(1, int), (), np.zeros(1),
                                     obs, conv)
        return refine_extrinsic

    images, scans, K = [np.zeros((4, 4), np.uint8)], [np.zeros((3, 3), np.float32)], np.diag([100.0, 100.0, 1.0])
    monkeypatch.setattr(align, "refine_extrinsic", fake(0.4))
    geo = C.refine_geometrically(images, scans, K, T_start)
    np.testing.assert_allclose(geo["refined"]["T_cam_lidar"], T_start, atol=1e-12)
    np.testing.assert_allclose(geo["alignment_result"]["T_cam_lidar"], moved, atol=1e-12)
    assert geo["convergence"]["kept"] == "start" and not geo["convergence"]["converged"]
    assert geo["change_from_start"]["translation_cm"] == pytest.approx(0.0, abs=1e-9)
    line = C.convergence_line(geo)
    assert line == "edge alignment did not converge: at the trust region's wall on tx; kept the start (the objective rose)"
    monkeypatch.setattr(align, "refine_extrinsic", fake(0.1))
    geo = C.refine_geometrically(images, scans, K, T_start)
    np.testing.assert_allclose(geo["refined"]["T_cam_lidar"], moved, atol=1e-12)
    assert geo["convergence"]["kept"] == "result" and "alignment_result" not in geo and C.convergence_line(geo) is None
