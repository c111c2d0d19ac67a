"""Train PoseContrast (angle loss + PoseNCE) with a jit-compiled step pmapped over the local devices.

    python train.py                                   # the demo: procedural 100-class benchmark, small model, ~20 min
    python train.py --recipe pascal3d --data-root data/Pascal3D --init moco_v2.safetensors --out runs/p3d
    python train.py --recipe objectnet3d-zero-shot --data-root data/ObjectNet3D --init moco_v2.safetensors
    python train.py --dataset path/to/table.csv --data-root path/to/images --arch resnet18 --image-size 96
    python train.py --out runs/p3d --resume ...       # continue the newest checkpoint of runs/p3d exactly

Defaults are the paper's recipe (ResNet-50, batch 32, 15 epochs, Adam lr 1e-4 with L2 5e-4, lr/10 from epoch
12, PoseNCE κ = 1, τ = 0.5, linear weighting, flip and ±15° rotation). --recipe starts from a named preset
(pcjax.config.RECIPES); options given on the command line override it. Writes under --out: train.log,
metrics.jsonl, checkpoints/step-…/ (every epoch and every --save-every steps; the newest two are kept),
weights.safetensors, curves.png and the final evaluation. A run locks its --out (--out/.lock) while it runs; a
--resume whose table rows, labels or images differ from the run's is refused (--resume-anyway goes on).

Exit status: 0 done; 1 bad input (options, tables, images, weights, a non-empty --out or one in use, an output
that is an input, different data on --resume, a full disk: one line says what and where); 2 bad command line; 3 the
loss, a gradient or the parameters became NaN or infinite (the last good checkpoint is kept); 130 SIGINT (Ctrl-C),
143 SIGTERM: the current step is finished and checkpointed, continue with --resume. More in docs/failures.md.

Several machines: run the same command on each, with --coordinator HOST:PORT --num-processes N --process-id I
(or JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES / JAX_PROCESS_ID, or --distributed to let JAX detect a
SLURM / Open MPI / Kubernetes cluster). Each process loads its share of every batch; process 0 writes.
"""

import argparse
import dataclasses
import os
import sys
import time

from pcjax.platform import preload_allocator

if __name__ == "__main__":
    preload_allocator()  # before jax is imported: may start this command again under tcmalloc (pcjax.platform)

from pcjax import cli  # noqa: E402
from pcjax import config as configs  # noqa: E402


def _env_int(name):
    value = os.environ.get(name)
    return int(value) if value not in (None, "") else None


def build_parser() -> argparse.ArgumentParser:
    """Options: one per TrainConfig field (defaults left None: the recipe fills them), plus run control."""
    parser = cli.documented_parser("python train.py", __doc__)
    add = parser.add_argument
    add("--recipe", choices=sorted(configs.RECIPES), help="start from this preset (default: the paper's recipe)")
    add("--demo", action="store_true", help="the demo recipe (also what no arguments at all means)")
    cli.add_field_options(parser, configs.TrainConfig, show_defaults=False)
    add("--resume", action="store_true", help="continue from the newest checkpoint under --out")
    add(
        "--resume-anyway",
        action="store_true",
        help="--resume although the table's rows, labels or images differ from the run's (the difference is logged)",
    )
    add("--overwrite", action="store_true", help="start afresh in a non-empty --out, deleting the run there")
    add("--coordinator", default=os.environ.get("JAX_COORDINATOR_ADDRESS"), help="multi-host: HOST:PORT")
    add("--num-processes", type=int, default=_env_int("JAX_NUM_PROCESSES"), help="multi-host: process count")
    add("--process-id", type=int, default=_env_int("JAX_PROCESS_ID"), help="multi-host: this process's index")
    add("--distributed", action="store_true", help="multi-host with JAX's cluster auto-detection")
    return parser


def parse_args(argv):
    """argv -> (TrainConfig, run-control namespace). No arguments at all: the demo."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.demo and args.recipe not in (None, "demo"):
        parser.error("--demo and --recipe are exclusive")
    args.resume = args.resume or args.resume_anyway
    if args.resume and args.overwrite:
        parser.error("--resume and --overwrite are exclusive")
    recipe = "demo" if args.demo or not argv else args.recipe
    base = configs.RECIPES[recipe] if recipe else configs.PAPER
    try:
        config = dataclasses.replace(base, **cli.given_fields(args, configs.TrainConfig))
    except ValueError as error:
        parser.error(str(error))
    if config.dataset is None:
        parser.error("--dataset or --recipe is required (or run without arguments for the demo)")
    if recipe in configs.NEEDS_INIT and not config.init:
        parser.error(f"--recipe {recipe} starts from trained weights: give --init (the zero-shot run's weights)")
    args.recipe = recipe
    return config, args


def init_distributed(args) -> None:
    """jax.distributed.initialize when several processes are asked for (flags, env vars or --distributed)."""
    if not (args.coordinator or args.distributed or (args.num_processes or 1) > 1):
        return
    import jax

    jax.config.update("jax_cpu_collectives_implementation", "gloo")  # CPU-only runs need cross-process collectives
    jax.distributed.initialize(
        coordinator_address=args.coordinator,
        num_processes=args.num_processes,
        process_id=args.process_id,
        shutdown_timeout_seconds=3600,  # the others wait at exit while process 0 runs the final evaluation
    )


def main(argv=None) -> int:
    config, args = parse_args(sys.argv[1:] if argv is None else argv)
    from pcjax import files, training

    lock = None
    try:  # every process, before any of them can write (process 0 waits for the others in initialize)
        if not args.distributed and not args.process_id:  # the writing process (0) locks the run folder
            lock = files.lock_folder(config.run_folder, "--out")
        training.check_outputs_apart(config, overwrite=args.overwrite)
        training.prepare_run_folder(config.run_folder, resume=args.resume, overwrite=args.overwrite)
        init_distributed(args)
        import jax

        if args.distributed and jax.process_index() == 0:  # its index is known only now
            lock = files.lock_folder(config.run_folder, "--out")
    except (ValueError, OSError) as error:
        print(f"error: {error}", file=sys.stderr)
        if lock is not None:
            lock.release()
        return 1
    try:
        return run(config, args, lock)
    finally:
        if lock is not None:
            lock.release()


def run(config, args, lock) -> int:
    """Train with a RunLog: the errors and signals of docs/failures.md become one logged line and an exit status."""
    import jax

    from pcjax import training
    from pcjax.runlog import RunLog, format_duration

    try:
        log = RunLog(config.run_folder, jax.process_index() == 0)
    except OSError as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    if lock is not None and lock.note:
        log.info(f"note: {lock.note}")
    started = time.perf_counter()

    def work() -> int:
        if args.recipe == "demo":
            novel = ": trained on its base classes, evaluated on them and on novel classes it never sees"
            log.info(
                f"demo: ResNet-18 from scratch on the {config.dataset} dataset"
                f"{novel if config.dataset == 'procedural' else ''} (python train.py --help for the real thing)"
            )
        code = training.train(config, log, resume=args.resume, resume_anyway=args.resume_anyway)
        if args.recipe == "demo":
            log.info(f"demo finished in {format_duration(time.perf_counter() - started)}")
        return code

    try:
        return training.exit_status(work, log, config.run_folder)
    finally:
        log.close()


if __name__ == "__main__":
    sys.exit(main())
