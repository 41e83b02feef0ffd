"""lccnet-jax: LiDAR-camera extrinsic self-calibration (LCCNet) in JAX/Flax.

Layers, bottom to top (each imports only those below it):

- ``lccnet_jax.geometry``: quaternions, SE(3), decalibration sampling, Z-buffer
  depth images, network input preparation. Pure jnp.
- ``lccnet_jax.ops``: the correlation (cost volume) layer. Pure jnp.
- ``lccnet_jax.models``: Flax ResNet-18 towers, LCCNet, checkpoint converters.
- ``lccnet_jax.data``: KITTI readers, synthetic scenes, TFDS builders, input pipeline.
"""

__version__ = "0.1.0"
