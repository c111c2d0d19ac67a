"""The command line of pcjax.experiments.initialization (usage in its docstring): the initialisation table, run
or reported."""

import os
import sys

from pcjax import config as configs
from pcjax.cli import OneLineParser, int_at_least
from pcjax.experiments import initialization


def main(argv=None) -> int:
    parser = OneLineParser(
        prog="python -m pcjax.experiments.initialization", description=initialization.__doc__.split("\n")[0]
    )
    parser.add_argument("--out", default=os.path.join("runs", "init"), help="experiment folder")
    parser.add_argument(
        "--seeds",
        type=int_at_least(1),
        default=initialization.SEEDS,
        help=f"seeds per start (default {initialization.SEEDS})",
    )
    parser.add_argument(
        "--report-only", action="store_true", help="train nothing: the table and curves of the finished runs so far"
    )
    args = parser.parse_args(argv)
    try:
        initialization.run_initialization(configs.RECIPES["demo"], args.out, args.seeds, train=not args.report_only)
    except (ValueError, OSError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
