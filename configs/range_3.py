"""Range model 3 of 5: +-0.5 m, +-5 deg.

Fine-tunes range 2's model (``init_from = runs/<source>_range_2``): train that first.

KITTI odometry at the paper's scale (needs the KITTI folder and an accelerator)::

    python train.py --config configs/range_3.py --config.data.manual_dir=/data/kitti/odometry

Synthetic scenes, CPU-sized::

    python train.py --config configs/range_3.py:synthetic
"""

from configs import common


def get_config(source: str = "kitti"):
    return common.range_config(3, source)
