"""What happens when things go wrong (docs/failures.md): bad options, bad rows, full disks, torn logs, signals.

In-process and fast; the faults that need a whole training process are in test_train_cli.py (marked slow).
"""

import errno
import os

import pytest

from pcjax import files, runlog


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
