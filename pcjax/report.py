"""Reports people look at, written atomically: the evaluation report laid out like the paper's tables (Markdown),
per-object CSV, per-class bar charts, azimuth-error histograms, error against azimuth, t-SNE of features, training
curves (PNG)."""

import csv
import io
import math

import numpy as np

from pcjax.files import atomic_write_bytes, save_figure_png
from pcjax.runlog import read_jsonl


def pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def bar_chart(path: str, summaries: dict, title: str, paper: dict | None = None) -> None:
    """PNG with per-class Acc30 and MedErr (degrees) bars for each summary (e.g. seen / unseen), paper bars if
    given ({row name: {class: {"acc30", "mederr"}}})."""
    plt = pyplot()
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


def plot_curves(metrics_path: str, png_path: str) -> None:
    """Training loss and Acc30 per step, validation Acc30 and MedErr (degrees) per epoch, from metrics.jsonl -> PNG."""
    plt = pyplot()
    records = read_jsonl(metrics_path)
    steps = [r for r in records if r.get("kind") == "step"]
    epochs = [r for r in records if r.get("kind") == "epoch"]
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    if steps:
        x = [r["step"] for r in steps]
        for ax, key in ((axes[0], "loss"), (axes[1], "acc30")):
            y = np.array([r[key] for r in steps])
            ax.plot(x, y, alpha=0.3, label=f"train {key} (batch)")
            window = max(1, len(y) // 20)
            ax.plot(x[window - 1 :], np.convolve(y, np.ones(window) / window, mode="valid"), label="moving average")
    if epochs:
        x = [r["step"] for r in epochs]
        axes[1].plot(x, [r.get("val_acc30", np.nan) for r in epochs], "o-", label="val acc30 (class mean)")
        for key in sorted({k for r in epochs for k in r if k.startswith("val_acc30_") and k != "val_acc30_global"}):
            group = key.removeprefix("val_acc30_")
            axes[1].plot(x, [r.get(key, np.nan) for r in epochs], "s--", label=f"val acc30, {group} classes")
        axes[2].plot(
            x, [r.get("val_mederr", np.nan) for r in epochs], "o-", color="C3", label="val mederr (class mean)"
        )
    for ax, title in zip(axes, ("loss", "Acc30", "MedErr (°)"), strict=True):
        ax.set_xlabel("step")
        ax.set_title(title)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure_png(fig, png_path)


# ------------------------------------------------------------------------------------------- tables and files


def write_csv(path: str, records: list, columns=None) -> None:
    """List of dicts -> CSV file (columns: those of the first record unless given), atomically."""
    buffer = io.StringIO()
    columns = list(columns or (records[0] if records else []))
    writer = csv.DictWriter(buffer, fieldnames=columns, lineterminator="\n")
    writer.writeheader()
    for record in records:
        writer.writerow({k: _csv_cell(v) for k, v in record.items()})
    atomic_write_bytes(path, buffer.getvalue().encode())


def _csv_cell(value):
    if isinstance(value, float):
        return "" if math.isnan(value) else f"{value:.6g}"
    return value


def _cell(value, spec: str) -> str:
    return "–" if value is None or (isinstance(value, float) and math.isnan(value)) else format(value, spec)


def markdown_table(header: list, rows: list) -> str:
    """Header cells and rows of cells (strings) -> a Markdown table."""
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(" --- " for _ in header) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def acc_title(key: str) -> str:
    """ "acc30" -> "Acc30 (fraction of objects with rotation error ≤ 30°)"; "mederr" -> "MedErr (degrees)"."""
    if key == "mederr":
        return "MedErr (median rotation error, degrees)"
    return f"Acc{key[3:]} (fraction of objects with rotation error ≤ {key[3:]}°)"


def comparison(key: str, columns: list, ours: dict, label: str, paper: dict) -> str:
    """One metric as the paper lays it out: a row per paper method ({name: {column: {key: value}}}, missing cells
    "–"), then this run's row ({column: {key: value}}); columns are classes, then "mean" / "global"."""
    ours_spec, paper_spec = (".1f", ".1f") if key == "mederr" else (".3f", ".2f")
    rows = [[name, *(_cell(row.get(c, {}).get(key), paper_spec) for c in columns)] for name, row in paper.items()]
    rows.append([f"**{label}**", *(_cell(ours.get(c, {}).get(key), ours_spec) for c in columns)])
    return markdown_table(["method", *columns], rows)


def evaluation_markdown(report: dict) -> str:
    """The evaluation report as Markdown.

    report: {"title", "settings": [(name, value text)], "label": this run's row name, "metrics": summary keys
    ("acc30", "mederr", "acc10", …), "columns": classes then "mean"/"global", "ours": {column: {metric: …}},
    "paper": {method: {column: {metric: …}}}, "class_groups": {name: metrics.class_mean}, "notes": [text]}.
    Acc30 and MedErr come with the paper's rows; the other thresholds are this run's only.
    """
    parts = [f"# {report['title']}", markdown_table(["setting", "value"], [list(s) for s in report["settings"]])]
    for key in report["metrics"]:
        paper = report["paper"] if key in ("acc30", "mederr") else {}
        table = comparison(key, report["columns"], report["ours"], report["label"], paper)
        parts.append(f"## {acc_title(key)}\n\n{table}")
    if report["class_groups"]:
        header = ["classes", "number of classes", *(acc_title(k).split(" (")[0] for k in report["metrics"])]
        rows = [
            [
                name,
                str(means["classes"]),
                *(_cell(means.get(k), ".1f" if k == "mederr" else ".3f") for k in report["metrics"]),
            ]
            for name, means in report["class_groups"].items()
        ]
        parts.append("## Class means\n\n" + markdown_table(header, rows))
    if report["notes"]:
        parts.append("## Notes\n\n" + "\n".join(f"- {note}" for note in report["notes"]))
    return "\n\n".join(parts) + "\n"


def report_content(summary, *, paper_classes=(), paper=None, class_groups=None, label="this run") -> dict:
    """The tables of the evaluation report from a summary (metrics.summarize) -> evaluation_markdown's "metrics",
    "columns", "ours", "paper", "class_groups", "label" and the notes they need.

    Columns: the paper's classes in its order (else the summary's), then "mean" (over the paper's classes) and
    "global" when the paper reports it or there is no paper section. class_groups: {name: classes} whose class
    means are reported (those with a class in the summary).
    """
    from pcjax import metrics

    paper = paper or {}
    classes = list(paper_classes or summary["classes"])
    ours = {name: summary["classes"][name] for name in classes if name in summary["classes"]}
    ours["mean"] = metrics.class_mean(summary, paper_classes) if paper_classes else summary["mean"]
    ours["global"] = summary["global"]
    has_global = not paper or any("global" in row for row in paper.values())
    notes = []
    missing = [name for name in paper_classes if name not in summary["classes"]]
    if missing:
        more = ", …" if len(missing) > 5 else ""
        notes.append(
            f"{len(missing)} of the paper's {len(paper_classes)} classes are not in this run "
            f"({', '.join(missing[:5])}{more}): the mean is over the others"
        )
    extra = [name for name in summary["classes"] if name not in ours]
    if paper_classes and extra:
        notes.append(
            f"mean: over the paper's classes; over all {len(summary['classes'])} classes of this run, "
            f"Acc30 {summary['mean']['acc30']:.3f} and MedErr {summary['mean']['mederr']:.1f}°"
        )
    groups = {
        name: metrics.class_mean(summary, members)
        for name, members in (class_groups or {}).items()
        if any(c in summary["classes"] for c in members)
    }
    return {
        "metrics": ["acc30", "mederr", *(key for key in summary["global"] if key not in ("n", "acc30", "mederr"))],
        "columns": [*classes, "mean", *(["global"] if has_global else [])],
        "ours": ours,
        "paper": paper,
        "class_groups": groups,
        "label": label,
        "notes": notes,
    }


# ------------------------------------------------------------------------------------------------- figures


def _grid(count: int, columns: int = 5):
    """(rows, columns) of a grid of subplots for `count` panels (at least one, left empty when count is 0)."""
    return max(1, math.ceil(count / columns)), max(1, min(count, columns))


def azimuth_histograms(path: str, azimuth_errors_deg, class_names, order, bin_deg: float = 10.0) -> None:
    """PNG: one histogram of the azimuth error (degrees, [0, 180]) per class, in `order` (the paper's
    supplementary figure), fraction of the class's objects per bin."""
    plt = pyplot()
    names = np.asarray(class_names).astype(str)
    errors = np.asarray(azimuth_errors_deg, np.float64)
    classes = [c for c in order if c in set(names.tolist())]
    rows, cols = _grid(len(classes))
    fig, axes = plt.subplots(rows, cols, figsize=(2.6 * cols, 2.0 * rows), sharex=True, squeeze=False)
    edges = np.arange(0.0, 180.0 + bin_deg, bin_deg)
    for ax, name in zip(axes.flat, classes, strict=False):
        members = errors[names == name]
        ax.hist(members, bins=edges, weights=np.full(len(members), 1.0 / len(members)), color="C0")
        ax.set_title(f"{name} ({len(members)})", fontsize=8)
        ax.tick_params(labelsize=6)
    for ax in list(axes.flat)[len(classes) :]:
        ax.axis("off")
    fig.supxlabel("azimuth error (°)", fontsize=9)
    fig.supylabel("fraction of objects", fontsize=9)
    fig.tight_layout()
    save_figure_png(fig, path)


def error_against_azimuth(path: str, gt_azimuth_deg, errors_deg, bin_deg: float = 15.0) -> None:
    """PNG: rotation error (degrees) of every object against its ground-truth azimuth, with the median per
    azimuth bin."""
    plt = pyplot()
    azimuth = np.mod(np.asarray(gt_azimuth_deg, np.float64), 360.0)
    errors = np.asarray(errors_deg, np.float64)
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.scatter(azimuth, errors, s=4, alpha=0.3, label="objects")
    edges = np.arange(0.0, 360.0 + bin_deg, bin_deg)
    which = np.digitize(azimuth, edges[1:-1])
    centres = (edges[:-1] + edges[1:]) / 2
    medians = [np.median(errors[which == k]) if np.any(which == k) else np.nan for k in range(len(centres))]
    ax.plot(centres, medians, "o-", color="C3", label=f"median per {bin_deg:g}° bin")
    ax.axhline(30.0, color="grey", lw=0.8, ls="--", label="30°")
    ax.set_xlim(0, 360)
    ax.set_ylim(0, 180)
    ax.set_xlabel("ground-truth azimuth (°)")
    ax.set_ylabel("rotation error (°)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure_png(fig, path)


EXACT_TSNE_MAX = 2000  # objects up to which t-SNE runs exactly (O(N²) memory), beyond: Barnes-Hut


def tsne_plot(path: str, features, gt_azimuth_deg, *, bin_deg: float = 15.0, seed: int = 0, title: str = "") -> None:
    """PNG: t-SNE of encoder features (N, D) coloured by ground-truth azimuth bin, as the reference's script (PCA to
    50 dimensions first, perplexity 40 or less for small sets). ValueError when the features are all equal.
    Needs scikit-learn (`pip install 'pcjax[tsne]'`)."""
    from sklearn.decomposition import PCA
    from sklearn.manifold import TSNE

    plt = pyplot()
    features = np.asarray(features, np.float64)
    count = len(features)
    if count < 3:
        raise ValueError(f"t-SNE needs at least 3 objects, got {count}")
    if not np.isfinite(features).all() or np.ptp(features, axis=0).max() == 0.0:
        raise ValueError("t-SNE: the encoder features are all equal (or not finite), there is nothing to embed")
    components = min(50, count, features.shape[1])
    reduced = PCA(n_components=components, random_state=seed).fit_transform(features)
    perplexity = min(40.0, (count - 1) / 3.0)
    method = "exact" if count <= EXACT_TSNE_MAX else "barnes_hut"
    tsne = TSNE(n_components=2, perplexity=perplexity, init="pca", method=method, random_state=seed)
    embedded = tsne.fit_transform(reduced)
    bins = np.floor(np.mod(np.asarray(gt_azimuth_deg, np.float64), 360.0) / bin_deg)
    fig, ax = plt.subplots(figsize=(8, 6))
    points = ax.scatter(embedded[:, 0], embedded[:, 1], c=bins * bin_deg, cmap="hsv", vmin=0, vmax=360, s=6, alpha=0.6)
    fig.colorbar(points, ax=ax, label=f"ground-truth azimuth ({bin_deg:g}° bins)")
    ax.set_title(title or f"t-SNE of encoder features ({count} objects)")
    ax.set_xticks([])
    ax.set_yticks([])
    fig.tight_layout()
    save_figure_png(fig, path)
