"""Real KITTI raw drives at the CPU scale; the argument picks the range model (default 1)::

    python train.py --config configs/kitti_raw.py:1        # drives laid out in ~/kitti_raw
    python train.py --config configs/kitti_raw.py:2        # fine-tunes runs/kitti_raw_range_1

The CPU recipe and network of configs/common.py on the ``kitti_raw`` builder
config ``2011_09_26`` (train drive 0005, validation the day's second drive:
whole drives, never single frames), every point of each scan. Range ``N > 1``
fine-tunes range ``N - 1`` (``init_from = runs/kitti_raw_range_<N-1>``).
"""

from configs import common


def get_config(index: str = "1"):
    return common.range_config(int(index), "kitti_raw")
