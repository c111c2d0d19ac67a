"""Plain PyTorch version of the official MoCo v2 step (facebookresearch/moco: moco/builder.py and main_moco.py's
train loop), written from the paper and that code's documented behaviour, independently of pcjax: the comparison
side of tests/test_moco.py, tests/test_pretrain.py and benchmarks/workloads.py.

The official code runs one process per GPU under DistributedDataParallel; here D "devices" run one after the other
in one process: each encodes its slice of the queries (batch norm over its slice), the key images are permuted
globally and each slice is encoded by the key encoder (per-slice batch norm), the per-device losses are averaged
(DDP averages gradients), and the batch-norm buffers kept are device 0's (DDP broadcasts rank 0's buffers before
every forward). Images are NCHW torch tensors here.
"""

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from reference.torch_models import ResNet, randomize_

_BN_BUFFERS = ("running_mean", "running_var", "num_batches_tracked")


def moco_encoder(arch: str, dim: int) -> ResNet:
    """torchvision-layout ResNet whose fc is MoCo v2's MLP: Linear(D, D), ReLU, Linear(D, dim)."""
    encoder = ResNet(arch, num_classes=dim)
    width = encoder.fc.weight.shape[1]
    encoder.fc = nn.Sequential(nn.Linear(width, width), nn.ReLU(), nn.Linear(width, dim))
    return encoder


class MoCo(nn.Module):
    """Query and key encoders, a (dim, K) queue of normalised keys and its pointer, named as the official module."""

    def __init__(self, arch="resnet18", dim=128, K=65536, m=0.999, T=0.2):
        super().__init__()
        self.K, self.m, self.T = K, m, T
        self.encoder_q = moco_encoder(arch, dim)
        self.encoder_k = moco_encoder(arch, dim)
        for q, k in zip(self.encoder_q.parameters(), self.encoder_k.parameters(), strict=True):
            k.data.copy_(q.data)
            k.requires_grad = False
        self.register_buffer("queue", F.normalize(torch.randn(dim, K), dim=0))
        self.register_buffer("queue_ptr", torch.zeros(1, dtype=torch.long))

    def encode(self, encoder, images):
        return F.normalize(encoder(images), dim=1)


@torch.no_grad()
def randomize_moco_(moco: MoCo, seed: int) -> MoCo:
    """Random weights and batch-norm statistics for both encoders (different ones), a random queue of unit keys
    and a non-zero pointer. Returns moco."""
    randomize_(moco.encoder_q, seed)
    randomize_(moco.encoder_k, seed + 1)
    generator = torch.Generator().manual_seed(seed + 2)
    queue = torch.randn(moco.queue.shape, generator=generator, dtype=moco.queue.dtype)
    moco.queue.copy_(F.normalize(queue, dim=0))
    return moco


def _bn_buffers(module):
    return {name: b.detach().clone() for name, b in module.named_buffers() if name.endswith(_BN_BUFFERS)}


@torch.no_grad()
def _load_buffers(module, saved):
    """Put copies of saved buffers in place as new tensors (batch norm's backward checks that the ones it saw were
    not changed in place)."""
    for name, _ in list(module.named_buffers()):
        if name in saved:
            owner, _, leaf = name.rpartition(".")
            setattr(module.get_submodule(owner), leaf, saved[name].clone())


def cosine_lr(base_lr: float, epoch: int, epochs: int) -> float:
    """main_moco.adjust_learning_rate with --cos."""
    return base_lr * 0.5 * (1.0 + np.cos(np.pi * epoch / epochs))


def moco_step(moco: MoCo, optimizer, im_q, im_k, perm, *, devices: int = 1, lr: float | None = None):
    """One official training step on D simulated devices. perm: (B,) the global key permutation of shuffle-BN.

    Returns {"loss", "acc1", "logits" (B, 1 + K) in device order}. Side effects as the official step: key encoder
    momentum-updated, query encoder stepped by `optimizer` (rate `lr` if given), queue and pointer advanced,
    batch-norm buffers those of device 0."""
    if lr is not None:
        for group in optimizer.param_groups:
            group["lr"] = lr
    moco.train()
    total, b = im_q.shape[0], im_q.shape[0] // devices
    with torch.no_grad():
        for q, k in zip(moco.encoder_q.parameters(), moco.encoder_k.parameters(), strict=True):
            k.data = k.data * moco.m + q.data * (1.0 - moco.m)
    several = devices > 1  # one device needs no buffer bookkeeping (and the benchmark should not pay for it)
    start_q, start_k = (_bn_buffers(moco.encoder_q), _bn_buffers(moco.encoder_k)) if several else ({}, {})

    with torch.no_grad():
        shuffled, chunks, kept_k = im_k[perm], [], None
        for r in range(devices):
            _load_buffers(moco.encoder_k, start_k)
            chunks.append(moco.encode(moco.encoder_k, shuffled[r * b : (r + 1) * b]))
            kept_k = kept_k or (_bn_buffers(moco.encoder_k) if several else {})
        keys = torch.cat(chunks)[torch.argsort(perm)]
        _load_buffers(moco.encoder_k, kept_k)

    queue = moco.queue.clone().detach()
    loss, logits_all, kept_q = 0.0, [], None
    for r in range(devices):
        _load_buffers(moco.encoder_q, start_q)
        q = moco.encode(moco.encoder_q, im_q[r * b : (r + 1) * b])
        k = keys[r * b : (r + 1) * b]
        logits = torch.cat([torch.einsum("nc,nc->n", q, k)[:, None], q @ queue], dim=1) / moco.T
        target = torch.zeros(b, dtype=torch.long)
        loss = loss + F.cross_entropy(logits, target) / devices
        logits_all.append(logits.detach())
        kept_q = kept_q or (_bn_buffers(moco.encoder_q) if several else {})
    _load_buffers(moco.encoder_q, kept_q)
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()

    with torch.no_grad():
        ptr = int(moco.queue_ptr)
        moco.queue[:, ptr : ptr + total] = keys.T
        moco.queue_ptr[0] = (ptr + total) % moco.K
    logits = torch.cat(logits_all)
    return {"loss": loss.item(), "acc1": 100.0 * (logits.argmax(1) == 0).double().mean().item(), "logits": logits}


def moco_sgd(moco: MoCo, lr: float, momentum=0.9, weight_decay=1e-4):
    """The official optimiser: SGD over all of the module's parameters (the key encoder's have no gradient)."""
    return torch.optim.SGD(moco.parameters(), lr, momentum=momentum, weight_decay=weight_decay)


def _jax_layout(value: np.ndarray) -> np.ndarray:
    return value.transpose(2, 3, 1, 0) if value.ndim == 4 else value.T if value.ndim == 2 else value


def moco_trees(moco: MoCo):
    """(params, state) in pcjax.moco's layout: HWIO kernels, (in, out) linear weights, the queue (K, dim)."""
    params, state = {}, {}
    for key, tensor in moco.state_dict().items():
        value = tensor.detach().numpy().copy()
        if key == "queue":
            state["queue"] = value.T.copy()
        elif key == "queue_ptr":
            state["queue_ptr"] = np.int32(value[0])
        else:
            *path, leaf = key.split(".")
            is_state = leaf in _BN_BUFFERS
            node = state if is_state else params
            for part in path:
                node = node.setdefault(part, {})
            node[leaf] = value.astype(np.int32) if leaf == "num_batches_tracked" else _jax_layout(value)
    return params, state


def momentum_buffer_tree(moco: MoCo, optimizer):
    """The SGD momentum buffers of the query encoder as a tree in pcjax layout (zeros where there is none yet)."""
    tree = {}
    for key, p in moco.encoder_q.named_parameters():
        buffer = optimizer.state.get(p, {}).get("momentum_buffer")
        value = np.zeros(p.shape, p.detach().numpy().dtype) if buffer is None else buffer.numpy().copy()
        *path, leaf = key.split(".")
        node = tree
        for part in path:
            node = node.setdefault(part, {})
        node[leaf] = _jax_layout(value)
    return tree


def nchw(x: np.ndarray):
    """(N, H, W, C) numpy -> (N, C, H, W) torch."""
    return torch.from_numpy(np.array(np.asarray(x).transpose(0, 3, 1, 2), order="C"))
