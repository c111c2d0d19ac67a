"""The computations `python -m benchmarks` times, each built twice, pcjax and PyTorch, on the same weights and inputs.

Train step: the paper's recipe on B originals (3B views [original, flipped, rotated] through encoder + head, angle
loss on them, B positives through the encoder, PoseNCE, backward, Adam with L2 weight decay on encoder and head).
pcjax runs `pcjax.train_step.recipe_step` (what `train.py` runs: pmapped over the local devices, one on a CPU);
PyTorch runs reference/torch_recipe.py's `torch_step`, the reference's semantics written independently.
Inference: eval mode, encoder + head on B preprocessed crops. pcjax runs `pcjax.model.predict` on the batch-norm-
folded trees (`pcjax.fold.fold_model`, what `evaluate.py` does by default); PyTorch runs the same modules eagerly in
NCHW, in channels_last, and as `torch.jit.freeze(torch.jit.trace(...))`.

MoCo v2 step: one pretraining update on B images (two views each: the query encoder forward and backward, the
momentum update and forward of the key encoder, the loss against a queue of K keys, SGD, the enqueue). pcjax runs
`pcjax.moco.shared_pmap_step` (what `python -m pcjax.pretrain` runs, pmapped over the local devices); PyTorch runs
reference/torch_moco.py's `moco_step`, the official step's semantics, with shuffle-BN over as many simulated
devices as JAX has.

Every builder returns a zero-argument callable that runs one repetition to completion (results synchronised).
"""

import os

import numpy as np

from reference.timing import Timer

ARCH, SIZE = "resnet50", 224  # the paper's encoder and crop size
LR = 1e-4


def loader_batch(b: int, size: int, seed: int = 0) -> dict:
    """A loader-shaped batch of b originals: four (b, S, S, 3) float32 views and the three views' angles."""
    rng = np.random.default_rng(seed)
    names = ("original", "flipped", "rotated", "positive")
    batch = {n: rng.normal(size=(b, size, size, 3)).astype(np.float32) for n in names}
    low, high = np.array([0.0, -85.0, -175.0]), np.array([360.0, 85.0, 175.0])
    batch.update({f"angles_{n}": rng.uniform(low, high, size=(b, 3)).astype(np.float32) for n in names[:3]})
    return batch


def recipe_batch(b: int, size: int, seed: int = 0) -> dict:
    """The same batch as the step functions take it: "views" (3, b, S, S, 3) [original, flipped, rotated],
    "angles" (3, b, 3) degrees, "positive" (b, S, S, 3)."""
    lb = loader_batch(b, size, seed)
    names = ("original", "flipped", "rotated")
    return {
        "views": np.stack([lb[n] for n in names]),
        "angles": np.stack([lb[f"angles_{n}"] for n in names]),
        "positive": lb["positive"],
    }


def torch_models(arch: str, seed: int = 0):
    """(encoder, head) torch modules with seeded random weights (reference/torch_models.py)."""
    import torch

    from reference.torch_models import random_head, random_resnet

    torch.set_num_threads(os.cpu_count() or 1)
    encoder = random_resnet(arch, seed=seed)
    return encoder, random_head(encoder.feature_dim, seed=seed + 1)


def jax_trees(encoder, head):
    """The torch modules' weights as pcjax (params, state)."""
    from reference.torch_recipe import torch_trees

    return torch_trees(encoder, head)


# ------------------------------------------------------------------------------------------------ train step


def jax_step_inputs(arch: str, size: int, b: int, precision: str = "f32", trees=None):
    """(step, carry, batch) of pcjax's recipe step over the local devices, on device, nothing run yet; trees
    (params, state) default to model.init's."""
    import jax

    from pcjax import model
    from pcjax import train_step as ts

    devices = jax.local_devices()
    params, state = trees if trees is not None else model.init(jax.random.key(0), arch)
    optimizer, step = ts.recipe_step(lr=LR, lr_feat=LR, decay_step=10**6, config=ts.StepConfig(precision=precision))
    carry = ts.replicate((params, state, optimizer.init(params)), devices)
    return step, carry, ts.shard(ts.device_batch(loader_batch(b, size), len(devices)), devices)


def jax_train_step(arch: str, size: int, b: int, precision: str = "f32", trees=None):
    """(run, compile_seconds): run() takes one pcjax training step on a fixed device batch."""
    import jax

    step, carry, batch = jax_step_inputs(arch, size, b, precision, trees)
    carry = [carry]

    def run():
        *out, metrics = step(*carry[0], batch)
        carry[0] = out
        jax.block_until_ready(metrics)

    with Timer() as first_call:
        run()  # trace + compile (or load from the persistent cache) + the first step
    return run, first_call.wall_s


def torch_train_step(
    arch: str, size: int, b: int, *, channels_last: bool = False, bf16: bool = False, models=None, device="cpu"
):
    """run() takes one step of the PyTorch recipe (eager; optionally channels_last and/or bf16 autocast) on
    `device` ("cpu" or "cuda"; the models are moved there)."""
    import contextlib

    import torch

    from reference.torch_recipe import torch_batch, torch_step

    encoder, head = models if models is not None else torch_models(arch)
    memory_format = torch.channels_last if channels_last else torch.contiguous_format
    encoder, head = encoder.to(device, memory_format=memory_format), head.to(device)
    optimizers = [torch.optim.Adam(m.parameters(), lr=LR, weight_decay=5e-4) for m in (encoder, head)]
    batch = torch_batch(recipe_batch(b, size), device)
    batch = {k: v.contiguous(memory_format=memory_format) if v.ndim == 4 else v for k, v in batch.items()}
    autocast = (lambda: torch.autocast(device, dtype=torch.bfloat16)) if bf16 else contextlib.nullcontext

    def run():
        with autocast():
            torch_step(encoder, head, optimizers, batch)  # ends with .item(): synchronised

    return run


# ------------------------------------------------------------------------------------------------- inference


def jax_inference(arch: str, size: int, b: int, trees=None, fold_batch_norm: bool = True):
    """(run, compile_seconds): run() predicts the viewpoints of b crops with pcjax.model.predict."""
    import jax

    from pcjax import fold, model

    params, state = trees if trees is not None else model.init(jax.random.key(0), arch)
    if fold_batch_norm:
        params, state = fold.fold_model(params, state)
    params, state = jax.device_put((params, state))
    images = jax.device_put(loader_batch(b, size)["original"])

    def run():
        model.predict(params, state, images).block_until_ready()

    with Timer() as first_call:
        run()
    return run, first_call.wall_s


class _TorchPredictor:
    """encoder.features + head as one module returning a tuple (torch.jit.trace wants tensors out)."""

    def __new__(cls, encoder, head):
        import torch

        class Predictor(torch.nn.Module):
            def __init__(self):
                super().__init__()
                self.encoder, self.head = encoder, head

            def forward(self, x):
                outputs = self.head(self.encoder.features(x))
                return tuple(outputs[k] for k in sorted(outputs))

        return Predictor().eval()


def torch_inference(arch: str, size: int, b: int, *, mode: str = "eager", bf16: bool = False, models=None):
    """run() computes the head outputs of b crops: mode "eager" (NCHW), "channels_last" or "jit.freeze" (NCHW);
    bf16: under bf16 autocast (the trace too)."""
    import contextlib
    import copy

    import torch

    from reference.torch_recipe import torch_batch

    encoder, head = models if models is not None else torch_models(arch)
    # copies: the train workloads may share these modules; no gradients: autocast's trace needs that
    encoder, head = (copy.deepcopy(m).eval().requires_grad_(False) for m in (encoder, head))
    predictor = _TorchPredictor(encoder, head)
    x = torch_batch({"views": loader_batch(b, size)["original"][None], "angles": np.zeros((1, b, 3), np.float32),
                     "positive": np.zeros((1, 1, 1, 3), np.float32)})["views"]  # fmt: skip
    autocast = (lambda: torch.autocast("cpu", dtype=torch.bfloat16)) if bf16 else contextlib.nullcontext
    if mode == "channels_last":
        predictor = predictor.to(memory_format=torch.channels_last)
        x = x.contiguous(memory_format=torch.channels_last)
    if mode == "jit.freeze":
        with torch.no_grad(), autocast():
            predictor = torch.jit.freeze(torch.jit.trace(predictor, x))
    elif mode not in ("eager", "channels_last"):
        raise ValueError(f"unknown torch inference mode {mode!r}")

    def run():
        with torch.inference_mode(), autocast():
            predictor(x)

    for _ in range(2 if mode == "jit.freeze" else 1):  # the TorchScript executor optimises on its first calls
        run()
    return run


# ---------------------------------------------------------------------------------------------- MoCo v2 step


def moco_models(arch: str, queue: int, seed: int = 0, dim: int = 128):
    """A torch MoCo module (reference/torch_moco.py) with seeded random weights, queue and pointer."""
    import torch

    from reference.torch_moco import MoCo, randomize_moco_

    torch.set_num_threads(os.cpu_count() or 1)
    return randomize_moco_(MoCo(arch, dim=dim, K=queue), seed)


def moco_views(b: int, size: int, seed: int = 0):
    """(query, key) (b, S, S, 3) float32 views."""
    rng = np.random.default_rng(seed)
    return tuple(rng.normal(size=(b, size, size, 3)).astype(np.float32) for _ in range(2))


def jax_moco_step(arch: str, size: int, b: int, queue: int, module=None):
    """(run, compile_seconds): run() takes one pcjax MoCo v2 step on a fixed device batch."""
    import jax

    from pcjax import moco
    from pcjax import train_step as ts
    from reference.torch_moco import moco_trees

    devices = jax.local_devices()
    params, state = moco_trees(module if module is not None else moco_models(arch, queue))
    step = moco.shared_pmap_step(moco.SGD_MOMENTUM, moco.WEIGHT_DECAY, moco.StepConfig())
    optimizer = moco.sgd(moco.default_lr(b), 100, 200)
    carry = [ts.replicate((params, state, optimizer.init(params["encoder_q"])), devices)]
    batch = ts.shard(moco.device_batch(*moco_views(b, size), len(devices)), devices)
    key = ts.replicate(moco.step_key(0, 0), devices)

    def run():
        *out, metrics = step(*carry[0], batch, key)
        carry[0] = out
        jax.block_until_ready(metrics)

    with Timer() as first_call:
        run()
    return run, first_call.wall_s


def torch_moco_step(arch: str, size: int, b: int, queue: int, module=None):
    """run() takes one step of the official MoCo v2 step in PyTorch (eager), shuffle-BN over as many simulated
    devices as JAX has local devices."""
    import jax
    import torch

    from pcjax import moco
    from reference.torch_moco import moco_sgd, moco_step, nchw

    module = module if module is not None else moco_models(arch, queue)
    optimizer = moco_sgd(module, moco.default_lr(b))
    query, key = (nchw(x) for x in moco_views(b, size))
    perm = torch.randperm(b, generator=torch.Generator().manual_seed(0))
    devices = jax.local_device_count()

    def run():
        moco_step(module, optimizer, query, key, perm, devices=devices)  # ends with .item(): synchronised

    return run
