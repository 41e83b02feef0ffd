"""Range model 1 of 5: +-1.5 m, +-20 deg.

KITTI odometry at the paper's scale (needs the KITTI folder and an accelerator)::

    python train.py --config configs/range_1.py --config.data.manual_dir=/data/kitti/odometry

Synthetic scenes, CPU-sized::

    python train.py --config configs/range_1.py:synthetic
"""

from configs import common


def get_config(source: str = "kitti"):
    return common.range_config(1, source)
