"""Every file in configs/ loads through train.py's flag parser and passes check_config.

References (docs/REFERENCE.md, "Decalibration sampling" and "Network"): the five ranges
(1.5 m, 20 deg), (1.0 m, 10 deg), (0.5 m, 5 deg), (0.2 m, 2 deg), (0.1 m,
1 deg); the network at 256x512 input uses about 58.3 M parameters, fc1 alone
67712 x 512 (+ bias).
"""

from __future__ import annotations

import pathlib

import pytest

from lccnet_jax import cli
from lccnet_jax.models import lccnet_from_config
from lccnet_jax.train.config import check_config

pytestmark = pytest.mark.filterwarnings("ignore:the load_module:DeprecationWarning")  # ml_collections

CONFIGS = pathlib.Path(__file__).resolve().parents[1] / "configs"
# The paper's range models, k -> (max translation m, max rotation deg), docs/REFERENCE.md.
PAPER_RANGES = {1: (1.5, 20.0), 2: (1.0, 10.0), 3: (0.5, 5.0), 4: (0.2, 2.0), 5: (0.1, 1.0)}
# (file[:argument], the paper's range it must train). kitti.py:N, kitti_raw.py:N and synthetic.py:N pick range N.
CASES = [
    ("common.py", 1), ("smoke.py", 1), ("smoke.py:synthetic", 1), ("gpu.py", 1), ("synthetic.py", 1),
    *((f"synthetic.py:{k}", k) for k in range(1, 6)), *((f"kitti.py:{k}", k) for k in range(1, 6)),
    *((f"kitti_raw.py:{k}", k) for k in range(1, 6)),
]


def _load(spec: str):
    argv = [f"--config={CONFIGS / spec}"]
    fv = cli.new_flags()
    cli.define_config_flag(fv, argv, default=CONFIGS / "common.py", help_="")
    assert cli.parse(fv, argv, prog="train.py", doc="") == []
    return cli.config(fv)


def test_every_config_file_is_covered():
    files = {p.name for p in CONFIGS.glob("*.py")} - {"__init__.py"}
    assert files == {spec.split(":")[0] for spec, _ in CASES}


@pytest.mark.parametrize("spec,index", CASES)
def test_config_files_load_and_validate(spec, index, tmp_path):
    c = _load(spec)
    assert (c.range.max_translation_m, c.range.max_rotation_deg) == pytest.approx(PAPER_RANGES[index])
    c.workdir, c.data.data_dir = str(tmp_path / "run"), str(tmp_path)
    if c.data.dataset == "kitti_odometry":  # not built: needs the raw folder
        (tmp_path / "sequences").mkdir()
        c.data.manual_dir = str(tmp_path)
    if c.data.dataset == "kitti_raw":  # not built: needs the raw folder of date folders
        c.data.manual_dir = str(tmp_path)
    if c.init_from:  # range k > 1 starts from range k - 1's workdir
        assert c.init_from.endswith(f"range_{index - 1}")
        (tmp_path / "prev").mkdir()
        c.init_from = str(tmp_path / "prev")
    check_config(c)


def test_gpu_config_builds_the_papers_network():
    """The model the gpu config trains has the paper's size: 58.3 M parameters, fc1 67712 -> 512."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    c = _load("gpu.py")
    model = lccnet_from_config(c.model, compute_dtype=c.train.compute_dtype)
    h, w = model.input_hw
    shapes = jax.eval_shape(lambda: model.init(jax.random.key(0), jnp.zeros((1, h, w, 3)), jnp.zeros((1, h, w, 1))))
    count = sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(shapes["params"]))
    assert abs(count / 1e6 - 58.3) < 0.05, count
    assert shapes["params"]["fc1"]["kernel"].shape == (67712, 512)
