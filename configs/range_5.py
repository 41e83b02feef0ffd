"""Range model 5 of 5: +-0.1 m, +-1 deg.

Fine-tunes range 4's model (``init_from = runs/<source>_range_4``): train that first.

KITTI odometry at the paper's scale (needs the KITTI folder and an accelerator)::

    python train.py --config configs/range_5.py --config.data.manual_dir=/data/kitti/odometry

Synthetic scenes, CPU-sized::

    python train.py --config configs/range_5.py:synthetic
"""

from configs import common


def get_config(source: str = "kitti"):
    return common.range_config(5, source)
