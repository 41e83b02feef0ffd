"""lccnet-jax: LiDAR-camera extrinsic self-calibration (LCCNet) in JAX/Flax.

Layers, bottom to top; each imports only layers listed before it (and
``lccnet_jax.errors``, the project's error types, which imports nothing, and
``lccnet_jax.interruption``, file locks and removal of what a killed writer
left, which imports only the error types):

- ``geometry``: quaternions, SE(3), decalibration sampling, Z-buffer depth
  images, projection, network input preparation. Pure jnp.
- ``ops``: the correlation (cost volume) layer. Pure jnp.
- ``models``: Flax ResNet-18 towers and LCCNet, ``lccnet_from_config`` (the
  one dict -> model builder), the PyTorch weight import (``torch_import``).
- ``losses``: the three loss terms. Pure jnp.
- ``refine``: the stage chain as one ``lax.scan``, the multi-frame median.
- ``align``: the pose-differentiable edge-alignment objective and the
  multi-frame geometric refinement. Pure jnp.
- ``checkpoints``: one loader for every on-disk form (``load``,
  ``load_chain``) and the exports.
- ``data``: KITTI and rig readers, synthetic scenes, TFDS builders, the grain
  pipeline, and ``data.batch``, the one builder of padded batches.
- ``visualize``: points over images, depth colouring, overlay panels.
- ``evaluation.metrics``: the one error rule of a stage's residual.
- ``train``: state, sharded step, loop, training checkpoints, logging.
- ``evaluation``: the chain over a split (``run``) or a rig's frames
  (``calibration``), tables, plots.
- ``cli`` and the entry points ``train.py``, ``eval.py``, ``python -m
  lccnet_jax.calibrate``, ``python -m lccnet_jax.convert``: absl flags, thin.
"""

__version__ = "0.1.0"
