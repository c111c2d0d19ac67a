"""Evaluation: weights in, batched prediction on table rows, per-class metrics, baselines, the paper side by side.

Objects are cropped with their ground-truth boxes (pcjax.data.preprocess_crop). Per-class tables follow the
dataset's class order (the paper's); "mean" is over classes, "global" over all objects.
"""

import json
import math
import os
import time
from importlib import resources

import numpy as np

from pcjax.data import table as tables

PAPER_TABLES = "paper_tables.json"  # package data: the paper's reported figures


# ------------------------------------------------------------------------------------------------- weights


def load_weights(path: str, image_size: int | None = None):
    """Weights file, checkpoint folder or run folder -> (params, state, info dict with "source", "arch",
    "image_size" (the crop side to use: `image_size` when given, else the one the weights record, else
    limits.DEFAULT_IMAGE_SIZE), "image_size_stored" (None when the weights record none)). Either container's
    parameters pass model.check_parameters (keys, shapes, float or integer, finite) and its image_size
    limits.image_size, each error naming the file."""
    from pcjax import checkpoint, limits, model

    if os.path.isdir(path):
        folder = path if os.path.isfile(os.path.join(path, checkpoint.META)) else checkpoint.latest(path)
        if folder is None:
            raise ValueError(f"{path}: no checkpoint found (expected {checkpoint.checkpoint_dir(path)}/step-…)")
        params, state, _, meta = checkpoint.load(folder)
        arrays = os.path.join(folder, checkpoint.ARRAYS)
        params, state = model.check_parameters(params, state, arrays)
        config = meta.get("config") if isinstance(meta.get("config"), dict) else {}
        size = config.get("image_size")
        where = f"{os.path.join(folder, checkpoint.META)}: config 'image_size'"
        info = {"source": folder, "image_size": None if size is None else limits.image_size(size, where)}
        info["step"] = meta.get("step")
    elif os.path.isfile(path):
        params, state = model.load(path)
        meta = model.read_metadata(path)
        info = {"source": path, "image_size": _int_metadata(meta, "image_size", path)}
    else:
        raise ValueError(f"{path}: no such weights file or folder")
    if "head" not in params:
        raise ValueError(f"{info['source']}: holds no viewpoint head (an encoder only, e.g. converted MoCo weights)")
    if "encoder" not in params:
        raise ValueError(f"{info['source']}: holds no encoder (a viewpoint head only)")
    info["arch"] = model.encoder_arch(params["encoder"])
    info["image_size_stored"] = info["image_size"]
    info["image_size"] = image_size or info["image_size"] or limits.DEFAULT_IMAGE_SIZE
    return params, state, info


def _int_metadata(meta: dict, key: str, path) -> int | None:
    """Metadata `key` of a weights file as a crop size (limits.image_size), or None when absent."""
    from pcjax import limits

    if key not in meta:
        return None
    try:
        value = int(meta[key])
    except ValueError:
        raise ValueError(f"{path}: metadata {key!r} is not an integer: {meta[key]!r}") from None
    return limits.image_size(value, f"{path}: metadata {key!r}")


# ------------------------------------------------------------------------------------------------ predicting


def predict_rows(
    params,
    state,
    rows,
    data_root,
    *,
    batch_size=64,
    image_size=224,
    workers=2,
    progress=None,
    boxes=None,
    flip_aggregation=False,
    features=False,
    skip_bad=False,
    fold_batch_norm=True,
    precision="f32",
):
    """Predictions for every row of `rows` -> dict.

    Crops of the ground-truth boxes, or of `boxes` ((N, 4) left, upper, right, lower pixels, e.g. detections),
    predicted in fixed-size batches (the last one padded: one compiled program) while the loader's threads decode
    the next ones. flip_aggregation: also the mirrored crops, `inference.aggregate_flip`. features: keep the encoder
    features. skip_bad: rows of a missing or undecodable image are left out (else loader.BadImageError).
    fold_batch_norm: run the forward with batch norm folded into the convolutions (pcjax.fold; same predictions).
    precision: "f32" or "bf16" (model.PRECISIONS): the network's dtype, after folding (model.infer).
    progress: optional callable(done, total).

    Returns {"angles": (N, 3) degrees, "confidence": (N, 3) softmax probability of each chosen bin, "mirrored":
    (N,) bool, "features": (N, D) or None, "bad": (N,) bool rows of bad images (NaN predictions), "bad_paths":
    sorted image paths that failed, "images_per_s": crops per second, compilation excluded}.
    """
    import jax

    from pcjax import fold, inference, model
    from pcjax.data import loader

    if batch_size < 1:
        raise ValueError(f"batch size must be >= 1, got {batch_size}")
    total = tables.num_rows(rows)
    if total == 0:
        raise ValueError("no rows to predict")
    if fold_batch_norm:
        params, state = fold.fold_model(params, state)
    params = model.cast_floats(params, model.PRECISIONS[precision])
    params, state = jax.device_put((params, state), jax.local_devices()[0])
    forward = inference.predict_with_features if features else inference.predict_with_confidence
    result = {
        "angles": np.full((total, 3), np.nan, np.float32),
        "confidence": np.full((total, 3), np.nan, np.float32),
        "mirrored": np.zeros(total, bool),
        "features": None,
    }
    done, bad, bad_paths = np.zeros(total, bool), np.zeros(total, bool), set()
    paths = np.array([os.path.join(data_root, p) for p in rows["im_path"]])

    def pad(images):
        short = batch_size - len(images)
        return images if short == 0 else np.concatenate([images, np.zeros((short, *images.shape[1:]), images.dtype)])

    def store(index, outputs, outputs_mirror):
        n = len(index)
        angles, confidence = (np.asarray(x)[:n] for x in outputs[:2])
        if outputs_mirror is not None:
            mirror = [np.asarray(x)[:n] for x in outputs_mirror[:2]]
            angles, confidence, result["mirrored"][index] = inference.aggregate_flip(angles, confidence, *mirror)
        result["angles"][index], result["confidence"][index] = angles, confidence
        if features:
            feats = np.asarray(outputs[2])[:n]
            if result["features"] is None:
                result["features"] = np.full((total, feats.shape[1]), np.nan, np.float32)
            result["features"][index] = feats
        done[index] = True
        if progress is not None:
            progress(int(done.sum()), total)

    warm_up = np.zeros((batch_size, image_size, image_size, 3), np.float32)
    jax.block_until_ready(forward(params, state, warm_up))  # compiled before the clock starts
    start = time.perf_counter()
    if progress is not None:
        progress(0, total)
    todo = np.arange(total)
    while len(todo):
        crop_boxes = None if boxes is None else np.asarray(boxes, np.float64)[todo]
        pending = None
        try:
            subset = tables.rows_take(rows, todo)
            with loader.eval_batches(
                subset,
                data_root,
                batch_size=batch_size,
                image_size=image_size,
                flip=flip_aggregation,
                workers=workers,
                boxes=crop_boxes,
            ) as batches:
                for batch in batches:
                    outputs = forward(params, state, pad(batch["images"]))  # dispatched: runs while we store
                    mirror = forward(params, state, pad(batch["images_flipped"])) if flip_aggregation else None
                    if pending is not None:
                        store(*pending)
                    pending = (todo[batch["index"]], outputs, mirror)
            if pending is not None:
                store(*pending)
            break
        except loader.BadImageError as error:
            if pending is not None:
                store(*pending)
            failed = (paths == error.path) & ~done
            if not skip_bad or not failed.any():
                raise
            bad |= failed
            bad_paths.add(error.path)
            todo = np.flatnonzero(~done & ~bad)
    if not np.all(done | bad):
        raise RuntimeError(f"predicted {int(done.sum())} of {total} rows: the loader stopped early")
    elapsed, predicted = time.perf_counter() - start, int(done.sum())
    result["images_per_s"] = predicted / elapsed if predicted and elapsed > 0 else math.nan
    result.update(bad=bad, bad_paths=sorted(bad_paths))
    return result


def evaluate(params, state, rows, data_root, *, order=(), thresholds=(30.0,), **kwargs):
    """(summary (pcjax.metrics.summarize, classes in `order` first), predictions (N, 3) degrees, errors (N,)
    degrees) of the model on `rows` (ground-truth boxes). kwargs go to predict_rows (not skip_bad: every row
    must be predicted)."""
    from pcjax import metrics

    predicted = predict_rows(params, state, rows, data_root, **kwargs)
    pred = predicted["angles"]
    errors = metrics.rotation_errors(pred, tables.angles_of(rows))
    return metrics.summarize(errors, rows["cls_name"], thresholds=thresholds, order=order), pred, errors


def evaluate_protocol(params, state, rows, data_root, *, order=(), thresholds=(30.0,), matches=None, **kwargs):
    """One evaluation of evaluate.py: predictions, errors and summary on `rows`, on ground-truth or detected boxes.

    matches: pcjax.detections.match_objects for `rows`, or None for ground-truth boxes. The pose is predicted on
    the matched boxes; an unmatched object gets rotation error 180° (never skipped). Rows of bad images
    (kwargs skip_bad=True) are left out of everything. kwargs go to predict_rows.

    Returns {"rows": rows evaluated, "predicted": (N,) bool (False: no detection, error 180°), "angles" (N, 3)
    degrees (NaN when unmatched), "confidence" (N, 3),
    "mirrored" (N,), "errors" (N,) degrees, "summary", "matches" (for the rows evaluated, or None), "features",
    "bad_paths", "bad_objects" (rows left out), "images_per_s"}.
    """
    from pcjax import metrics
    from pcjax.detections import UNMATCHED_ERROR_DEG

    total = tables.num_rows(rows)
    predicted_rows = np.arange(total) if matches is None else np.flatnonzero(matches["matched"])
    count = len(predicted_rows)
    angles, confidence = np.full((total, 3), np.nan, np.float32), np.full((total, 3), np.nan, np.float32)
    mirrored, bad, feats = np.zeros(total, bool), np.zeros(total, bool), None
    bad_paths, rate = [], math.nan
    if count:
        boxes = None if matches is None else matches["boxes"][predicted_rows]
        got = predict_rows(params, state, tables.rows_take(rows, predicted_rows), data_root, boxes=boxes, **kwargs)
        angles[predicted_rows], confidence[predicted_rows] = got["angles"], got["confidence"]
        mirrored[predicted_rows], bad[predicted_rows] = got["mirrored"], got["bad"]
        if got["features"] is not None:
            feats = np.full((total, got["features"].shape[1]), np.nan, np.float32)
            feats[predicted_rows] = got["features"]
        bad_paths, rate = got["bad_paths"], got["images_per_s"]
    errors = np.full(total, UNMATCHED_ERROR_DEG)
    if count:
        errors[predicted_rows] = metrics.rotation_errors(angles[predicted_rows], tables.angles_of(rows)[predicted_rows])
    keep = np.flatnonzero(~bad)
    if len(keep) == 0:
        raise ValueError(f"no object left to evaluate: all {total} are in bad images")
    kept_rows = tables.rows_take(rows, keep)
    summary = metrics.summarize(errors[keep], kept_rows["cls_name"], thresholds=thresholds, order=order)
    predicted = np.zeros(total, bool)
    predicted[predicted_rows] = True
    return {
        "rows": kept_rows,
        "predicted": predicted[keep],
        "angles": angles[keep],
        "confidence": confidence[keep],
        "mirrored": mirrored[keep],
        "errors": errors[keep],
        "summary": summary,
        "matches": None if matches is None else {k: np.asarray(v)[keep] for k, v in matches.items()},
        "features": None if feats is None else feats[keep],
        "bad_paths": bad_paths,
        "bad_objects": int(bad.sum()),
        "images_per_s": rate,
    }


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


def read_paper_tables(path: str | None = None, section: str | None = None) -> dict:
    """The paper's reported figures: pcjax's own copy (package data), or the JSON file at `path`. With `section`
    (a paper_key), that section is checked (`check_paper_section`) so that a malformed file fails here."""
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
    if section is not None and section in paper:
        check_paper_section(paper[section], f"{path}: {section}")
    return paper


def _is_number(value) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def check_paper_section(section, where: str) -> None:
    """ValueError naming `where` and the entry unless `section` is {"classes": [names], "rows": {method:
    {"acc30"/"mederr": [one number per class], "acc30_mean"/"mederr_mean"/"acc30_global": number}}}."""
    if not isinstance(section, dict):
        raise ValueError(f"{where}: expected an object with 'classes' and 'rows', got {type(section).__name__}")
    classes, rows = section.get("classes"), section.get("rows")
    if not isinstance(classes, list) or not all(isinstance(c, str) for c in classes):
        raise ValueError(f"{where}.classes: expected a list of class names, got {classes!r}"[:300])
    if not isinstance(rows, dict):
        raise ValueError(f"{where}.rows: expected an object of methods, got {type(rows).__name__}")
    for name, row in rows.items():
        if not isinstance(row, dict):
            raise ValueError(f"{where}.rows.{name}: expected an object of figures, got {type(row).__name__}")
        for metric in (m for m in ("acc30", "mederr") if m in row):
            values = row[metric]
            if not isinstance(values, list) or len(values) != len(classes) or not all(map(_is_number, values)):
                raise ValueError(f"{where}.rows.{name}.{metric}: expected {len(classes)} numbers, got {values!r}"[:300])
        for key in ("acc30_mean", "mederr_mean", "acc30_global"):
            if key in row and not _is_number(row[key]):
                raise ValueError(f"{where}.rows.{name}.{key}: expected a number, got {row[key]!r}")


def paper_classes(paper: dict, paper_key: str | None) -> tuple:
    """The classes of one section of the paper's figures, in the paper's order (() when absent)."""
    return tuple(paper.get(paper_key or "", {}).get("classes", ()))


def paper_rows(paper: dict, paper_key: str | None, prefix: str | None = "PoseContrast") -> dict:
    """{row name: {class: {"acc30": …, "mederr": …}}, plus "mean"/"global"} for the rows of one section of the
    paper's figures whose name starts with `prefix` (None: every method); {} when the section is absent."""
    section = paper.get(paper_key or "", {})
    rows = {}
    for name, row in section.get("rows", {}).items():
        if prefix is not None and not name.startswith(prefix):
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


OBJECT_COLUMNS = (
    "im_path",
    "object",
    "cls_name",
    "gt_azimuth",
    "gt_elevation",
    "gt_inplane",
    "pred_azimuth",
    "pred_elevation",
    "pred_inplane",
    "conf_azimuth",
    "conf_elevation",
    "conf_inplane",
    "error_deg",
)


def object_records(evaluated: dict) -> list:
    """One dict per evaluated object (evaluate_protocol's result): OBJECT_COLUMNS (angles in degrees, confidences
    the softmax probability of each chosen bin), plus "mirrored" (flip aggregation kept the mirror) and, on
    detections, "det_iou", "det_entry" (index in the detections file, -1: none), "det_score"."""
    rows, matches = evaluated["rows"], evaluated["matches"]
    gt = tables.angles_of(rows)
    records = []
    for k in range(tables.num_rows(rows)):
        values = (
            str(rows["im_path"][k]),
            int(rows["object"][k]),
            str(rows["cls_name"][k]),
            *gt[k],
            *evaluated["angles"][k],
            *evaluated["confidence"][k],
            evaluated["errors"][k],
        )
        record = {
            name: value if isinstance(value, str | int) else float(value)
            for name, value in zip(OBJECT_COLUMNS, values, strict=True)
        }
        record["mirrored"] = bool(evaluated["mirrored"][k])
        if matches is not None:
            record.update(
                det_iou=float(matches["iou"][k]),
                det_entry=int(matches["entry"][k]),
                det_score=float(matches["score"][k]),
            )
        records.append(record)
    return records
