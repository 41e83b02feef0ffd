"""Every file in configs/ loads through train.py's flag parser and passes check_config."""

from __future__ import annotations

import pathlib

import pytest
from absl import flags
from ml_collections import config_flags

from lccnet_jax.train.config import check_config

pytestmark = pytest.mark.filterwarnings("ignore:the load_module:DeprecationWarning")  # ml_collections

CONFIGS = pathlib.Path(__file__).resolve().parents[1] / "configs"
# (file[:argument], expected range index). kitti/range_k configs name a source.
CASES = [
    ("common.py", 1), ("synthetic.py", 1), ("synthetic.py:3", 3), ("smoke.py", 1), ("smoke.py:synthetic", 1),
    ("gpu.py", 1), ("kitti.py:1", 1), ("kitti.py:5", 5),
    ("range_1.py", 1), ("range_2.py", 2), ("range_3.py:synthetic", 3), ("range_4.py", 4), ("range_5.py", 5),
]


def _load(spec: str):
    fv = flags.FlagValues()
    config_flags.DEFINE_config_file("config", str(CONFIGS / "common.py"), "", flag_values=fv)
    fv(["prog", f"--config={CONFIGS / spec}"])
    return fv.config


def test_every_config_file_is_covered():
    files = {p.name for p in CONFIGS.glob("*.py")} - {"__init__.py"}
    assert files == {spec.split(":")[0] for spec, _ in CASES}


@pytest.mark.parametrize("spec,index", CASES)
def test_config_files_load_and_validate(spec, index, tmp_path):
    c = _load(spec)
    assert c.range.index == index
    c.workdir, c.data.data_dir = str(tmp_path / "run"), str(tmp_path)
    if c.data.dataset == "kitti_odometry":  # not built: needs the raw folder
        (tmp_path / "sequences").mkdir()
        c.data.manual_dir = str(tmp_path)
    if c.init_from:  # range k > 1 starts from range k - 1's workdir
        assert c.init_from.endswith(f"range_{index - 1}")
        (tmp_path / "prev").mkdir()
        c.init_from = str(tmp_path / "prev")
    check_config(c)


def test_gpu_config_is_the_papers_network():
    c = _load("gpu.py")
    assert tuple(c.model.input_hw) == (256, 512) and c.model.width == 1.0
    assert c.train.compute_dtype == "bfloat16" and c.data.dataset == "lccnet_synthetic"
