"""Evaluation metrics on rotation errors in degrees: Acc@θ, median error, per-class / mean / global summaries.

Acc@θ is the fraction (not percent) of errors ≤ θ. The "mean" row is the unweighted mean of the per-class values;
"global" is computed over all instances together.
"""

import jax
import numpy as np

from pcjax.geometry import rotation_error_deg

_rotation_error_deg = jax.jit(rotation_error_deg)


def _errors_array(errors_deg):
    """Validate and return errors as a 1-D float64 numpy array."""
    errors = np.asarray(errors_deg, dtype=np.float64)
    if errors.ndim != 1:
        raise ValueError(f"metrics: errors_deg must be 1-D, got shape {errors.shape}")
    if errors.size == 0:
        raise ValueError("metrics: errors_deg is empty")
    bad = np.flatnonzero(np.isnan(errors))
    if bad.size:
        raise ValueError(f"metrics: {bad.size} NaN errors, first at index {bad[0]}")
    return errors


def rotation_errors(pred_deg, gt_deg):
    """(N, 3) x2 Euler angles in degrees -> (N,) float64 numpy geodesic errors in degrees."""
    errors = _rotation_error_deg(np.asarray(pred_deg, np.float32), np.asarray(gt_deg, np.float32))
    return np.asarray(errors, np.float64)


def acc_at(errors_deg, theta_deg=30.0):
    """(N,) degrees -> fraction of errors ≤ theta_deg (float)."""
    return float(np.mean(_errors_array(errors_deg) <= theta_deg))


def median_error(errors_deg):
    """(N,) degrees -> median error in degrees (float)."""
    return float(np.median(_errors_array(errors_deg)))


def _acc_key(theta_deg):
    """Summary key of an Acc@θ threshold: 30 -> "acc30", 22.5 -> "acc22.5"."""
    return f"acc{float(theta_deg):g}"


def _scores(errors, thresholds):
    """{"accθ": …, "mederr": …} for one group of errors."""
    scores = {_acc_key(theta): acc_at(errors, theta) for theta in thresholds}
    scores["mederr"] = median_error(errors)
    return scores


def summarize(errors_deg, class_names, thresholds=(30.0,), order=()):
    """(N,) errors in degrees and (N,) class names -> summary dict.

    {"classes": {name: {"n", "acc30", "mederr"}} (the classes of `order` first, in that order, e.g. the paper's;
    then the others sorted by name), "mean": {"acc30", "mederr"} (unweighted over
    classes), "global": {"n", "acc30", "mederr"} (over all instances)}; one "accθ" key per threshold.
    """
    errors = _errors_array(errors_deg)
    names = np.asarray(class_names).astype(str)
    if names.shape != errors.shape:
        raise ValueError(f"metrics: class_names shape {names.shape} does not match errors_deg shape {errors.shape}")
    classes = {}
    present = set(names.tolist())
    for name in [c for c in order if c in present] + sorted(present - set(order)):
        members = errors[names == name]
        classes[name] = {"n": int(members.size), **_scores(members, thresholds)}
    metric_keys = [*(_acc_key(theta) for theta in thresholds), "mederr"]
    mean = {key: float(np.mean([row[key] for row in classes.values()])) for key in metric_keys}
    overall = {"n": int(errors.size), **_scores(errors, thresholds)}
    return {"classes": classes, "mean": mean, "global": overall}


def class_mean(summary, classes) -> dict:
    """Unweighted mean of each metric over the classes of `classes` present in summary["classes"]:
    {"classes": how many were present, "accθ": …, "mederr": …}; ValueError when none is."""
    rows = [summary["classes"][name] for name in classes if name in summary["classes"]]
    if not rows:
        raise ValueError(f"metrics: none of the classes {list(classes)[:5]} is in the summary")
    keys = [key for key in rows[0] if key != "n"]
    return {"classes": len(rows), **{key: float(np.mean([row[key] for row in rows])) for key in keys}}


def azimuth_errors(pred_deg, gt_deg):
    """(N, 3) x2 Euler angles in degrees -> (N,) float64 circular azimuth difference in degrees, in [0, 180]."""
    difference = np.mod(np.asarray(pred_deg, np.float64)[:, 0] - np.asarray(gt_deg, np.float64)[:, 0], 360.0)
    return np.minimum(difference, 360.0 - difference)


def format_table(summary):
    """Summary dict from summarize -> fixed-width text table: one row per class, then mean and global."""
    metric_keys = [key for key in summary["global"] if key != "n"]
    rows = [(name, str(row["n"]), row) for name, row in summary["classes"].items()]
    rows += [("mean", "", summary["mean"]), ("global", str(summary["global"]["n"]), summary["global"])]
    name_width = max(len("class"), *(len(name) for name, _, _ in rows))
    header = f"{'class':<{name_width}} {'n':>7}" + "".join(f" {key:>8}" for key in metric_keys)
    lines = [header, "-" * len(header)]
    for name, count, row in rows:
        cells = "".join(f" {row[key]:>8.3f}" if key != "mederr" else f" {row[key]:>8.2f}" for key in metric_keys)
        lines.append(f"{name:<{name_width}} {count:>7}{cells}")
    return "\n".join(lines)
