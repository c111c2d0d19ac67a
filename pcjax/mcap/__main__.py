"""The command line: viewpoints of the objects in a robot recording, MCAP in, MCAP out (docs/mcap.md).

    python -m pcjax.mcap --weights W --mcap in.mcap --image-topic /camera/image [--boxes-topic /detections] \
        [--max-skew-ms 50] [--annotated-images] [--calibration-topic /camera/info --depth-m 2] --out out.mcap

SIGINT (Ctrl-C) and SIGTERM (timeout, docker stop, Slurm) stop the run after the current batch: the output is
finished with the frames so far, and the exit status is 130 or 143. A second signal stops at once, leaving no output.
"""

import os
import shlex
import signal
import sys
import threading
from collections import Counter

from pcjax import cli, evaluation, model
from pcjax.mcap.recording import ChunkSkipped
from pcjax.mcap.run import (
    EXIT_FAILED,
    NoFrames,
    RunReport,
    annotate_recording,
    check_output_path,
    signal_name,
    summary_text,
)
from pcjax.runlog import Progress

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def parse_args(argv):
    parser = cli.OneLineParser(
        prog="python -m pcjax.mcap",
        description="Predict object viewpoints on the images of an MCAP recording and write them to an MCAP that "
        "Foxglove shows over the source images (docs/mcap.md).",
    )
    parser.add_argument("--weights", required=True, help="weights file, checkpoint folder or run folder")
    parser.add_argument("--mcap", required=True, help="input recording")
    parser.add_argument(
        "--image-topic", action="append", required=True, help="image topic (repeat for several cameras)"
    )
    parser.add_argument(
        "--boxes-topic", help="foxglove.ImageAnnotations or JSON detections topic (default: whole frame)"
    )
    parser.add_argument(
        "--max-skew-ms",
        type=cli.finite_float(low=0),
        default=50.0,
        help="largest box-to-frame stamp difference (ms)",
    )
    parser.add_argument(
        "--annotated-images",
        action="store_true",
        help="also write each frame as JPEG with the axes drawn (for sharing the output without the input)",
    )
    parser.add_argument(
        "--calibration-topic",
        help="foxglove.CameraCalibration or sensor_msgs/msg/CameraInfo topic: write foxglove.FrameTransforms "
        "(needs --depth-m)",
    )
    parser.add_argument(
        "--depth-m",
        type=cli.finite_float(above=0),
        help="distance (m, along the optical axis) at which the transforms put each object",
    )
    parser.add_argument("--out", required=True, help="output MCAP")
    parser.add_argument("--batch-size", type=cli.int_at_least(1), default=32, help="crops per batch")
    parser.add_argument(
        "--image-size",
        type=cli.image_size,
        help="crop size (default: the weights' image_size, else 224)",
    )
    args = parser.parse_args(argv)
    if (args.calibration_topic is None) != (args.depth_m is None):
        parser.error("--calibration-topic and --depth-m go together (the transforms need both)")
    return args


class StopSignals:
    """While active, the first SIGINT or SIGTERM is only noted (call the object: its number, or None) so the run can
    finish its batch; a second one raises KeyboardInterrupt at once. The previous handlers come back on leaving.
    Outside the main thread (where Python allows no handlers) nothing is installed."""

    def __init__(self):
        self.signum = None
        self.previous = {}

    def __call__(self):
        return self.signum

    def _handle(self, signum, frame):
        if self.signum is not None:
            raise KeyboardInterrupt
        self.signum = signum

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self.previous = {s: signal.signal(s, self._handle) for s in STOP_SIGNALS}
        return self

    def __exit__(self, *exc):
        for s, handler in self.previous.items():
            signal.signal(s, handler)
        return False


def main(argv=None) -> int:
    """The command line; returns the exit status (docs/mcap.md, "Exit status")."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parse_args(argv)
    with StopSignals() as stop:
        try:
            return _run(args, argv, stop)
        except KeyboardInterrupt:
            signum = stop() or signal.SIGINT
            print(f"stopped at once by a second {signal_name(signum)}: no output written", file=sys.stderr)
            return 128 + signum


def _run(args, argv, stop) -> int:
    try:
        check_output_path(args.out, {"--mcap": args.mcap, "--weights": args.weights})
        params, state, info = evaluation.load_weights(args.weights, args.image_size)
        weights_meta = model.read_metadata(info["source"]) if os.path.isfile(info["source"]) else {}
        check_output_path(args.out, {"--weights": info["source"]})
    except (ValueError, OSError) as err:
        print(f"error: {err}", file=sys.stderr)
        return EXIT_FAILED
    if stop() is not None:
        print(f"interrupted by {signal_name(stop())} while loading the weights: no output written", file=sys.stderr)
        return 128 + stop()
    image_size = info["image_size"]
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

    def on_skip(error):
        key = error.key
        shown[key] += 1
        if isinstance(error, ChunkSkipped):  # each one: they are few, and each loses many messages
            print(f"skipped: {error}", file=sys.stderr)
        elif shown[key] <= 3:
            more = " (further ones are counted, not shown)" if shown[key] == 3 else ""
            print(f"skipped: {error}{more}", file=sys.stderr)

    progress = Progress(0, label="mcap", unit="frames", skip_first=True)
    report = RunReport()
    try:
        report = annotate_recording(
            params,
            state,
            args.mcap,
            args.out,
            image_topics=args.image_topic,
            boxes_topic=args.boxes_topic,
            calibration_topic=args.calibration_topic,
            depth_m=args.depth_m,
            annotated_images=args.annotated_images,
            max_skew_ms=args.max_skew_ms,
            image_size=image_size,
            batch_size=args.batch_size,
            metadata=metadata,
            on_skip=on_skip,
            progress=progress,
            stop=stop,
            report=report,
        )
    except NoFrames as err:
        print(f"error: {err}", file=sys.stderr)
        return err.report.exit_code
    except (ValueError, OSError, RuntimeError, MemoryError) as err:
        kept = f" ({args.out} holds the {report.frames} frames before it)" if report.frames else ""
        print(f"error: {err}{kept}", file=sys.stderr)
        return EXIT_FAILED
    print(summary_text(report, args.out), file=sys.stderr)
    return report.exit_code


if __name__ == "__main__":
    sys.exit(main())
