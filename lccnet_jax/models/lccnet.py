"""LCCNet: two ResNet-18 towers, a correlation cost volume and a regression head.

Flax modules.

Data flow (NHWC, shapes for the default 256x512 input)::

    rgb   (B,256,512,3) -> RGB tower   -> (B,8,16,512) --+
                                                        +-> correlation (d=4) -> LeakyReLU
    depth (B,256,512,1) -> depth tower -> (B,8,16,512) --+      (B,8,16,81)
    dense block: 5 x [x = concat(LeakyReLU(conv3x3(x)), x)]      (B,8,16,529)
    flatten (NHWC order) -> fc1 512 -> LeakyReLU
        -> fc1_trasl 256 -> LeakyReLU -> fc2_trasl 3   translation (metres)
        -> fc1_rot   256 -> LeakyReLU -> fc2_rot   4   quaternion (w,x,y,z), L2-normalised

The architecture is the one of docs/REFERENCE.md, "Network". The prediction is
the decalibration ``G`` applied to the calibrated cloud (same file, "Frames and
conventions"). The flatten is NHWC, so fc1's kernel rows are in (H, W, C)
order; the checkpoint converter permutes the original's (C, H, W) rows.

Init as the original: every conv Kaiming-normal (fan-in, gain sqrt 2) with zero
bias, every Dense PyTorch's default ``U(-1/sqrt(fan_in), 1/sqrt(fan_in))`` for
kernel and bias. ``init_lccnet`` optionally takes an ImageNet ResNet-18 for the
RGB tower (read by :mod:`lccnet_jax.models.torch_import`).

:func:`lccnet_from_config` is the one way to build an ``LCCNet`` from a dict
(a checkpoint's metadata, a training config's ``model`` section);
:func:`lccnet_config` is its inverse.

References:
    X. Lv, B. Wang, Z. Dou, D. Ye, S. Wang, "LCCNet: LiDAR and Camera
    Self-Calibration using Cost Volume Network", CVPR Workshops 2021.
"""

from __future__ import annotations

import functools
import math
from typing import Any, Mapping, Sequence

import jax
import jax.numpy as jnp
import flax.linen as nn
from flax import traverse_util

from lccnet_jax.errors import CheckpointError, ConfigError

from lccnet_jax.geometry import quat_normalize
from lccnet_jax.models.resnet import ResNet18, conv_kernel_init, leaky_relu
from lccnet_jax.ops import correlation

DEFAULT_INPUT_HW = (256, 512)
DENSE_FEATURES = (128, 128, 96, 64, 32)
# The constructor arguments that define an LCCNet's variables (dtype, fused_bn, bn_axis_name do not).
CONFIG_KEYS = ("input_hw", "width", "max_displacement", "dense_features", "fc_features", "head_features",
               "feature_stride")
# Keys a training config's model section may hold besides CONFIG_KEYS: how to initialise, not what to build.
INIT_KEYS = ("resnet18_pth",)
COMPUTE_DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}


def _torch_default_uniform(fan_in: int):
    """PyTorch's default Linear init, U(-1/sqrt(fan_in), 1/sqrt(fan_in))."""
    bound = 1.0 / math.sqrt(fan_in)

    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


def _dense(features: int, fan_in: int, name: str, dtype: Any) -> nn.Dense:
    init = _torch_default_uniform(fan_in)
    return nn.Dense(features, kernel_init=init, bias_init=init, dtype=dtype, name=name)


def _strided(n: int, stride: int) -> int:
    """Size after the tower: 7x7/2 pad 3, max-pool 3/2 pad 1 and the 3x3/2 pad 1 stages each take ceil(n / 2)."""
    for _ in range(stride.bit_length() - 1):
        n = -(-n // 2)
    return n


class LCCNet(nn.Module):
    """The LCCNet regression network.

    Attributes:
        input_hw: network input size ``(H, W)``; fc1's size follows from it.
        feature_stride: stride of the tower outputs the cost volume compares:
            32 (the original) or 16 (a finer cost volume, 4x the cells).
        max_displacement: correlation search radius in feature pixels.
        width: tower channel multiplier (1.0 = the original ResNet-18).
        dense_features: output channels of the five dense-block convs.
        fc_features: fc1 output size.
        head_features: hidden size of each head.
        fused_bn: BatchNorm folded into the convs (inference only; variables
            from ``fold_batchnorm``).
        bn_axis_name: mapped axis for BatchNorm statistics under
            shard_map/pmap (not needed under jit with sharded arrays).
        dtype: computation dtype (parameters stay float32; outputs float32).
    """

    input_hw: tuple[int, int] = DEFAULT_INPUT_HW
    max_displacement: int = 4
    width: float = 1.0
    dense_features: Sequence[int] = DENSE_FEATURES
    fc_features: int = 512
    head_features: int = 256
    feature_stride: int = 32
    fused_bn: bool = False
    bn_axis_name: str | None = None
    dtype: Any = jnp.float32

    @property
    def feature_hw(self) -> tuple[int, int]:
        """Spatial size of the tower outputs (``feature_stride``, rounded up)."""
        return _strided(self.input_hw[0], self.feature_stride), _strided(self.input_hw[1], self.feature_stride)

    @property
    def fc1_in_features(self) -> int:
        """Length of the flattened dense-block output."""
        channels = (2 * self.max_displacement + 1) ** 2 + sum(self.dense_features)
        return channels * self.feature_hw[0] * self.feature_hw[1]

    @nn.compact
    def __call__(self, rgb: jax.Array, depth: jax.Array, *, train: bool = False,
                 depth_match: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
        """Predict the decalibration.

        Args:
            rgb: ``(B, H, W, 3)`` ImageNet-normalised image, ``(H, W) = input_hw``.
            depth: ``(B, H, W, 1)`` depth image in metres / 80 (0 = empty).
            train: BatchNorm batch statistics; pass ``mutable=["batch_stats"]``.
            depth_match: optional ``(B, H, W, 1)`` second depth image (the
                calibrated one, for :func:`lccnet_jax.losses.feature_match_loss`):
                it goes through the depth tower with the tower's running
                BatchNorm statistics (never its batch statistics, which stay
                ``depth``'s own), and the tower outputs ``f_rgb`` and ``f_depth_match``
                ``(B, h, w, C)`` are sown into the ``"features"`` collection
                (pass ``mutable=[..., "features"]``). The prediction uses ``depth`` only.

        Returns:
            ``(translation (B, 3) metres, quaternion (B, 4) unit (w, x, y, z))``,
            float32.
        """
        h, w = self.input_hw
        if rgb.ndim != 4 or rgb.shape[1:] != (h, w, 3):
            raise ValueError(f"rgb must be (B, {h}, {w}, 3), got {rgb.shape}")
        if depth.shape != rgb.shape[:3] + (1,):
            raise ValueError(f"depth must be (B, {h}, {w}, 1) matching rgb {rgb.shape}, got {depth.shape}")
        tower = functools.partial(
            ResNet18, width=self.width, output_stride=self.feature_stride, fused_bn=self.fused_bn,
            bn_axis_name=self.bn_axis_name, dtype=self.dtype,
        )
        f_rgb = tower(stem="rgb", name="rgb_encoder")(rgb, train=train)
        depth_tower = tower(stem="depth", name="depth_encoder")
        f_depth = depth_tower(depth, train=train)
        if depth_match is not None:
            if depth_match.shape != depth.shape:
                raise ValueError(f"depth_match must have depth's shape {depth.shape}, got {depth_match.shape}")
            # The same tower with its running statistics: the main path's batch statistics (and their update)
            # stay those of ``depth`` alone, so the prediction does not change with the matching loss on.
            f_match = depth_tower(depth_match, train=False)
            self.sow("features", "f_rgb", f_rgb)
            self.sow("features", "f_depth_match", f_match)

        x = correlation(f_rgb, f_depth, max_displacement=self.max_displacement)
        x = leaky_relu(x.astype(self.dtype))
        for i, features in enumerate(self.dense_features):
            y = nn.Conv(
                features, (3, 3), padding=((1, 1), (1, 1)), kernel_init=conv_kernel_init,
                bias_init=nn.initializers.zeros, dtype=self.dtype, name=f"conv6_{i}",
            )(x)
            x = jnp.concatenate([leaky_relu(y), x], axis=-1)  # new features in front

        x = x.reshape(x.shape[0], -1)  # NHWC flatten; the converter permutes fc1's rows
        x = leaky_relu(_dense(self.fc_features, x.shape[-1], "fc1", self.dtype)(x))
        t = leaky_relu(_dense(self.head_features, self.fc_features, "fc1_trasl", self.dtype)(x))
        t = _dense(3, self.head_features, "fc2_trasl", self.dtype)(t)
        q = leaky_relu(_dense(self.head_features, self.fc_features, "fc1_rot", self.dtype)(x))
        q = _dense(4, self.head_features, "fc2_rot", self.dtype)(q).astype(jnp.float32)
        q = quat_normalize(q)  # torch's F.normalize(q, dim=-1, eps=1e-12), as the original head
        return t.astype(jnp.float32), q


# A small variant for tests: 64x128 input (2x4 feature map), quarter-width towers.
LCCNetTiny = functools.partial(LCCNet, input_hw=(64, 128), width=0.25)


def abstract_variables(model: nn.Module, *inputs) -> dict[str, Any]:
    """Shapes and dtypes of ``model.init(key, *inputs, train=False)``, without computing it."""
    return dict(jax.eval_shape(lambda: model.init(jax.random.key(0), *inputs, train=False)))


def lccnet_abstract_variables(model: LCCNet) -> dict[str, Any]:
    """:func:`abstract_variables` of an LCCNet at its own input size."""
    h, w = model.input_hw
    return abstract_variables(model, jnp.zeros((1, h, w, 3)), jnp.zeros((1, h, w, 1)))


def lccnet_config(model: LCCNet) -> dict[str, Any]:
    """The JSON-able constructor arguments of an ``LCCNet`` (:data:`CONFIG_KEYS`, tuples as lists)."""
    cfg = {k: getattr(model, k) for k in CONFIG_KEYS}
    return {k: list(v) if isinstance(v, tuple) else v for k, v in cfg.items()}


def lccnet_from_config(config: Mapping[str, Any], *, compute_dtype: str = "float32") -> LCCNet:
    """The ``LCCNet`` a dict describes; missing keys take the defaults.

    Args:
      config: a mapping (dict, ConfigDict) with keys from :data:`CONFIG_KEYS`
        (lists become tuples); :data:`INIT_KEYS` (a training config's
        ``resnet18_pth``) are accepted and ignored.
      compute_dtype: ``"float32"`` or ``"bfloat16"`` (activations; parameters
        stay float32).

    Raises:
      ConfigError: an unknown key or compute dtype.
    """
    if compute_dtype not in COMPUTE_DTYPES:
        raise ConfigError(f"compute_dtype must be one of {sorted(COMPUTE_DTYPES)}, got {compute_dtype!r}")
    config = dict(config.items())
    unknown = sorted(set(config) - set(CONFIG_KEYS) - set(INIT_KEYS))
    if unknown:
        raise ConfigError(f"unknown model config keys {unknown}; known: {list(CONFIG_KEYS)}")
    kwargs = {k: tuple(v) if isinstance(v, (list, tuple)) else v for k, v in config.items() if k in CONFIG_KEYS}
    if "input_hw" in kwargs:
        kwargs["input_hw"] = tuple(int(v) for v in kwargs["input_hw"])
    return LCCNet(**kwargs, dtype=COMPUTE_DTYPES[compute_dtype])


def merge_rgb_tower(
    variables: Mapping[str, Any], tower: Mapping[str, Any], *, keep_convs: bool = False
) -> dict[str, Any]:
    """Put pretrained RGB-tower weights into LCCNet variables.

    BatchNorm scale, bias and running statistics always come from ``tower``
    (``ResNet18(stem="rgb")`` variables); conv kernels only with
    ``keep_convs=True`` (the original re-initialises them).

    Raises:
      CheckpointError: a tower entry with no place, or another shape, in the model.
    """
    flat_params = traverse_util.flatten_dict(dict(variables["params"]))
    flat_stats = traverse_util.flatten_dict(dict(variables["batch_stats"]))
    for path, value in traverse_util.flatten_dict(dict(tower["params"])).items():
        full = ("rgb_encoder", *path)
        if full not in flat_params:
            raise CheckpointError(f"pretrained tower entry {'/'.join(path)} has no place in the model")
        if flat_params[full].shape != value.shape:
            raise CheckpointError(f"pretrained {'/'.join(path)} {value.shape} != model {flat_params[full].shape}")
        if path[-1] != "kernel" or keep_convs:
            flat_params[full] = jnp.asarray(value)
    for path, value in traverse_util.flatten_dict(dict(tower["batch_stats"])).items():
        flat_stats[("rgb_encoder", *path)] = jnp.asarray(value)
    return {"params": traverse_util.unflatten_dict(flat_params), "batch_stats": traverse_util.unflatten_dict(flat_stats)}


@functools.lru_cache(maxsize=8)
def _compiled_init(model: LCCNet):
    """One jitted init per model config (modules hash by value); compiling the
    random init is slow on CPU, so it is done once, not op by op."""
    h, w = model.input_hw
    return jax.jit(lambda key: model.init(key, jnp.zeros((1, h, w, 3)), jnp.zeros((1, h, w, 1)), train=False))


def init_lccnet(
    key: jax.Array,
    model: LCCNet,
    *,
    rgb_tower: Mapping[str, Any] | None = None,
    keep_pretrained_convs: bool = False,
) -> dict[str, Any]:
    """Initialise LCCNet as the original does.

    The original builds its RGB tower from an ImageNet-pretrained torchvision
    ResNet-18 and then re-initialises every conv (Kaiming), so only the RGB
    tower's BatchNorm (scale, bias, running statistics) stays pretrained. That
    is what ``rgb_tower`` does by default; ``keep_pretrained_convs=True``
    keeps the pretrained conv kernels too (not what the original does).

    Args:
        key: PRNG key.
        model: an ``LCCNet`` with ``fused_bn=False`` and full width (when
            loading ImageNet weights).
        rgb_tower: optional ImageNet ``ResNet18(stem="rgb")`` variables, e.g.
            :func:`lccnet_jax.models.torch_import.load_torchvision_resnet18`
            of a local ``resnet18-*.pth``.
        keep_pretrained_convs: also keep the ImageNet conv kernels.

    Returns:
        ``{"params", "batch_stats"}``.
    """
    if model.fused_bn:
        raise ValueError("init_lccnet builds trainable variables; use fused_bn=False and fold_batchnorm afterwards")
    variables = dict(_compiled_init(model)(key))
    if rgb_tower is None:
        return variables
    return merge_rgb_tower(variables, rgb_tower, keep_convs=keep_pretrained_convs)
