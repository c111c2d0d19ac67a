"""Where a ResNet train step's time goes on the CPU: its convolution shapes one by one, forward and backward,
pcjax's paths against PyTorch (channels_last, the faster torch layout on the CPU), same inputs, same process.

    python -m benchmarks.conv_layers [--net resnet50-224] [--batch 32] [--reps 5] [--precision bf16]

Rows are the distinct convolutions of ResNet-50 at 224 px (torchvision v1.5 layout: the stride sits on the 3x3), or
with --net resnet18-32 those of the demo's ResNet-18 at 32 px (its train step's encoder sees 128 images: 32
originals x 3 pose views + 32 positives);
per row the median milliseconds of the forward pass and of the backward pass (both gradients, d/dx and d/dweight)
for every pcjax path that applies ("xla": lax.conv_general_dilated; "onednn": pcjax.onednn, where it builds; "dot":
1x1 as slice + matmul; "patches": shifted slices + matmul) and for torch. The path pcjax picks on this backend is
marked with *. --precision bf16 runs every operand in bfloat16 on both sides (torch: the bf16 convolution its CPU
autocast calls), so the rows say which bf16 kernels are fast on this CPU (oneDNN's bf16 is native with AMX-BF16 or
AVX512-BF16, emulated without).
"""

import argparse
import os

import numpy as np

from reference.timing import median_seconds

# (input side, C_in, C_out, kernel, stride): the convolutions that carry ResNet-50's FLOPs at 224 px
RESNET50_224 = (
    (224, 3, 64, 7, 2),
    (56, 64, 64, 3, 1),
    (28, 128, 128, 3, 1),
    (14, 256, 256, 3, 1),
    (7, 512, 512, 3, 1),
    (56, 128, 128, 3, 2),
    (28, 256, 256, 3, 2),
    (56, 256, 64, 1, 1),
    (56, 64, 256, 1, 1),
    (14, 1024, 256, 1, 1),
    (56, 256, 512, 1, 2),
)
# every distinct convolution of ResNet-18 at 32 px (maps 16, 8, 4, 2, 1 after the stem's stride and the max pool)
RESNET18_32 = (
    (32, 3, 64, 7, 2),
    (8, 64, 64, 3, 1),
    (8, 64, 128, 3, 2),
    (4, 128, 128, 3, 1),
    (8, 64, 128, 1, 2),
    (4, 128, 256, 3, 2),
    (2, 256, 256, 3, 1),
    (4, 128, 256, 1, 2),
    (2, 256, 512, 3, 2),
    (1, 512, 512, 3, 1),
    (2, 256, 512, 1, 2),
)
NETS = {"resnet50-224": RESNET50_224, "resnet18-32": RESNET18_32}


def jax_timings(x, w, cotangent, stride: int, padding: int, impl: str, reps: int, dtype: str = "float32"):
    """(forward s, backward s) of pcjax.nn.conv2d with `impl`; backward = both gradients given the cotangent (the
    convolution is linear, so its VJP needs no forward pass and XLA leaves it out)."""
    import jax

    from pcjax import nn

    def conv(x, w):
        return nn.conv2d(x, w, stride=stride, padding=padding, impl=impl)

    forward = jax.jit(conv)
    grads = jax.jit(lambda x, w, cotangent: jax.vjp(conv, x, w)[1](cotangent))
    x, w, cotangent = (jax.numpy.asarray(a, dtype) for a in (x, w, cotangent))  # on the device once, as activations
    fwd = median_seconds(lambda: jax.block_until_ready(forward(x, w)), reps, warmup=1)
    return fwd, median_seconds(lambda: jax.block_until_ready(grads(x, w, cotangent)), reps, warmup=1)


def torch_timings(x, w, cotangent, stride: int, padding: int, reps: int, dtype: str = "float32"):
    import torch

    dt = getattr(torch, dtype)
    xt = torch.tensor(x).permute(0, 3, 1, 2).to(dt).contiguous(memory_format=torch.channels_last).requires_grad_()
    wt = torch.tensor(w).permute(3, 2, 0, 1).to(dt).contiguous().requires_grad_()
    gt = torch.tensor(cotangent).permute(0, 3, 1, 2).to(dt).contiguous(memory_format=torch.channels_last)

    def forward():
        with torch.no_grad():
            torch.nn.functional.conv2d(xt, wt, stride=stride, padding=padding)

    def forward_backward():
        y = torch.nn.functional.conv2d(xt, wt, stride=stride, padding=padding)
        torch.autograd.grad(y, (xt, wt), gt)

    fwd = median_seconds(forward, reps, warmup=1)
    return fwd, max(median_seconds(forward_backward, reps, warmup=1) - fwd, 0.0)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--net", choices=tuple(NETS), default="resnet50-224", help="whose convolutions")
    parser.add_argument("--batch", type=int, default=32, help="images (32: the paper's B = 8 originals x 4 views)")
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--precision", choices=("f32", "bf16"), default="f32", help="operands of both frameworks")
    args = parser.parse_args(argv)
    dtype = {"f32": "float32", "bf16": "bfloat16"}[args.precision]

    import torch

    import pcjax
    from pcjax import nn, onednn

    torch.set_num_threads(len(os.sched_getaffinity(0)))
    flags = pcjax.platform.settings()["XLA_FLAGS"]
    status = onednn.status()
    dnnl = (
        f"oneDNN {status['version']} (bf16 ISA: {status['bf16_isa']})"
        if status["enabled"]
        else f"no oneDNN ({status['reason']})"
    )
    threads = torch.get_num_threads()
    setting = f"{args.net}, batch {args.batch}, {dtype}; torch channels_last, {threads} threads"
    print(f"XLA_FLAGS: {flags}; {dnnl}; {setting}")
    print(f"{'layer':>26} | {'path':>8} {'fwd ms':>7} {'bwd ms':>7} | {'torch fwd':>9} {'bwd':>5} | time / torch")
    rng = np.random.default_rng(0)
    for side, cin, cout, k, stride in NETS[args.net]:
        padding = k // 2
        x = rng.standard_normal((args.batch, side, side, cin)).astype(np.float32)
        w = (rng.standard_normal((k, k, cin, cout)) / np.sqrt(k * k * cin)).astype(np.float32)
        out = nn.conv_output_hw((side, side), (k, k), stride=stride, padding=padding)
        cotangent = rng.standard_normal((args.batch, *out, cout)).astype(np.float32)
        chosen = nn.conv_impl((k, k), out, dtype=dtype)
        t_fwd, t_bwd = torch_timings(x, w, cotangent, stride, padding, args.reps, dtype)
        name = f"{side}x{side}x{cin}->{cout} {k}x{k}/{stride}"
        impls = ("xla", "onednn") if status["enabled"] else ("xla",)
        for impl in (*impls, "dot", "patches") if k == 1 else (*impls, "patches"):
            fwd, bwd = jax_timings(x, w, cotangent, stride, padding, impl, args.reps, dtype)
            mark = "*" if impl == chosen else " "
            print(
                f"{name:>26} | {impl + mark:>8} {fwd * 1e3:7.1f} {bwd * 1e3:7.1f} |"
                f" {t_fwd * 1e3:9.1f} {t_bwd * 1e3:5.1f} | {(fwd + bwd) / (t_fwd + t_bwd):.2f}"
            )
            name = ""
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
