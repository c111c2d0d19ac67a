"""The initialisation experiment's harness: plan, pretraining once, resume, the table and its epochs-to-reach column.

Pretraining and training are replaced by stubs that write what real runs write, so this checks the bookkeeping;
pretraining itself is checked by tests/test_pretrain.py and tests/test_moco.py, learning by tests/test_learning.py.
"""

import json
import os

import pytest

from pcjax import training
from pcjax.config import RECIPES
from pcjax.experiments import initialization
from pcjax.experiments.initialization.__main__ import main as initialization_command
from pcjax.pretrain import run as pretrain_run


def fake_pretrain(calls):
    def pretrain(config, log, resume=False):
        calls.append(config)
        with open(os.path.join(config.run_folder, pretrain_run.WEIGHTS), "wb") as f:
            f.write(b"weights")
        return 0

    return pretrain


def fake_train(calls):
    """Seed k scores 0.4 + 0.05 k (random) or 0.6 + 0.05 k (MoCo) on both groups; validation Acc30 climbs linearly
    to that score over 6 epochs, so the random runs never reach 0.5."""

    def train(config, log, resume=False):
        calls.append((config.run_folder, config.init, resume))
        score = (0.6 if config.init else 0.4) + 0.05 * config.seed
        os.makedirs(config.run_folder, exist_ok=True)
        with open(os.path.join(config.run_folder, "metrics.jsonl"), "w") as f:
            for epoch in range(1, 7):
                f.write(json.dumps({"kind": "step", "step": epoch}) + "\n")
                f.write(json.dumps({"kind": "epoch", "epoch": epoch, "val_acc30": score * epoch / 6}) + "\n")
        groups = {g: {"summary": {"mean": {"acc30": score, "mederr": 100 * (1 - score)}}} for g in ("base", "novel")}
        with open(os.path.join(config.run_folder, "eval.json"), "w") as f:
            json.dump({"groups": groups}, f)
        return 0

    return train


def test_pretraining_runs_once_then_every_start_and_seed_and_a_restart_skips_finished_runs(tmp_path, monkeypatch):
    pretrained, trained = [], []
    monkeypatch.setattr(pretrain_run, "pretrain", fake_pretrain(pretrained))
    monkeypatch.setattr(training, "train", fake_train(trained))
    table = initialization.run_initialization(RECIPES["demo"], str(tmp_path), seeds=2, say=lambda text: None)
    assert len(pretrained) == 1 and len(trained) == 4 and all(resume for *_, resume in trained)
    weights = str(tmp_path / "pretrain" / pretrain_run.WEIGHTS)
    assert sorted(init for _, init, _ in trained if init) == [weights, weights]
    mean, std, n = table["MoCo v2"]["novel"]["acc30"]
    assert (mean, n) == (pytest.approx(0.625), 2) and std == pytest.approx(0.05 / 2**0.5)
    text = (tmp_path / "initialization.md").read_text()
    # MoCo seed 0 reaches 0.5 at epoch 5 (0.6 * 5/6), seed 1 at epoch 5 (0.65 * 5/6 = 0.54); random seed 1 (0.45)
    # never does
    assert (
        "| MoCo v2 | 2 | 0.625 ± 0.035 | 37.5 ± 3.5 | 0.625 ± 0.035 | 37.5 ± 3.5 | +0.200 ± 0.000 | 5.0 (2 of 2) |"
        in text
    )
    assert "| random | 2 | 0.425 ± 0.035 |" in text and "| – | not reached (0 of 2) |" in text
    assert "| MoCo v2 | 0.85 | 9.6 |" in text  # the paper's row
    assert (tmp_path / "curves.png").stat().st_size > 0
    record = json.loads((tmp_path / "initialization.json").read_text())
    assert record["reached"] == {"random": [None, None], "MoCo v2": [5, 5]}
    os.remove(os.path.join(trained[1][0], "eval.json"))  # an unfinished run: the restart trains only that one
    pretrained.clear(), trained.clear()
    initialization.run_initialization(RECIPES["demo"], str(tmp_path), seeds=2, say=lambda text: None)
    assert pretrained == [] and len(trained) == 1


def test_report_only_trains_nothing_and_names_the_missing_runs(tmp_path, monkeypatch):
    monkeypatch.setattr(pretrain_run, "pretrain", lambda *a, **k: pytest.fail("pretrained in --report-only"))
    monkeypatch.setattr(training, "train", lambda *a, **k: pytest.fail("trained in --report-only"))
    assert initialization_command(["--out", str(tmp_path), "--seeds", "1", "--report-only"]) == 0
    text = (tmp_path / "initialization.md").read_text()
    assert "Not run yet (2 of 2 runs): random, seed 0; MoCo v2, seed 0." in text


def test_starts_differ_only_in_init_and_pretraining_uses_the_recipes_encoder_and_training_images():
    demo = RECIPES["demo"]
    plan = initialization.run_configs(demo, "out", seeds=2)
    assert [(start, seed) for start, seed, _ in plan] == [(s, k) for k in range(2) for s in initialization.STARTS]
    for start, seed, config in plan:
        changed = {k for k, v in config.as_dict().items() if v != demo.as_dict()[k]}
        assert changed <= {"init", "out", "seed"} and config.seed == seed
        assert (config.init is None) == (start == "random")
    pre = initialization.pretrain_config(demo, "out")
    assert (pre.dataset, pre.data_root, pre.arch, pre.image_size) == (demo.dataset, demo.data_root, "resnet18", 32)
    assert pre.split == "train" and pre.queue % pre.bs == 0 and pre.run_folder == os.path.join("out", "pretrain")


def test_epoch_reached_is_the_first_epoch_at_or_above_the_threshold():
    records = [{"kind": "epoch", "epoch": e, "val_acc30": v} for e, v in enumerate((0.2, 0.5, 0.4, 0.7), start=1)]
    assert initialization.epoch_reached(records, 0.5) == 2
    assert initialization.epoch_reached(records, 0.6) == 4
    assert initialization.epoch_reached(records, 0.8) is None
    assert initialization.epoch_reached([{"kind": "step", "val_acc30": 0.9}], 0.5) is None
