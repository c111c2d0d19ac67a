"""The learning signal: a short run on a tiny synthetic set lowers the training loss and beats the prior-only
baseline (always the training set's mean pose) on the training classes. A broken loss, label rule or optimiser
turns this red.

Measured when written: 25 training objects, 60 steps of batch 8 at 32 px; loss 12.8 -> 7.2, Acc30 0.36 against
the prior's 0.08, MedErr 73° against 93°. The bars below leave room for another CPU's rounding. In bf16 (measured
2026-12-17, XLA's bf16 convolutions): loss 12.8 -> 6.9, Acc30 0.64 (MedErr 11°) against 0.32 (64°) for the f32
run of the same day; 25 objects make either figure noisy, and both clear the same bars.
"""

import dataclasses

import numpy as np
import pytest

from pcjax import config, evaluation, model, training
from pcjax.data import synthetic
from pcjax.data import table as tables
from pcjax.runlog import RunLog, read_jsonl


@pytest.mark.slow
@pytest.mark.parametrize("precision", ["f32", "bf16"])
def test_a_short_run_learns_more_than_the_prior(tmp_path, precision):
    """The same bars for a bf16 run (bf16 network, float32 parameters and optimiser): it learns as well as float32
    within this test's margins."""
    root = tmp_path / "set"
    synthetic.build_dataset(root, images=32, seed=3, size=48, val_fraction=0.0)
    run = dataclasses.replace(
        config.RECIPES["demo"],
        dataset="synthetic",
        data_root=str(root),
        out=str(tmp_path / "run"),
        bs=8,
        epochs=20,
        lr=2e-3,
        lr_feat=2e-3,
        lr_step=0,
        eval=False,
        workers=1,
        precision=precision,
    )
    log = RunLog(run.run_folder, True)
    try:
        training.train(run, log)
    finally:
        log.close()
    steps = [r for r in read_jsonl(tmp_path / "run" / "metrics.jsonl") if r.get("kind") == "step"]
    first, last = np.mean([r["loss"] for r in steps[:3]]), np.mean([r["loss"] for r in steps[-3:]])
    assert last < 0.75 * first, (first, last)

    params, state = model.load(tmp_path / "run" / "weights.safetensors")
    rows = tables.select(tables.read_table(root / "annotations.csv", root=root), split="train")
    assert set(rows["cls_name"]).isdisjoint(synthetic.UNSEEN_CLASSES) and tables.num_rows(rows) >= 20
    learned, _, _ = evaluation.evaluate(params, state, rows, str(root), batch_size=32, image_size=run.image_size)
    prior = evaluation.mean_pose_baseline(tables.angles_of(rows), rows)
    assert learned["global"]["acc30"] >= prior["global"]["acc30"] + 0.12, (learned["global"], prior["global"])
    assert learned["global"]["mederr"] < prior["global"]["mederr"], (learned["global"], prior["global"])
