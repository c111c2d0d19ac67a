"""The command line: viewpoints of the objects in a robot recording, MCAP in, MCAP out (docs/mcap.md).

    python -m pcjax.mcap --weights W --mcap in.mcap --image-topic /camera/image [--boxes-topic /detections] \
        [--max-skew-ms 50] --out out.mcap
"""

import argparse
import os
import shlex
import sys
from collections import Counter

from pcjax import evaluation, model
from pcjax.mcap.recording import MessageError
from pcjax.mcap.run import EXIT_FAILED, annotate_recording, summary_text
from pcjax.runlog import Progress


def parse_args(argv):
    parser = argparse.ArgumentParser(
        prog="python -m pcjax.mcap",
        description="Predict object viewpoints on the images of an MCAP recording; write them, and the images with "
        "the viewpoints drawn, to an MCAP that Foxglove opens (docs/mcap.md).",
    )
    parser.add_argument("--weights", required=True, help="weights file, checkpoint folder or run folder")
    parser.add_argument("--mcap", required=True, help="input recording")
    parser.add_argument(
        "--image-topic", action="append", required=True, help="image topic (repeat for several cameras)"
    )
    parser.add_argument(
        "--boxes-topic", help="foxglove.ImageAnnotations or JSON detections topic (default: whole frame)"
    )
    parser.add_argument("--max-skew-ms", type=float, default=50.0, help="largest box-to-frame stamp difference")
    parser.add_argument("--out", required=True, help="output MCAP")
    parser.add_argument("--batch-size", type=int, default=32, help="crops per inference batch")
    parser.add_argument("--image-size", type=int, help="crop size (default: the weights' image_size, else 224)")
    return parser.parse_args(argv)


def main(argv=None) -> int:
    """The command line; returns the exit status (EXIT_*)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parse_args(argv)
    try:
        params, state, info = evaluation.load_weights(args.weights)
        weights_meta = model.read_metadata(info["source"]) if os.path.isfile(info["source"]) else {}
    except (ValueError, OSError) as err:
        print(f"error: {err}", file=sys.stderr)
        return EXIT_FAILED
    image_size = args.image_size or info["image_size"] or 224
    metadata = {
        "pcjax.weights": {
            **weights_meta,
            "path": os.path.abspath(info["source"]),
            "arch": info["arch"],
            "image_size": image_size,
        },
        "pcjax.command": {"argv": shlex.join(["python", "-m", "pcjax.mcap", *argv]), "cwd": os.getcwd()},
    }
    shown = Counter()

    def on_skip(error: MessageError):
        key = (error.position.topic, error.kind)
        shown[key] += 1
        if shown[key] <= 3:
            print(
                f"skipped: {error}" + (" (further ones are counted, not shown)" if shown[key] == 3 else ""),
                file=sys.stderr,
            )

    progress = Progress(0, label="mcap", unit="frames", skip_first=True)
    try:
        report = annotate_recording(
            params,
            state,
            args.mcap,
            args.out,
            image_topics=args.image_topic,
            boxes_topic=args.boxes_topic,
            max_skew_ms=args.max_skew_ms,
            image_size=image_size,
            batch_size=args.batch_size,
            metadata=metadata,
            on_skip=on_skip,
            progress=progress,
        )
    except (ValueError, OSError) as err:
        print(f"error: {err}", file=sys.stderr)
        return EXIT_FAILED
    print(summary_text(report, args.out), file=sys.stderr)
    return report.exit_code


if __name__ == "__main__":
    sys.exit(main())
