"""The paper's loss ablation (its Table 5) repeated on the built-in procedural benchmark, over several seeds.

    python -m pcjax.experiments.ablation --out runs/ablation            # 6 variants x 5 seeds of the demo recipe
    python -m pcjax.experiments.ablation --out runs/ablation --quick    # 1 seed, 2 epochs: a check that it runs
    taskset -c 0 python -m pcjax.experiments.ablation --part 0/2 &      # two processes share the runs,
    taskset -c 1 python -m pcjax.experiments.ablation --part 1/2 &      # one per core

Every variant trains from the same recipe (the demo's, `pcjax.config.RECIPES["demo"]`, at its full length unless
--epochs shortens it, the lr step moved in proportion; or --recipe) on the same data for the same number of steps,
and is evaluated on the dataset's groups (procedural: base classes on held-out instances, and novel classes).
Runs go to OUT/runs/<variant>-seed<k>/ (each a normal training run folder: logs, curves.png, eval.json); an
interrupted ablation started again continues the unfinished run from its newest checkpoint and skips the finished
ones; --seeds can grow between calls. --part K/N trains only runs K, K+N, K+2N, ... of the plan, so that N processes
share one ablation folder (on 2 cores, two processes pinned to one core each train 1.3x as many 32 px ResNet-18
steps per second as one process on both); each writes the report of every run finished so far when its part ends.
Every finished run whose weights are here is then evaluated on the test set as well (--test-images N, default
TEST_IMAGES; procedural benchmark only): the base-class held-out instances and the novel classes in images
DEFAULT_IMAGES to N − 1 of the procedural set, rendered once into OUT/test-set/, about 5.5 times as many objects as
the validation set, so that a difference between variants is not lost in the sampling noise of a small evaluation
set; the result is OUT/runs/<run>/test.json (laid out as eval.json).
Writes OUT/ablation.md (the test set's table above the validation set's; in each: Acc30 / MedErr per group, mean ±
standard deviation over seeds, each variant's difference to the angle-only runs of the same seeds with its standard
error, beside the paper's Table 5), OUT/ablation.json,
OUT/ablation.png (bars with error bars), OUT/differences.png (each variant's paired difference to angle only, ± 2
standard errors, per group and evaluation set) and OUT/curves.png (every run's validation Acc30 per epoch); the table's
"last 3 epochs" column is the largest range (max − min) of validation Acc30 over a run's last three epochs among the
variant's runs: the convergence check.
"""

import dataclasses
import json
import os
import time

import numpy as np

from pcjax import config as configs

# variant name -> (TrainConfig changes, the paper's Table 5 row or None)
VARIANTS = {
    "angle only": ({"pose_nce": 0.0}, "angle loss only"),
    "angle + InfoNCE": ({"info_nce": True}, "angle + InfoNCE"),
    "angle + PoseNCE linear": ({"weighting": "linear"}, "angle + PoseNCE linear"),
    "angle + PoseNCE sqrt": ({"weighting": "sqrt"}, "angle + PoseNCE sqrt"),
    "angle + PoseNCE square": ({"weighting": "square"}, "angle + PoseNCE square"),
    "PoseNCE linear, no flip / rotation": ({"flip": False, "rot": 0.0}, None),
}
BASELINE = "angle only"
SEEDS = 5
TEST_IMAGES = 40_000  # procedural images rendered for the test set; the first DEFAULT_IMAGES are the benchmark's
TEST_FILE = "test.json"
QUICK_EPOCHS = 2


def with_epochs(base: configs.TrainConfig, epochs: int) -> configs.TrainConfig:
    """The recipe shortened (or lengthened) to `epochs`, its lr step moved in proportion (lr / 10 for the last
    quarter of the demo's epochs stays the last quarter)."""
    if not base.lr_step:
        return dataclasses.replace(base, epochs=epochs)
    step = min(max(round(base.lr_step * epochs / base.epochs), 1), epochs)
    return dataclasses.replace(base, epochs=epochs, lr_step=step)


def run_name(variant: str, seed: int) -> str:
    """Folder name of one run: "angle-poseNCE-linear-seed0"-style, filesystem-safe."""
    safe = "".join(c if c.isalnum() else "-" for c in variant.lower())
    return "-".join(part for part in safe.split("-") if part) + f"-seed{seed}"


def run_configs(base: configs.TrainConfig, out: str, seeds: int) -> list:
    """[(variant, seed, TrainConfig)] of the whole ablation, in the order they run (seed-major, so a partial
    ablation has every variant at the first seed)."""
    plan = []
    for seed in range(seeds):
        for variant, (changes, _) in VARIANTS.items():
            folder = os.path.join(out, "runs", run_name(variant, seed))
            plan.append((variant, seed, dataclasses.replace(base, seed=seed, out=folder, **changes)))
    return plan


def has_file(config: configs.TrainConfig, name: str) -> bool:
    """Whether the run's folder holds `name` (eval.json, TEST_FILE, weights.safetensors)."""
    return os.path.isfile(os.path.join(config.run_folder, name))


def is_finished(config: configs.TrainConfig) -> bool:
    """A run is finished once its final evaluation (eval.json) is written."""
    return has_file(config, "eval.json")


def run_results(config: configs.TrainConfig, file: str = "eval.json") -> dict:
    """{group: {"acc30", "mederr"}} (class means) of a finished run, groups in the order of `file` (eval.json: the
    validation set; TEST_FILE: the test set)."""
    with open(os.path.join(config.run_folder, file)) as f:
        groups = json.load(f)["groups"]
    return {g: {k: groups[g]["summary"]["mean"][k] for k in ("acc30", "mederr")} for g in groups}


def test_set_table(folder: str, images: int, say=print) -> str:
    """The table of the procedural set of `images` images (the benchmark's seed, classes and size, so its first
    procedural.DEFAULT_IMAGES images are the benchmark's own) in `folder`, rendered there first when absent."""
    from pcjax.data import procedural
    from pcjax.runlog import Progress

    path = os.path.join(folder, "annotations.csv")
    if not os.path.isfile(path):
        say(f"rendering the test set: {images} procedural images into {folder}")
        progress = Progress(images, label="rendering", every_s=10.0)
        try:
            procedural.build_dataset(
                folder, images=images, size=procedural.DEFAULT_SIZE, workers=procedural.default_workers(),
                progress=progress,
            )  # fmt: skip
        except FileExistsError:  # another part of the ablation rendered it meanwhile (whole: an atomic folder)
            pass
    return path


def test_groups(entry, table, first_image: int) -> dict:
    """The dataset's evaluation groups (entry.eval_groups: procedural base and novel) of the images of index
    `first_image` and above (im_name is the index in the built-in sets): the images no run's validation saw."""
    from pcjax.data import table as tables

    later = np.array([int(name) >= first_image for name in table["im_name"].tolist()], dtype=bool)
    return entry.eval_groups(tables.rows_take(table, np.flatnonzero(later)))


def needs_test(config: configs.TrainConfig) -> bool:
    """A finished run with its final weights here and no test result yet."""
    return is_finished(config) and has_file(config, "weights.safetensors") and not has_file(config, TEST_FILE)


def evaluate_on_test(config: configs.TrainConfig, groups: dict, root: str, order=()) -> None:
    """The run's final weights evaluated on `groups` ({name: rows} under `root`) -> TEST_FILE in its folder, laid
    out as eval.json ({"groups": {name: {"summary", "objects"}}}), written atomically."""
    from pcjax import evaluation
    from pcjax.data import table as tables
    from pcjax.files import atomic_write_json

    params, state, info = evaluation.load_weights(os.path.join(config.run_folder, "weights.safetensors"))
    evaluated = evaluation.evaluate_groups(
        params, state, groups, root, order=order, batch_size=config.eval_bs, image_size=info["image_size"]
    )
    result = {
        "groups": {
            name: {"summary": group["summary"], "objects": tables.num_rows(group["rows"])}
            for name, group in evaluated.items()
        }
    }
    atomic_write_json(os.path.join(config.run_folder, TEST_FILE), result)


def test_unfinished(plan: list, out: str, images: int, say=print) -> None:
    """Evaluate every run of `plan` that needs_test on the test set: the evaluation groups of images
    procedural.DEFAULT_IMAGES to `images` − 1 of the procedural set rendered in OUT/test-set (once)."""
    from pcjax import datasets
    from pcjax.data import procedural
    from pcjax.data import table as tables

    todo = [config for _, _, config in plan if needs_test(config)]
    if not todo:
        return
    entry, table_path, root = datasets.resolve("procedural", os.path.join(out, "test-set"))
    test_set_table(root, images, say)
    table = tables.read_table(table_path, root=root)
    groups = test_groups(entry, table, procedural.DEFAULT_IMAGES)
    order = datasets.class_order(entry, table)
    sizes = ", ".join(f"{tables.num_rows(rows)} {name}" for name, rows in groups.items())
    for config in todo:
        say(f"test set ({sizes} objects): {config.run_folder}")
        evaluate_on_test(config, groups, root, order)


def groups_of(results: dict) -> list:
    """The evaluation groups present in {variant: [per-seed results or None]}, in first-seen order."""
    return list(dict.fromkeys(g for runs in results.values() for r in runs if r is not None for g in r))


def aggregate(results: dict) -> dict:
    """{variant: [per-seed results, None for a run not finished]} -> {variant: {group: {metric: (mean, std, n)}}}
    over the finished runs (std with ddof 1; 0 for n=1); a variant with none finished has no entry."""
    table = {}
    for variant, runs in results.items():
        if all(r is None for r in runs):
            continue
        table[variant] = {}
        for group in groups_of(results):
            for metric in ("acc30", "mederr"):
                values = np.array([r[group][metric] for r in runs if r is not None and group in r], np.float64)
                if values.size:
                    std = float(values.std(ddof=1)) if values.size > 1 else 0.0
                    table[variant].setdefault(group, {})[metric] = (float(values.mean()), std, int(values.size))
    return table


def differences(results: dict, group: str, metric: str = "acc30", baseline: str = BASELINE) -> dict:
    """{variant: (mean, standard error, n)} of the per-seed difference variant − `baseline` on `group` (paired by
    seed: both runs saw the same data order and head initialisation); SE = std(ddof 1)/√n, NaN for n < 2."""
    base = results.get(baseline, [])
    out = {}
    for variant, runs in results.items():
        pairs = [
            r[group][metric] - b[group][metric]
            for r, b in zip(runs, base, strict=False)
            if r is not None and b is not None and group in r and group in b
        ]
        if variant != baseline and pairs:
            values = np.array(pairs, np.float64)
            se = float(values.std(ddof=1) / np.sqrt(values.size)) if values.size > 1 else float("nan")
            out[variant] = (float(values.mean()), se, int(values.size))
    return out


def difference_cell(mean: float, se: float, n: int) -> str:
    """A paired difference for a table: "+0.012 ± 0.004", "+0.012 (1 seed)" where one pair gives no SE, "–" where
    no seed has both runs."""
    if n == 0:
        return "–"
    return f"{mean:+.3f} ± {se:.3f}" if n > 1 else f"{mean:+.3f} ({n} seed)"


def spread_cell(mean: float, std: float, n: int, spec: str) -> str:
    """A metric over seeds for a table: "0.781 ± 0.005" (mean ± std), the value alone for one seed, "–" for none."""
    if n == 0:
        return "–"
    return f"{mean:{spec}} ± {std:{spec}}" if n > 1 else f"{mean:{spec}}"


def markdown(table: dict, paper: dict, heading: str, results: dict | None = None, ranges: dict | None = None) -> str:
    """The ablation table: Acc30 and MedErr per group (mean ± std over seeds), the Acc30 difference to the angle-only
    runs of the same seeds (± its standard error) on the last group, the largest last-3-epoch range of validation
    Acc30 among the variant's runs ({variant: range}, `ranges`; the convergence check), beside the paper's Table 5."""
    columns = paper.get("columns", [])
    groups = list(dict.fromkeys(g for v in table.values() for g in v))
    last = groups[-1] if groups else ""
    diffs = differences(results, last) if results else {}
    lines = [
        heading,
        "",
        "| variant | seeds | "
        + " | ".join(f"{g} Acc30 | {g} MedErr (°)" for g in groups)
        + f" | {last} Acc30 − angle only (± SE) | val Acc30 range, last 3 epochs | "
        + " | ".join(f"paper {c.replace('_', ' ')}" for c in columns)
        + " |",
        "|" + " --- |" * (4 + 2 * len(groups) + len(columns)),
    ]
    for variant, by_group in table.items():
        cells = []
        seeds = max((v[2] for g in by_group.values() for v in g.values()), default=0)
        for group in groups:
            for metric, spec in (("acc30", ".3f"), ("mederr", ".1f")):
                cells.append(spread_cell(*by_group.get(group, {}).get(metric, (0.0, 0.0, 0)), spec))
        cells.append(difference_cell(*diffs.get(variant, (0.0, 0.0, 0))))  # the baseline has no pairs: "–"
        spread = (ranges or {}).get(variant, float("nan"))
        cells.append("–" if np.isnan(spread) else f"{spread:.3f}")
        row = paper.get(VARIANTS[variant][1] or "", [None] * len(columns))
        cells += ["–" if v is None else f"{v:g}" for v in row]
        lines.append(f"| {variant} | {seeds} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def bar_plot(path: str, table: dict, which: str = "validation set") -> None:
    """Acc30 and MedErr per group and variant on `which` set, mean with standard-deviation error bars -> PNG."""
    from pcjax.files import save_figure_png
    from pcjax.report import pyplot

    plt = pyplot()
    names = list(table)
    x = np.arange(len(names))
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    for ax, metric, label in ((axes[0], "acc30", "Acc30 (class mean)"), (axes[1], "mederr", "MedErr (°)")):
        groups = list(dict.fromkeys(g for v in table.values() for g in v))
        for k, group in enumerate(groups):
            stats = [table[n].get(group, {}).get(metric, (np.nan, np.nan, 0)) for n in names]
            ax.bar(x + (k - 0.5) * 0.38, [s[0] for s in stats], 0.38, yerr=[s[1] for s in stats], capsize=3,
                   label=f"{group} classes")  # fmt: skip
        ax.set_xticks(x, names, rotation=30, ha="right", fontsize=8)
        ax.set_ylabel(label)
        ax.legend(fontsize=8)
    fig.suptitle(f"loss ablation on the procedural benchmark, {which} (mean ± std over seeds)")
    fig.tight_layout()
    save_figure_png(fig, path)


def seeds_label(counts: list) -> str:
    """The seeds behind a set of paired differences, from each variant's number of pairs (0: none): "4 seeds",
    "3-4 seeds" where the variants have different numbers (a partial ablation), "1 seed, no SE" where every
    difference is a single pair (drawn without error bars)."""
    present = sorted({n for n in counts if n}) or [0]
    span = f"{present[0]}" if len(present) == 1 else f"{present[0]}-{present[-1]}"
    return "1 seed, no SE" if span == "1" else f"{span} seeds"


def differences_plot(path: str, sets: dict) -> None:
    """Each variant's paired Acc30 difference to angle only per group, ± 2 standard errors, one marker per
    evaluation set ({set name: {variant: [per-seed results or None]}}, e.g. test and validation) -> PNG."""
    from pcjax.files import save_figure_png
    from pcjax.report import pyplot

    plt = pyplot()
    groups = list(dict.fromkeys(g for results in sets.values() for g in groups_of(results)))
    names = [v for v in VARIANTS if v != BASELINE]
    fig, axes = plt.subplots(1, len(groups), figsize=(6.5 * len(groups), 4.5), squeeze=False)
    for ax, group in zip(axes[0], groups, strict=True):
        for k, (label, results) in enumerate(sets.items()):
            diffs = differences(results, group)
            y = np.arange(len(names)) + (k - (len(sets) - 1) / 2) * 0.25
            stats = [diffs.get(n, (np.nan, np.nan, 0)) for n in names]
            means, errors = [m for m, _, _ in stats], [2 * np.nan_to_num(se) for _, se, _ in stats]
            seeds = seeds_label([n for _, _, n in stats])
            ax.errorbar(means, y, xerr=errors, fmt="o", capsize=3, label=f"{label} ({seeds})")
        ax.axvline(0.0, color="grey", lw=1)
        ax.set_yticks(np.arange(len(names)), names, fontsize=8)
        ax.invert_yaxis()
        ax.set_xlabel(f"{group} Acc30 − angle only (paired by seed, ± 2 SE)")
        ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure_png(fig, path)


def curves_plot(path: str, plan: list, names=VARIANTS) -> None:
    """Validation Acc30 (class mean) per epoch of every run of `plan` [(name, seed, TrainConfig)] so far, one colour
    per name of `names`: one panel for all validation classes, one per evaluation group recorded every epoch
    (val_acc30_<group>) -> PNG."""
    from pcjax.files import save_figure_png
    from pcjax.report import pyplot
    from pcjax.runlog import read_jsonl

    runs = []
    for variant, seed, config in plan:
        metrics = os.path.join(config.run_folder, "metrics.jsonl")
        epochs = [r for r in read_jsonl(metrics) if r.get("kind") == "epoch"] if os.path.isfile(metrics) else []
        runs.append((variant, seed, epochs))
    keys = sorted(
        {k for _, _, e in runs for r in e for k in r if k.startswith("val_acc30_") and k != "val_acc30_global"}
    )
    keys = ["val_acc30", *keys]  # all validation classes (every run records it), then each group
    plt = pyplot()
    fig, axes = plt.subplots(1, len(keys), figsize=(7 * len(keys), 4.5), squeeze=False)
    colours = {name: f"C{k}" for k, name in enumerate(names)}
    for ax, key in zip(axes[0], keys, strict=True):
        for variant, seed, epochs in runs:
            if epochs:
                ax.plot([r["epoch"] for r in epochs], [r.get(key, np.nan) for r in epochs], "o-",
                        color=colours[variant], alpha=0.6, label=variant if seed == 0 else None)  # fmt: skip
        ax.set_xlabel("epoch")
        group = key.removeprefix("val_acc30_") if key != "val_acc30" else "all validation"
        ax.set_ylabel(f"val Acc30 (class mean, {group} classes)")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure_png(fig, path)


def plan_part(plan: list, part: tuple) -> list:
    """Runs K, K+N, K+2N, ... of `plan` for part=(K, N): the share of one of N processes."""
    k, n = part
    if not 0 <= k < n:
        raise ValueError(f"--part K/N needs 0 <= K < N, got {k}/{n}")
    return plan[k::n]


def last_epochs_range(config: configs.TrainConfig, epochs: int = 3) -> float:
    """max − min of validation Acc30 (all validation classes) over the run's last `epochs` epochs (metrics.jsonl);
    NaN where the run has fewer."""
    from pcjax.runlog import read_jsonl

    path = os.path.join(config.run_folder, "metrics.jsonl")
    rows = [r for r in read_jsonl(path) if r.get("kind") == "epoch"] if os.path.isfile(path) else []
    values = [r["val_acc30"] for r in rows[-epochs:] if "val_acc30" in r]
    return float(np.ptp(values)) if len(values) == epochs else float("nan")


class Stopped(Exception):
    """A run of the ablation ended without finishing (a signal, a non-finite loss, bad input: its run log says
    which, in one line); `exit_code` is train.py's status for it (docs/failures.md)."""

    def __init__(self, exit_code: int, run_folder: str):
        super().__init__(
            f"stopped in {run_folder} (status {exit_code}); the same command continues from its newest checkpoint"
        )
        self.exit_code = exit_code


def train_unfinished(plan: list, say=print) -> None:
    """Train every run of `plan` [(name, seed, TrainConfig)] that has no eval.json yet, resuming an interrupted
    one from its newest checkpoint. Raises Stopped at the first run that does not finish; the later runs wait."""
    from pcjax import training
    from pcjax.runlog import RunLog, format_duration

    started = time.perf_counter()
    for k, (name, seed, config) in enumerate(plan, start=1):
        if is_finished(config):
            continue
        say(f"[{k}/{len(plan)}] {name}, seed {seed} -> {config.run_folder}")
        log = RunLog(config.run_folder, True)
        try:
            status = training.exit_status(
                lambda c=config, g=log: training.train(c, g, resume=True), log, config.run_folder
            )
        finally:
            log.close()
        if status:
            raise Stopped(status, config.run_folder)
        say(f"  {format_duration(time.perf_counter() - started)} elapsed")


def finished_results(plan: list, file: str = "eval.json") -> tuple:
    """({name: [run_results of seed 0, 1, ... (None for a run without `file`)]}, ["name, seed k" of each run
    without it]). Position k is seed k, so that differences pair runs by seed. `file`: eval.json (the validation
    set; a run is finished once it has one) or TEST_FILE (the test set)."""
    results, missing = {}, []
    for name, seed, config in plan:
        present = has_file(config, file)
        results.setdefault(name, []).append(run_results(config, file) if present else None)
        if not present:
            missing.append(f"{name}, seed {seed}")
    return results, missing


def largest_ranges(plan: list) -> dict:
    """{name: the largest last_epochs_range among its finished runs} (NaN where none has three epochs)."""
    ranges = {}
    for name, _, config in plan:
        if is_finished(config):
            ranges.setdefault(name, []).append(last_epochs_range(config))
    return {name: max((v for v in values if not np.isnan(v)), default=float("nan")) for name, values in ranges.items()}


def test_heading(plan: list, images: int) -> str:
    """The test table's heading: which images, how many objects per group (from a finished run's TEST_FILE)."""
    from pcjax.data import procedural

    counts = ""
    for _, _, config in plan:
        path = os.path.join(config.run_folder, TEST_FILE)
        if os.path.isfile(path):
            with open(path) as f:
                groups = json.load(f)["groups"]
            counts = " (" + ", ".join(f"{g['objects']} {name}" for name, g in groups.items()) + " objects)"
            break
    return (
        f"Test set: the base-class held-out instances and the novel classes in procedural images "
        f"{procedural.DEFAULT_IMAGES}-{images - 1}{counts}, images no run saw in training or validation."
    )


def run_ablation(
    base: configs.TrainConfig,
    out: str,
    seeds: int,
    say=print,
    train: bool = True,
    part: tuple = (0, 1),
    test_images: int = 0,
) -> dict:
    """Train every unfinished run of the plan (resuming an interrupted one; only this process's share of it with
    part=(K, N), plan_part), evaluate each finished run with its weights here on the test set (test_images > 0, the
    procedural benchmark: test_unfinished), then write the tables and plots of every finished run: the test set's
    (where runs have one) above the validation set's. train=False writes them from the finished runs only, naming
    the missing ones under each table (a partial ablation). Returns the aggregated table (the test set's where any
    run has one, else the validation set's)."""
    from pcjax import evaluation
    from pcjax.files import atomic_write_bytes, atomic_write_json

    plan = run_configs(base, out, seeds)
    if train:
        train_unfinished(plan_part(plan, part), say)
    testing = test_images > 0 and base.dataset == "procedural"
    if testing:
        test_unfinished(plan, out, test_images, say)
    results, missing = finished_results(plan)
    table = aggregate(results)
    paper = evaluation.read_paper_tables().get("ablation_loss", {})
    heading = (
        f"{base.dataset} benchmark, {base.arch} at {base.image_size} px, {base.epochs} epochs"
        + (f" ({base.steps} steps)" if base.steps else "")
        + f", {seeds} seed(s) per variant; paper: Pascal3D+ and Pix3D (Table 5)."
    )
    ranges = largest_ranges(plan)
    text = markdown(table, paper, "Validation set: " + heading, results, ranges)
    if missing:
        text += f"\nNot run yet ({len(missing)} of {len(plan)} runs): " + "; ".join(missing) + ".\n"
    test_results, untested = finished_results(plan, TEST_FILE) if testing else ({}, [])
    test_table = aggregate(test_results)
    if test_table:
        test_text = markdown(test_table, paper, f"{test_heading(plan, test_images)} {heading}", test_results, ranges)
        if untested:
            test_text += f"\nNo test result yet ({len(untested)} of {len(plan)} runs): " + "; ".join(untested) + ".\n"
        text = test_text + "\n" + text
    atomic_write_bytes(os.path.join(out, "ablation.md"), text.encode())
    atomic_write_json(
        os.path.join(out, "ablation.json"),
        {"table": table, "results": results, "test_table": test_table, "test_results": test_results,
         "config": base.as_dict()},
    )  # fmt: skip
    bar_plot(os.path.join(out, "ablation.png"), test_table or table, "test set" if test_table else "validation set")
    curves_plot(os.path.join(out, "curves.png"), plan)
    sets = {"test set": test_results, "validation set": results} if test_table else {"validation set": results}
    differences_plot(os.path.join(out, "differences.png"), sets)
    say(text)
    return test_table or table
