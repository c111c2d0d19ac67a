"""Torch checkpoints (MoCo v1/v2, torchvision ResNets, PoseContrast) to pcjax weights, and back.

    from pcjax import convert
    params, state = convert.load_torch_checkpoint("moco_v2_800ep_pretrain.pth.tar")   # arch inferred
    convert.save_torch_checkpoint("out.pth", params, state)                          # net_feat/net_vp or plain
    convert.save_moco_checkpoint("moco.pth.tar", params, state, epoch=200)          # pcjax.moco trees, official layout

Command line: ``pcjax-convert SRC DST [--arch ARCH] [--verify]`` (from a clone also ``python -m convert``). Needs
torch (the ``convert`` extra); ``import pcjax`` does not import this package.
"""

from pcjax.convert.core import (
    Conversion,
    convert_to_safetensors,
    load_torch_checkpoint,
    read_torch_checkpoint,
    read_weights,
    save_torch_checkpoint,
    torch_state_dicts,
)
from pcjax.convert.errors import (
    ArchitectureError,
    ConversionError,
    KeyMismatchError,
    NotACheckpointError,
    UnknownFormatError,
    UnsafeCheckpointError,
)
from pcjax.convert.moco import moco_state_dict, save_moco_checkpoint

__all__ = [
    "ArchitectureError",
    "Conversion",
    "ConversionError",
    "KeyMismatchError",
    "NotACheckpointError",
    "UnknownFormatError",
    "UnsafeCheckpointError",
    "convert_to_safetensors",
    "load_torch_checkpoint",
    "moco_state_dict",
    "read_torch_checkpoint",
    "read_weights",
    "save_moco_checkpoint",
    "save_torch_checkpoint",
    "torch_state_dicts",
]
