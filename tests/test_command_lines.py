"""Every command line, run as a user runs it, exits with one line on a bad argument: no usage dump, no traceback
(docs/failures.md). The commands start together (each spends its few seconds importing)."""

import os
import subprocess
import sys

import pytest

from tests.support.cli_runs import REPO

TRAIN, EVALUATE = str(REPO / "train.py"), str(REPO / "evaluate.py")
# (command, bad arguments, what the one line must say)
COMMANDS = [
    ([TRAIN], ["--bs", "0"], "--bs must be >= 1, got 0"),
    ([TRAIN], ["--image-size", "-5"], "--image-size must be >= 32, got -5"),
    ([EVALUATE], ["--weights", "w", "--dataset", "x", "--image-size", "-5"], "must be >= 32, got -5"),
    ([EVALUATE], ["--weights", "w", "--images", "a.jpg", "--bogus"], "unrecognized arguments: --bogus"),
    (["-m", "convert"], ["only-one"], "the following arguments are required: dst"),
    (["-m", "pcjax.data.build"], ["shapenet", "raw"], "invalid choice: 'shapenet'"),
    (["-m", "pcjax.data.synthetic"], ["out", "--images", "4", "--seed", "-1"], "--seed: must be >= 0, got -1"),
    (["-m", "pcjax.experiments.ablation"], ["--seeds", "0"], "--seeds: must be >= 1, got 0"),  # ran 3 seeds
    (["-m", "benchmarks"], ["--reps", "0"], "--reps: must be >= 1, got 0"),
]


@pytest.mark.slow
def test_every_command_line_refuses_a_bad_argument_in_one_line(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(REPO)}  # run from an empty folder: whatever a command writes lands there
    running = [
        (command + args, fragment, subprocess.Popen([sys.executable, *command, *args], cwd=tmp_path, env=env,
                                                    text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE))
        for command, args, fragment in COMMANDS
    ]  # fmt: skip
    failures = []
    try:
        for argv, fragment, process in running:
            out, err = process.communicate(timeout=300)
            one_line = err.count("\n") == 1 and err.startswith("error: ") and "Traceback" not in err
            if process.returncode != 2 or not one_line or fragment not in err or out:
                failures.append(f"{' '.join(argv)}: exit {process.returncode}, stderr {err!r}, stdout {out!r}")
    finally:
        for _, _, process in running:  # one that took the bad argument and started working
            if process.poll() is None:
                process.kill()
                process.wait()
    assert not failures, "\n".join(failures)
