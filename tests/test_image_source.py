"""The image-reliance check: frames with their own, another frame's or a blank image.

References: numpy indexing and block means for the swapped and resized
images; the evaluation of frames whose images were swapped by hand; the
dependence formula evaluated by hand on the benchmark's own rows.
"""

from __future__ import annotations

import json
import pathlib
import subprocess
import sys

import numpy as np
import pytest

from lccnet_jax.data import batch as data_batch
from lccnet_jax.data.image_source import BLANK_GREY, ImageSource, image_dependence
from lccnet_jax.data.record import Frame
from lccnet_jax.errors import ConfigError
from lccnet_jax.evaluation import run as ev
from lccnet_jax.models import LCCNetTiny
from lccnet_jax.refine import stack_variables
from model_fixtures import random_variables, write_training_workdir  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _frames(n, rng, hw=(40, 80)):
    return [Frame(image=rng.integers(0, 256, (*hw, 3), dtype=np.uint8),
                  points_lidar=rng.normal(size=(50, 3)).astype(np.float32), reflectance=np.zeros(50, np.float32),
                  points_cam=rng.normal(size=(50, 3)).astype(np.float32) + [0, 0, 10],
                  K=np.diag([60.0, 60.0, 1.0]), T_cam_lidar=np.eye(4), sequence="s", frame_id=str(i))
            for i in range(n)]


def test_shifted_blank_and_own_images_of_frames_and_records():
    rng = np.random.default_rng(0)
    frames = _frames(5, rng)
    records = [{"image": f.image, "points_cam": f.points_cam, "K": f.K} for f in frames]
    for source, image_of in ((frames, lambda r: r.image), (records, lambda r: r["image"])):
        own = ImageSource(source, "own")
        shifted = ImageSource(source, "shifted", shift=2)
        blank = ImageSource(source, "blank")
        assert len(shifted) == 5
        for i in range(5):
            assert image_of(own[i]) is image_of(source[i])
            np.testing.assert_array_equal(image_of(shifted[i]), image_of(source[(i + 2) % 5]))
            assert np.all(image_of(blank[i]) == BLANK_GREY) and image_of(blank[i]).shape == image_of(source[i]).shape
            # The cloud and the intrinsics stay the frame's own.
            other = shifted[i]
            cloud = other.points_cam if isinstance(other, Frame) else other["points_cam"]
            np.testing.assert_array_equal(cloud, frames[i].points_cam)
        assert [image_of(r).tobytes() for r in shifted] == [image_of(source[(i + 2) % 5]).tobytes() for i in range(5)]


def test_another_size_is_resized_to_the_frames_own():
    """A 2x larger image of constant 2x2 blocks: the area resize gives exactly the block values."""
    rng = np.random.default_rng(1)
    small = _frames(1, rng, hw=(40, 80))[0]
    blocks = rng.integers(0, 256, (40, 80, 3), dtype=np.uint8)
    large = Frame(**{**small.__dict__, "image": np.repeat(np.repeat(blocks, 2, axis=0), 2, axis=1)})
    got = ImageSource([small, large], "shifted", shift=1)[0].image
    np.testing.assert_array_equal(got, blocks)


def test_bad_mode_or_shift_is_a_config_error():
    frames = _frames(3, np.random.default_rng(2))
    with pytest.raises(ConfigError, match="image source must be one of own, shifted, blank"):
        ImageSource(frames, "other")
    with pytest.raises(ConfigError, match="image shift 6 gives each of the 3 records its own image"):
        ImageSource(frames, "shifted", shift=6)


def test_image_dependence_formula():
    assert image_dependence(100.0, 20.0, 20.0) == 0.0
    assert image_dependence(100.0, 20.0, 100.0) == 1.0
    assert image_dependence(100.0, 20.0, 60.0) == pytest.approx(0.5)
    assert np.isnan(image_dependence(10.0, 12.0, 5.0))


def test_evaluation_with_shifted_images_equals_frames_swapped_by_hand():
    """A random tiny network (it reads the image): the shifted source is the hand-swapped frames exactly."""
    rng = np.random.default_rng(3)
    frames = _frames(4, rng, hw=(60, 120))
    swapped = [Frame(**{**f.__dict__, "image": frames[(i + 3) % 4].image}) for i, f in enumerate(frames)]
    model = LCCNetTiny()
    stacked = stack_variables([random_variables(model, 0)])
    params = np.concatenate([rng.uniform(-0.2, 0.2, (4, 3)), np.deg2rad(rng.uniform(-3, 3, (4, 3)))], -1)

    def run(source):
        batches = data_batch.frame_batches(source, batch_size=2, num_points=50, canvas_hw=(64, 128), seed=0)
        return ev.evaluate(model, stacked, batches, params, ev.EvalOptions(
            batch_size=2, multi_frame_trials=0, num_overlays=0, timing_repeats=0)).residuals

    by_hand, shifted, own = run(swapped), run(ImageSource(frames, "shifted", shift=3)), run(frames)
    np.testing.assert_array_equal(shifted, by_hand)
    assert np.abs(shifted[1] - own[1]).max() > 1e-6  # the network does look at the image


def test_benchmark_writes_rows_and_the_dependence_of_its_rows(tmp_path):
    model = LCCNetTiny()
    workdir = write_training_workdir(tmp_path / "run", model, random_variables(model, 0), num_points=300,
                                     canvas_hw=(64, 208))
    out = tmp_path / "rel"
    cmd = [sys.executable, str(ROOT / "benchmarks" / "image_reliance.py"), f"--checkpoints={workdir}",
           "--ranges=3", "--dataset=random", "--num_frames=4", "--batch_size=4", "--seeds=0,1",
           "--image_shift=1", f"--out={out}"]
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads((out / "reliance.json").read_text())
    rows = {r["mode"]: r for r in result["rows"]}
    assert set(rows) == {"own", "shifted", "blank"} and all(r["frames"] == 8 for r in rows.values())
    # Same decalibrations whatever the image: the errors before agree.
    assert len({r["Et_before_cm"] for r in rows.values()}) == 1
    for d in result["dependence"]:
        wrong, own = rows[d["mode"]], rows["own"]
        want = (wrong["Et_after_cm"] - own["Et_after_cm"]) / (own["Et_before_cm"] - own["Et_after_cm"])
        if own["Et_before_cm"] > own["Et_after_cm"]:
            assert d["D_t"] == pytest.approx(want)
    assert "| 3 | shifted |" in (out / "reliance.md").read_text()
