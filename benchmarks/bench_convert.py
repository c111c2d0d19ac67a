"""Converting a ResNet-50 MoCo v2 release-format checkpoint to a pcjax weights file (target: under 3 s).

The checkpoint is built here with random tensors in the exact layout of `moco_v2_800ep_pretrain.pth.tar`
(encoder_q and encoder_k with the 2048-2048-128 MLP projection, the 128 x 65536 queue, queue_ptr, epoch,
arch, optimizer), about 230 MB. Reported: the library call (first call, as the command line pays it, and the
best of the repeats), where its time goes, the whole command line in a fresh interpreter (imports included),
the reverse direction, and the plain-PyTorch equivalent: the PoseContrast repository's own re-save of a MoCo
file (torch.load, keep encoder_q, torch.save).

    python -m benchmarks.bench_convert [--repeats 3]
"""

import argparse
import os
import subprocess
import sys
import tempfile

import torch

from pcjax import model as pc_model
from pcjax.convert import core, layout, torch_files
from reference.timing import Timer, fastest

TARGET_S = 3.0


def moco_v2_checkpoint(seed: int = 0) -> dict:
    """A random ResNet-50 checkpoint laid out like the MoCo v2 release."""
    gen = torch.Generator().manual_seed(seed)
    state_dict = {}
    for encoder in ("encoder_q", "encoder_k"):
        for name, (_, shape, _) in layout.expected_layout("encoder", "resnet50").items():
            if name.endswith("num_batches_tracked"):
                tensor = torch.tensor(500_000, dtype=torch.int64)
            else:
                tensor = torch.randn(shape, generator=gen) * 0.05
            state_dict[f"module.{encoder}.{name}"] = tensor
        for name, shape in (("fc.0.weight", (2048, 2048)), ("fc.0.bias", (2048,))) + (
            ("fc.2.weight", (128, 2048)),
            ("fc.2.bias", (128,)),
        ):
            state_dict[f"module.{encoder}.{name}"] = torch.randn(shape, generator=gen) * 0.02
    state_dict["module.queue"] = torch.randn(128, 65536, generator=gen)
    state_dict["module.queue_ptr"] = torch.zeros(1, dtype=torch.int64)
    return {"epoch": 800, "arch": "resnet50", "state_dict": state_dict, "optimizer": {"state": {}, "param_groups": []}}


def plain_torch_resave(src: str, dst: str) -> None:
    """What the PoseContrast repository does with a MoCo file: keep encoder_q's tensors, save them again."""
    obj = torch.load(src, map_location="cpu", weights_only=True)
    prefix = "module.encoder_q."
    model = {k[len(prefix) :]: v for k, v in obj["state_dict"].items() if k.startswith(prefix)}
    torch.save({"model": model, "__author__": "MOCO"}, dst)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as folder:
        src = os.path.join(folder, "moco_v2_800ep_pretrain.pth.tar")
        dst = os.path.join(folder, "moco_v2.safetensors")
        torch.save(moco_v2_checkpoint(), src)
        print(f"input: ResNet-50 MoCo v2 layout, {os.path.getsize(src) / 1e6:.0f} MB; {os.cpu_count()} CPU cores")

        with Timer() as first:
            core.convert_to_safetensors(src, dst)
        best = fastest(lambda: core.convert_to_safetensors(src, dst), args.repeats)
        wall = best.wall_s
        print(
            f"library convert_to_safetensors: first call {first.wall_s:.2f} s (CPU {first.cpu_s:.2f} s), "
            f"best of {args.repeats} {wall:.2f} s (CPU {best.cpu_s:.2f} s); output {os.path.getsize(dst) / 1e6:.0f} MB"
        )

        stages, clock = {}, Timer()
        checkpoint = torch_files.identify(torch_files.read_torch_file(src), src)
        stages["read + recognise"] = clock.lap()
        layouts = {"encoder": layout.expected_layout("encoder", "resnet50")}
        layout.check_parts({"encoder": checkpoint.encoder}, layouts, checkpoint.prefix, src)
        params, state = layout.torch_to_pytrees({"encoder": checkpoint.encoder}, layouts)
        stages["check + transpose"] = clock.lap()
        pc_model.save(dst, params, state, {"source": "bench"})
        stages["write safetensors (fsync)"] = clock.lap()
        total = sum(stages.values())
        for name, seconds in stages.items():
            print(f"  {name:<28}{seconds:>7.2f} s {seconds / total:>6.1%}")

        command = [sys.executable, "-m", "convert", src, dst]
        runs = []
        for _ in range(max(1, args.repeats - 1)):
            with Timer() as timer:
                done = subprocess.run(command, capture_output=True, text=True)
            runs.append(timer.wall_s)
            if done.returncode != 0:
                print(done.stdout + done.stderr)
                return 1
        reported = [line for line in done.stdout.splitlines() if line.startswith("wrote")][0]
        print(
            f"command line, fresh interpreter (imports of torch + jax included): {min(runs):.2f} s wall; "
            f"it reports: {reported.split(' in ')[-1]} after its imports"
        )

        back = os.path.join(folder, "back.pth")
        reverse = fastest(lambda: core.save_torch_checkpoint(back, *core.read_weights(dst)), args.repeats)
        print(f"reverse (weights file -> torch state_dict): {reverse.wall_s:.2f} s")

        plain = os.path.join(folder, "plain.pth")
        plain_torch = fastest(lambda: plain_torch_resave(src, plain), args.repeats)
        print(
            f"plain PyTorch re-save of encoder_q (the reference's convert_pretrain): {plain_torch.wall_s:.2f} s "
            f"(CPU {plain_torch.cpu_s:.2f} s) -> ratio library / plain torch = {wall / plain_torch.wall_s:.2f}"
        )
        verdict = "met" if first.wall_s < TARGET_S else "MISSED"
        print(f"target: conversion under {TARGET_S:.0f} s: {verdict} ({first.wall_s:.2f} s first call)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
