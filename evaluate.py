"""Evaluate viewpoint predictions on a dataset (the paper's protocols), or predict viewpoints on any image.

    python evaluate.py --weights runs/demo/weights.safetensors --dataset synthetic --data-root data/synthetic
    python evaluate.py --weights W --dataset pix3d --data-root data/Pix3D --boxes detections.json
    python evaluate.py --weights W --images photo.jpg other.png [--boxes detections.json]

--weights takes a weights file (`python -m convert`, or train.py's weights.safetensors), a training checkpoint
folder (runs/x/checkpoints/step-…) or a run folder (its newest checkpoint). Objects are cropped with their
ground-truth boxes, or with the detections of --boxes (COCO-style results; docs/evaluation.md has the matching
rule). A dataset evaluation writes OUT/report.md (laid out like the paper's tables, this run's row under the paper's),
OUT/eval.json (the same numbers), OUT/predictions.csv (one line per object) and PNG figures; OUT defaults to
eval-<dataset>-<split>[-flip][-<detections>]/ beside the weights, so other datasets and protocols keep their
reports. --images writes viewpoints.csv, viewpoints.json and one PNG per image with the viewpoint drawn.

    python evaluate.py --weights W --mcap in.mcap --image-topic /camera/image [--boxes-topic /detections] --out out.mcap

runs on a robot recording (ROS 2 / Foxglove MCAP): the same as `python -m pcjax.mcap` (docs/mcap.md).
"""

import argparse
import sys

from pcjax import cli
from pcjax.platform import preload_allocator
from pcjax.protocols import EvaluateOptions


def build_parser() -> argparse.ArgumentParser:
    """One option per EvaluateOptions field (pcjax.cli.add_field_options)."""
    parser = cli.documented_parser("python evaluate.py", __doc__)
    cli.add_field_options(parser, EvaluateOptions, show_defaults=True)
    return parser


def parse_args(argv=None) -> EvaluateOptions:
    """argv -> EvaluateOptions; a bad option exits 2 with one line naming it."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return EvaluateOptions(**cli.given_fields(args, EvaluateOptions))
    except ValueError as error:
        parser.error(str(error))


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if "--mcap" in argv:
        from pcjax.mcap.__main__ import main as mcap_main

        return mcap_main(argv)
    options = parse_args(argv)
    try:
        from pcjax import protocols

        return protocols.predict_images(options) if options.images else protocols.evaluate_dataset(options)
    except (ValueError, OSError, RuntimeError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:  # every output is written whole (temporary file, then rename) or not at all
        print("error: SIGINT (Ctrl-C): stopped", file=sys.stderr)
        return 130


if __name__ == "__main__":
    preload_allocator()  # jax is not imported yet: may start this command again under tcmalloc (pcjax.platform)
    sys.exit(main())
