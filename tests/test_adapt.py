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
from lccnet_jax.models import LCCNetTiny
from model_fixtures import random_variables, write_training_workdir  # noqa: E402  (tests/ is on sys.path)

TINY = SyntheticConfig(image_hw=(64, 208), num_beams=16, azimuth_step_deg=0.64)


@pytest.fixture(scope="module")
def rig_files(tmp_path_factory):
    """Four tiny synthetic frames as image + scan files, and a guess 4 cm / 1.5 deg off their extrinsic."""
    root = tmp_path_factory.mktemp("rig")
    images, scans = [], []
    for seed in range(4):
        f = synthetic_frame(seed, config=TINY)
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
    """Two tiny stage workdirs (train.py's layout) trained on the tiny canvas."""
    root = tmp_path_factory.mktemp("chain")
    model = LCCNetTiny()
    return [str(write_training_workdir(root / f"stage_{k}", model, random_variables(model, k), num_points=4096,
                                       canvas_hw=(64, 208))) for k in (1, 2)]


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
    teacher = json.loads((out / "teacher.json").read_text())
    # The stages were trained on the teacher's extrinsic (the search, then the alignment), not on a ground truth.
    np.testing.assert_allclose(rig.RigFrames(out / "rig").T_cam_lidar, teacher["T_cam_lidar"], atol=1e-12)
    assert teacher["search"]["poses_scored"] == 5 ** 3 + 9 ** 3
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
    assert (out / "adaptation_curve.png").is_file() and (out / "overlay_000000.png").is_file()
    for k in (1, 2):
        assert (out / "stages" / f"stage_{k}" / "checkpoints" / "2").is_dir()
    if result["improved"]:
        assert rc == 0 and "wrote" in captured.out
        chain = checkpoints.load_chain([out / "chain"])
        assert jax.tree_util.tree_leaves(chain.variables)[0].shape[0] == 2
        assert chain.inputs.to_json() == {"num_points": 4096, "canvas_hw": [64, 208], "resample": "original"}
        for k in (0, 1):  # stage k of the export is the fine-tuned stage's last step, bit for bit
            _, stage = checkpoints.load(out / "stages" / f"stage_{k + 1}", step="latest")
            got = jax.tree_util.tree_map(lambda x: np.asarray(x[k]), chain.variables)
            jax.tree_util.tree_map(np.testing.assert_array_equal, got, jax.tree_util.tree_map(np.asarray, stage))
    else:
        assert rc == 3 and "did not improve" in captured.out and not (out / "chain").exists()
    # Re-running resumes: nothing is trained again, the same extrinsic comes out.
    lines = (out / "stages" / "stage_1" / "metrics.jsonl").read_text().count("\n")
    assert adapt.main(argv) == rc
    assert (out / "stages" / "stage_1" / "metrics.jsonl").read_text().count("\n") <= lines + 1
    again = json.loads((out / "adaptation.json").read_text())
    np.testing.assert_allclose(again["T_cam_lidar"], result["T_cam_lidar"], atol=1e-6)
    # The same folder from another guess is refused, naming it; nothing in it is touched.
    other = tmp_path / "other.json"
    shifted = np.array(T_guess)
    shifted[0, 3] += 0.05
    other.write_text(json.dumps({"K": K.tolist(), "T_cam_lidar": shifted.tolist()}))
    assert adapt.main([a if not a.startswith("--calib=") else f"--calib={other}" for a in argv]) == 1
    assert "from another guess or other frames" in capsys.readouterr().err
    assert json.loads((out / "adaptation.json").read_text()) == again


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
    assert not (tmp_path / "o" / "adaptation.json").exists()


def test_config_check_names_a_missing_rig_folder(tmp_path):
    from configs import common
    from lccnet_jax.train.config import check_config

    c = common.get_config()
    c.data.dataset, c.data.data_dir = "rig", str(tmp_path / "nowhere")
    with pytest.raises(FileNotFoundError, match=r"config.data.data_dir = .*nowhere.*: no rig.json"):
        check_config(c)
