"""The command line of pcjax.data.build (usage in its docstring): a raw download -> its annotation table, and the
build report beside it."""

import os
import sys

from pcjax import datasets
from pcjax.cli import OneLineParser, check_outputs_apart
from pcjax.data import build
from pcjax.data import table as tables
from pcjax.runlog import Progress


def main(argv=None) -> int:
    parser = OneLineParser(prog="python -m pcjax.data.build", description=build.__doc__.split("\n")[0])
    buildable = datasets.buildable()
    parser.add_argument("dataset", choices=sorted(buildable))
    parser.add_argument("raw_root", help="folder of the raw download (im_path values are relative to it)")
    parser.add_argument("--out", help="CSV to write (default RAW_ROOT/<Dataset>.csv); the report goes beside it")
    parser.add_argument(
        "--strict",
        action="store_true",
        help="drop questionable rows (all-zero viewpoints, empty boxes, angles out of range) instead of keeping them",
    )
    parser.add_argument("--check-images", action="store_true", help="also check that images exist and hold the boxes")
    args = parser.parse_args(argv)
    entry = buildable[args.dataset]
    out = args.out or os.path.join(args.raw_root, entry.table_file)
    try:
        inputs = [("(raw download)", os.path.join(args.raw_root, path)) for path in entry.builder.inputs]
        check_outputs_apart([("--out", out), ("the build report", build.report_path(out))], inputs)
        progress = Progress(0, label=args.dataset, every_s=2.0)
        table, report = datasets.builder_of(entry)(args.raw_root, strict=args.strict, progress=progress)
        tables.write_table(out, table)
        build.write_report(build.report_path(out), report)
    except ValueError as error:  # BuildError, TableError, an output that is an input
        print(f"error: {error}", file=sys.stderr)
        return 1
    except OSError as error:  # e.g. a read-only --out folder
        print(f"error: {error.filename or out}: cannot write the table ({error.strerror or error})", file=sys.stderr)
        return 1
    print(f"wrote {out}: {build.format_report(report)}; report {build.report_path(out)}")
    if args.check_images:
        problems = tables.validate_images(table, args.raw_root, out)
        for message in problems[:20]:
            print(message, file=sys.stderr)
        if problems:
            print(f"{len(problems)} image problems (first 20 shown)", file=sys.stderr)
            return 1
        print("images: all present, all boxes inside")
    return 0


if __name__ == "__main__":
    sys.exit(main())
