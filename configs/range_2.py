"""Range model 2 of 5: +-1.0 m, +-10 deg.

Fine-tunes range 1's model (``init_from = runs/<source>_range_1``): train that first.

KITTI odometry at the paper's scale (needs the KITTI folder and an accelerator)::

    python train.py --config configs/range_2.py --config.data.manual_dir=/data/kitti/odometry

Synthetic scenes, CPU-sized::

    python train.py --config configs/range_2.py:synthetic
"""

from configs import common


def get_config(source: str = "kitti"):
    return common.range_config(2, source)
