"""Training-step throughput: the jitted, pmapped JAX step vs the same recipe in PyTorch, same model and batch.

    python -m benchmarks.bench_train_step                      # CPU table: resnet18 and resnet50, small crops
    python -m benchmarks.bench_train_step --configs resnet50:224:32 --precision f32 bf16 --no-torch   # a GPU

One step = the reference recipe on a batch of B originals: encoder + head on the 3B views [original, flipped,
rotated], encoder on the B positives, angle loss + PoseNCE, backward, Adam-L2 update of encoder and head.
Throughput is in images/s counted as originals per second (each brings four crops). Both sides use all local
cores (torch threads = os.cpu_count()); compilation and the first torch steps are excluded; the median of
--steps timed steps is reported. The ratio is JAX / PyTorch (> 1: JAX faster).
"""

import argparse
import os
import statistics
import sys
import time

import numpy as np


def random_loader_batch(rng, b, size):
    names = ("original", "flipped", "rotated", "positive")
    batch = {n: rng.normal(size=(b, size, size, 3)).astype(np.float32) for n in names}
    low, high = np.array([0.0, -85.0, -175.0]), np.array([360.0, 85.0, 175.0])
    batch.update({f"angles_{n}": rng.uniform(low, high, size=(b, 3)).astype(np.float32) for n in names[:3]})
    return batch


def time_jax(arch, size, b, precision, steps):
    """Median seconds per JAX step (pmapped over the local devices) and the compile time."""
    import jax

    from pcjax import model
    from pcjax import train_step as ts

    devices = jax.local_devices()
    params, state = jax.jit(model.init, static_argnums=1)(jax.random.key(0), arch)
    optimizer, step = ts.recipe_step(lr=1e-4, lr_feat=1e-4, decay_step=10**6, config=ts.StepConfig(precision=precision))
    replicated = ts.replicate((params, state, optimizer.init(params)), devices)
    batch = ts.device_batch(random_loader_batch(np.random.default_rng(0), b, size), len(devices))
    batch = ts.shard(batch, devices)  # time the step, not the host-to-device copy of the batch
    start = time.perf_counter()
    *replicated, metrics = step(*replicated, batch)
    jax.block_until_ready(metrics)
    compile_s = time.perf_counter() - start
    times = []
    for _ in range(steps):
        start = time.perf_counter()
        *replicated, metrics = step(*replicated, batch)
        jax.block_until_ready(metrics)
        times.append(time.perf_counter() - start)
    return statistics.median(times), compile_s, f"{len(devices)}x {devices[0].platform}"


def time_torch(arch, size, b, steps, device="cpu", warmup=2):
    """Median seconds per step of the torch recipe (tests/support/torch_recipe.py) on the same kind of batch."""
    import torch

    from tests.support.torch_models import random_head, random_resnet
    from tests.support.torch_recipe import torch_batch, torch_step

    torch.set_num_threads(os.cpu_count() or 1)
    encoder = random_resnet(arch, seed=0).to(device)
    head = random_head(encoder.feature_dim, seed=1).to(device)
    optimizers = [torch.optim.Adam(m.parameters(), lr=1e-4, weight_decay=5e-4) for m in (encoder, head)]
    loader_batch = random_loader_batch(np.random.default_rng(0), b, size)
    names = ("original", "flipped", "rotated")
    batch = {
        "views": np.stack([loader_batch[n] for n in names]),
        "angles": np.stack([loader_batch[f"angles_{n}"] for n in names]),
        "positive": loader_batch["positive"],
    }
    batch = torch_batch(batch, device)  # on the device beforehand, as the JAX side's
    times = []
    for k in range(warmup + steps):
        start = time.perf_counter()
        torch_step(encoder, head, optimizers, batch)  # ends with .item(): synchronised
        if k >= warmup:
            times.append(time.perf_counter() - start)
    return statistics.median(times)


def parse_configs(text):
    configs = []
    for item in text.split(","):
        arch, size, b = item.split(":")
        configs.append((arch, int(size), int(b)))
    return configs


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--configs",
        default="resnet18:32:32,resnet18:96:16,resnet50:96:8",
        help="comma-separated ARCH:IMAGE_SIZE:BATCH (default: small CPU sizes; 33-64 px inputs give 2x2 maps "
        "in layer4, on which XLA's CPU convolutions are very slow)",
    )
    parser.add_argument("--steps", type=int, default=5, help="timed steps per configuration")
    parser.add_argument("--precision", nargs="+", default=["f32"], choices=("f32", "bf16"))
    parser.add_argument("--no-torch", dest="torch", action="store_false", help="time the JAX step only")
    parser.add_argument("--torch-device", default="cpu", help="device of the PyTorch side (cpu, cuda)")
    args = parser.parse_args(argv)

    header = f"{'arch':<9} {'px':>4} {'batch':>5} {'prec':>5} {'devices':>8} {'compile s':>9} {'jax img/s':>10}"
    if args.torch:
        header += f" {'torch img/s':>11} {'jax/torch':>9}"
    print(header)
    print("-" * len(header))
    for arch, size, b in parse_configs(args.configs):
        torch_s = time_torch(arch, size, b, args.steps, args.torch_device) if args.torch else None
        for precision in args.precision:
            jax_s, compile_s, devices = time_jax(arch, size, b, precision, args.steps)
            line = f"{arch:<9} {size:>4} {b:>5} {precision:>5} {devices:>8} {compile_s:>9.1f} {b / jax_s:>10.1f}"
            if torch_s is not None:
                line += f" {b / torch_s:>11.1f} {torch_s / jax_s:>9.2f}"
            print(line, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
