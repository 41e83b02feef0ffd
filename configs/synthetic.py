"""Synthetic street scenes, CPU-sized; the argument picks the range model (default 1)::

    python train.py --config configs/synthetic.py        # = the default of train.py
    python train.py --config configs/synthetic.py:2      # fine-tunes runs/synthetic_range_1
"""

from configs import common


def get_config(index: str = "1"):
    return common.range_config(int(index), "synthetic")
