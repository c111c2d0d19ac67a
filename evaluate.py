"""Evaluate viewpoint predictions on an annotation table: per-class Acc30 / MedErr, mean and global.

    python evaluate.py --weights runs/demo/weights.safetensors --dataset synthetic --data-root data/synthetic
    python evaluate.py --weights runs/p3d --dataset pascal3d --data-root data/Pascal3D

--weights takes a weights file (`python -m convert`, or train.py's weights.safetensors), a training checkpoint
folder (runs/x/checkpoints/step-…) or a run folder (its newest checkpoint). Objects are cropped with their
ground-truth boxes. Writes OUT/eval.json (summary and per-object predictions) and OUT/eval.png (bar chart); OUT
defaults to eval-<dataset>-<split>/ beside the weights, so evaluating on another dataset keeps earlier reports.
For Pascal3D+, Pix3D and ObjectNet3D the paper's figures (shipped with pcjax, or --paper-tables) are shown beside
ours.
"""

import argparse
import os
import sys


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--weights", required=True, help="weights file, checkpoint folder or run folder")
    parser.add_argument("--dataset", required=True, help="pascal3d | objectnet3d | pix3d | synthetic | TABLE.csv")
    parser.add_argument("--data-root", help="dataset folder (image paths in the table are relative to it)")
    parser.add_argument("--split", choices=("val", "all"), default="val", help="rows to evaluate (default val)")
    parser.add_argument("--classes", nargs="+", help="evaluate only these classes")
    parser.add_argument("--image-size", type=int, help="crop size (default: the training size, else 224)")
    parser.add_argument("--bs", type=_positive_int, default=64, help="batch size")
    parser.add_argument("--workers", type=_positive_int, default=2, help="image loading threads")
    parser.add_argument(
        "--out", help="folder for eval.json and eval.png (default: eval-<dataset>-<split>/ beside the weights)"
    )
    parser.add_argument("--paper-tables", help="paper figures JSON (default: the copy shipped with pcjax)")
    args = parser.parse_args(argv)
    if args.image_size is not None and args.image_size < 32:
        parser.error(f"--image-size must be >= 32, got {args.image_size}")
    return args


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def default_out(weights: str, dataset: str, split: str) -> str:
    """eval-<dataset name or table stem>-<split>/ beside the weights (inside a run or checkpoint folder)."""
    folder = weights if os.path.isdir(weights) else os.path.dirname(os.path.abspath(weights))
    name = os.path.splitext(os.path.basename(dataset))[0].lower()
    return os.path.join(folder, f"eval-{name}-{split}")


def main(argv=None) -> int:
    args = parse_args(argv)
    from pcjax import datasets, evaluation, metrics, report
    from pcjax.data import table as tables
    from pcjax.files import atomic_write_json
    from pcjax.runlog import Progress

    try:
        entry, table_path, root = datasets.resolve(args.dataset, args.data_root)
        table = tables.read_table(table_path, root=root)
        rows = datasets.evaluation_rows(entry, table) if args.split == "val" else tables.select(table, split="all")
        if args.classes:
            rows = tables.select(rows, split="all", classes=args.classes)
        if tables.num_rows(rows) == 0:
            raise ValueError(f"{table_path}: no rows to evaluate (split {args.split}, classes {args.classes})")
        params, state, info = evaluation.load_weights(args.weights)
        reference = evaluation.paper_rows(evaluation.read_paper_tables(args.paper_tables), entry.paper_key)
        out = args.out or default_out(args.weights, args.dataset, args.split)
        os.makedirs(out, exist_ok=True)
        image_size = args.image_size or info.get("image_size") or 224
        print(
            f"weights {info['source']} ({info['arch']}), {tables.num_rows(rows)} objects of {table_path}, "
            f"{image_size} px"
        )
        summary, pred, errors = evaluation.evaluate(
            params,
            state,
            rows,
            root,
            order=datasets.class_order(entry, table),
            batch_size=args.bs,
            image_size=image_size,
            workers=args.workers,
            progress=Progress(tables.num_rows(rows), label="evaluating", every_s=5.0),
        )
        print(metrics.format_table(summary))
        if reference:
            print("\nside by side with the paper (PoseContrast, GT boxes):")
            print(evaluation.side_by_side(summary, reference))
        result = {"weights": info["source"], "table": table_path, "image_size": image_size, "summary": summary}
        result["paper"] = reference
        result["objects"] = evaluation.per_object_records(rows, pred, errors)
        atomic_write_json(os.path.join(out, "eval.json"), result)
        report.bar_chart(os.path.join(out, "eval.png"), {"ours": summary}, os.path.basename(table_path), reference)
    except (ValueError, OSError, RuntimeError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    print(f"wrote {os.path.join(out, 'eval.json')} and {os.path.join(out, 'eval.png')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
