"""Tiny shapes for tests and a first end-to-end check (seconds per step on a CPU)::

    python train.py --config configs/smoke.py --config.workdir=runs/smoke
    python train.py --config configs/smoke.py:synthetic --config.workdir=runs/smoke_synth

Default: random noise frames fed through the real pipeline (nothing to build,
nothing to learn). ``:synthetic`` reads the ``tiny`` config of the
``lccnet_synthetic`` TFDS builder instead (64x208 images, 16-beam LiDAR; built
on first use). The network is the quarter-width LCCNet at 64x128, trained with
the original's recipe (``common.use_paper_recipe``).
"""

from configs import common


def get_config(source: str = "random"):
    if source not in ("random", "synthetic"):
        raise ValueError(f"configs/smoke.py: argument must be 'random' or 'synthetic', got {source!r}")
    c = common.use_paper_recipe(common.get_config())
    c.name = f"smoke_{source}"
    c.workdir = f"runs/{c.name}"
    c.data.dataset = "random" if source == "random" else "lccnet_synthetic"
    c.data.builder_config = "" if source == "random" else "tiny"
    c.data.canvas_hw = (64, 208)
    c.data.num_points = 4096
    c.data.read_threads = 1
    c.model.input_hw = (64, 128)
    c.model.width = 0.25
    c.train.batch_size = 4
    c.train.steps = 6
    c.train.time_limit_min = 0.0
    c.train.log_every = 1
    c.train.checkpoint_every = 2
    c.train.keep_checkpoints = 2
    c.val.every = 3
    c.val.num_examples = 8
    c.val.batch_size = 4
    c.val.num_overlays = 1
    return c
