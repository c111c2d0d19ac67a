"""One measurement in a fresh interpreter, printed as one JSON line: what `python -m benchmarks` cannot measure in
its own process (compile time against a given persistent-cache folder; peak RSS of one framework alone).

    python -m benchmarks.probe compile --cache DIR [--arch resnet50 --size 224 --batch 8]
    python -m benchmarks.probe warm-start --cache DIR [--arch resnet50 --size 224 --batch 8]
    python -m benchmarks.probe rss --framework pcjax|torch [--arch ... --size ... --batch ... --steps 2]
    python -m benchmarks.probe steps [--after-torch K] [--arch ... --size ... --batch ... --steps 2]

compile: seconds to trace + lower, to compile (or load from the cache) and to run the first step, of the pcjax
training step, with JAX's persistent compilation cache in DIR (pcjax's default settings otherwise).
warm-start: the parts of a start up to the first step with the exported step (pcjax.step_export) and both
caches under DIR: run it twice on one DIR for the warm start.
rss: peak resident set size (VmHWM) of this process after building the model and taking `--steps` steps,
and the RSS before the first step (weights and batch allocated, nothing run).
steps: wall, user and kernel time and minor page faults per pcjax train step (steps_probe), under whatever
allocator the environment preloads (LD_PRELOAD; benchmarks.allocators runs it under each).
"""

import argparse
import json
import os
import sys

from reference.memory import rss_mib
from reference.timing import Timer


def compile_probe(args) -> dict:
    os.environ["PCJAX_COMPILATION_CACHE"] = args.cache
    import jax

    import pcjax
    from benchmarks.workloads import jax_step_inputs
    from pcjax import model

    entries_before = len(os.listdir(args.cache)) if os.path.isdir(args.cache) else 0
    clock = Timer()
    trees = jax.jit(model.init, static_argnums=1)(jax.random.key(0), args.arch)
    step, carry, batch = jax_step_inputs(args.arch, args.size, args.batch, trees=trees)
    jax.block_until_ready((carry, batch))
    setup_s = clock.lap()
    lowered = step.lower(*carry, batch)
    lower_s = clock.lap()
    compiled = lowered.compile()
    compile_s = clock.lap()
    jax.block_until_ready(compiled(*carry, batch))
    first_step_s = clock.lap()
    entries_after = len(os.listdir(args.cache)) if os.path.isdir(args.cache) else 0
    return {
        "setup_s": setup_s,
        "trace_lower_s": lower_s,
        "compile_s": compile_s,
        "first_step_s": first_step_s,
        "cache_entries_before": entries_before,
        "cache_entries_after": entries_after,
        "peak_rss_mb": rss_mib(peak=True),
        "settings": {k: v for k, v in pcjax.platform.settings().items() if k != "cpu"},
    }


def warm_start_probe(args) -> dict:
    """What train.py does before its first step runs, in parts: import (jax, pcjax's step modules), setup (model
    and inputs), prepare (the exported step: key, read or export; pcjax.step_export), and the first call (lower the
    wrapper, compile it or load it from the compilation cache, run the step), with both caches under --cache.
    Where the step is cached, prepare is load_in_background's read and lowering (train.py then reads its data
    while the executable loads) and the first call waits for the load."""
    clock = Timer()
    os.environ["PCJAX_COMPILATION_CACHE"] = os.path.join(args.cache, "jax")
    os.environ["XDG_CACHE_HOME"] = args.cache
    import jax

    from benchmarks.workloads import jax_step_inputs
    from pcjax import model, step_export
    from pcjax import train_step as ts

    import_s = clock.lap()
    trees = jax.jit(model.init, static_argnums=1)(jax.random.key(0), args.arch)
    _, carry, batch = jax_step_inputs(args.arch, args.size, args.batch, trees=trees)
    step = ts.exported_recipe_step(lr_feat=1.0, config=ts.StepConfig(), folder=step_export.cache_folder())
    jax.block_until_ready((carry, batch))
    setup_s = clock.lap()
    background = step.load_in_background(tuple(carry), batch)
    prepare_s = clock.lap()
    jax.block_until_ready(step(*carry, batch))
    first_call_s = clock.lap()
    return {"import_s": import_s, "setup_s": setup_s, "prepare_s": prepare_s, "first_call_s": first_call_s,
            "source": step.source, "loaded_in_background": background, "peak_rss_mb": rss_mib(peak=True)}  # fmt: skip


def rss_probe(args) -> dict:
    from benchmarks import workloads

    if args.framework == "pcjax":
        import jax

        from pcjax import model

        params, state = jax.jit(model.init, static_argnums=1)(jax.random.key(0), args.arch)
        jax.block_until_ready((params, state))
        before = rss_mib()
        run, _ = workloads.jax_train_step(args.arch, args.size, args.batch, trees=(params, state))
        del params, state
    else:
        import torch

        torch.set_num_threads(os.cpu_count() or 1)
        from reference.torch_models import ResNet
        from reference.torch_models import random_head as head_of

        encoder = ResNet(args.arch)
        models = (encoder, head_of(encoder.feature_dim, seed=1))
        before = rss_mib()
        run = workloads.torch_train_step(args.arch, args.size, args.batch, models=models)
        run()
    for _ in range(args.steps - 1):
        run()
    return {
        "framework": args.framework,
        "rss_before_mb": before,
        "peak_rss_mb": rss_mib(peak=True),
        "rss_after_mb": rss_mib(),
    }


def _usage() -> tuple:
    """(wall s, user s, kernel s, minor page faults) of this process so far."""
    import resource
    import time

    r = resource.getrusage(resource.RUSAGE_SELF)
    return time.perf_counter(), r.ru_utime, r.ru_stime, r.ru_minflt


def steps_probe(args) -> dict:
    """Per pcjax train step: wall, user and kernel seconds and minor page faults (getrusage), medians over --steps
    steps after one untimed step; with --after-torch K, K torch steps of the same size run before each timed one
    (outside its figures), as in the alternating benchmark rows."""
    import statistics

    import jax

    from benchmarks import workloads

    run, _ = workloads.jax_train_step(args.arch, args.size, args.batch)
    torch_run = None
    if args.after_torch:
        import torch

        torch.set_num_threads(os.cpu_count() or 1)
        torch_run = workloads.torch_train_step(args.arch, args.size, args.batch)
    run()
    rows = []
    for _ in range(args.steps):
        for _ in range(args.after_torch):
            torch_run()
        before = _usage()
        run()
        rows.append([b - a for a, b in zip(before, _usage(), strict=True)])
    median = lambda k: statistics.median(r[k] for r in rows)
    return {
        "arch": args.arch,
        "size": args.size,
        "batch": args.batch,
        "after_torch": args.after_torch,
        "preload": os.environ.get("LD_PRELOAD", ""),
        "malloc_conf": os.environ.get("MALLOC_CONF", ""),
        "wall_s": median(0),
        "user_s": median(1),
        "kernel_s": median(2),
        "minor_faults": median(3),
        "steps": rows,
        "peak_rss_mb": rss_mib(peak=True),
        "jax": jax.__version__,
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("what", choices=("compile", "warm-start", "rss", "steps"))
    parser.add_argument("--cache", help="compile: the persistent compilation cache folder")
    parser.add_argument("--framework", choices=("pcjax", "torch"), default="pcjax")
    parser.add_argument("--arch", default="resnet50")
    parser.add_argument("--size", type=int, default=224)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--steps", type=int, default=2)
    parser.add_argument("--after-torch", type=int, default=0, help="steps: torch steps before each timed step")
    args = parser.parse_args(argv)
    if args.what in ("compile", "warm-start") and not args.cache:
        parser.error(f"{args.what} needs --cache DIR")
    probes = {"compile": compile_probe, "warm-start": warm_start_probe, "rss": rss_probe, "steps": steps_probe}
    result = probes[args.what](args)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
