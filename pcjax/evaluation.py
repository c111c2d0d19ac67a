"""Evaluation: weights in, batched prediction on table rows, per-class metrics, baselines, the paper side by side.

Objects are cropped with their ground-truth boxes (pcjax.data.preprocess_crop). Per-class tables follow the
dataset's class order (the paper's); "mean" is over classes, "global" over all objects.
"""

import json
import math
import os
from importlib import resources

import numpy as np

from pcjax.data import table as tables

PAPER_TABLES = "paper_tables.json"  # package data: the paper's reported figures


# ------------------------------------------------------------------------------------------------- weights


def load_weights(path: str):
    """Weights file, checkpoint folder or run folder -> (params, state, info dict with "source", "arch",
    "image_size" (None when unknown))."""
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
        info = {"source": path, "image_size": _int_metadata(meta, "image_size", path)}
    else:
        raise ValueError(f"{path}: no such weights file or folder")
    if "head" not in params:
        raise ValueError(f"{info['source']}: holds no viewpoint head (an encoder only, e.g. converted MoCo weights)")
    info["arch"] = resnet.arch_of(params["encoder"])
    return params, state, info


def _int_metadata(meta: dict, key: str, path) -> int | None:
    if key not in meta:
        return None
    try:
        return int(meta[key])
    except ValueError:
        raise ValueError(f"{path}: metadata {key!r} is not an integer: {meta[key]!r}") from None


# ------------------------------------------------------------------------------------------------ predicting


def predict_table(params, state, rows, data_root, *, batch_size=64, image_size=224, workers=2, progress=None):
    """Predictions for every row of `rows` (GT-box crops) -> (pred (N, 3), gt (N, 3)) degrees.

    Runs model.predict on fixed-size batches (the last one padded) so it compiles once. Raises RuntimeError if
    the loader did not deliver every row. progress: optional callable(done, total).
    """
    import jax

    from pcjax import model
    from pcjax.data import loader

    if batch_size < 1:
        raise ValueError(f"batch size must be >= 1, got {batch_size}")
    total = tables.num_rows(rows)
    predictions, labels = np.full((total, 3), np.nan, np.float32), np.full((total, 3), np.nan, np.float32)
    params, state = jax.device_put((params, state), jax.local_devices()[0])
    done = 0
    with loader.eval_batches(rows, data_root, batch_size=batch_size, image_size=image_size, workers=workers) as it:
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
    if done != total or np.isnan(predictions).any():
        raise RuntimeError(f"predicted {done} of {total} rows: the loader stopped early")
    return predictions, labels


def evaluate(params, state, rows, data_root, *, order=(), **kwargs):
    """(summary (pcjax.metrics.summarize, classes in `order` first), predictions (N, 3) degrees, errors (N,)
    degrees) of the model on `rows`. kwargs go to predict_table."""
    from pcjax import metrics

    pred, gt = predict_table(params, state, rows, data_root, **kwargs)
    errors = np.asarray(metrics.rotation_errors(pred, gt), np.float64)
    return metrics.summarize(errors, rows["cls_name"], order=order), pred, errors


# ------------------------------------------------------------------------------------------------ baselines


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


def mean_pose_baseline(train_angles, eval_rows, order=()):
    """Summary of always predicting one pose: the rotation minimising the summed squared chordal distance to
    the training rotations (projection of their mean matrix onto SO(3)). A prior-only baseline."""
    import jax.numpy as jnp

    from pcjax import geometry, metrics

    mean = np.asarray(geometry.euler_to_matrix(jnp.asarray(train_angles, jnp.float32)), np.float64).mean(axis=0)
    u, _, vt = np.linalg.svd(mean)
    rotation = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
    gt = np.asarray(geometry.euler_to_matrix(jnp.asarray(tables.angles_of(eval_rows), jnp.float32)))
    errors = np.degrees(np.asarray(geometry.geodesic_distance(jnp.asarray(rotation, jnp.float32), jnp.asarray(gt))))
    return metrics.summarize(errors.astype(np.float64), eval_rows["cls_name"], order=order)


# ---------------------------------------------------------------------------------------------- paper figures


def read_paper_tables(path: str | None = None) -> dict:
    """The paper's reported figures: pcjax's own copy (package data), or the JSON file at `path`."""
    try:
        if path is None:
            text = resources.files("pcjax").joinpath(PAPER_TABLES).read_text(encoding="utf-8")
            path = f"pcjax/{PAPER_TABLES}"
        else:
            with open(path, encoding="utf-8") as f:
                text = f.read()
        paper = json.loads(text)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ValueError(f"{path}: unreadable paper figures ({error})") from error
    if not isinstance(paper, dict):
        raise ValueError(f"{path}: paper figures must be a JSON object, got {type(paper).__name__}")
    return paper


def paper_rows(paper: dict, paper_key: str | None) -> dict:
    """{row name: {class: {"acc30": …, "mederr": …}}, plus "mean"/"global"} for the PoseContrast rows of one
    section of the paper's figures ({} when the section is absent)."""
    section = paper.get(paper_key or "", {})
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


# ------------------------------------------------------------------------------------------------ one call


def evaluate_groups(params, state, groups: dict, data_root, *, order=(), train_angles=None, **kwargs):
    """Evaluate each named group of rows: {group: {"summary", "predictions", "errors", "mean_pose_baseline"?}}.

    Empty groups are left out. train_angles: (M, 3) degrees of the training rows, for the prior-only baseline.
    """
    results = {}
    for name, rows in groups.items():
        if tables.num_rows(rows) == 0:
            continue
        summary, pred, errors = evaluate(params, state, rows, data_root, order=order, **kwargs)
        results[name] = {"summary": summary, "predictions": pred, "errors": errors, "rows": rows}
        if train_angles is not None:
            results[name]["mean_pose_baseline"] = mean_pose_baseline(train_angles, rows, order=order)
    return results


def per_object_records(rows, pred, errors) -> list:
    """One JSON-ready dict per evaluated object: image, class, ground truth, prediction, error (degrees)."""
    return [
        {"im_path": str(p), "cls_name": str(c), "gt": g.tolist(), "pred": q.tolist(), "error_deg": float(e)}
        for p, c, g, q, e in zip(rows["im_path"], rows["cls_name"], tables.angles_of(rows), pred, errors, strict=True)
    ]
