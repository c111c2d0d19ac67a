"""pcjax.mcap runs that end early or never start: SIGTERM and SIGINT sent to a real process, no frames, a failure
part-way, an output path that is the input, and numbers out of range (docs/mcap.md, "Exit status")."""

import os
import signal
import subprocess
import sys
import time

import pytest
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from mcap.writer import Writer
from mcap_protobuf.schema import register_schema

from pcjax import mcap as pcjax_mcap
from pcjax.mcap import run as mcap_run
from pcjax.mcap.__main__ import main as mcap_main
from tests.support.mcap_recordings import (
    IMAGE_TOPIC,
    foxglove_image,
    image_messages,
    read_output,
    stamp,
    write_foxglove_protobuf,
)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def args_for(weights_path, source, out, *more):
    return ["--weights", str(weights_path), "--mcap", str(source), "--image-topic", IMAGE_TOPIC, "--out", str(out),
            "--batch-size", "4", *more]  # fmt: skip


@pytest.mark.slow
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_a_signal_finishes_the_output_with_the_frames_so_far(weights, tmp_path, signum):
    frames = 3000
    source, out = tmp_path / "in.mcap", tmp_path / "out" / "out.mcap"
    write_foxglove_protobuf(source, image_messages(frames))
    command = [sys.executable, "-m", "pcjax.mcap", *args_for(weights[0], source, out)]
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    child = subprocess.Popen(command, cwd=ROOT, env=env, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while not list(out.parent.glob(".tmp-*")):  # the output is open: reading has begun
            assert child.poll() is None and time.monotonic() < deadline, child.stderr.read() if child.poll() else ""
            time.sleep(0.05)
        time.sleep(2.0)
        child.send_signal(signum)
        stderr = child.communicate(timeout=300)[1]
    finally:
        child.kill()
    assert child.returncode == 128 + signum, stderr
    assert "Traceback" not in stderr
    name = signal.Signals(signum).name
    assert f"interrupted by {name}: stopped after the frames read before it" in stderr
    assert f"exit status {128 + signum}" in stderr
    assert [p.name for p in out.parent.iterdir()] == ["out.mcap"]  # no temporary file left
    messages, metadata, summary = read_output(out)  # finished: summary, index, footer
    run = metadata["pcjax.run"]
    assert (run["interrupted"], run["signal"], run["exit_code"]) == ("true", name, str(128 + signum))
    written = [m.log_time for _, m, _ in messages[pcjax_mcap.VIEWPOINTS_TOPIC]]
    assert 1 <= len(written) < frames and run["frames"] == str(len(written))
    assert written == [stamp(k) for k in range(len(written))]  # the first frames, none missing
    assert summary.statistics.message_count == 2 * len(written)


def write_undecodable(path, frames: int):
    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start()
        channel = writer.register_channel(IMAGE_TOPIC, "protobuf", register_schema(writer, CompressedImage))
        for k in range(frames):
            image = foxglove_image(k)
            image.data = b"not an image"
            writer.add_message(channel, log_time=stamp(k), publish_time=stamp(k), data=image.SerializeToString())
        writer.finish()


@pytest.mark.parametrize("case", ["undecodable", "empty topic"])
def test_no_frame_means_exit_1_and_no_output(weights, tmp_path, capsys, case):
    source, out = tmp_path / "in.mcap", tmp_path / "out.mcap"
    if case == "undecodable":
        write_undecodable(source, 2)
        reason = "none of the 2 image messages gave a frame"
    else:
        write_foxglove_protobuf(source, [])
        reason = "no messages on the image topics"
    assert mcap_main(args_for(weights[0], source, out)) == pcjax_mcap.EXIT_FAILED
    stderr = capsys.readouterr().err
    assert f"error: no frame written, so no output: {reason}" in stderr and "Traceback" not in stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.mcap"]


def test_a_failure_part_way_keeps_the_frames_before_it_and_records_exit_1(weights, tmp_path, capsys, monkeypatch):
    source, out = tmp_path / "in.mcap", tmp_path / "out.mcap"
    write_foxglove_protobuf(source, image_messages(10))
    calls, predict = [], mcap_run.predict_crops

    def failing(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise MemoryError("cannot allocate 2.6 EiB")
        return predict(*args, **kwargs)

    monkeypatch.setattr(mcap_run, "predict_crops", failing)
    assert mcap_main(args_for(weights[0], source, out)) == pcjax_mcap.EXIT_FAILED
    stderr = capsys.readouterr().err
    assert stderr.strip().splitlines()[-1] == f"error: cannot allocate 2.6 EiB ({out} holds the 4 frames before it)"
    messages, metadata, _ = read_output(out)
    assert len(messages[pcjax_mcap.VIEWPOINTS_TOPIC]) == 4
    run = metadata["pcjax.run"]
    assert (run["exit_code"], run["error"], run["frames"]) == ("1", "MemoryError: cannot allocate 2.6 EiB", "4")
    assert not list(tmp_path.glob(".tmp-*"))


@pytest.mark.parametrize("how", ["same path", "symlink", "hard link"])
def test_an_output_that_is_the_input_is_refused_before_any_work(tmp_path, capsys, how):
    source = tmp_path / "in.mcap"
    write_foxglove_protobuf(source, image_messages(2))
    before = source.read_bytes()
    out = {"same path": source, "symlink": tmp_path / "link.mcap", "hard link": tmp_path / "hard.mcap"}[how]
    if how == "symlink":
        out.symlink_to(source)
    elif how == "hard link":
        os.link(source, out)
    # the weights do not exist: the refusal comes first, before they are loaded
    assert mcap_main(args_for(tmp_path / "missing.safetensors", source, out)) == pcjax_mcap.EXIT_FAILED
    stderr = capsys.readouterr().err
    assert stderr == f"error: --out {out} is the input --mcap {source}: choose another output path\n"
    assert source.read_bytes() == before and not list(tmp_path.glob(".tmp-*"))


@pytest.mark.parametrize(
    ("option", "message"),
    [
        (["--max-skew-ms", "inf"], "argument --max-skew-ms: must be a finite number, got inf"),
        (["--max-skew-ms", "nan"], "argument --max-skew-ms: must be a finite number, got nan"),
        (["--max-skew-ms", "-1"], "argument --max-skew-ms: must be >= 0, got -1"),
        (["--batch-size", "0"], "argument --batch-size: must be >= 1, got 0"),
        (["--image-size", "8"], "argument --image-size: must be >= 32, got 8"),
        (["--depth-m", "0"], "argument --depth-m: must be > 0, got 0"),
        (["--depth-m", "2"], "--calibration-topic and --depth-m go together (the transforms need both)"),
    ],
)
def test_numbers_out_of_range_are_usage_errors_in_one_line(tmp_path, capsys, option, message):
    with pytest.raises(SystemExit) as exit_info:
        mcap_main(args_for("w.safetensors", "in.mcap", tmp_path / "out.mcap", *option))
    assert exit_info.value.code == pcjax_mcap.EXIT_USAGE
    assert capsys.readouterr().err == f"error: {message} (python -m pcjax.mcap --help lists the options)\n"


@pytest.mark.parametrize(
    "settings",
    [{"max_skew_ms": float("inf")}, {"max_skew_ms": float("nan")}, {"batch_size": 0}, {"depth_m": 1.0}],
)
def test_the_library_refuses_the_same_numbers(weights, tmp_path, settings):
    _, params, state = weights
    with pytest.raises(ValueError, match="must be|go together"):
        pcjax_mcap.annotate_recording(
            params, state, "in.mcap", str(tmp_path / "out.mcap"), image_topics=[IMAGE_TOPIC], **settings
        )


def test_stop_signals_note_the_first_signal_and_raise_on_the_second():
    from pcjax.mcap.__main__ import StopSignals

    before = signal.getsignal(signal.SIGTERM)
    with StopSignals() as stop:
        assert stop() is None
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.01)  # the handler runs between bytecodes of the main thread
        assert stop() == signal.SIGTERM
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.01)
    assert signal.getsignal(signal.SIGTERM) is before


def test_a_stop_before_the_first_frame_leaves_no_output(weights, tmp_path):
    _, params, state = weights
    source, out = tmp_path / "in.mcap", tmp_path / "out.mcap"
    write_foxglove_protobuf(source, image_messages(3))
    with pytest.raises(pcjax_mcap.NoFrames, match="interrupted by SIGTERM before the first frame") as raised:
        pcjax_mcap.annotate_recording(
            params, state, str(source), str(out), image_topics=[IMAGE_TOPIC], image_size=32,
            stop=lambda: signal.SIGTERM,
        )  # fmt: skip
    assert raised.value.report.exit_code == 143
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.mcap"]
