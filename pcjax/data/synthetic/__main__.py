"""The command line of pcjax.data.synthetic (usage in its docstring): render the hand-made or the procedural set."""

import sys

from pcjax.cli import OneLineParser, int_at_least
from pcjax.data import synthetic
from pcjax.runlog import Progress


def main(argv=None) -> int:
    parser = OneLineParser(prog="python -m pcjax.data.synthetic", description=synthetic.__doc__.split("\n\n")[0])
    parser.add_argument("out", help="output folder (created; must be absent or empty unless --overwrite)")
    parser.add_argument("--images", type=int_at_least(1), required=True, help="number of images")
    parser.add_argument("--seed", type=int_at_least(0), required=True, help="random seed (same seed, same bytes)")
    parser.add_argument("--size", type=int, default=128, help="image side in pixels (default 128)")
    parser.add_argument("--val-fraction", type=float, default=0.2, help="val share of the seen classes (default 0.2)")
    parser.add_argument(
        "--procedural",
        type=int_at_least(2),
        metavar="CLASSES",
        help="the procedural benchmark of CLASSES generated classes (base and novel; docs/procedural.md) instead of "
        "the hand-made shapes; --val-fraction does not apply",
    )
    parser.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    args = parser.parse_args(argv)
    progress = Progress(args.images, label="rendering", every_s=2.0)
    try:
        common = {"images": args.images, "seed": args.seed, "size": args.size, "overwrite": args.overwrite}
        if args.procedural:
            from pcjax.data import procedural

            workers = procedural.default_workers()
            path = procedural.build_dataset(
                args.out, classes=args.procedural, progress=progress, workers=workers, **common
            )
        else:
            path = synthetic.build_dataset(args.out, val_fraction=args.val_fraction, progress=progress, **common)
    except (ValueError, FileExistsError, OSError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
