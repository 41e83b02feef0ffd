"""Tests of label-free adaptation (lccnet_jax.adapt) and the rig data source it trains on (data.rig.RigFrames).

References: numpy for the records (ego filter and ``R p + t`` written out
here), the checkpoint loader of a stage workdir for the exported chain's
variables, the score recomputed from the files; the command's one-line errors.
"""

from __future__ import annotations

import json

import cv2
import jax
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lccnet_jax import adapt, checkpoints
from lccnet_jax.data import rig
from lccnet_jax.data.synthetic import SyntheticConfig, synthetic_frame
from lccnet_jax.errors import DataError
from lccnet_jax.models import LCCNetTiny, lccnet_config
from model_fixtures import random_variables, write_training_workdir  # noqa: E402  (tests/ is on sys.path)

# Half-KITTI frames with all 64 beams: the smallest rig on which the teacher (rotation search, edge alignment) is
# reliable; at 64x208 with 16 beams its optimum lies 60 cm from the truth and the label-free score cannot tell.
RIG = SyntheticConfig(image_hw=(188, 621), num_beams=64, azimuth_step_deg=0.16)
CANVAS = (192, 624)


@pytest.fixture(scope="module")
def rig_files(tmp_path_factory):
    """Four half-size synthetic frames as image + scan files, and a guess 5.4 cm / 1.9 deg off their extrinsic."""
    root = tmp_path_factory.mktemp("rig")
    images, scans = [], []
    for seed in range(4):
        f = synthetic_frame(seed, config=RIG)
        images.append(root / f"{seed:06d}.png")
        scans.append(root / f"{seed:06d}.bin")
        cv2.imwrite(str(images[-1]), cv2.cvtColor(f.image, cv2.COLOR_RGB2BGR))
        np.concatenate([f.points_lidar, f.reflectance[:, None]], axis=1).astype("<f4").tofile(scans[-1])
    H = np.eye(4)
    H[:3, :3] = Rotation.from_euler("xyz", [1.5, -1.0, 0.5], degrees=True).as_matrix()
    H[:3, 3] = [0.04, -0.02, 0.03]
    guess = root / "guess.json"
    guess.write_text(json.dumps({"K": f.K.tolist(), "T_cam_lidar": (H @ f.T_cam_lidar).tolist()}))
    return images, scans, guess, f.K, H @ f.T_cam_lidar


@pytest.fixture(scope="module")
def tiny_chain(tmp_path_factory):
    """Two tiny stage workdirs (train.py's layout, random weights) on a canvas that holds the rig's frames."""
    root = tmp_path_factory.mktemp("chain")
    model = LCCNetTiny()
    return [str(write_training_workdir(root / f"stage_{k}", model, random_variables(model, k), num_points=4096,
                                       canvas_hw=CANVAS)) for k in (1, 2)]


def test_rig_frames_records_match_numpy(rig_files, tmp_path):
    images, scans, _, K, T = rig_files
    rig.write_rig_folder(tmp_path, K=K, T_cam_lidar=T, images=images, scans=scans, note="test")
    source = rig.RigFrames(tmp_path)
    assert len(source) == 4 and repr(source) == "RigFrames(4 frames)"
    raw = np.fromfile(scans[2], "<f4").reshape(-1, 4)
    keep = ~((np.abs(raw[:, 0]) <= 3.0) & (np.abs(raw[:, 1]) <= 3.0))
    expected = np.array([T[:3, :3] @ p + T[:3, 3] for p in raw[keep, :3].astype(np.float64)])
    record = source[2]
    np.testing.assert_allclose(record["points_cam"], expected, atol=1e-5)
    np.testing.assert_array_equal(record["reflectance"], raw[keep, 3])
    np.testing.assert_array_equal(record["image"], cv2.cvtColor(cv2.imread(str(images[2])), cv2.COLOR_BGR2RGB))
    np.testing.assert_allclose(record["T_cam_lidar"], T, atol=1e-12)
    with pytest.raises(IndexError):
        source[4]
    with pytest.raises(FileNotFoundError, match="no rig.json"):
        rig.RigFrames(tmp_path / "nowhere")
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "rig.json").write_text(json.dumps({"K": K.tolist()}))
    with pytest.raises(DataError, match="malformed"):
        rig.RigFrames(tmp_path / "bad")


def found_error(T) -> tuple[float, float]:
    """Et (cm) and ER (deg) of an extrinsic against the tiny rig's true one (numpy / scipy)."""
    E = np.asarray(T) @ np.linalg.inv(synthetic_frame(0, config=RIG).T_cam_lidar)
    return float(100 * np.linalg.norm(E[:3, 3])), float(np.rad2deg(Rotation.from_matrix(E[:3, :3]).magnitude()))


def test_adapt_command_writes_a_loadable_chain_and_resumes(rig_files, tiny_chain, tmp_path, capsys):
    images, scans, guess, K, T_guess = rig_files
    out = tmp_path / "out"
    argv = [*(f"--images={p}" for p in images), *(f"--scans={p}" for p in scans), f"--calib={guess}",
            *(f"--checkpoints={p}" for p in tiny_chain), "--steps=2", "--batch_size=2", "--search_deg=2",
            f"--out_dir={out}"]
    rc = adapt.main(argv)
    captured = capsys.readouterr()
    assert rc in (0, 3), captured.err
    result = json.loads((out / "adaptation.json").read_text())
    # The extrinsic found is the teacher's optimum on these frames, about 5 cm / 0.6 deg from the truth (measured):
    # within 8 cm / 1 deg, and its rotation closer than the guess's 1.9 deg.
    t_cm, r_deg = found_error(result["T_cam_lidar"])
    assert t_cm < 8.0 and r_deg < 1.0, (t_cm, r_deg)
    teacher = json.loads((out / "teacher.json").read_text())
    # The stages were trained on the teacher's extrinsic (the search, then the alignment), not on a ground truth.
    np.testing.assert_allclose(rig.RigFrames(out / "rig").T_cam_lidar, teacher["T_cam_lidar"], atol=1e-12)
    assert teacher["search"]["half_deg"] == 2.0 and teacher["search"]["poses_scored"] > 3 ** 3  # beyond its 2 deg grid
    np.testing.assert_allclose(result["T_initial"], T_guess, atol=1e-12)
    scores = result["label_free_score"]
    # The extrinsic found is the better of the teacher and the polished adapted chain by the label-free score,
    # and the score is the contrast score of that extrinsic (recomputed here).
    assert scores["found"] == max(scores["teacher"], scores["adapted_network_aligned"] or -np.inf)
    np.testing.assert_allclose(adapt.label_free_score(
        [cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB) for p in images],
        [np.fromfile(p, "<f4").reshape(-1, 4)[:, :3] for p in scans], K, np.asarray(result["T_cam_lidar"]),
        T_ref=T_guess), scores["found"], rtol=1e-5)
    assert result["improved"] == (scores["found"] > scores["initial"])
    # The guard judges the chain: written exactly when the adapted chain's estimate outscores the base chain's.
    assert result["chain_written"] == (scores["adapted_network"] > scores["base_network"]) == (rc == 0)
    assert (out / "adaptation_curve.png").is_file() and (out / "overlay_000000.png").is_file()
    for k in (1, 2):
        assert (out / "stages" / f"stage_{k}" / "checkpoints" / "2").is_dir()
    if result["chain_written"]:
        assert rc == 0 and "wrote" in captured.out
        chain = checkpoints.load_chain([out / "chain"])
        assert jax.tree_util.tree_leaves(chain.variables)[0].shape[0] == 2
        assert chain.inputs.to_json() == {"num_points": 4096, "canvas_hw": list(CANVAS), "resample": "original"}
        for k in (0, 1):  # stage k of the export is the fine-tuned stage's last step, bit for bit
            _, stage = checkpoints.load(out / "stages" / f"stage_{k + 1}", step="latest")
            got = jax.tree_util.tree_map(lambda x: np.asarray(x[k]), chain.variables)
            jax.tree_util.tree_map(np.testing.assert_array_equal, got, jax.tree_util.tree_map(np.asarray, stage))
    else:
        assert rc == 3 and "does not score above" in captured.out and not (out / "chain").exists()
    # Re-running resumes: nothing is trained again, the same extrinsic comes out.
    lines = (out / "stages" / "stage_1" / "metrics.jsonl").read_text().count("\n")
    assert adapt.main(argv) == rc
    assert (out / "stages" / "stage_1" / "metrics.jsonl").read_text().count("\n") == lines  # a finished stage adds no row
    again = json.loads((out / "adaptation.json").read_text())
    np.testing.assert_allclose(again["T_cam_lidar"], result["T_cam_lidar"], atol=1e-6)
    # The same folder from another guess is refused, naming it; nothing in it is touched.
    other = tmp_path / "other.json"
    shifted = np.array(T_guess)
    shifted[0, 3] += 0.05
    other.write_text(json.dumps({"K": K.tolist(), "T_cam_lidar": shifted.tolist()}))
    assert adapt.main([a if not a.startswith("--calib=") else f"--calib={other}" for a in argv]) == 1
    assert "from another guess, intrinsics, frames or --search_deg" in capsys.readouterr().err
    assert adapt.main([*argv, "--search_deg=3"]) == 1  # a teacher found with another search is not reused
    assert "from another guess, intrinsics, frames or --search_deg" in capsys.readouterr().err
    assert json.loads((out / "adaptation.json").read_text()) == again


def test_a_fine_tuning_that_diverges_writes_no_chain_and_removes_a_stale_one(rig_files, tiny_chain, tmp_path, capsys):
    """A learning rate of 1e4 wrecks the stages: the adapted chain's estimate scores below the base chain's, so the
    command says so in one line, exits with 3, and the chain an earlier run left in the folder is gone."""
    images, scans, guess, K, T_guess = rig_files
    out = tmp_path / "out"
    (out / "chain").mkdir(parents=True)
    (out / "chain" / "stale").write_text("an earlier run's chain")
    argv = [*(f"--images={p}" for p in images), *(f"--scans={p}" for p in scans), f"--calib={guess}",
            *(f"--checkpoints={p}" for p in tiny_chain), "--steps=3", "--batch_size=2", "--search_deg=2",
            "--learning_rate=1e4", "--teacher_frames=3", f"--out_dir={out}"]
    assert adapt.main(argv) == 3
    printed = capsys.readouterr().out
    result = json.loads((out / "adaptation.json").read_text())
    # --teacher_frames=3 of 4: the teacher and the guard read frames 0, 2, 3 (evenly spaced, both ends), the
    # fine-tuning every frame.
    assert result["frames"] == ["000000", "000002", "000003"] and len(result["train_frames"]) == 4
    assert len(rig.RigFrames(out / "rig")) == 4
    scores = result["label_free_score"]
    assert not result["chain_written"] and not (out / "chain").exists()
    assert not scores["adapted_network"] > scores["base_network"]  # NaN (a wrecked network) is not better either
    assert "does not score above the base chain's" in printed


def test_each_stage_is_fine_tuned_on_its_own_range_whatever_the_chains_form(tmp_path):
    """A custom range (index 0) and a paper range, read from the workdirs and again from their stacked export;
    a converted folder, which records no range, falls back to the paper's range of its position."""
    model = LCCNetTiny()
    ranges = [(0, 0.7, 7.0), (2, 1.0, 10.0)]
    dirs = [write_training_workdir(tmp_path / f"s{k}", model, random_variables(model, k), num_points=64,
                                   canvas_hw=(64, 208), train_range=r) for k, r in enumerate(ranges)]
    chain = checkpoints.load_chain(dirs)
    checkpoints.save_stacked(tmp_path / "stacked", chain)
    converted = tmp_path / "conv"
    checkpoints.save_converted(converted, random_variables(model, 5), kind="lccnet",
                               config=lccnet_config(model))
    for loaded in (chain, checkpoints.load_chain([tmp_path / "stacked"])):
        for k, (index, t, r) in enumerate(ranges):
            c = adapt.stage_config(loaded, k, out_dir=tmp_path / "o", steps=1, batch_size=1, learning_rate=1e-4, seed=0)
            assert (c.range.index, c.range.max_translation_m, c.range.max_rotation_deg) == (index, t, r)
    two = checkpoints.load_chain([converted, converted])
    for k, want in enumerate([(1, 1.5, 20.0), (2, 1.0, 10.0)]):
        c = adapt.stage_config(two, k, out_dir=tmp_path / "o", steps=1, batch_size=1, learning_rate=1e-4, seed=0)
        assert (c.range.index, c.range.max_translation_m, c.range.max_rotation_deg) == want


def test_adapt_errors_are_one_line(rig_files, tiny_chain, tmp_path, capsys):
    images, scans, guess, K, T_guess = rig_files
    base = [f"--calib={guess}", *(f"--checkpoints={p}" for p in tiny_chain), f"--out_dir={tmp_path / 'o'}"]
    few = [*(f"--images={p}" for p in images[:2]), *(f"--scans={p}" for p in scans[:2])]
    assert adapt.main([*few, *base]) == 1
    assert "adaptation needs at least 3 image + scan pairs" in capsys.readouterr().err
    pairs = [*(f"--images={p}" for p in images), *(f"--scans={p}" for p in scans)]
    skew = tmp_path / "skew.json"
    S = np.array(T_guess)
    S[0, 1] += 0.3
    skew.write_text(json.dumps({"K": K.tolist(), "T_cam_lidar": S.tolist()}))
    assert adapt.main([*pairs, f"--calib={skew}", *base[1:]]) == 1
    assert "not a rigid transform" in capsys.readouterr().err
    away = tmp_path / "away.json"  # the camera 500 m to the side: no point in the image
    shifted = np.array(T_guess)
    shifted[0, 3] += 500.0
    away.write_text(json.dumps({"K": K.tolist(), "T_cam_lidar": shifted.tolist()}))
    assert adapt.main([*pairs, f"--calib={away}", *base[1:]]) == 1
    err = capsys.readouterr().err
    assert "under the initial extrinsic" in err and len(err.strip().splitlines()) == 1
    assert adapt.main([*pairs, *base[1:]]) == 1
    assert "pass --calib" in capsys.readouterr().err
    assert adapt.main([*pairs, *base, "--steps=2,2,2"]) == 1
    assert "--steps has 3 values for a chain of 2 stages" in capsys.readouterr().err
    assert adapt.main([*pairs, *base, "--teacher_frames=2"]) == 1
    assert "--teacher_frames=2 leaves 2 frame(s); the teacher needs at least 3" in capsys.readouterr().err
    assert not (tmp_path / "o" / "adaptation.json").exists()


def test_config_check_names_a_missing_rig_folder(tmp_path):
    from configs import common
    from lccnet_jax.train.config import check_config

    c = common.get_config()
    c.data.dataset, c.data.data_dir = "rig", str(tmp_path / "nowhere")
    with pytest.raises(FileNotFoundError, match=r"config.data.data_dir = .*nowhere.*: no rig.json"):
        check_config(c)
