"""The paper's initialisation table (PoseContrast from random weights against from MoCo v2 weights) repeated on
the built-in procedural benchmark, over several seeds.

    python -m pcjax.experiments.initialization --out runs/init                # pretrain once, 2 starts x 3 seeds
    python -m pcjax.experiments.initialization --out runs/init --report-only  # the table of the finished runs

1. MoCo v2 pretraining (`pcjax.pretrain`, settings in PRETRAIN) on the benchmark's training images, labels unused:
   every training image once, whole. These are the base classes' training instances only; no image of a novel
   class or of a held-out instance enters, as the paper's MoCo (ImageNet) never saw Pascal3D+'s test set.
2. PoseContrast fine-tuning with the demo recipe (`pcjax.config.RECIPES["demo"]`), the same budget for both
   starts: from random weights, and from the pretrained encoder (`--init OUT/pretrain/weights.safetensors`).
   Seed k of both starts shares the head initialisation and the data order.

Runs go to OUT/pretrain/ and OUT/runs/<start>-seed<k>/ (normal run folders); an interrupted call continues the
unfinished run from its newest checkpoint and skips the finished ones. Writes OUT/initialization.md (Acc30 and
MedErr per group, mean ± std over seeds; the paired MoCo − random difference in novel Acc30 with its standard
error; the first epoch at which validation Acc30 reaches REACH), OUT/initialization.json and OUT/curves.png.
"""

import dataclasses
import os

import numpy as np

from pcjax import config as configs
from pcjax.experiments import ablation

STARTS = ("random", "MoCo v2")
BASELINE = "random"
SEEDS = 3
# Validation Acc30 (class mean over all validation classes, base and novel) whose first epoch is reported: the
# benchmark's target for novel classes (docs/procedural.md), fixed before any run.
REACH = 0.5
# MoCo v2 on 3,584 images of 64 px at the recipe's 32 px crops: batch 64 (lr 0.03 * 64/256), a queue of 1,024
# keys (16 batches, under a third of the images, so an image's key from the previous epoch is rarely a
# negative), key momentum 0.99 (MoCo's m = 0.999 assumes hundreds of thousands of steps; these are 2,800),
# 50 epochs: about 40 minutes on 2 cores. Everything else is MoCo v2's default.
PRETRAIN = {"split": "train", "crop": "image", "bs": 64, "queue": 1024, "m": 0.99, "epochs": 50, "seed": 0}


def pretrain_config(base: configs.TrainConfig, out: str):
    """The PretrainConfig of the pretraining run: `base`'s dataset, encoder and image size, PRETRAIN's settings."""
    from pcjax.pretrain.config import DEFAULTS

    return dataclasses.replace(
        DEFAULTS,
        dataset=base.dataset,
        data_root=base.data_root,
        arch=base.arch,
        image_size=base.image_size,
        out=os.path.join(out, "pretrain"),
        **PRETRAIN,
    )


def pretrained_weights(out: str) -> str:
    """Path of the pretraining's pcjax weights file (what the MoCo runs take as --init)."""
    from pcjax.pretrain.run import WEIGHTS

    return os.path.join(out, "pretrain", WEIGHTS)


def run_configs(base: configs.TrainConfig, out: str, seeds: int) -> list:
    """[(start, seed, TrainConfig)] of the fine-tuning runs, seed-major; they differ only in `init` and `out`."""
    plan = []
    for seed in range(seeds):
        for start in STARTS:
            init = None if start == BASELINE else pretrained_weights(out)
            folder = os.path.join(out, "runs", ablation.run_name(start, seed))
            plan.append((start, seed, dataclasses.replace(base, seed=seed, init=init, out=folder)))
    return plan


def epoch_reached(metrics: list, reach: float = REACH) -> int | None:
    """First epoch whose validation Acc30 (class mean, all validation classes) is at least `reach`, from a run's
    metrics.jsonl records; None if no epoch reached it."""
    for record in metrics:
        if record.get("kind") == "epoch" and record.get("val_acc30", -1.0) >= reach:
            return int(record["epoch"])
    return None


def run_epochs(config: configs.TrainConfig) -> list:
    """The epoch records of a run's metrics.jsonl ([] before the first epoch ends)."""
    from pcjax.runlog import read_jsonl

    path = os.path.join(config.run_folder, "metrics.jsonl")
    return [r for r in read_jsonl(path) if r.get("kind") == "epoch"] if os.path.isfile(path) else []


def reach_summary(epochs: list) -> tuple:
    """(mean epoch over the runs that reached REACH, runs that reached it, runs) from per-run epochs (None: not
    reached)."""
    reached = [e for e in epochs if e is not None]
    return (float(np.mean(reached)) if reached else float("nan"), len(reached), len(epochs))


def markdown(table: dict, results: dict, reached: dict, paper: dict, heading: str) -> str:
    """The table: Acc30 and MedErr per group (mean ± std over seeds), novel Acc30 − random (paired by seed, ± SE),
    the mean first epoch at validation Acc30 ≥ REACH; then the paper's Pascal3D+ rows."""
    groups = list(dict.fromkeys(g for v in table.values() for g in v))
    last = groups[-1] if groups else ""
    diffs = ablation.differences(results, last, baseline=BASELINE)
    lines = [
        heading,
        "",
        "| start | seeds | "
        + " | ".join(f"{g} Acc30 | {g} MedErr (°)" for g in groups)
        + f" | {last} Acc30 − random (± SE) | first epoch at val Acc30 ≥ {REACH} (runs that reached it) |",
        "|" + " --- |" * (4 + 2 * len(groups)),
    ]
    for start, by_group in table.items():
        seeds = max((v[2] for g in by_group.values() for v in g.values()), default=0)
        cells = []
        for group in groups:
            for metric, spec in (("acc30", ".3f"), ("mederr", ".1f")):
                mean, std, _ = by_group.get(group, {}).get(metric, (float("nan"), float("nan"), 0))
                cells.append(f"{mean:{spec}} ± {std:{spec}}")
        mean, se, n = diffs.get(start, (float("nan"), float("nan"), 0))
        cells.append("–" if start == BASELINE else ablation.difference_cell(mean, se, n))
        epoch, hit, runs = reach_summary(reached.get(start, []))
        cells.append(f"{epoch:.1f} ({hit} of {runs})" if hit else f"not reached (0 of {runs})")
        lines.append(f"| {start} | {seeds} | " + " | ".join(cells) + " |")
    if paper:
        lines += ["", "The paper (Pascal3D+, ResNet-50, 15 epochs of fine-tuning unless named):", ""]
        lines += ["| start | Acc30 | MedErr (°) |", "| --- | --- | --- |"]
        lines += [f"| {name} | {row['acc30']:g} | {row['mederr']:g} |" for name, row in paper.items()]
    return "\n".join(lines) + "\n"


def run_pretraining(base: configs.TrainConfig, out: str, say=print) -> None:
    """MoCo v2 pretraining to its end (resuming an interrupted run), unless its weights file exists."""
    from pcjax import training
    from pcjax.pretrain.run import pretrain
    from pcjax.runlog import RunLog

    if os.path.isfile(pretrained_weights(out)):
        return
    config = pretrain_config(base, out)
    say(f"MoCo v2 pretraining -> {config.run_folder}")
    training.prepare_run_folder(config.run_folder, resume=True, overwrite=False)
    log = RunLog(config.run_folder, True)
    try:
        pretrain(config, log, resume=True)
    finally:
        log.close()


def run_initialization(base: configs.TrainConfig, out: str, seeds: int, say=print, train: bool = True) -> dict:
    """Pretrain, then train every unfinished fine-tuning run (resuming an interrupted one), then write the table
    and the curves. train=False writes them from the finished runs only, naming the missing ones under the table.
    Returns {start: {group: {metric: (mean, std, n)}}}."""
    from pcjax import evaluation
    from pcjax.files import atomic_write_bytes, atomic_write_json

    plan = run_configs(base, out, seeds)
    if train:
        run_pretraining(base, out, say)
        ablation.train_unfinished(plan, say)
    results, missing = ablation.finished_results(plan)
    reached = {}
    for start, _, config in plan:
        if ablation.is_finished(config):
            reached.setdefault(start, []).append(epoch_reached(run_epochs(config)))
    table = ablation.aggregate(results)
    paper = evaluation.read_paper_tables().get("ablation_initialisation_pascal3d", {})
    heading = (
        f"{base.dataset} benchmark, {base.arch} at {base.image_size} px, {base.epochs} epochs of fine-tuning from "
        f"each start, {seeds} seed(s) per start; MoCo v2 pretrained for {PRETRAIN['epochs']} epochs on the training "
        "images."
    )
    text = markdown(table, results, reached, paper, heading)
    if missing:
        text += f"\nNot run yet ({len(missing)} of {len(plan)} runs): " + "; ".join(missing) + ".\n"
    atomic_write_bytes(os.path.join(out, "initialization.md"), text.encode())
    record = {"table": table, "results": results, "reached": reached, "reach": REACH, "pretrain": PRETRAIN}
    atomic_write_json(os.path.join(out, "initialization.json"), record | {"config": base.as_dict()})
    ablation.curves_plot(os.path.join(out, "curves.png"), plan, names=STARTS)
    say(text)
    return table
