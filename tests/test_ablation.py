"""The ablation harness: plan, resume (finished runs are skipped), mean ± std over seeds, the table and plots.

Training is replaced by a stub that writes the eval.json a real run writes, so this checks the bookkeeping; the
learning itself is checked by tests/test_learning.py.
"""

import dataclasses
import json
import os
import shutil

import numpy as np
import pytest

from pcjax import training
from pcjax.config import RECIPES
from pcjax.experiments import ablation


def fake_train(calls):
    def train(config, log, resume=False):
        calls.append((config.run_folder, resume))
        score = 0.1 * config.seed + (0.5 if config.pose_nce else 0.2)
        groups = {g: {"summary": {"mean": {"acc30": score, "mederr": 100 * (1 - score)}}} for g in ("base", "novel")}
        os.makedirs(config.run_folder, exist_ok=True)
        with open(os.path.join(config.run_folder, "eval.json"), "w") as f:
            json.dump({"groups": groups}, f)
        return 0

    return train


def test_every_variant_and_seed_runs_once_and_a_restart_skips_finished_runs(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(training, "train", fake_train(calls))
    table = ablation.run_ablation(RECIPES["demo"], str(tmp_path), seeds=2, say=lambda text: None)
    assert len(calls) == 2 * len(ablation.VARIANTS) and all(resume for _, resume in calls)
    assert len({folder for folder, _ in calls}) == len(calls)
    mean, std, n = table["angle only"]["novel"]["acc30"]
    assert (mean, n) == (pytest.approx(0.25), 2) and std == pytest.approx(np.std([0.2, 0.3], ddof=1))
    text = (tmp_path / "ablation.md").read_text()
    assert "| angle + PoseNCE linear | 2 | 0.550 ± 0.071 |" in text and "0.85 | 9.6 | 0.62 | 29.3 |" in text
    assert "| +0.300 ± 0.000 |" in text  # paired by seed: PoseNCE − angle only is 0.3 at both seeds
    assert (tmp_path / "ablation.png").stat().st_size > 0 and (tmp_path / "curves.png").stat().st_size > 0
    assert (tmp_path / "differences.png").stat().st_size > 0
    os.remove(os.path.join(calls[3][0], "eval.json"))  # an unfinished run: the restart trains only that one
    calls.clear()
    ablation.run_ablation(RECIPES["demo"], str(tmp_path), seeds=2, say=lambda text: None)
    assert len(calls) == 1


def test_variants_change_only_what_they_name():
    plan = ablation.run_configs(RECIPES["demo"], "out", seeds=1)
    changed = {
        variant: {k for k, v in c.as_dict().items() if v != RECIPES["demo"].as_dict()[k]} for variant, _, c in plan
    }
    assert changed["angle only"] == {"pose_nce", "out"}
    assert changed["angle + InfoNCE"] == {"info_nce", "out"}
    assert changed["angle + PoseNCE sqrt"] == {"weighting", "out"}
    assert changed["PoseNCE linear, no flip / rotation"] == {"flip", "rot", "out"}


def test_with_epochs_moves_the_lr_step_in_proportion():
    base = dataclasses.replace(RECIPES["demo"], epochs=16, lr_step=12)
    assert (ablation.with_epochs(base, 8).epochs, ablation.with_epochs(base, 8).lr_step) == (8, 6)
    assert ablation.with_epochs(base, 1).lr_step == 1  # never 0 (0 means no step) and never past the last epoch
    assert ablation.with_epochs(dataclasses.replace(base, lr_step=0), 4).lr_step == 0
    changed = {k for k, v in ablation.with_epochs(base, 8).as_dict().items() if v != base.as_dict()[k]}
    assert changed == {"epochs", "lr_step"}


def test_differences_are_paired_by_seed_with_their_standard_error():
    rng = np.random.default_rng(4)
    base, other = rng.uniform(0.2, 0.6, 5), rng.uniform(0.2, 0.6, 5)
    results = {
        "angle only": [{"novel": {"acc30": b}} for b in base],
        "angle + InfoNCE": [{"novel": {"acc30": o}} for o in other],
    }
    mean, se, n = ablation.differences(results, "novel")["angle + InfoNCE"]
    diff = other - base
    assert n == 5 and mean == pytest.approx(diff.mean()) and se == pytest.approx(diff.std(ddof=1) / np.sqrt(5))
    assert "angle only" not in ablation.differences(results, "novel")


def test_report_only_tabulates_the_finished_runs_and_names_the_missing_ones(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(training, "train", fake_train(calls))
    plan = ablation.run_configs(RECIPES["demo"], str(tmp_path), seeds=1)
    fake_train(calls)(plan[0][2], None)  # only "angle only", seed 0 has finished
    calls.clear()
    table = ablation.run_ablation(RECIPES["demo"], str(tmp_path), seeds=1, say=lambda text: None, train=False)
    assert not calls and list(table) == ["angle only"]
    text = (tmp_path / "ablation.md").read_text()
    assert "| angle only | 1 |" in text and "Not run yet (5 of 6 runs): angle + InfoNCE, seed 0;" in text


def test_a_difference_of_one_pair_says_so_instead_of_a_standard_error():
    assert ablation.difference_cell(0.0123, 0.0041, 3) == "+0.012 ± 0.004"
    assert ablation.difference_cell(-0.102, float("nan"), 1) == "-0.102 (1 seed)"
    assert ablation.difference_cell(float("nan"), float("nan"), 0) == "–"


def test_one_seed_shows_its_value_without_a_spread_and_no_baseline_no_difference():
    run = lambda acc30, mederr: {"base": {"acc30": acc30, "mederr": mederr}}
    results = {"angle + PoseNCE sqrt": [run(0.7331, 15.94)], "angle + InfoNCE": [run(0.5, 30.0), run(0.6, 20.0)]}
    lines = ablation.markdown(ablation.aggregate(results), {}, "heading", results).splitlines()
    assert "| angle + PoseNCE sqrt | 1 | 0.733 | 15.9 | – | – |" in lines
    assert "| angle + InfoNCE | 2 | 0.550 ± 0.071 | 25.0 ± 7.1 | – | – |" in lines


def test_differences_pair_runs_by_seed_when_some_are_not_finished():
    run = lambda score: {"novel": {"acc30": score, "mederr": 10.0}}
    # the baseline's seed 0 is not finished: only seed 1 pairs (0.7 - 0.4), never seed 0 with the baseline's seed 1
    results = {"angle only": [None, run(0.4)], "angle + InfoNCE": [run(0.9), run(0.7)], "angle + PoseNCE sqrt": [None]}
    mean, se, n = ablation.differences(results, "novel")["angle + InfoNCE"]
    assert (mean, n) == (pytest.approx(0.3), 1) and np.isnan(se)
    table = ablation.aggregate(results)
    assert "angle + PoseNCE sqrt" not in table and table["angle only"]["novel"]["acc30"] == (0.4, 0.0, 1)


def test_parts_share_the_plan_without_overlap_and_cover_it():
    plan = ablation.run_configs(RECIPES["demo"], "out", seeds=2)
    parts = [ablation.plan_part(plan, (k, 3)) for k in range(3)]
    folders = [config.run_folder for part in parts for _, _, config in part]
    assert sorted(folders) == sorted(config.run_folder for _, _, config in plan) and len(set(folders)) == len(plan)
    with pytest.raises(ValueError, match="0 <= K < N"):
        ablation.plan_part(plan, (2, 2))


def test_two_parts_train_every_run_once_and_the_last_report_has_them_all(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(training, "train", fake_train(calls))
    for k in (0, 1):
        table = ablation.run_ablation(RECIPES["demo"], str(tmp_path), seeds=1, say=lambda text: None, part=(k, 2))
    assert len(calls) == len(ablation.VARIANTS) == len({folder for folder, _ in calls})
    assert list(table) == list(ablation.VARIANTS)


def test_part_option_parses_k_of_n_and_refuses_the_rest(capsys):
    from pcjax.experiments.ablation.__main__ import main, part_of

    assert part_of("1/2") == (1, 2)
    for text in ("2/2", "1", "a/2", "-1/2"):
        with pytest.raises(SystemExit):
            main(["--part", text, "--report-only"])
        assert "--part" in capsys.readouterr().err


def test_last_epochs_range_is_the_spread_of_the_last_three_validation_figures(tmp_path):
    config = dataclasses.replace(RECIPES["demo"], out=str(tmp_path))
    os.makedirs(config.run_folder, exist_ok=True)
    rows = [{"kind": "epoch", "epoch": e, "val_acc30": v} for e, v in enumerate([0.1, 0.5, 0.62, 0.60, 0.61], 1)]
    rows.insert(2, {"kind": "step", "loss": 1.0})
    with open(os.path.join(config.run_folder, "metrics.jsonl"), "w") as f:
        f.writelines(json.dumps(r) + "\n" for r in rows)
    assert ablation.last_epochs_range(config) == pytest.approx(0.02)
    assert np.isnan(ablation.last_epochs_range(config, epochs=6))


def test_a_signal_stops_the_ablation_in_one_line_and_the_same_command_continues(tmp_path, monkeypatch, capsys):
    import signal

    from pcjax.experiments.ablation.__main__ import main

    calls = []
    finishing = fake_train(calls)

    def interrupted_second_run(config, log, resume=False):
        if len(calls) == 1:
            calls.append((config.run_folder, resume))
            raise training.Interrupted(signal.SIGTERM, "stopped after step 3 of 9")
        return finishing(config, log, resume)

    monkeypatch.setattr(training, "train", interrupted_second_run)
    assert main(["--out", str(tmp_path), "--seeds", "1"]) == 143
    err = capsys.readouterr().err
    assert len(calls) == 2 and "ablation: stopped in" in err and "continues from its newest checkpoint" in err
    assert "Traceback" not in err
    assert main(["--out", str(tmp_path), "--seeds", "1"]) == 0  # the interrupted run again, then the rest
    assert calls[2][0] == calls[1][0] and len(calls) == 1 + len(ablation.VARIANTS)


def fake_train_with_weights(calls, weights_file):
    """fake_train that also leaves final weights (a random ResNet-18) in the run folder, as a real run does."""
    finishing = fake_train(calls)

    def train(config, log, resume=False):
        finishing(config, log, resume)
        shutil.copyfile(weights_file, os.path.join(config.run_folder, "weights.safetensors"))
        return 0

    return train


def test_finished_runs_are_evaluated_once_on_the_images_beyond_the_benchmarks_own(tmp_path, monkeypatch, weights):
    """The test set: a small procedural set (10 classes) standing in for the 40,000-image one, its first 30 images
    standing in for the benchmark's own. Each run with weights gets a test.json counting only the later images'
    base and novel objects; the test table comes above the validation table; a run without weights is named."""
    from pcjax.data import procedural
    from pcjax.data import table as tables

    build = procedural.build_dataset
    monkeypatch.setattr(procedural, "build_dataset", lambda folder, **kw: build(folder, **{**kw, "classes": 10}))
    monkeypatch.setattr(procedural, "DEFAULT_IMAGES", 30)
    calls = []
    monkeypatch.setattr(training, "train", fake_train_with_weights(calls, weights[0]))
    plan = ablation.run_configs(RECIPES["demo"], str(tmp_path), seeds=1)
    fake_train(calls)(plan[1][2], None)  # angle + InfoNCE, seed 0 finished elsewhere: no weights here
    ablation.run_ablation(RECIPES["demo"], str(tmp_path), seeds=1, say=lambda text: None, test_images=80)

    table = tables.read_table(str(tmp_path / "test-set" / "annotations.csv"))
    assert tables.num_rows(table) == 80
    later = tables.rows_take(table, np.flatnonzero(table["im_name"].astype(int) >= 30))
    val = later["set"] == "val"
    expected = {
        "base": int(sum(val & ~np.array([procedural.is_novel(c) for c in later["cls_name"]]))),
        "novel": int(sum(val & np.array([procedural.is_novel(c) for c in later["cls_name"]]))),
    }
    assert expected["base"] > 0 and expected["novel"] > 0
    with open(os.path.join(plan[0][2].run_folder, ablation.TEST_FILE)) as f:
        result = json.load(f)["groups"]
    assert {name: group["objects"] for name, group in result.items()} == expected
    assert sum(c["n"] for c in result["novel"]["summary"]["classes"].values()) == expected["novel"]
    assert not os.path.exists(os.path.join(plan[1][2].run_folder, ablation.TEST_FILE))

    text = (tmp_path / "ablation.md").read_text()
    assert text.index("Test set:") < text.index("Validation set:")
    assert f"({expected['base']} base, {expected['novel']} novel objects)" in text
    assert "No test result yet (1 of 6 runs): angle + InfoNCE, seed 0." in text
    saved = json.loads((tmp_path / "ablation.json").read_text())
    assert saved["test_results"]["angle only"][0]["novel"]["acc30"] == pytest.approx(
        result["novel"]["summary"]["mean"]["acc30"]
    )

    monkeypatch.setattr(ablation, "evaluate_on_test", lambda *a, **k: pytest.fail("evaluated twice"))
    ablation.run_ablation(RECIPES["demo"], str(tmp_path), seeds=1, say=lambda text: None, test_images=80)


def test_seeds_label_names_the_range_of_seeds_behind_the_differences():
    assert ablation.seeds_label([4, 4, 4]) == "4 seeds"
    assert ablation.seeds_label([4, 0, 3, 4]) == "3-4 seeds"  # a variant without pairs does not count
    assert ablation.seeds_label([1, 1]) == "1 seed, no SE"  # one pair: no standard error to draw
    assert ablation.seeds_label([0, 0]) == "0 seeds"
