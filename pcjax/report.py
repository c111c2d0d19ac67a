"""Reports people look at: per-class bar charts and training curves (PNG), written atomically."""

import numpy as np

from pcjax.files import save_figure_png
from pcjax.runlog import read_jsonl


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def bar_chart(path: str, summaries: dict, title: str, paper: dict | None = None) -> None:
    """PNG with per-class Acc30 and MedErr (degrees) bars for each summary (e.g. seen / unseen), paper bars if
    given ({row name: {class: {"acc30", "mederr"}}})."""
    plt = _pyplot()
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
    plt = _pyplot()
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
