"""What happens when things go wrong (docs/failures.md): bad options, bad rows, full disks, torn logs, signals.

In-process and fast; the faults that need a whole training process are in test_train_cli.py (marked slow).
"""

import dataclasses
import errno
import math
import os
import runpy
import shutil
import signal

import jax
import numpy as np
import pytest

from pcjax import checkpoint, files, runlog, training
from pcjax.config import TrainConfig, flag_of
from pcjax.data import synthetic
from pcjax.data import table as tables
from tests.support.cli_runs import REPO


def _metrics(out, lines: list) -> str:
    path = os.path.join(out, "metrics.jsonl")
    with open(path, "w") as f:
        f.write("".join(lines))
    return path


def test_a_torn_last_log_line_is_skipped_with_a_warning_naming_file_and_line(tmp_path, capsys):
    path = _metrics(tmp_path, ['{"kind": "step", "step": 1}\n', '{"kind": "step", "step": 2}\n', '{"kind": "st'])
    log = runlog.RunLog(str(tmp_path), enabled=True)
    log.truncate_after(5)
    log.record({"kind": "step", "step": 3})
    log.close()
    assert f"warning: {path}: line 3 is incomplete" in capsys.readouterr().err
    assert [r["step"] for r in runlog.read_jsonl(path)] == [1, 2, 3]


def test_a_bad_log_line_before_the_last_names_file_and_line(tmp_path):
    path = _metrics(tmp_path, ['{"step": 1}\n', "[1, 2]\n", '{"step": 3}\n'])
    with pytest.raises(ValueError, match=f"{path}: line 2: not a JSON object"):
        runlog.read_jsonl(path)
    _metrics(tmp_path, ['{"step": 1}\n', '{"step": 2,\n', '{"step": 3}\n'])
    with pytest.raises(ValueError, match=f"{path}: line 2: not JSON"):
        runlog.read_jsonl(path)


def test_a_full_disk_while_logging_is_reported_once_and_leaves_only_whole_lines(tmp_path, monkeypatch, capsys):
    log = runlog.RunLog(str(tmp_path), enabled=True)
    log.record({"kind": "step", "step": 1})
    real_write = os.write

    def half_then_full(fd, data):  # what a nearly full disk does: a short write, then ENOSPC
        if os.path.basename(os.readlink(f"/proc/self/fd/{fd}")) not in ("metrics.jsonl", "train.log"):
            return real_write(fd, data)
        if len(data) > 8:
            return real_write(fd, bytes(data[: len(data) // 2]))
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "write", half_then_full)
    for step in (2, 3):
        log.record({"kind": "step", "step": step})
        log.info(f"step {step}")
    log.error("the run failed")
    monkeypatch.undo()
    log.close()
    err = capsys.readouterr().err
    warnings = [line for line in err.splitlines() if line.startswith("warning:")]
    assert len(warnings) == 2, err  # one per file
    assert any(f"{tmp_path}/metrics.jsonl: no space left on device" in w for w in warnings)
    assert "error: the run failed" in err
    assert [r["step"] for r in runlog.read_jsonl(tmp_path / "metrics.jsonl")] == [1]
    assert (tmp_path / "train.log").read_text() == ""


def test_a_run_folder_that_cannot_be_created_is_a_one_line_error(tmp_path):
    (tmp_path / "file").write_text("")
    with pytest.raises(OSError, match=f"{tmp_path}/file/run: cannot write the run folder") as info:
        runlog.RunLog(str(tmp_path / "file" / "run"), enabled=True)
    assert "\n" not in str(info.value)


def test_a_full_disk_names_the_file_and_the_bytes_needed(tmp_path, monkeypatch):
    (tmp_path / "eval.json").write_text("old")
    monkeypatch.setattr(os, "write", lambda fd, data: (_ for _ in ()).throw(OSError(errno.ENOSPC, "full")))
    with pytest.raises(files.NoSpaceError, match=r"eval.json: no space left on device \(writing 2.0 kB, .* free\)"):
        files.atomic_write_bytes(tmp_path / "eval.json", b"x" * 2000)
    monkeypatch.undo()
    assert os.listdir(tmp_path) == ["eval.json"] and (tmp_path / "eval.json").read_text() == "old"


# ------------------------------------------------------------------------------------------ options and --out

train = runpy.run_path(str(REPO / "train.py"), run_name="train_cli")  # the command line's functions, not run

BAD_OPTIONS = [
    ("--eval-bs", "-1"), ("--eval-bs", "0"), ("--bs", "0"), ("--bs", "-4"), ("--tau", "0"), ("--tau", "nan"),
    ("--steps", "0"), ("--image-size", "16"), ("--lr", "nan"), ("--lr", "inf"), ("--lr-feat", "-1"),
    ("--pose-nce", "inf"), ("--rot", "nan"), ("--rot", "200"), ("--log-every", "0"), ("--seed", "-1"),
    ("--epochs", "0"), ("--workers", "-1"), ("--save-every", "-2"), ("--synthetic-images", "0"), ("--shot", "0"),
    ("--lr-step", "-1"), ("--lr", "1e39"), ("--tau", "3.5e38"),  # finite as float64 only
]  # fmt: skip


@pytest.mark.parametrize(("flag", "value"), BAD_OPTIONS)
def test_every_numeric_option_is_checked_at_parse_time_in_one_line(flag, value, capsys):
    with pytest.raises(SystemExit) as info:
        train["parse_args"](["--dataset", "synthetic", flag, value])
    err = capsys.readouterr().err
    assert info.value.code == 2 and err.startswith(f"error: {flag} must be ") and err.count("\n") == 1, err


def test_every_float_option_must_be_finite():
    floats = [f for f in dataclasses.fields(TrainConfig) if f.type is float or f.type == "float"]
    assert len(floats) >= 5
    for f in floats:
        for value in (math.nan, math.inf, -math.inf):
            with pytest.raises(ValueError, match=f"^{flag_of(f)} must be a finite number"):
                dataclasses.replace(TrainConfig(dataset="synthetic"), **{f.name: value})


def _used_run_folder(out):
    (out / "checkpoints" / "step-000000009").mkdir(parents=True)
    (out / "weights.safetensors").write_bytes(b"first run")
    (out / "metrics.jsonl").write_text('{"kind": "step", "step": 1}\n')
    return {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}


def test_a_second_run_into_a_used_out_is_refused_and_leaves_it_untouched(tmp_path, capsys):
    before = _used_run_folder(tmp_path / "run")
    assert train["main"](["--dataset", "nowhere.csv", "--out", str(tmp_path / "run")]) == 1
    err = capsys.readouterr().err
    assert f"--out {tmp_path / 'run'} is not empty (checkpoints, weights.safetensors, metrics.jsonl)" in err
    assert "--resume continues the run there, --overwrite replaces it" in err and err.count("\n") == 1
    assert {p: p.read_bytes() for p in (tmp_path / "run").rglob("*") if p.is_file()} == before
    with pytest.raises(SystemExit):
        train["parse_args"](["--dataset", "x.csv", "--resume", "--overwrite"])


def test_overwrite_deletes_only_what_a_run_writes(tmp_path):
    out = tmp_path / "run"
    _used_run_folder(out)
    (out / "eval-pix3d-test").mkdir()
    (out / "notes.txt").write_text("mine")
    training.prepare_run_folder(str(out), resume=False, overwrite=True)
    assert os.listdir(out) == ["notes.txt"]


def test_a_run_that_failed_before_its_first_step_can_be_started_again(tmp_path):
    (tmp_path / "train.log").write_text("error: bad table\n")
    (tmp_path / "metrics.jsonl").write_text('{"kind": "config", "step": 0}\n')
    training.prepare_run_folder(str(tmp_path), resume=False, overwrite=False)  # no error
    with pytest.raises(ValueError, match="is not a folder"):
        training.prepare_run_folder(str(tmp_path / "train.log"), resume=False, overwrite=False)


def test_an_out_that_cannot_be_written_is_a_one_line_error(tmp_path, capsys):
    (tmp_path / "file").write_text("")
    assert train["main"](["--dataset", "nowhere.csv", "--out", str(tmp_path / "file" / "run")]) == 1
    err = capsys.readouterr().err
    assert err == f"error: {tmp_path}/file/run: cannot write the run folder (Not a directory)\n"


# ------------------------------------------------------------------------------------------------ bad rows


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic") / "set"
    synthetic.build_dataset(root, images=40, seed=1, size=48)
    return root


def _table_with(dataset, tmp_path, change) -> str:
    """A copy of the synthetic table (images stay under `dataset`) with change(table) applied."""
    table = tables.read_table(dataset / "annotations.csv")
    path = str(tmp_path / "changed.csv")
    tables.write_table(path, change(table))
    return path


def _widen_first_train_box(table):
    first = int(np.flatnonzero(table["set"] == "train")[0])
    table["right"][first] = 60.0  # images are 48 px wide
    return table


def test_a_box_outside_its_image_stops_training_at_setup_naming_the_row(dataset, tmp_path, capsys):
    path = _table_with(dataset, tmp_path, _widen_first_train_box)
    args = ["--dataset", path, "--data-root", str(dataset), "--arch", "resnet18", "--out", str(tmp_path / "run")]
    assert train["main"](args) == 1
    err = capsys.readouterr().err
    assert f"error: {path}: image '000000' object 1: box (" in err and "outside image 'images/000000.jpg'" in err
    assert err.strip().endswith("; --skip-bad leaves such rows out") and err.count("\n") == 1, err


def test_a_label_finite_only_in_float64_is_a_bad_row_not_a_divergence(dataset, tmp_path, capsys):
    def huge_azimuth(table):  # 1e39 is infinite in float32: the loss was NaN at step 1 (exit 3)
        table["azimuth"][int(np.flatnonzero(table["set"] == "train")[2])] = 1e39
        return table

    path = _table_with(dataset, tmp_path, huge_azimuth)
    args = ["--dataset", path, "--data-root", str(dataset), "--arch", "resnet18", "--out", str(tmp_path / "run")]
    args += ["--image-size", "32", "--bs", "4", "--steps", "1", "--no-eval", "--workers", "0"]
    assert train["main"](args) == 1
    err = capsys.readouterr().err
    assert f"error: {path}: row " in err and "column 'azimuth' is out of range" in err and err.count("\n") == 1, err


def test_duplicated_rows_are_warned_with_a_count(dataset, tmp_path, capsys):
    path = _table_with(dataset, tmp_path, lambda t: tables.concat([t, tables.rows_take(t, [0, 5, 5])]))
    args = ["--dataset", path, "--data-root", str(dataset), "--bs", "1000", "--out", str(tmp_path / "run")]
    assert train["main"](args) == 1  # fewer rows than a batch: stops after reading them
    assert f"warning: {path}: 3 rows repeat an earlier row exactly" in capsys.readouterr().out


def test_skip_bad_leaves_the_row_out_and_counts_it(dataset, tmp_path, capsys):
    path = _table_with(dataset, tmp_path, _widen_first_train_box)
    config = TrainConfig(dataset=path, data_root=str(dataset), skip_bad=True, out=str(tmp_path / "run"))
    clean = TrainConfig(dataset=str(dataset / "annotations.csv"), data_root=str(dataset), out=str(tmp_path / "r"))
    log = runlog.RunLog(config.run_folder, enabled=True)
    got, want = training._read_rows(config, log), training._read_rows(clean, log)
    assert tables.num_rows(got[3]) == tables.num_rows(want[3]) - 1 and "000000" not in got[3]["im_name"]
    assert got[7]["train"] == {"missing_image": 0, "box_outside_image": 1}
    assert "--skip-bad: left out 1 training rows (box outside image 1); the first: " in capsys.readouterr().out


def test_no_validation_rows_is_refused_at_setup(dataset, tmp_path, capsys):
    path = _table_with(dataset, tmp_path, lambda t: tables.rows_take(t, t["set"] == "train"))
    args = ["--dataset", path, "--data-root", str(dataset), "--arch", "resnet18", "--out", str(tmp_path / "run")]
    assert train["main"](args) == 1
    assert capsys.readouterr().err == f"error: {path}: no validation rows (table: val); --no-eval trains without\n"


def test_a_missing_validation_image_is_refused_at_setup(dataset, tmp_path, capsys):
    def lose_a_val_image(table):
        table["im_path"][int(np.flatnonzero(table["set"] == "val")[-1])] = "images/absent.jpg"
        return table

    path = _table_with(dataset, tmp_path, lose_a_val_image)
    args = ["--dataset", path, "--data-root", str(dataset), "--arch", "resnet18", "--out", str(tmp_path / "run")]
    assert train["main"](args) == 1
    err = capsys.readouterr().err
    assert "images/absent.jpg' is missing or unreadable; --skip-bad leaves such rows out" in err


def test_crafted_init_key_layouts_are_one_line_errors(dataset, tmp_path, capsys):
    from safetensors.numpy import save_file

    path = tmp_path / "crafted.safetensors"
    save_file({"params": np.zeros((), np.float32)}, str(path))  # was "TypeError: iteration over a 0-d array"
    table = str(dataset / "annotations.csv")
    args = ["--dataset", table, "--bs", "4", "--init", str(path), "--out", str(tmp_path / "r")]
    assert train["main"](args) == 1
    err = capsys.readouterr().err
    assert err == f"error: {path}: 'params' is a tensor, expected a group of tensors (params.<part>.…)\n"


# ------------------------------------------------------------------------- the training loop, with a fake step

METRICS = ("loss", "loss_angle", "loss_nce", "acc30", "grad_norm", "finite")


def fake_run(tmp_path, *, per_epoch=4, total_steps=8, step=None, **config):
    """(Setup, State) over a tiny model (one weight per part) whose step adds 1 to the weight; p_step replaced by
    `step`."""
    import jax.numpy as jnp

    from pcjax import train_step as ts

    params = {"encoder": {"w": np.zeros(3, np.float32)}, "head": {"w": np.zeros(2, np.float32)}}
    state = {"encoder": {}, "head": {}}
    optimizer = ts.make_optimizer(lr=1e-3, lr_feat=1e-3, decay_step=100)
    devices = jax.local_devices()

    def add_one(params, state, opt_state, batch):
        metrics = {name: jnp.ones((len(devices),)) for name in METRICS}
        return jax.tree.map(lambda x: x + 1, params), state, opt_state, metrics

    config = TrainConfig(dataset="t.csv", out=str(tmp_path / "run"), **({"bs": 4, "workers": 0} | config))
    log = runlog.RunLog(config.run_folder, enabled=True)
    run = training.Setup(
        config=config, log=log, dataset=None, table_path="t.csv", root=str(tmp_path), train_rows={}, val_groups={},
        val_rows={}, class_order=(), per_epoch=per_epoch, total_steps=total_steps, decay_step=100, devices=devices,
        process_index=0, process_count=1, p_step=step or add_one, rng_data=[0, 0], paper={}, left_out={}, data={},
        stop=training.StopSignals(), progress=runlog.Progress(total_steps * config.bs, label="training", enabled=False),
        start_time=0.0,
    )  # fmt: skip
    return run, training.State(step=0, replicated=ts.replicate((params, state, optimizer.init(params)), devices))


def fake_batches(monkeypatch, batches):
    """loader.train_batches yields from `batches` (an iterable; may raise); device_batch passes batches through."""
    from pcjax import train_step as ts
    from pcjax.data import loader

    monkeypatch.setattr(ts, "device_batch", lambda batch, *args, **kwargs: batch)
    monkeypatch.setattr(
        loader,
        "train_batches",
        lambda *args, **kwargs: loader.BatchIterator((b for b in batches), {"skipped": 0, "bad_paths": []}),
    )


def test_an_error_during_training_waits_for_the_dispatched_step(tmp_path, monkeypatch):
    import jax.numpy as jnp

    from pcjax.data import loader

    @jax.jit
    def slow_step(params, state, opt_state, batch):  # about a second of matrix products
        m = jax.lax.fori_loop(0, 600, lambda i, m: jnp.tanh(m @ m), jnp.full((400, 400), 1 / 400))
        metrics = {name: jnp.ones((2,)) for name in METRICS}
        return jax.tree.map(lambda x: x + m[0, 0], params), state, opt_state, metrics

    def one_batch_then_a_bad_image():
        yield {}
        raise loader.BadImageError("images/broken.jpg", "cannot decode image")

    outputs = []

    def recorded_step(*args):
        outputs.append(slow_step(*args))
        return outputs[-1]

    run, state = fake_run(tmp_path, step=recorded_step)
    slow_step(*state.replicated, {})  # compiled
    fake_batches(monkeypatch, one_batch_then_a_bad_image())
    with pytest.raises(loader.BadImageError):
        training.train_epoch(run, state)
    assert len(outputs) == 1 and all(leaf.is_ready() for leaf in jax.tree.leaves(outputs))


def test_sigterm_finishes_the_step_checkpoints_it_and_stops_with_143(tmp_path, monkeypatch):
    def batches():
        yield {}
        os.kill(os.getpid(), signal.SIGTERM)  # arrives while step 1 runs and batch 2 is prepared
        yield {}
        yield {}

    run, state = fake_run(tmp_path)
    fake_batches(monkeypatch, batches())
    before = signal.getsignal(signal.SIGTERM)  # whatever the test runner inherited (a background job ignores some)
    with run.stop.installed(), pytest.raises(training.Interrupted) as info:
        training.train_epoch(run, state)
    assert info.value.exit_code == 143
    assert str(info.value) == "SIGTERM: stopped after step 2 of 8"
    params, _, _, meta = checkpoint.load(checkpoint.latest(run.out))
    assert meta["step"] == 2 and params["head"]["w"].tolist() == [2.0, 2.0]
    run.log.close()
    assert [r["step"] for r in runlog.read_jsonl(run.log.metrics_path)] == [1, 2]
    assert signal.getsignal(signal.SIGTERM) is before  # the previous handler is back


def test_a_signal_outside_the_steps_stops_at_once():
    stop = training.StopSignals()
    before = signal.getsignal(signal.SIGINT)  # default_int_handler, or SIG_IGN in a background job
    with stop.installed(), pytest.raises(training.Interrupted) as info:
        os.kill(os.getpid(), signal.SIGINT)
        for _ in range(1000):  # the handler runs between two bytecodes of the main thread
            pass
    assert info.value.exit_code == 130 and str(info.value) == "SIGINT: stopped"
    assert signal.getsignal(signal.SIGINT) is before


def test_non_finite_parameters_after_an_update_are_a_failed_step(tmp_path, monkeypatch):
    def overflow(params, state, opt_state, batch):  # finite loss and gradient, but the update overflows
        import jax.numpy as jnp

        metrics = {name: jnp.ones((2,)) for name in METRICS}
        return jax.tree.map(lambda x: x + jnp.inf, params), state, opt_state, metrics

    run, state = fake_run(tmp_path, step=overflow, save_every=1)
    fake_batches(monkeypatch, [{}, {}])
    with pytest.raises(training.NonFiniteLoss, match=r"non-finite parameters after the update at step 1 \(epoch 1"):
        training.train_epoch(run, state)
    assert checkpoint.latest(run.out) is None


def test_the_epoch_checkpoint_is_written_before_validation(tmp_path, monkeypatch):
    from pcjax.data import loader

    def bad_validation_image(*args, **kwargs):
        raise loader.BadImageError("images/val.jpg", "cannot decode image")

    run, state = fake_run(tmp_path, per_epoch=2)
    fake_batches(monkeypatch, [{}, {}])
    monkeypatch.setattr(training.evaluation, "evaluate", bad_validation_image)
    with pytest.raises(loader.BadImageError):
        training.end_of_epoch(run, *training.train_epoch(run, state))
    assert checkpoint.read_meta(checkpoint.latest(run.out))["step"] == 2


# ----------------------------------------------------------------------------------------------------- resume


def test_a_refused_resume_names_the_option_and_paths_compare_resolved(tmp_path, monkeypatch):
    (tmp_path / "t.csv").write_text("")
    monkeypatch.chdir(tmp_path)
    saved = TrainConfig(dataset="t.csv", data_root=".", lr_feat=1e-4)
    meta = {"step": 3, "steps_per_epoch": 5, "config": saved.as_dict()}
    same_table = dataclasses.replace(saved, dataset=str(tmp_path / "t.csv"))
    training.check_resumable(meta, same_table, 5, "ckpt")  # relative then absolute: the same table
    with pytest.raises(ValueError, match=r"^cannot resume ckpt with different settings: --lr-feat: 0.0001 -> 0.001$"):
        training.check_resumable(meta, dataclasses.replace(same_table, lr_feat=1e-3), 5, "ckpt")


RESUMED = ["--dataset", "synthetic", "--arch", "resnet18", "--image-size", "32", "--bs", "4", "--steps", "3"]
RESUMED += ["--no-eval", "--workers", "0"]


@pytest.fixture(scope="module")
def saved_run(dataset, tmp_path_factory):
    """(data root, run folder): a run of RESUMED on a copy of the synthetic set, checkpointed at step 3 (no step
    taken: setup's parameters), as train.py would have left it."""
    base = tmp_path_factory.mktemp("saved")
    root, out = base / "data", base / "run"
    shutil.copytree(dataset, root)
    config, _ = train["parse_args"]([*RESUMED, "--data-root", str(root), "--out", str(out)])
    log = runlog.RunLog(str(out), enabled=False)
    run, state = training.setup(config, log, training.StopSignals())
    training.save(run, dataclasses.replace(state, step=3))
    log.close()
    return root, out


def _resume(capsys, saved_run, tmp_path, *extra, change=None):
    """train.py --resume on a copy of the saved run, the data copied elsewhere with change(table) applied."""
    root, out = tmp_path / "data", tmp_path / "run"
    shutil.copytree(saved_run[0], root)
    shutil.copytree(saved_run[1], out)
    if change is not None:
        tables.write_table(root / "annotations.csv", change(tables.read_table(root / "annotations.csv")))
    code = train["main"]([*RESUMED, "--data-root", str(root), "--out", str(out), "--resume", *extra])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def _turn_around(table):
    table["azimuth"] = np.mod(table["azimuth"] + 180.0, 360.0)
    return table


def test_resume_refuses_different_labels_and_names_them(saved_run, tmp_path, capsys):
    code, _, err = _resume(capsys, saved_run, tmp_path, change=_turn_around)  # was "resumed … step 3"
    assert code == 1 and err.count("\n") == 1, err
    assert err.startswith("error: cannot resume: ") and "was trained on different data: values of azimuth (" in err
    assert err.strip().endswith("--resume-anyway continues all the same")


def test_resume_anyway_goes_on_with_the_difference_logged(saved_run, tmp_path, capsys):
    code, out, err = _resume(capsys, saved_run, tmp_path, "--resume-anyway", change=_turn_around)
    assert code == 0, err
    assert "note: --resume-anyway: " in out and "values of azimuth" in out and "resumed " in out


def test_resume_on_the_same_data_moved_elsewhere_is_accepted(saved_run, tmp_path, capsys):
    code, out, err = _resume(capsys, saved_run, tmp_path)
    assert code == 0 and "resumed " in out and "different data" not in out + err, out + err


def test_resume_with_another_arch_names_the_option(saved_run, tmp_path, capsys):
    code, _, err = _resume(capsys, saved_run, tmp_path, "--arch", "resnet34")  # was a list of mismatched keys
    assert code == 1 and "with different settings: --arch: 'resnet18' -> 'resnet34'" in err, err


# --------------------------------------------------------------------------------------- the run folder's lock


def test_a_run_folder_in_use_is_refused_naming_the_holder(tmp_path):
    import subprocess
    import sys

    out = tmp_path / "run"
    lock = files.lock_folder(out, "--out")  # as a running train.py holds it
    try:
        command = [sys.executable, str(REPO / "train.py"), "--dataset", "synthetic", "--out", str(out)]
        done = subprocess.run(command, capture_output=True, text=True, timeout=300)
    finally:
        lock.release()
    assert done.returncode == 1, done.stderr  # both runs ran, into the same folder
    assert done.stderr.startswith(f"error: --out {out} is in use by process {os.getpid()} on ")
    assert done.stderr.count("\n") == 1 and "wait for it to finish, or stop it" in done.stderr
    assert not out.joinpath(".lock").exists() and not out.joinpath("train.log").exists()


def test_a_stale_lock_of_a_dead_process_is_taken_over_with_a_note(tmp_path, capsys):
    import json
    import subprocess

    dead = subprocess.Popen(["true"])
    dead.wait()
    out = tmp_path / "run"
    out.mkdir()
    stale = {"pid": dead.pid, "host": "here", "command": "python train.py", "since": "2026-01-01 00:00:00"}
    (out / ".lock").write_text(json.dumps(stale))  # what a run killed with SIGKILL leaves
    assert train["main"](["--dataset", "nowhere.csv", "--out", str(out)]) == 1  # the lock is not "a used --out"
    captured = capsys.readouterr()
    assert f"note: took over the lock of process {dead.pid} on here (python train.py" in captured.out
    assert "neither a dataset name" in captured.err and not (out / ".lock").exists()


@pytest.mark.parametrize("overwrite", [False, True])
def test_an_output_that_is_an_input_is_refused_before_any_work(dataset, tmp_path, capsys, overwrite):
    out = tmp_path / "run"
    out.mkdir()
    (out / "weights.safetensors").write_bytes(b"the weights to start from")
    table = tmp_path / "table.csv"
    (out / "checkpoints").mkdir()
    shutil.copy(dataset / "annotations.csv", out / "checkpoints" / "table.csv")
    table.symlink_to(out / "checkpoints" / "table.csv")
    init = ["--init", str(out / "weights.safetensors")]
    flags = ["--overwrite"] if overwrite else []
    assert train["main"](["--dataset", str(dataset / "annotations.csv"), *init, "--out", str(out), *flags]) == 1
    err = capsys.readouterr().err
    weights = out / "weights.safetensors"
    assert err == f"error: output {weights} is the input --init {weights}: choose another output\n"
    assert train["main"](["--dataset", str(table), "--data-root", str(dataset), "--out", str(out), *flags]) == 1
    err = capsys.readouterr().err
    assert f"error: output {out}/checkpoints/ holds the input --dataset {table}" in err and err.count("\n") == 1
    assert (out / "weights.safetensors").read_bytes() == b"the weights to start from"  # --overwrite deleted it
    assert (out / "checkpoints" / "table.csv").exists()
