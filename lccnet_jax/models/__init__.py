"""Flax modules (ResNet-18 towers, LCCNet) and the PyTorch checkpoint import.

Nothing here imports torch at module load; only reading ``.tar``/``.pth``
files does (``pip install 'lccnet-jax[torch]'``).
"""

from lccnet_jax.models.convert import (
    CheckpointError,
    convert_lccnet_state_dict,
    convert_resnet18_state_dict,
    lccnet_from_checkpoint,
    load_converted,
    load_converted_model,
    load_lccnet_checkpoint,
    load_torchvision_resnet18,
    merge_rgb_tower,
    read_torch_state_dict,
    save_converted,
)
from lccnet_jax.models.lccnet import LCCNet, LCCNetTiny, init_lccnet
from lccnet_jax.models.resnet import BasicBlock, BatchNorm, ResNet18, fold_batchnorm

__all__ = [
    "BasicBlock",
    "BatchNorm",
    "CheckpointError",
    "LCCNet",
    "LCCNetTiny",
    "ResNet18",
    "convert_lccnet_state_dict",
    "convert_resnet18_state_dict",
    "fold_batchnorm",
    "init_lccnet",
    "lccnet_from_checkpoint",
    "load_converted",
    "load_converted_model",
    "load_lccnet_checkpoint",
    "load_torchvision_resnet18",
    "merge_rgb_tower",
    "read_torch_state_dict",
    "save_converted",
]
