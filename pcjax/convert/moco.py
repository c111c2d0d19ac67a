"""pcjax.moco trees -> the checkpoint layout of the official MoCo code (facebookresearch/moco, main_moco.py).

    {"epoch": epochs done, "arch": "resnet50",
     "state_dict": {"module.queue": (dim, K), "module.queue_ptr": (1,) int64,
                    "module.encoder_q.conv1.weight", …, "module.encoder_q.fc.0.weight", …, "module.encoder_k.…"},
     "optimizer": torch.optim.SGD state_dict (momentum buffers of the query encoder's parameters)}

Only tensors and plain containers, so `torch.load(path, weights_only=True)` reads it; the official main_lincls.py
loads its encoder_q into a torchvision ResNet (fc aside), main_moco.py --resume takes it whole, and
pcjax.convert.load_torch_checkpoint reads it back as "moco-v2" (encoder_q without the projection MLP).
"""

import os

import numpy as np
import torch

from pcjax.convert import layout
from pcjax.convert.errors import UnknownFormatError
from pcjax.convert.torch_files import write_torch_file
from pcjax.model import flatten

PREFIX = "module."
ENCODERS = ("encoder_q", "encoder_k")
PROJECTION = ("fc.0.weight", "fc.0.bias", "fc.2.weight", "fc.2.bias")


def encoder_state_dict(params: dict, state: dict, path="weights") -> tuple:
    """One MoCo encoder (backbone + "fc" MLP) in JAX layout -> (arch, torch state_dict in torch's key order).
    The backbone part is checked against the architecture's layout, tensor by tensor."""
    backbone = {name: value for name, value in params.items() if name != "fc"}
    arch = layout.tree_arch(backbone, path)
    sd = layout.pytrees_to_torch({"encoder": backbone}, {"encoder": state}, arch)["encoder"]
    layout.check_parts({"encoder": sd}, {"encoder": layout.expected_layout("encoder", arch)}, {}, path)
    projection = {f"fc.{name}": value for name, value in flatten(params.get("fc", {})).items()}
    if sorted(projection) != sorted(PROJECTION):
        raise UnknownFormatError(f"{path}: the encoder's projection is not MoCo v2's fc.0 / fc.2 MLP")
    sd.update({name: torch.from_numpy(layout.jax_to_torch(np.asarray(value))) for name, value in projection.items()})
    return arch, layout.torch_order(sd)


def moco_state_dict(params: dict, state: dict, path="weights") -> tuple:
    """pcjax.moco (params, state) -> (arch, the official module's state_dict, "module."-prefixed, in its order:
    queue and queue_ptr, then encoder_q, then encoder_k)."""
    missing = [name for name in ENCODERS if name not in params or name not in state]
    if missing or "queue" not in state or "queue_ptr" not in state:
        raise UnknownFormatError(f"{path}: not pcjax.moco trees (need encoder_q, encoder_k, queue, queue_ptr)")
    queue = np.ascontiguousarray(np.asarray(state["queue"]).T)
    sd = {
        PREFIX + "queue": torch.from_numpy(queue),
        PREFIX + "queue_ptr": torch.tensor([int(np.asarray(state["queue_ptr"]))], dtype=torch.int64),
    }
    archs = set()
    for name in ENCODERS:
        arch, part = encoder_state_dict(params[name], state[name], f"{path} ({name})")
        archs.add(arch)
        sd.update({f"{PREFIX}{name}.{key}": value for key, value in part.items()})
    if len(archs) != 1:
        raise UnknownFormatError(f"{path}: encoder_q and encoder_k are different architectures {sorted(archs)}")
    return archs.pop(), sd


def sgd_state_dict(sd: dict, momentum_buffers: dict | None, *, lr: float, momentum: float, weight_decay: float):
    """torch.optim.SGD(MoCo.parameters(), …).state_dict() for a MoCo state_dict: the parameters in the module's
    order (encoder_q's, then encoder_k's, which get no gradient and so no buffer), momentum buffers (a tree in JAX
    layout like params["encoder_q"], or None before the first step) on the query encoder's."""
    names = [key for key in sd if key.startswith(PREFIX + "encoder_") and not key.endswith(layout.STATE_LEAVES)]
    tensors = [torch.nn.Parameter(sd[name].clone()) for name in names]
    optimizer = torch.optim.SGD(tensors, lr=lr, momentum=momentum, weight_decay=weight_decay)
    if momentum_buffers is not None:
        flat = flatten(momentum_buffers)
        query = PREFIX + "encoder_q."
        for name, tensor in zip(names, tensors, strict=True):
            if name.startswith(query):
                buffer = layout.jax_to_torch(np.asarray(flat[name[len(query) :]]))
                optimizer.state[tensor]["momentum_buffer"] = torch.from_numpy(buffer)
    return optimizer.state_dict()


def save_moco_checkpoint(
    path,
    params: dict,
    state: dict,
    *,
    epoch: int,
    momentum_buffers: dict | None = None,
    lr: float = 0.03,
    momentum: float = 0.9,
    weight_decay: float = 1e-4,
) -> str:
    """Write pcjax.moco (params, state) as the official main_moco.py saves a checkpoint, atomically. Returns arch.

    epoch: epochs done (the official file stores epoch + 1 after 0-based epoch `epoch`); lr: the rate of the
    last epoch; momentum_buffers: pcjax.moco.momentum_buffers(opt_state)."""
    path = os.fspath(path)
    arch, sd = moco_state_dict(params, state, path)
    optimizer = sgd_state_dict(sd, momentum_buffers, lr=lr, momentum=momentum, weight_decay=weight_decay)
    write_torch_file(path, {"epoch": int(epoch), "arch": arch, "state_dict": sd, "optimizer": optimizer})
    return arch
