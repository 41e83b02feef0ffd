"""Range model 4 of 5: +-0.2 m, +-2 deg.

Fine-tunes range 3's model (``init_from = runs/<source>_range_3``): train that first.

KITTI odometry at the paper's scale (needs the KITTI folder and an accelerator)::

    python train.py --config configs/range_4.py --config.data.manual_dir=/data/kitti/odometry

Synthetic scenes, CPU-sized::

    python train.py --config configs/range_4.py:synthetic
"""

from configs import common


def get_config(source: str = "kitti"):
    return common.range_config(4, source)
