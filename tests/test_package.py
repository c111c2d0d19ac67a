"""The package surface: the public API of the README exists, and pcjax (and reference's measurement helpers) import
and run without torch."""

import subprocess
import sys

import jax
import numpy as np
import pytest

import pcjax
from tests.support.cli_runs import REPO


def test_public_api_runs_with_the_documented_shapes_and_units(tmp_path):
    """Each README function on small random inputs: shapes, units (degrees, radians) and a value it must give."""
    rng = np.random.default_rng(0)
    angles = np.stack([rng.uniform(0, 360, 4), rng.uniform(-80, 80, 4), rng.uniform(-170, 170, 4)], 1)
    rotations = np.asarray(pcjax.euler_to_matrix(angles))
    assert rotations.shape == (4, 3, 3)
    np.testing.assert_allclose(
        rotations @ rotations.transpose(0, 2, 1), np.broadcast_to(np.eye(3), (4, 3, 3)), atol=1e-5
    )
    np.testing.assert_allclose(
        np.asarray(pcjax.euler_to_matrix([0.0, 0.0, 0.0])), [[1, 0, 0], [0, 0, 1], [0, -1, 0]], atol=1e-7
    )
    assert np.all(np.asarray(pcjax.geodesic_distance(rotations, rotations)) == 0.0)  # radians, exact at 0
    turned = angles + [0.0, 0.0, 20.0]
    np.testing.assert_allclose(np.asarray(pcjax.rotation_error_deg(turned, angles)), 20.0, atol=1e-3)  # degrees
    features = rng.normal(size=(4, 8)).astype(np.float32)
    positives = features + 0.1 * rng.normal(size=(4, 8)).astype(np.float32)
    loss = float(pcjax.pose_nce(features, positives, rotations))
    assert np.isfinite(loss) and loss > 0
    bins, offsets = pcjax.encode_bins(angles)
    assert np.asarray(bins).shape == (4, 3) and np.all((np.asarray(offsets) >= 0) & (np.asarray(offsets) < 1))

    key = jax.random.PRNGKey(0)
    params, state = pcjax.model.init(key, arch="resnet18")
    crops = np.stack(
        [pcjax.data.preprocess_crop(rng.integers(0, 256, (40, 50, 3), dtype=np.uint8), (5, 4, 45, 36), size=32)] * 2
    )
    assert crops.shape == (2, 32, 32, 3) and crops.dtype == np.float32
    outputs, _ = pcjax.model.apply(params, state, crops, train=False)
    assert {k: v.shape for k, v in outputs.items()} == {
        **{f"cls_{a}": (2, n) for a, n in (("azi", 24), ("ele", 12), ("inp", 24))},
        **{f"reg_{a}": (2, n) for a, n in (("azi", 24), ("ele", 12), ("inp", 24))},
    }
    decoded = np.asarray(pcjax.decode_bins(outputs))
    predicted = np.asarray(pcjax.model.predict(params, state, crops))
    np.testing.assert_allclose(predicted, decoded, atol=1e-4)
    assert predicted.shape == (2, 3) and np.all((predicted[:, 0] >= 0) & (predicted[:, 0] < 360))
    assert np.isfinite(float(pcjax.angle_loss(outputs, angles[:2])))
    pcjax.model.save(tmp_path / "w.safetensors", params, state)
    loaded, _ = pcjax.model.load(tmp_path / "w.safetensors")
    np.testing.assert_array_equal(np.asarray(pcjax.model.predict(loaded, state, crops)), predicted)
    # model composes the pieces: resnet's encoder, then head on its (N, feature_dim) features
    encoder_params, _ = pcjax.resnet.init(key, "resnet18")
    assert jax.tree.structure(encoder_params) == jax.tree.structure(params["encoder"])
    feats, _ = pcjax.resnet.apply(params["encoder"], state["encoder"], crops, train=False)
    assert feats.shape == (2, pcjax.resnet.feature_dim("resnet18"))
    pieces, _ = pcjax.head.apply(params["head"], state["head"], feats, train=False)
    for name, value in outputs.items():
        np.testing.assert_allclose(np.asarray(pieces[name]), np.asarray(value), rtol=1e-5, atol=1e-5)


def test_pcjax_works_without_torch():
    script = """
import sys
sys.modules["torch"] = None  # any `import torch` now raises ImportError
import jax, numpy as np
import pcjax
from pcjax import data, geometry, head, losses, metrics, model, nn, pose, resnet, train_step, checkpoint
from pcjax.data import augment, build, loader, synthetic, table
import reference, reference.memory, reference.timing  # the measurement helpers need no torch either
params, state = pcjax.model.init(jax.random.PRNGKey(0), "resnet18")
x = np.random.default_rng(0).normal(size=(2, 32, 32, 3)).astype(np.float32)
print(pcjax.model.predict(params, state, x).shape)
"""
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300, cwd=REPO)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "(2, 3)"


def test_the_torch_converter_installs_under_pcjax_with_its_command():
    """No top-level `convert` in site-packages (a name other distributions use): the converter is pcjax.convert and
    its command pcjax-convert; the repository's convert/ only forwards to it, for `python -m convert` in a clone."""
    from setuptools import find_packages

    tomllib = pytest.importorskip("tomllib")  # Python >= 3.11
    project = tomllib.loads((REPO / "pyproject.toml").read_text())
    installed = find_packages(REPO, include=project["tool"]["setuptools"]["packages"]["find"]["include"])
    assert "pcjax.convert" in installed and not any(name.split(".")[0] == "convert" for name in installed)
    assert project["project"]["scripts"]["pcjax-convert"] == "pcjax.convert.__main__:main"
    shim = subprocess.run([sys.executable, "-m", "convert", "only-one"], cwd=REPO, capture_output=True, text=True)
    assert shim.returncode == 2 and "required: dst" in shim.stderr  # pcjax.convert's own parser answered
