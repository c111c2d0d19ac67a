"""The package surface: the public API of the README exists, and pcjax imports and runs without torch."""

import subprocess
import sys

import pcjax

PUBLIC = [
    "euler_to_matrix",
    "geodesic_distance",
    "rotation_error_deg",
    "pose_nce",
    "angle_loss",
    "encode_bins",
    "decode_bins",
]


def test_public_functions_exist():
    for name in PUBLIC:
        assert callable(getattr(pcjax, name)), name
    for module, names in {
        "resnet": ["init", "apply"],
        "head": ["init", "apply"],
        "model": ["init", "apply", "predict", "save", "load"],
        "data": ["preprocess_crop"],
    }.items():
        for name in names:
            assert callable(getattr(getattr(pcjax, module), name)), f"pcjax.{module}.{name}"


def test_pcjax_works_without_torch():
    script = """
import sys
sys.modules["torch"] = None  # any `import torch` now raises ImportError
import jax, numpy as np
import pcjax
from pcjax import data, geometry, head, losses, metrics, model, nn, pose, resnet, train_step, checkpoint
from pcjax.data import augment, build, loader, synthetic, table
params, state = pcjax.model.init(jax.random.PRNGKey(0), "resnet18")
x = np.random.default_rng(0).normal(size=(2, 32, 32, 3)).astype(np.float32)
print(pcjax.model.predict(params, state, x).shape)
"""
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "(2, 3)"
