"""GPU throughput of the paper's recipe, pcjax against PyTorch; run by benchmarks/gpu_check.sh, one framework per
process (each framework may then take the whole card).

    python -m benchmarks.gpu_bench --framework jax|torch [--steps 10] [--json out.json]

Per precision (f32; bf16 = pcjax's StepConfig(precision="bf16") / torch.autocast bf16 + channels_last): the train
step of the paper's recipe (ResNet-50, 224 px, B originals = 4B encoder images, angle loss + PoseNCE, Adam-L2) at
B = 32 and at the batch that fills the card (estimated from the peak memory at B = 32, then tried, halved on
out-of-memory), and inference (eval, encoder + head) at 256 images. Needs only jax (CUDA) or torch (CUDA) besides
numpy; optax is used when present, else the same Adam-L2 is written out here (torch's Adam with weight_decay).
"""

import argparse
import json
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

from benchmarks.workloads import loader_batch, recipe_batch, torch_train_step  # noqa: E402  (after the path)
from reference.timing import Timer, median_seconds  # noqa: E402

ARCH, SIZE = "resnet50", 224
RECIPE_BATCH = int(os.environ.get("GPU_BENCH_BATCH", 32))  # the env variables and --arch / --size: CPU smoke tests
PASCAL3D_TRAIN_OBJECTS, EPOCHS = 28_648, 15
INFER_BATCH = int(os.environ.get("GPU_BENCH_INFER_BATCH", 256))


def train_row(precision: str, batch: int, step_s: float, **extra) -> dict:
    """One train-step record of the JSON report (extra: compile_s, peak_bytes where measured)."""
    return {"precision": precision, "batch": batch, "step_s": step_s, "originals_per_s": batch / step_s, **extra}


# ------------------------------------------------------------------------------------------------------- JAX


def _jax_step(b, precision):
    """(run, compile_s, peak_bytes or None): one pcjax training step on a fixed device batch."""
    import jax
    import jax.numpy as jnp

    from pcjax import model

    params, state = jax.jit(model.init, static_argnums=1)(jax.random.key(0), ARCH)
    batch = recipe_batch(b, SIZE)
    try:
        import optax  # noqa: F401

        from pcjax import train_step as ts

        optimizer = ts.make_optimizer(lr=1e-4, lr_feat=1e-4, decay_step=10**6)
        config = ts.StepConfig(precision=precision)
        step = jax.jit(lambda p, s, o, bt: ts.train_step(p, s, o, bt, optimizer=optimizer, config=config),
                       donate_argnums=(0, 1, 2))  # fmt: skip
        opt_state = optimizer.init(params)
    except ImportError:  # the recipe written out: same loss as pcjax.train_step.loss_fn, torch Adam-L2
        from pcjax.geometry import euler_to_matrix
        from pcjax.losses import angle_loss, pose_nce

        dtype = {"f32": jnp.float32, "bf16": jnp.bfloat16}[precision]

        def loss_fn(p, s, bt):
            cast = lambda t: jax.tree.map(lambda x: x.astype(dtype) if x.dtype == jnp.float32 else x, t)
            v, nb = bt["views"].shape[:2]
            images = bt["views"].reshape(v * nb, *bt["views"].shape[2:]).astype(dtype)
            fp = cast(p)
            feats, s = model.features(fp, s, images, train=True)
            outputs, s = model.head_apply(fp, s, feats, train=True)
            outputs = jax.tree.map(lambda x: x.astype(jnp.float32), outputs)
            loss = angle_loss(outputs, bt["angles"].reshape(-1, 3))
            fpos, s = model.features(fp, s, bt["positive"].astype(dtype), train=True)
            loss += pose_nce(feats[:nb].astype(jnp.float32), fpos.astype(jnp.float32), euler_to_matrix(bt["angles"][0]))
            return loss, jax.tree.map(lambda x, r: x.astype(r.dtype), s, state)

        def step(p, s, o, bt):
            (loss, s), g = jax.value_and_grad(loss_fn, has_aux=True)(p, s, bt)
            m, v, t = o
            t = t + 1
            g = jax.tree.map(lambda gi, pi: gi + 5e-4 * pi, g, p)
            m = jax.tree.map(lambda mi, gi: 0.9 * mi + 0.1 * gi, m, g)
            v = jax.tree.map(lambda vi, gi: 0.999 * vi + 0.001 * gi * gi, v, g)
            update = lambda pi, mi, vi: pi - 1e-4 * (mi / (1 - 0.9**t)) / (jnp.sqrt(vi / (1 - 0.999**t)) + 1e-8)
            p = jax.tree.map(update, p, m, v)
            return p, s, (m, v, t), {"loss": loss}

        step = jax.jit(step, donate_argnums=(0, 1, 2))
        zeros = jax.tree.map(jnp.zeros_like, params)
        opt_state = (zeros, jax.tree.map(jnp.zeros_like, params), jnp.zeros((), jnp.float32))
    batch = jax.device_put(batch)
    carry = [(params, state, opt_state)]

    def run():
        *out, metrics = step(*carry[0], batch)
        carry[0] = tuple(out)
        jax.block_until_ready(metrics)

    with Timer() as first_call:
        run()
    compile_s = first_call.wall_s
    stats = jax.local_devices()[0].memory_stats() or {}
    return run, compile_s, stats.get("peak_bytes_in_use"), stats.get("bytes_limit")


def _jax_inference(b, precision):
    import jax
    import jax.numpy as jnp

    from pcjax import fold, model

    params, state = jax.jit(model.init, static_argnums=1)(jax.random.key(0), ARCH)
    params, state = fold.fold_model(params, state)
    dtype = {"f32": jnp.float32, "bf16": jnp.bfloat16}[precision]
    params = jax.tree.map(lambda x: x.astype(dtype) if x.dtype == jnp.float32 else x, params)
    images = jax.device_put(loader_batch(b, SIZE)["original"].astype(dtype))
    predict = jax.jit(lambda p, s, x: model.apply(p, s, x, train=False)[0])

    def run():
        jax.block_until_ready(predict(params, state, images))

    run()
    return run


def run_jax(steps):
    import jax

    out = {"framework": "jax", "devices": [str(d) for d in jax.devices()], "train": [], "inference": []}
    for precision in ("f32", "bf16"):
        run, compile_s, peak, limit = _jax_step(RECIPE_BATCH, precision)
        sec = median_seconds(run, steps)
        out["train"].append(train_row(precision, RECIPE_BATCH, sec, compile_s=compile_s, peak_bytes=peak))
        print(
            f"jax train {precision} B={RECIPE_BATCH}: {RECIPE_BATCH / sec:8.1f} originals/s "
            f"({4 * RECIPE_BATCH / sec:.0f} encoder img/s), compile {compile_s:.0f} s, peak {peak}",
            flush=True,
        )
        del run
        if peak and limit:
            fill = max(RECIPE_BATCH, int(0.85 * limit / peak * RECIPE_BATCH) // 32 * 32)
            while fill > RECIPE_BATCH:
                try:
                    run, compile_s, peak2, _ = _jax_step(fill, precision)
                    sec = median_seconds(run, max(3, steps // 2))
                    del run
                    break
                except Exception as error:  # XLA's RESOURCE_EXHAUSTED
                    if "RESOURCE_EXHAUSTED" not in str(error) and "out of memory" not in str(error).lower():
                        raise
                    fill = fill // 2 // 32 * 32
            if fill > RECIPE_BATCH:
                out["train"].append(train_row(precision, fill, sec, compile_s=compile_s, peak_bytes=peak2))
                print(
                    f"jax train {precision} B={fill} (fills the card): {fill / sec:8.1f} originals/s "
                    f"({4 * fill / sec:.0f} encoder img/s)",
                    flush=True,
                )
        run = _jax_inference(INFER_BATCH, precision)
        sec = median_seconds(run, steps)
        out["inference"].append({"precision": precision, "batch": INFER_BATCH, "images_per_s": INFER_BATCH / sec})
        print(f"jax inference {precision} B={INFER_BATCH}: {INFER_BATCH / sec:8.0f} img/s", flush=True)
    return out


# ----------------------------------------------------------------------------------------------------- torch


def _torch_step(b, precision):
    """run(): one step of the PyTorch recipe on the GPU (bf16: autocast + channels_last), warmed up."""
    from reference.torch_models import random_head, random_resnet

    encoder = random_resnet(ARCH, seed=0)
    models = (encoder, random_head(encoder.feature_dim, seed=1))
    bf16 = precision == "bf16"
    run = torch_train_step(ARCH, SIZE, b, channels_last=bf16, bf16=bf16, models=models, device="cuda")
    for _ in range(3):
        run()
    return run


def _torch_inference(b, precision):
    import torch

    from reference.torch_models import random_head, random_resnet

    encoder = random_resnet(ARCH, seed=0).cuda().eval()
    head = random_head(encoder.feature_dim, seed=1).cuda().eval()
    fmt = torch.channels_last if precision == "bf16" else torch.contiguous_format
    encoder = encoder.to(memory_format=fmt)
    nchw = loader_batch(b, SIZE)["original"].transpose(0, 3, 1, 2).copy()
    x = torch.from_numpy(nchw).cuda().contiguous(memory_format=fmt)

    def run():
        with torch.inference_mode(), torch.autocast("cuda", dtype=torch.bfloat16, enabled=precision == "bf16"):
            head(encoder.features(x))
        torch.cuda.synchronize()

    for _ in range(3):
        run()
    return run


def run_torch(steps):
    import torch

    torch.backends.cudnn.benchmark = True
    out = {"framework": "torch", "devices": [torch.cuda.get_device_name(0)], "train": [], "inference": []}
    total = torch.cuda.get_device_properties(0).total_memory
    for precision in ("f32", "bf16"):
        torch.cuda.reset_peak_memory_stats()
        run = _torch_step(RECIPE_BATCH, precision)
        sec = median_seconds(run, steps)
        peak = torch.cuda.max_memory_allocated()
        out["train"].append(train_row(precision, RECIPE_BATCH, sec, peak_bytes=peak))
        print(f"torch train {precision} B={RECIPE_BATCH}: {RECIPE_BATCH / sec:8.1f} originals/s, peak {peak}")
        del run
        torch.cuda.empty_cache()
        fill = max(RECIPE_BATCH, int(0.85 * total / peak * RECIPE_BATCH) // 32 * 32)
        while fill > RECIPE_BATCH:
            try:
                run = _torch_step(fill, precision)
                sec = median_seconds(run, max(3, steps // 2))
                del run
                break
            except torch.OutOfMemoryError:
                torch.cuda.empty_cache()
                fill = fill // 2 // 32 * 32
        if fill > RECIPE_BATCH:
            out["train"].append(train_row(precision, fill, sec))
            print(f"torch train {precision} B={fill} (fills the card): {fill / sec:8.1f} originals/s", flush=True)
        torch.cuda.empty_cache()
        run = _torch_inference(INFER_BATCH, precision)
        sec = median_seconds(run, steps)
        out["inference"].append({"precision": precision, "batch": INFER_BATCH, "images_per_s": INFER_BATCH / sec})
        print(f"torch inference {precision} B={INFER_BATCH}: {INFER_BATCH / sec:8.0f} img/s", flush=True)
        del run
        torch.cuda.empty_cache()
    return out


def projection(results) -> list:
    """Projected wall time of the paper's recipe (15 epochs of Pascal3D+ train at batch 32), steps only."""
    steps = EPOCHS * -(-PASCAL3D_TRAIN_OBJECTS // RECIPE_BATCH)
    lines = []
    for r in results:
        for row in r["train"]:
            if row["batch"] == RECIPE_BATCH:
                minutes = steps * row["step_s"] / 60
                lines.append(f"{r['framework']:<6} {row['precision']:<5} {steps} steps x {row['step_s'] * 1e3:.0f} ms "
                             f"= {minutes:.1f} min (training steps only: no data loading, no evaluation)")  # fmt: skip
    return lines


def main(argv=None) -> int:
    global ARCH, SIZE
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--framework", choices=("jax", "torch"))
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--arch", default=ARCH)
    parser.add_argument("--size", type=int, default=SIZE)
    parser.add_argument("--no-optax", action="store_true", help="use the written-out Adam-L2 even if optax is there")
    parser.add_argument("--json", help="write (jax/torch run) or read and merge (--project A.json B.json)")
    parser.add_argument("--project", nargs="+", help="JSON files of earlier runs: print the projection")
    args = parser.parse_args(argv)
    if args.project:
        results = [json.load(open(p)) for p in args.project if os.path.exists(p)]
        print("\nprojected 15-epoch Pascal3D+ recipe (28,648 objects, batch 32):")
        for line in projection(results):
            print("  " + line)
        by = {(r["framework"], row["precision"]): row for r in results for row in r["train"]
              if row["batch"] == RECIPE_BATCH}  # fmt: skip
        for precision in ("f32", "bf16"):
            if ("jax", precision) in by and ("torch", precision) in by:
                ratio = by[("torch", precision)]["step_s"] / by[("jax", precision)]["step_s"]
                print(f"  train step {precision}, B=32: pcjax / PyTorch = {ratio:.2f}")
        return 0
    ARCH, SIZE = args.arch, args.size
    if args.no_optax:
        sys.modules["optax"] = None  # makes `import optax` raise ImportError
    result = run_jax(args.steps) if args.framework == "jax" else run_torch(args.steps)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
