"""The paper's network on one accelerator, synthetic scenes, range 1, a short run::

    python train.py --config configs/gpu.py
    python train.py --config configs/gpu.py --config.train.time_limit_min=4 --config.workdir=runs/gpu_run

Full-width ResNet-18 towers at the paper's 256x512 input, batch 32, bfloat16
compute (float32 parameters), 131,072 points per cloud, on the ``cpu`` config
of ``lccnet_synthetic`` (400 / 50 / 50 scenes, built on first use; the renderer
runs on the accelerator), with the original's recipe
(``common.use_paper_recipe``). Validation every 100 steps. Used by
``benchmarks/device/gpu_run.sh`` for the GPU learning curve.
"""

from configs import common


def get_config():
    c = common.use_paper_recipe(common.range_config(1, "synthetic"))
    c.name = "gpu_synthetic_range_1"
    c.workdir = "runs/gpu_synthetic_range_1"
    c.model.input_hw = (256, 512)
    c.model.width = 1.0
    c.data.num_points = 131072
    c.data.worker_count = 4
    c.train.batch_size = 32
    c.train.steps = 20000
    c.train.time_limit_min = 10.0
    c.train.compute_dtype = "bfloat16"
    c.train.checkpoint_every = 500
    c.val.batch_size = 16
    return c
