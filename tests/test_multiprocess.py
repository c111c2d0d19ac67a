"""Multi-host training on localhost: two processes with one CPU device each (jax.distributed, gloo collectives)
train exactly like one process with two devices; only process 0 writes."""

import os
import socket

import numpy as np
import pytest

from pcjax import checkpoint
from pcjax.data import synthetic
from tests.support.cli_runs import launch, records, subprocess_env

STEPS = 3
RUN = ["--arch", "resnet18", "--image-size", "32", "--bs", "4", "--epochs", "1", "--steps", str(STEPS)]
RUN += ["--lr", "1e-3", "--lr-feat", "1e-3", "--workers", "0", "--no-eval"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_processes_train_like_one_process_with_two_devices(tmp_path, tmp_path_factory):
    data = tmp_path / "set"
    synthetic.build_dataset(data, images=40, seed=2, size=48)
    common = ["--dataset", "synthetic", "--data-root", str(data), *RUN]
    # every process gets an XLA_FLAGS of its own, so pcjax leaves them all on the same convolution kernels
    two_devices = subprocess_env(tmp_path_factory, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    one_device = {**two_devices, "XLA_FLAGS": "--xla_force_host_platform_device_count=1"}
    address = f"localhost:{free_port()}"
    second_host = {**one_device, "JAX_COORDINATOR_ADDRESS": address, "JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "1"}
    runs = {  # process 0 gets the multi-host settings as flags, process 1 as environment variables
        "one": launch([*common, "--out", str(tmp_path / "one")], two_devices, tmp_path / "one.log"),
        "p0": launch([*common, "--out", str(tmp_path / "multi"), "--coordinator", address, "--num-processes", "2",
                      "--process-id", "0"], one_device, tmp_path / "p0.log"),
        "p1": launch([*common, "--out", str(tmp_path / "multi")], second_host, tmp_path / "p1.log"),
    }  # fmt: skip
    for name, process in runs.items():
        assert process.wait(timeout=600) == 0, (tmp_path / f"{name}.log").read_text()

    assert "2 process(es) x 1 cpu device(s)" in (tmp_path / "multi" / "train.log").read_text()
    assert "epoch" not in (tmp_path / "p1.log").read_text()  # process 1 prints no progress or logs
    # one config record, one start record and one per step: process 0's only
    assert [r["kind"] for r in records(tmp_path / "multi")] == ["config", "start", *["step"] * STEPS]
    from safetensors.numpy import load_file

    want = load_file(os.path.join(checkpoint.latest(tmp_path / "one"), checkpoint.ARRAYS))
    got = load_file(os.path.join(checkpoint.latest(tmp_path / "multi"), checkpoint.ARRAYS))
    assert checkpoint.read_meta(checkpoint.latest(tmp_path / "multi"))["step"] == STEPS
    assert got.keys() == want.keys()
    for key in want:  # the same arithmetic on the same shards: bit for bit
        np.testing.assert_array_equal(got[key], want[key], err_msg=key)
