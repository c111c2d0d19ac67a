"""Evaluate viewpoint predictions on an annotation table: per-class Acc30 / MedErr, mean and global.

    python evaluate.py --weights runs/demo/weights.safetensors --dataset synthetic --data-root data/synthetic
    python evaluate.py --weights runs/p3d --dataset pascal3d --data-root data/Pascal3D

--weights takes a weights file (`python -m convert`, or train.py's weights.safetensors), a training checkpoint
folder (runs/x/checkpoints/step-…) or a run folder (its newest checkpoint). Objects are cropped with their
ground-truth boxes. Writes OUT/eval.json (summary and per-object predictions) and OUT/eval.png (bar chart).
For Pascal3D+, Pix3D and ObjectNet3D the paper's figures (../shared/paper_tables.json, or --paper-tables) are
shown beside ours.
"""

import argparse
import json
import math
import os
import sys
import time

import numpy as np

REPO = os.path.dirname(os.path.abspath(__file__))
DEFAULT_PAPER_TABLES = os.path.join(REPO, os.pardir, "shared", "paper_tables.json")
DATASET_TABLES = {"pascal3d": "Pascal3D.csv", "objectnet3d": "ObjectNet3D.csv", "pix3d": "Pix3D.csv"}
SYNTHETIC_TABLE = "annotations.csv"
PAPER_KEYS = {"pascal3d": "pascal3d", "pix3d": "pix3d", "objectnet3d": "objectnet3d_novel"}


# ------------------------------------------------------------------------------------------------ datasets


def resolve_dataset(dataset: str, data_root: str | None):
    """--dataset NAME|TABLE and --data-root -> (kind, table path, image root).

    kind: "pascal3d" / "objectnet3d" / "pix3d" (table DATA_ROOT/<Name>.csv, as `python -m pcjax.data.build`
    writes it), "synthetic" (DATA_ROOT/annotations.csv) or "table" (any table path; images relative to
    --data-root, default the table's folder).
    """
    name = dataset.lower()
    if name in DATASET_TABLES or name == "synthetic":
        if data_root is None:
            raise ValueError(f"--dataset {dataset} needs --data-root (the dataset's folder)")
        table_name = SYNTHETIC_TABLE if name == "synthetic" else DATASET_TABLES[name]
        return name, os.path.join(data_root, table_name), data_root
    if not os.path.isfile(dataset):
        raise ValueError(
            f"--dataset {dataset!r} is neither a dataset name "
            f"({', '.join([*DATASET_TABLES, 'synthetic'])}) nor an existing table file"
        )
    return "table", dataset, data_root if data_root is not None else os.path.dirname(os.path.abspath(dataset))


def evaluation_rows(kind: str, table):
    """The rows the reference evaluates: ObjectNet3D's novel classes, else the val split (non-occluded etc.)."""
    from pcjax.data import table as tables

    if kind == "objectnet3d":
        return tables.zero_shot_eval(table)
    return tables.select(table, split="val")


# ------------------------------------------------------------------------------------------------- weights


def load_weights(path: str):
    """Weights file, checkpoint folder or run folder -> (params, state, info dict with "arch", "image_size"?)."""
    from pcjax import checkpoint, model, resnet

    if os.path.isdir(path):
        folder = path if os.path.isfile(os.path.join(path, checkpoint.META)) else checkpoint.latest(path)
        if folder is None:
            raise ValueError(f"{path}: no checkpoint found (expected {checkpoint.checkpoint_dir(path)}/step-…)")
        params, state, _, meta = checkpoint.load(folder)
        config = meta.get("config", {})
        info = {"source": folder, "image_size": config.get("image_size"), "step": meta.get("step")}
    elif os.path.isfile(path):
        params, state = model.load(path)
        meta = model.read_metadata(path)
        info = {"source": path, "image_size": int(meta["image_size"]) if "image_size" in meta else None}
    else:
        raise ValueError(f"{path}: no such weights file or folder")
    if "head" not in params:
        raise ValueError(f"{info['source']}: holds no viewpoint head (an encoder only, e.g. converted MoCo weights)")
    info["arch"] = resnet.arch_of(params["encoder"])
    return params, state, info


# ------------------------------------------------------------------------------------------------ predicting


def predict_table(params, state, table, data_root, *, batch_size=64, image_size=224, workers=2, progress=None):
    """Predictions for every row of `table` (GT-box crops) -> (pred (N, 3), gt (N, 3)) degrees.

    Runs model.predict on fixed-size batches (the last one padded) so it compiles once.
    progress: optional callable(done, total).
    """
    import jax

    from pcjax import model
    from pcjax.data import loader
    from pcjax.data import table as tables

    total = tables.num_rows(table)
    predictions, labels = np.zeros((total, 3), np.float32), np.zeros((total, 3), np.float32)
    params, state = jax.device_put((params, state), jax.local_devices()[0])
    done = 0
    with loader.eval_batches(table, data_root, batch_size=batch_size, image_size=image_size, workers=workers) as it:
        for batch in it:
            n = batch["images"].shape[0]
            images = batch["images"]
            if n < batch_size:
                images = np.concatenate([images, np.zeros((batch_size - n, *images.shape[1:]), images.dtype)])
            predictions[done : done + n] = np.asarray(model.predict(params, state, images))[:n]
            labels[done : done + n] = batch["angles"]
            done += n
            if progress is not None:
                progress(done, total)
    return predictions, labels


def evaluate(params, state, table, data_root, **kwargs):
    """Summary (pcjax.metrics.summarize) and per-row errors (degrees) of the model on `table`."""
    from pcjax import metrics

    pred, gt = predict_table(params, state, table, data_root, **kwargs)
    errors = np.asarray(metrics.rotation_errors(pred, gt), np.float64)
    return metrics.summarize(errors, table["cls_name"]), pred, errors


def uniform_chance_acc(theta_deg: float = 30.0) -> float:
    """Acc@θ of rotations drawn uniformly on SO(3): P(angle ≤ θ) = (θ − sin θ) / π (0.0075 at 30°)."""
    theta = math.radians(theta_deg)
    return (theta - math.sin(theta)) / math.pi


def uniform_chance_median_deg() -> float:
    """Median rotation error of uniformly random rotations: the θ with (θ − sin θ)/π = 1/2 (about 132.3°)."""
    low, high = 0.0, math.pi
    for _ in range(60):  # bisection; the CDF is increasing on [0, π]
        mid = 0.5 * (low + high)
        low, high = (mid, high) if (mid - math.sin(mid)) / math.pi < 0.5 else (low, mid)
    return math.degrees(0.5 * (low + high))


def mean_pose_baseline(train_angles, eval_table):
    """Summary of always predicting one pose: the rotation minimising the summed squared chordal distance to
    the training rotations (projection of their mean matrix onto SO(3)). A prior-only baseline."""
    import jax.numpy as jnp

    from pcjax import geometry, metrics
    from pcjax.data import table as tables

    mean = np.asarray(geometry.euler_to_matrix(jnp.asarray(train_angles, jnp.float32)), np.float64).mean(axis=0)
    u, _, vt = np.linalg.svd(mean)
    rotation = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
    gt = np.asarray(geometry.euler_to_matrix(jnp.asarray(tables.angles_of(eval_table), jnp.float32)))
    errors = np.degrees(np.asarray(geometry.geodesic_distance(jnp.asarray(rotation, jnp.float32), jnp.asarray(gt))))
    return metrics.summarize(errors.astype(np.float64), eval_table["cls_name"])


# ---------------------------------------------------------------------------------------------- paper figures


def read_paper_tables(path: str | None):
    """paper_tables.json as a dict, or None when absent (a message says so)."""
    path = path or DEFAULT_PAPER_TABLES
    if not os.path.isfile(path):
        print(f"(paper figures not shown: {os.path.normpath(path)} not found; pass --paper-tables)", file=sys.stderr)
        return None
    with open(path) as f:
        return json.load(f)


def paper_rows(paper: dict, kind: str) -> dict:
    """{row name: {class: {"acc30": …, "mederr": …}}, plus "mean"} for the PoseContrast rows of a dataset."""
    section = paper.get(PAPER_KEYS.get(kind, ""), {})
    rows = {}
    for name, row in section.get("rows", {}).items():
        if not name.startswith("PoseContrast"):
            continue
        per_class = {}
        for metric in ("acc30", "mederr"):
            for cls, value in zip(section["classes"], row.get(metric, []), strict=False):
                per_class.setdefault(cls, {})[metric] = value
            if f"{metric}_mean" in row:
                per_class.setdefault("mean", {})[metric] = row[f"{metric}_mean"]
        if "acc30_global" in row:
            per_class.setdefault("global", {})["acc30"] = row["acc30_global"]
        rows[name] = per_class
    return rows


def side_by_side(summary: dict, rows: dict) -> str:
    """Our Acc30 / MedErr per class next to each paper row's, as a fixed-width text table."""
    names = [*summary["classes"], "mean", "global"]
    ours = {**summary["classes"], "mean": summary["mean"], "global": summary["global"]}
    width = max(len("class"), *(len(n) for n in names))
    header = f"{'class':<{width}} {'ours acc30':>10} {'mederr':>7}"
    for name in rows:
        header += f" | {name[:28]:>28} acc30 {'mederr':>7}"
    lines = [header, "-" * len(header)]
    fmt = lambda value, spec: "-" if value is None else format(value, spec)
    for cls in names:
        line = f"{cls:<{width}} {ours[cls]['acc30']:>10.3f} {ours[cls]['mederr']:>7.1f}"
        for row in rows.values():
            paper = row.get(cls, {})
            line += f" | {'':>28} {fmt(paper.get('acc30'), '.2f'):>5} {fmt(paper.get('mederr'), '.1f'):>7}"
        lines.append(line)
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------------- outputs


def bar_chart(path: str, summaries: dict, title: str, paper: dict | None = None) -> None:
    """PNG with per-class Acc30 and MedErr bars for each summary (e.g. seen / unseen), paper bars if given."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pcjax.files import save_figure_png

    classes = [c for s in summaries.values() for c in s["classes"]] + ["mean"]
    x = np.arange(len(classes))
    series = {}
    for name, summary in summaries.items():
        series[name] = {c: summary["classes"].get(c) for c in classes[:-1]} | {"mean": summary["mean"]}
    for name, row in (paper or {}).items():
        series[name] = {c: row.get(c) for c in classes}
    width = 0.8 / max(len(series), 1)
    fig, axes = plt.subplots(2, 1, figsize=(max(6, 0.5 * len(classes) + 2), 6), sharex=True)
    for k, (name, values) in enumerate(series.items()):
        for ax, metric in zip(axes, ("acc30", "mederr"), strict=True):
            heights = [np.nan if not values.get(c) or metric not in values[c] else values[c][metric] for c in classes]
            ax.bar(x + (k - (len(series) - 1) / 2) * width, heights, width, label=name)
    axes[0].set_ylabel("Acc30")
    axes[0].set_ylim(0, 1)
    axes[1].set_ylabel("MedErr (°)")
    axes[1].set_xticks(x, classes, rotation=45, ha="right")
    axes[0].legend(fontsize=7)
    axes[0].set_title(title)
    fig.tight_layout()
    save_figure_png(fig, path)


def write_json(path: str, obj) -> None:
    from pcjax.files import atomic_write_bytes

    atomic_write_bytes(path, json.dumps(obj, indent=1).encode())


def _progress(label: str):
    start = time.perf_counter()
    last = [0.0]

    def report(done, total):
        now = time.perf_counter()
        if now - last[0] < 0.5 and done < total:
            return
        last[0] = now
        rate = done / max(now - start, 1e-9)
        end = "\n" if done == total else ""
        eta = (total - done) / max(rate, 1e-9)
        print(f"\r{label}: {done}/{total} images  {rate:6.1f} images/s  ETA {eta:5.0f} s", end=end, file=sys.stderr)

    return report


# ---------------------------------------------------------------------------------------------- command line


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--weights", required=True, help="weights file, checkpoint folder or run folder")
    parser.add_argument("--dataset", required=True, help="pascal3d | objectnet3d | pix3d | synthetic | TABLE.csv")
    parser.add_argument("--data-root", help="dataset folder (image paths in the table are relative to it)")
    parser.add_argument("--split", choices=("val", "all"), default="val", help="rows to evaluate (default val)")
    parser.add_argument("--classes", nargs="+", help="evaluate only these classes")
    parser.add_argument("--image-size", type=int, help="crop size (default: the training size, else 224)")
    parser.add_argument("--bs", type=int, default=64, help="batch size")
    parser.add_argument("--workers", type=int, default=2, help="image loading threads")
    parser.add_argument("--out", help="folder for eval.json and eval.png (default: beside the weights)")
    parser.add_argument("--paper-tables", help=f"paper figures JSON (default {os.path.normpath(DEFAULT_PAPER_TABLES)})")
    return parser.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    from pcjax import metrics
    from pcjax.data import table as tables

    try:
        kind, table_path, root = resolve_dataset(args.dataset, args.data_root)
        table = tables.read_table(table_path, root=root)
        rows = evaluation_rows(kind, table) if args.split == "val" else tables.select(table, split="all")
        if args.classes:
            rows = tables.select(rows, split="all", classes=args.classes)
        if tables.num_rows(rows) == 0:
            raise ValueError(f"{table_path}: no rows to evaluate (split {args.split}, classes {args.classes})")
        params, state, info = load_weights(args.weights)
    except (ValueError, OSError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    image_size = args.image_size or info.get("image_size") or 224
    print(
        f"weights {info['source']} ({info['arch']}), {tables.num_rows(rows)} objects of {table_path}, {image_size} px"
    )
    summary, pred, errors = evaluate(
        params,
        state,
        rows,
        root,
        batch_size=args.bs,
        image_size=image_size,
        workers=args.workers,
        progress=_progress("evaluating"),
    )
    print(metrics.format_table(summary))
    paper = read_paper_tables(args.paper_tables) if kind in PAPER_KEYS else None
    reference = paper_rows(paper, kind) if paper else {}
    if reference:
        print("\nside by side with the paper (PoseContrast, GT boxes):")
        print(side_by_side(summary, reference))
    out = args.out or (args.weights if os.path.isdir(args.weights) else os.path.dirname(os.path.abspath(args.weights)))
    os.makedirs(out, exist_ok=True)
    per_object = [
        {"im_path": str(p), "cls_name": str(c), "gt": g.tolist(), "pred": q.tolist(), "error_deg": float(e)}
        for p, c, g, q, e in zip(rows["im_path"], rows["cls_name"], tables.angles_of(rows), pred, errors, strict=True)
    ]
    result = {"weights": info["source"], "table": table_path, "image_size": image_size, "summary": summary}
    result["paper"] = reference
    write_json(os.path.join(out, "eval.json"), {**result, "objects": per_object})
    bar_chart(os.path.join(out, "eval.png"), {"ours": summary}, f"{os.path.basename(table_path)}", reference)
    print(f"wrote {os.path.join(out, 'eval.json')} and {os.path.join(out, 'eval.png')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
