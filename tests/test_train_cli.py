"""train.py end to end on a tiny synthetic set: kill -9 and --resume, NaN stop, the demo path, evaluate.py.

Runs use ResNet-18 at 32 px, batch 4 (2 per simulated device), as subprocesses sharing a persistent compilation
cache: they all run the same step program, compiled once.
"""

import json
import os
import runpy
import signal
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from pcjax import checkpoint, datasets, evaluation, model, training
from pcjax.data import synthetic
from pcjax.runlog import RunLog
from tests.support.cli_runs import REPO, launch, records, subprocess_env

train = runpy.run_path(str(REPO / "train.py"), run_name="train_cli")  # the command line's functions, not run
evaluate = runpy.run_path(str(REPO / "evaluate.py"), run_name="evaluate_cli")

TOTAL_STEPS = 9
# The demo's settings (ResNet-18, lr 1e-3) on the hand-made synthetic set, shrunk to 32 px, batch 4 and 9 steps over
# 2 epochs of about 6 steps, lr / 10 from epoch 2: the run crosses an epoch boundary (validation, checkpoint) and the
# decay.
TINY = ["--demo", "--dataset", "synthetic", "--image-size", "32", "--bs", "4", "--epochs", "2", "--lr-step", "2"]
TINY += ["--steps", str(TOTAL_STEPS)]
TINY += ["--save-every", "3", "--workers", "1"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic") / "set"
    synthetic.build_dataset(root, images=40, seed=1, size=48)
    return str(root)


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    return subprocess_env(tmp_path_factory)


@pytest.fixture(scope="module")
def reference_run(dataset, env, tmp_path_factory):
    """The uninterrupted tiny demo run (subprocess): its folder and its console output."""
    out = tmp_path_factory.mktemp("reference") / "run"
    log = out.parent / "console.log"
    process = launch(["--data-root", dataset, *TINY, "--out", str(out)], env, log)
    assert process.wait(timeout=600) == 0, log.read_text()
    return out, log.read_text()


def step_records(out):
    return records(out, "step")


def kill_after_step(process, out, step, timeout_s=600, sig=signal.SIGKILL):
    """Poll `out`/metrics.jsonl until `step` is recorded, then send `sig` (default SIGKILL: a run dying mid-epoch)."""
    deadline = time.monotonic() + timeout_s
    while process.poll() is None and time.monotonic() < deadline:
        if any(r["step"] >= step for r in step_records(out)):
            os.kill(process.pid, sig)
            break
        time.sleep(0.02)
    return process.wait(timeout=600)


def load_latest(out):
    path = checkpoint.latest(out)
    assert path is not None, f"no checkpoint under {out}"
    return checkpoint.load(path)


@pytest.mark.slow
def test_killed_run_resumes_to_the_same_parameters(dataset, env, reference_run, tmp_path):
    reference_out, _ = reference_run
    per_epoch = checkpoint.read_meta(checkpoint.latest(reference_out))["steps_per_epoch"]
    assert 4 < per_epoch < TOTAL_STEPS
    args = ["--data-root", dataset, *TINY, "--no-eval", "--out", str(tmp_path / "run")]
    victim = launch(args, env, tmp_path / "killed.log")
    assert kill_after_step(victim, tmp_path / "run", 4) == -signal.SIGKILL, (tmp_path / "killed.log").read_text()
    last = max(r["step"] for r in step_records(tmp_path / "run"))
    assert 4 <= last < per_epoch, f"killed after step {last}: not mid-epoch"
    assert checkpoint.read_meta(checkpoint.latest(tmp_path / "run"))["step"] == 3

    resumed = launch([*args, "--resume"], env, tmp_path / "resumed.log")
    assert resumed.wait(timeout=600) == 0, (tmp_path / "resumed.log").read_text()
    assert "resumed" in (tmp_path / "resumed.log").read_text()

    want_meta, got_meta = (checkpoint.read_meta(checkpoint.latest(o)) for o in (reference_out, tmp_path / "run"))
    assert got_meta["step"] == want_meta["step"] == TOTAL_STEPS
    assert (got_meta["epoch"], got_meta["step_in_epoch"]) == (1, TOTAL_STEPS - per_epoch)
    assert_same_final_checkpoint(tmp_path / "run", reference_out)
    # the resumed log holds each step once (the killed run's steps past its checkpoint were dropped)
    steps = step_records(tmp_path / "run")
    assert [r["step"] for r in steps] == list(range(1, TOTAL_STEPS + 1))
    assert [r["loss"] for r in steps] == [r["loss"] for r in step_records(reference_out)]
    assert len(os.listdir(checkpoint.checkpoint_dir(tmp_path / "run"))) == 2  # the newest two


@pytest.mark.slow
def test_nan_loss_stops_with_a_clear_message_and_keeps_the_last_good_checkpoint(dataset, env, reference_run, tmp_path):
    out = tmp_path / "nan"
    # Adam moves every weight by about lr: with lr 1e30 the first update blows the network up. The rates live in
    # the optimiser state, so this run reuses the reference run's compiled step.
    args = ["--data-root", dataset, *TINY, "--no-eval", "--out", str(out), "--lr", "1e30", "--lr-feat", "1e30"]
    process = launch([*args, "--save-every", "1"], env, tmp_path / "nan.log")
    assert process.wait(timeout=600) == 3
    err = (tmp_path / "nan.log").read_text()
    assert "non-finite loss" in err and "the step was discarded" in err
    assert f"Last good checkpoint: {checkpoint.latest(out)}" in err
    params, state, _, meta = load_latest(out)
    assert f"at step {meta['step'] + 1} " in err
    assert all(np.isfinite(v).all() for v in model.flatten({"p": params, "s": state}).values())
    logged = records(out)
    assert logged[-1]["kind"] == "error" and max(r.get("step", 0) for r in logged) == meta["step"]


@pytest.mark.slow
def test_demo_path_reports_seen_and_unseen_classes_and_evaluate_reads_its_weights(dataset, reference_run, tmp_path):
    out, console = reference_run
    for expected in ("seen classes", "unseen classes", "prior-only baseline", "chance: uniformly random rotations"):
        assert expected in console
    assert "epoch 1: train loss" in console and "val acc30" in console  # validation after the first epoch
    for name in ("train.log", "metrics.jsonl", "curves.png", "eval.png", "eval.json", "weights.safetensors"):
        assert (out / name).stat().st_size > 0, name
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    epochs = [r for r in records if r["kind"] == "epoch"]
    assert len(epochs) == 1 and {"train_loss", "train_acc30", "val_acc30", "val_mederr"} <= set(epochs[0])
    (start,) = [r for r in records if r["kind"] == "start"]  # the parts of the start, seconds since the fork
    assert 0 < start["setup_done_s"] <= start["first_step_dispatched_s"] < 600
    assert f"first step dispatched {start['first_step_dispatched_s']} s after the process started" in console
    report = json.loads((out / "eval.json").read_text())
    assert set(report["groups"]) == {"seen", "unseen"}
    assert set(report["groups"]["unseen"]["summary"]["classes"]) <= set(synthetic.UNSEEN_CLASSES)
    assert report["chance_acc30_uniform"] == pytest.approx(0.0075, abs=5e-5)

    eval_out = tmp_path / "eval"
    args = ["--weights", str(out / "weights.safetensors"), "--dataset", "synthetic", "--data-root", dataset]
    assert evaluate["main"]([*args, "--out", str(eval_out), "--workers", "1"]) == 0
    evaluated = json.loads((eval_out / "eval.json").read_text())
    assert evaluated["image_size"] == 32  # read from the weights file's metadata
    # evaluate.py on the validation rows gives train.py's final figures
    groups = report["groups"]
    final = {**groups["seen"]["summary"]["classes"], **groups["unseen"]["summary"]["classes"]}
    assert evaluated["summary"]["classes"].keys() == final.keys()
    for name, row in evaluated["summary"]["classes"].items():
        assert row["acc30"] == pytest.approx(final[name]["acc30"])
        assert row["mederr"] == pytest.approx(final[name]["mederr"], abs=1e-3)
    assert (eval_out / "eval.png").stat().st_size > 0


def assert_same_final_checkpoint(out, reference_out):
    """The newest checkpoints of the two runs hold the same params, batch-norm state and Adam moments, bit for bit."""
    from safetensors.numpy import load_file

    want = load_file(os.path.join(checkpoint.latest(reference_out), checkpoint.ARRAYS))
    got = load_file(os.path.join(checkpoint.latest(out), checkpoint.ARRAYS))
    assert got.keys() == want.keys() and any(k.startswith("opt") for k in want)
    for key in want:
        np.testing.assert_array_equal(got[key], want[key], err_msg=key)


@pytest.mark.slow
def test_sigterm_checkpoints_the_current_step_exits_143_and_resume_finishes_bit_identically(
    dataset, env, reference_run, tmp_path
):
    out = tmp_path / "run"
    args = ["--data-root", dataset, *TINY, "--no-eval", "--out", str(out)]
    victim = launch(args, env, tmp_path / "term.log")
    assert kill_after_step(victim, out, 4, sig=signal.SIGTERM) == 143, (tmp_path / "term.log").read_text()
    console = (tmp_path / "term.log").read_text()
    stopped = checkpoint.read_meta(checkpoint.latest(out))["step"]
    assert max(r["step"] for r in step_records(out)) == stopped >= 4  # the steps done are all checkpointed
    assert f"error: SIGTERM: stopped after step {stopped} of {TOTAL_STEPS}; newest checkpoint " in console
    assert console.strip().endswith("; continue with --resume") and "Traceback" not in console

    resumed = launch([*args, "--resume"], env, tmp_path / "resumed.log")
    assert resumed.wait(timeout=600) == 0, (tmp_path / "resumed.log").read_text()
    assert [r["step"] for r in step_records(out)] == list(range(1, TOTAL_STEPS + 1))
    assert_same_final_checkpoint(out, reference_run[0])


def _spoil(dataset, tmp_path, *, undecodable=(), outside=()):
    """A copy of `dataset` (its table and images) with the images of the training rows `undecodable` (indices among
    the train rows) replaced by a PNG whose header reads but whose data does not decode, and the boxes of the
    training rows `outside` widened past the image."""
    import shutil
    import struct
    import zlib

    from pcjax.data import table as tables

    root = tmp_path / "spoiled"
    shutil.copytree(dataset, root)
    table = tables.read_table(root / "annotations.csv")
    train_rows = np.flatnonzero(table["set"] == "train")
    header = struct.pack(">IIBBBBB", 48, 48, 8, 2, 0, 0, 0)
    chunk = struct.pack(">I", len(header)) + b"IHDR" + header + struct.pack(">I", zlib.crc32(b"IHDR" + header))
    for k in undecodable:
        (root / table["im_path"][train_rows[k]]).write_bytes(b"\x89PNG\r\n\x1a\n" + chunk + b"not image data" * 9)
    for k in outside:
        table["right"][train_rows[k]] = 60.0
    tables.write_table(root / "annotations.csv", table)
    return str(root), [str(root / table["im_path"][train_rows[k]]) for k in undecodable]


@pytest.mark.slow
def test_an_undecodable_training_image_is_a_one_line_error_and_exit_1(dataset, env, reference_run, tmp_path):
    root, (bad,) = _spoil(dataset, tmp_path, undecodable=[0])
    process = launch(["--data-root", root, *TINY, "--no-eval", "--out", str(tmp_path / "run")], env, tmp_path / "log")
    assert process.wait(timeout=600) == 1, (tmp_path / "log").read_text()  # not 139: no crash at exit
    console = (tmp_path / "log").read_text()
    assert console.strip().endswith(f"error: cannot decode image: {bad}") and "Traceback" not in console
    assert not list(tmp_path.glob("core*")) and not list(REPO.glob("core*"))


@pytest.mark.slow
def test_skip_bad_trains_around_bad_rows_and_counts_them(dataset, env, reference_run, tmp_path):
    root, (bad,) = _spoil(dataset, tmp_path, undecodable=[0], outside=[1])
    out = tmp_path / "run"
    args = ["--data-root", root, *TINY, "--epochs", "1", "--no-eval", "--skip-bad", "--out", str(out)]
    process = launch(args, env, tmp_path / "log")
    assert process.wait(timeout=600) == 0, (tmp_path / "log").read_text()
    console = (tmp_path / "log").read_text()
    assert "--skip-bad: left out 1 training rows (box outside image 1)" in console
    assert f"--skip-bad: 1 training images failed to decode, their samples replaced: {bad}" in console
    assert records(out, "epoch")[-1]["replaced_samples"] >= 1


def test_a_learning_rate_infinite_in_float32_is_refused_before_the_run(dataset, env, tmp_path):
    # lr 1e39 is a finite Python float but infinite in the float32 optimiser state: it used to make the weights
    # infinite in the first update (exit 3). Every float option must now be finite in float32 (pcjax.limits), so it
    # is a bad command line; no float32-finite rate overflows the weights in one Adam step (|update| <= lr), and the
    # check of the parameters after an update is tested with a fake step in test_reliability.py.
    out = tmp_path / "run"
    args = ["--data-root", dataset, *TINY, "--no-eval", "--out", str(out), "--lr", "1e39", "--lr-feat", "1e39"]
    process = launch([*args, "--steps", "1"], env, tmp_path / "log")
    assert process.wait(timeout=600) == 2, (tmp_path / "log").read_text()
    assert (tmp_path / "log").read_text().startswith("error: --lr must be a finite number, got 1e+39")
    assert not out.exists()


@pytest.fixture
def tiny_disk(tmp_path):
    """A 2 MB tmpfs (needs root and mount; else the test is skipped), unmounted afterwards."""
    import subprocess

    mount = tmp_path / "disk"
    mount.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(mount)], capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here")
    yield mount
    subprocess.run(["umount", str(mount)], check=True)


@pytest.mark.slow
def test_a_full_disk_names_the_checkpoint_and_its_size_and_keeps_the_logs_whole(dataset, env, reference_run, tiny_disk):
    out = tiny_disk / "run"
    process = launch(["--data-root", dataset, *TINY, "--no-eval", "--out", str(out)], env, tiny_disk.parent / "log")
    assert process.wait(timeout=600) == 1, (tiny_disk.parent / "log").read_text()
    console = (tiny_disk.parent / "log").read_text()
    error = console.strip().splitlines()[-1]
    assert error.startswith(f"error: {out}/checkpoints/step-000000003: no space left on device (writing ")
    assert " MB, " in error and error.endswith(" free)") and "Traceback" not in console
    assert [r["step"] for r in records(out, "step")] == [1, 2, 3]  # whole lines, nothing torn
    assert not os.listdir(out / "checkpoints")


def test_chance_level_is_the_volume_of_a_30_degree_ball_in_so3():
    # Monte Carlo: angles of uniformly random rotations (uniform quaternions) within 30°
    rng = np.random.default_rng(0)
    q = rng.normal(size=(200_000, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    angles = np.degrees(2 * np.arccos(np.clip(np.abs(q[:, 0]), 0, 1)))
    assert evaluation.uniform_chance_acc(30.0) == pytest.approx(np.mean(angles <= 30.0), abs=1e-3)
    assert evaluation.uniform_chance_acc(180.0) == pytest.approx(1.0)
    assert evaluation.uniform_chance_median_deg() == pytest.approx(np.median(angles), abs=0.5)


@pytest.mark.slow
def test_demo_on_the_procedural_benchmark_reports_base_and_novel_classes(env, tmp_path):
    """The demo's own dataset (a tiny procedural set of 10 classes, 8 base and 2 novel): both groups, baselines."""
    from pcjax.data import procedural

    root = tmp_path / "procedural"
    procedural.build_dataset(root, images=60, classes=10, size=48)
    out, log = tmp_path / "run", tmp_path / "console.log"
    args = ["--demo", "--data-root", str(root), "--image-size", "32", "--bs", "4", "--epochs", "1", "--steps", "2"]
    process = launch([*args, "--workers", "1", "--out", str(out)], env, log)
    assert process.wait(timeout=600) == 0, log.read_text()
    console = log.read_text()
    for expected in ("base classes", "novel classes", "prior-only baseline", "chance: uniformly random rotations"):
        assert expected in console
    report = json.loads((out / "eval.json").read_text())
    assert set(report["groups"]) == {"base", "novel"}
    assert set(report["groups"]["novel"]["summary"]["classes"]) == {"n000", "n001"}
    assert all(name.startswith("b") for name in report["groups"]["base"]["summary"]["classes"])


def test_group_means_average_each_groups_classes():
    summary = {"classes": {"b000": {"acc30": 0.5}, "b001": {"acc30": 0.25}, "n000": {"acc30": 0.125}}}
    groups = {"base": {"cls_name": np.array(["b000", "b001", "b000"])}, "novel": {"cls_name": np.array(["n000"])}}
    assert training.group_means(summary, groups) == {"val_acc30_base": 0.375, "val_acc30_novel": 0.125}
    assert training.group_means(summary, {"val": groups["base"]}) == {}  # one group: the overall mean says it


def test_missing_synthetic_set_is_built(tmp_path):
    root = tmp_path / "built"
    log = RunLog(str(tmp_path / "run"), enabled=False)
    training.ensure_rendered(datasets.DATASETS["synthetic"], str(root / "annotations.csv"), str(root), 12, log)
    assert (root / "annotations.csv").exists() and len(os.listdir(root / "images")) == 12


def test_bad_arguments_are_clear_errors(dataset, tmp_path, capsys):
    out = str(tmp_path / "bad")
    assert train["main"](["--dataset", "nowhere.csv", "--out", out]) == 1
    assert "neither a dataset name" in capsys.readouterr().err
    assert train["main"](["--dataset", "synthetic", "--data-root", dataset, "--bs", "1000", "--out", out]) == 1
    assert "fewer than one batch of 1000" in capsys.readouterr().err
    pix3d_root = tmp_path / "pix3d"
    pix3d_root.mkdir()
    (pix3d_root / "Pix3D.csv").write_text((Path(dataset) / "annotations.csv").read_text())
    assert train["main"](["--dataset", "pix3d", "--data-root", str(pix3d_root), "--out", out]) == 1
    assert "Pix3D is test-only" in capsys.readouterr().err


def test_init_weights_replace_the_parts_they_hold(tmp_path):
    # an encoder-only weights file (as `python -m convert` writes from MoCo): encoder from the file, head random
    log = RunLog(str(tmp_path / "run"), enabled=False)
    random, _ = train["parse_args"](["--dataset", "synthetic", "--arch", "resnet18"])
    params, state = training.initial_model(random, jax.random.key(3), log)
    encoder_only = tmp_path / "encoder.safetensors"
    model.save(encoder_only, {"encoder": params["encoder"]}, {"encoder": state["encoder"]})
    config, _ = train["parse_args"](["--dataset", "synthetic", "--arch", "resnet18", "--init", str(encoder_only)])
    got_params, got_state = training.initial_model(config, jax.random.key(4), log)
    for got, want in ((got_params["encoder"], params["encoder"]), (got_state["encoder"], state["encoder"])):
        for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert got_params["head"].keys() == params["head"].keys()
    assert not np.array_equal(got_params["head"]["fc_cls_azi"]["weight"], params["head"]["fc_cls_azi"]["weight"])

    wrong_arch, _ = train["parse_args"](["--dataset", "synthetic", "--arch", "resnet50", "--init", str(encoder_only)])
    with pytest.raises(ValueError, match="holds a resnet18 encoder but --arch is resnet50"):
        training.initial_model(wrong_arch, jax.random.key(4), log)


def test_paper_figures_sit_beside_ours():
    paper = {
        "pascal3d": {
            "classes": ["aeroplane", "bus"],
            "rows": {
                "PoseContrast": {"acc30": [0.85, 0.97], "acc30_mean": 0.91, "mederr": [10.0, 2.8], "mederr_mean": 6.4},
                "StarMap": {"acc30": [0.82, 0.97], "acc30_mean": 0.9},
            },
        }
    }
    rows = evaluation.paper_rows(paper, "pascal3d")
    assert list(rows) == ["PoseContrast"]  # only the paper's own rows
    assert rows["PoseContrast"]["bus"] == {"acc30": 0.97, "mederr": 2.8}
    assert rows["PoseContrast"]["mean"] == {"acc30": 0.91, "mederr": 6.4}
    ours = {
        "classes": {"aeroplane": {"n": 3, "acc30": 0.5, "mederr": 31.0}, "bus": {"n": 2, "acc30": 1.0, "mederr": 4.0}},
        "mean": {"acc30": 0.75, "mederr": 17.5},
        "global": {"n": 5, "acc30": 0.7, "mederr": 20.0},
    }
    lines = evaluation.side_by_side(ours, rows).splitlines()
    bus = next(line for line in lines if line.startswith("bus"))
    assert bus.split() == ["bus", "1.000", "4.0", "|", "0.97", "2.8"]
    assert next(line for line in lines if line.startswith("global")).split()[-2:] == ["-", "-"]
    assert evaluation.paper_rows(paper, None) == {}


@pytest.mark.slow
def test_onednn_required_but_not_buildable_is_one_line_and_exit_1(dataset, env, tmp_path):
    out, log = tmp_path / "run", tmp_path / "console.log"
    no_compiler = {"PCJAX_ONEDNN": "1", "CXX": str(tmp_path / "no-compiler"), "XDG_CACHE_HOME": str(tmp_path)}
    process = launch(["--data-root", dataset, *TINY, "--out", str(out)], {**env, **no_compiler}, log)
    assert process.wait(timeout=600) == 1, log.read_text()  # was a 70-line traceback
    errors = [line for line in log.read_text().splitlines() if "error" in line.lower() or "Traceback" in line]
    assert len(errors) == 1 and errors[0].startswith("error: PCJAX_ONEDNN=1 requires oneDNN: cannot run the compiler")
