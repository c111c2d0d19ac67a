"""MoCo v2 self-supervised pretraining in JAX, jit-compiled and pmapped over the local devices.

    python -m pcjax.pretrain --dataset path/to/table.csv --data-root path/to/images --out runs/moco
    python -m pcjax.pretrain --images path/to/folder --arch resnet18 --image-size 96 --bs 64 --queue 4096
    python -m pcjax.pretrain --mcap robot.mcap --image-topic /camera/image --out runs/moco-robot
    python -m pcjax.pretrain --out runs/moco --resume ...      # continue the newest checkpoint of runs/moco exactly
    python train.py --dataset table.csv --init runs/moco/weights.safetensors     # fine-tune PoseContrast from it

Defaults are MoCo v2's (Chen et al. 2020; the official main_moco.py with --mlp --aug-plus --cos --moco-t 0.2):
ResNet-50 with a 2048-2048-128 projection, queue of 65,536 keys, key momentum 0.999, τ = 0.2, batch 256, SGD lr
0.03·B/256, momentum 0.9, weight decay 1e-4, cosine schedule over 200 epochs, 224 px views. Writes under --out:
train.log, metrics.jsonl, checkpoints/step-…/, and at the end weights.safetensors (pcjax weights of the query
encoder) and, when torch is installed, moco_v2.pth.tar in the official checkpoint layout. docs/pretraining.md.

Exit status as train.py's: 0 done; 1 bad input (options, images, a non-empty --out: one line says what); 2 bad
command line; 3 the loss or a gradient became NaN or infinite; 130 SIGINT, 143 SIGTERM (checkpointed: --resume).
"""

import argparse
import dataclasses
import glob
import os
import sys

from pcjax.platform import preload_allocator

if __name__ == "__main__":
    preload_allocator()  # before jax is imported: may start this command again under tcmalloc (pcjax.platform)

from pcjax import cli  # noqa: E402
from pcjax.pretrain.config import DEFAULTS, PretrainConfig  # noqa: E402


def build_parser() -> argparse.ArgumentParser:
    """One option per PretrainConfig field (defaults left None: the dataclass fills them), plus run control."""
    parser = cli.documented_parser("python -m pcjax.pretrain", __doc__)
    cli.add_field_options(parser, PretrainConfig, show_defaults=True)
    parser.add_argument("--resume", action="store_true", help="continue from the newest checkpoint under --out")
    parser.add_argument("--overwrite", action="store_true", help="start afresh in a non-empty --out, deleting the run")
    return parser


def parse_args(argv):
    """argv -> (PretrainConfig, run-control namespace)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.resume and args.overwrite:
        parser.error("--resume and --overwrite are exclusive")
    try:
        config = dataclasses.replace(DEFAULTS, **cli.given_fields(args, PretrainConfig))
    except ValueError as error:
        parser.error(str(error))
    if config.source is None:
        parser.error("give the images: --dataset (a table), --images (a folder) or --mcap with --image-topic")
    return config, args


def prepare_out(config: PretrainConfig, *, resume: bool, overwrite: bool) -> None:
    """train.py's refusal of a used --out (pcjax.training.prepare_run_folder); --overwrite also deletes the
    pretraining outputs."""
    from pcjax import training
    from pcjax.pretrain.run import RUN_OUTPUTS

    out = config.run_folder
    if overwrite and os.path.isdir(out):
        for name in RUN_OUTPUTS:
            for path in glob.glob(os.path.join(glob.escape(out), name)):
                os.unlink(path)
    training.prepare_run_folder(out, resume=resume, overwrite=overwrite)


def main(argv=None) -> int:
    config, args = parse_args(sys.argv[1:] if argv is None else argv)
    from pcjax import training
    from pcjax.runlog import RunLog

    try:
        prepare_out(config, resume=args.resume, overwrite=args.overwrite)
        log = RunLog(config.run_folder, True)
    except (ValueError, OSError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    from pcjax.pretrain.run import pretrain

    try:
        return training.exit_status(lambda: pretrain(config, log, resume=args.resume), log, config.run_folder)
    finally:
        log.close()


if __name__ == "__main__":
    sys.exit(main())
