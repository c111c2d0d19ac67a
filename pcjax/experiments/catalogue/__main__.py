"""The command line of pcjax.experiments.catalogue (usage in its docstring): the procedural classes' catalogue,
picture and speed."""

import sys

from pcjax.cli import OneLineParser, int_at_least
from pcjax.data import procedural
from pcjax.experiments import catalogue


def main(argv=None) -> int:
    parser = OneLineParser(prog="python -m pcjax.experiments.catalogue", description=catalogue.__doc__.split("\n")[0])
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--seed", type=int_at_least(0), default=procedural.DEFAULT_SEED, help="generator seed")
    parser.add_argument("--classes", type=int_at_least(1), default=procedural.DEFAULT_CLASSES, help="classes")
    parser.add_argument(
        "--images", type=int_at_least(1), default=procedural.DEFAULT_IMAGES, help="images rendered for the speed figure"
    )
    parser.add_argument(
        "--workers", type=int_at_least(1), default=procedural.default_workers(), help="processes (default: the CPUs)"
    )
    parser.add_argument("--size", type=int_at_least(32), default=procedural.DEFAULT_SIZE, help="image side, pixels")
    args = parser.parse_args(argv)
    try:
        timing = catalogue.write_catalogue(
            args.out, seed=args.seed, classes=args.classes, images=args.images, size=args.size, workers=args.workers
        )
    except (ValueError, OSError, RuntimeError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    print(
        f"{timing['classes']} classes in {timing['generate_s']:.1f} s ({timing['rejected']} rejected); "
        f"building a set of {timing['render_images']} images: {timing['render_images_per_s']:.0f} images/s at "
        f"{timing['render_size']} px in {timing['workers']} process(es); wrote {args.out}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
