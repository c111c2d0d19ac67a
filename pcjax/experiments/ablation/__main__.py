"""The command line of pcjax.experiments.ablation (usage in its docstring): the loss ablation, run or reported."""

import argparse
import os
import sys

from pcjax import config as configs
from pcjax.cli import OneLineParser, int_at_least
from pcjax.experiments import ablation


def part_of(text: str) -> tuple:
    """argparse type of --part: "K/N" -> (K, N) with 0 <= K < N."""
    k, slash, n = text.partition("/")
    if not (slash and k.isdigit() and n.isdigit() and 0 <= int(k) < int(n)):
        raise argparse.ArgumentTypeError(f"expected K/N with 0 <= K < N, got {text!r}")
    return int(k), int(n)


def main(argv=None) -> int:
    parser = OneLineParser(prog="python -m pcjax.experiments.ablation", description=ablation.__doc__.split("\n")[0])
    parser.add_argument("--out", default=os.path.join("runs", "ablation"), help="ablation folder")
    parser.add_argument("--recipe", default="demo", choices=sorted(configs.RECIPES), help="base recipe")
    parser.add_argument(
        "--seeds", type=int_at_least(1), help=f"seeds per variant (default {ablation.SEEDS}; --quick: 1)"
    )
    parser.add_argument("--epochs", type=int_at_least(1), help="epochs of every run (default: the recipe's)")
    parser.add_argument(
        "--quick", action="store_true", help=f"1 seed, {ablation.QUICK_EPOCHS} epochs: a check that it runs"
    )
    parser.add_argument(
        "--part",
        type=part_of,
        default=(0, 1),
        help="K/N: train only runs K, K+N, ... of the plan (N processes share the folder; default 0/1: all)",
    )
    parser.add_argument(
        "--test-images",
        type=int_at_least(0),
        help=f"procedural images rendered for the test set (default {ablation.TEST_IMAGES}; --quick: 0, none): "
        "every finished run is also evaluated on the base and novel objects beyond the benchmark's own images",
    )
    parser.add_argument(
        "--report-only", action="store_true", help="train nothing: the table and plots of the finished runs so far"
    )
    args = parser.parse_args(argv)
    seeds = args.seeds or (1 if args.quick else ablation.SEEDS)
    recipe = configs.RECIPES[args.recipe]
    epochs = args.epochs or (ablation.QUICK_EPOCHS if args.quick else recipe.epochs)
    if seeds < 1 or epochs < 1:
        parser.error("--seeds and --epochs must be >= 1")
    base = ablation.with_epochs(recipe, epochs)
    try:
        test_images = args.test_images if args.test_images is not None else 0 if args.quick else ablation.TEST_IMAGES
        ablation.run_ablation(
            base, args.out, seeds, train=not args.report_only, part=args.part, test_images=test_images
        )
    except ablation.Stopped as stopped:
        print(f"ablation: {stopped}", file=sys.stderr)
        return stopped.exit_code
    except (ValueError, OSError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
