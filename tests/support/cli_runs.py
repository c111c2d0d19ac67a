"""Helpers for the tests that run train.py as subprocesses (test_train_cli.py, test_multiprocess.py)."""

import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def subprocess_env(tmp_path_factory, **extra) -> dict:
    """os.environ (conftest's two CPU devices included) + a persistent compilation cache shared by the whole test
    session (all xdist workers): runs with the same step program compile it once."""
    session = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):  # each worker has its own basetemp under the session's folder
        session = session.parent
    env = dict(os.environ)
    env.update(
        JAX_PLATFORMS="cpu",
        JAX_COMPILATION_CACHE_DIR=str(session / "pcjax-jax-cache"),
        JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
    )
    env.update(extra)
    return env


def launch(args, env, log_path):
    """Start `python train.py ARGS` from the repository root, stdout and stderr into log_path."""
    log = open(log_path, "w")
    return subprocess.Popen([sys.executable, str(REPO / "train.py"), *args], cwd=REPO, env=env, stdout=log, stderr=log)


def records(out, kind=None):
    """Records of OUT/metrics.jsonl (of one kind if given); a half-written last line is ignored."""
    path = Path(out) / "metrics.jsonl"
    found = []
    for line in path.read_text().splitlines() if path.exists() else []:
        try:
            found.append(json.loads(line))
        except json.JSONDecodeError:
            break
    return [r for r in found if kind is None or r.get("kind") == kind]
