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
import math
import sys

from pcjax.cli import OneLineParser
from pcjax.cli import image_size as _image_size


def parse_args(argv=None):
    parser = OneLineParser(prog="python evaluate.py", description=__doc__.split("\n\n")[0])
    parser.add_argument("--weights", required=True, help="weights file, checkpoint folder or run folder")
    parser.add_argument("--dataset", help="pascal3d | objectnet3d | pix3d | synthetic | TABLE.csv")
    parser.add_argument("--data-root", help="dataset folder (image paths in the table are relative to it)")
    parser.add_argument("--split", choices=("val", "all"), default="val", help="rows to evaluate (default val)")
    parser.add_argument("--classes", nargs="+", help="evaluate only these classes")
    parser.add_argument("--images", nargs="+", metavar="IMAGE", help="predict on these images instead of a dataset")
    parser.add_argument("--boxes", metavar="DETECTIONS.json", help="COCO-style detections to crop with")
    parser.add_argument("--min-score", type=_finite_float, default=0.0, help="ignore detections scored below this")
    parser.add_argument(
        "--flip-aggregation",
        action="store_true",
        help="also predict on the mirrored crop, keep the more confident azimuth (the reference's --AggFlip)",
    )
    parser.add_argument(
        "--thresholds",
        nargs="+",
        type=_threshold,
        default=[],
        metavar="DEG",
        help="also report Acc at these thresholds in degrees (Acc30 always)",
    )
    parser.add_argument("--tsne", action="store_true", help="t-SNE of encoder features (needs pcjax[tsne])")
    parser.add_argument("--tsne-bin", type=_threshold, default=15.0, help="azimuth bin of the t-SNE colours (deg)")
    parser.add_argument("--skip-bad", action="store_true", help="leave out missing or undecodable images (counted)")
    parser.add_argument(
        "--drop-outside-boxes",
        action="store_true",
        help="leave out objects whose box is not inside their image (counted)",
    )
    parser.add_argument("--image-size", type=_image_size, help="crop size (default: the training size, else 224)")
    parser.add_argument("--bs", type=_positive_int, default=64, help="batch size")
    parser.add_argument("--workers", type=_positive_int, default=2, help="image loading threads")
    parser.add_argument("--no-fold", action="store_true", help="keep batch norm apart from the convolutions")
    parser.add_argument("--out", help="output folder (default: see above)")
    parser.add_argument("--paper-tables", help="paper figures JSON (default: the copy shipped with pcjax)")
    args = parser.parse_args(argv)
    if (args.dataset is None) == (args.images is None):
        parser.error("give either --dataset (evaluate on a dataset) or --images (predict on images)")
    if args.images and args.tsne:
        parser.error("--tsne needs --dataset (it colours objects by their ground-truth azimuth)")
    return args


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def _finite_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text}")
    return value


def _threshold(text: str) -> float:
    value = _finite_float(text)
    if not 0 < value <= 180:
        raise argparse.ArgumentTypeError(f"must be in (0, 180] degrees, got {text}")
    return value


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if "--mcap" in argv:
        from pcjax.mcap.__main__ import main as mcap_main

        return mcap_main(argv)
    args = parse_args(argv)
    try:
        from pcjax import protocols

        options = protocols.EvaluateOptions(**vars(args))
        return protocols.predict_images(options) if args.images else protocols.evaluate_dataset(options)
    except (ValueError, OSError, RuntimeError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:  # every output is written whole (temporary file, then rename) or not at all
        print("error: SIGINT (Ctrl-C): stopped", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
