"""pcjax.mcap's output read by a real client: tests/node/check_mcap.mjs, with @mcap/core, protobufjs, ajv and the
official @foxglove/schemas (pinned in tests/node/package.json), as Foxglove reads it. Skipped without node or
without `npm ci` in tests/node, unless PCJAX_NODE_TEST=required (as .ci/run sets it), which makes that a failure."""

import json
import os
import shutil
import subprocess

import pytest

from pcjax.mcap.__main__ import main as mcap_main
from tests.support.mcap_recordings import (
    BOXES_TOPIC,
    CALIBRATION_TOPIC,
    IMAGE_TOPIC,
    stamp,
    write_foxglove,
)

NODE_FOLDER = os.path.join(os.path.dirname(os.path.abspath(__file__)), "node")


def node_or_skip() -> str:
    node = shutil.which("node")
    missing = "node is not installed" if node is None else None
    if node is not None and not os.path.isdir(os.path.join(NODE_FOLDER, "node_modules")):
        missing = "tests/node has no node_modules (run `npm ci` there)"
    if missing is None:
        return node
    if os.environ.get("PCJAX_NODE_TEST") == "required":
        pytest.fail(f"PCJAX_NODE_TEST=required, but {missing}")
    pytest.skip(missing)


def test_foxglove_client_libraries_read_and_validate_the_output(weights, tmp_path):
    node = node_or_skip()
    source, out = tmp_path / "in.mcap", tmp_path / "out.mcap"
    write_foxglove(source, calibration_at=stamp(0) - 1_000_000)
    status = mcap_main(["--weights", weights[0], "--mcap", str(source), "--image-topic", IMAGE_TOPIC,
                        "--boxes-topic", BOXES_TOPIC, "--calibration-topic", CALIBRATION_TOPIC, "--depth-m", "2",
                        "--annotated-images", "--out", str(out), "--batch-size", "4"])  # fmt: skip
    assert status == 0
    checked = subprocess.run(
        [node, "check_mcap.mjs", str(source), str(out)], cwd=NODE_FOLDER, capture_output=True, text=True, timeout=120
    )
    assert checked.returncode == 0, checked.stdout + checked.stderr
    counts = json.loads(checked.stdout.strip().splitlines()[-1])
    # viewpoints, annotations, annotated images, transforms; 3 frames of 2, 1 and 1 objects
    assert counts == {"channels": 4, "messages": 12, "objects": 4, "transforms": 4, "failures": []}
