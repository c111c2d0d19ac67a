"""Run the torch reference and pcjax side by side on one random batch (eval mode) and compare."""

import numpy as np
import torch

from pcjax import model as pc_model
from reference import torch_functional


def max_relative_difference(actual, expected) -> float:
    """max |actual - expected| / max |expected| (0 when both are all zeros)."""
    actual, expected = np.asarray(actual, np.float64), np.asarray(expected, np.float64)
    scale = np.max(np.abs(expected))
    diff = np.max(np.abs(actual - expected))
    return float(diff / scale) if scale > 0 else float(diff)


def random_images(batch: int, size: int, seed: int) -> np.ndarray:
    """(batch, size, size, 3) float32 standard-normal images (ImageNet-normalised range), NHWC."""
    return np.random.default_rng(seed).standard_normal((batch, size, size, 3), dtype=np.float32)


def compare(params: dict, state: dict, torch_parts: dict, *, batch: int = 2, size: int = 224, seed: int = 0) -> dict:
    """Max relative differences {"features": float[, "head": float]} between pcjax and the torch reference.

    params/state: pcjax trees (JAX layout); torch_parts: {"encoder": ResNet state_dict[, "head": head state_dict]}.
    The head of both sides is fed the torch features, so its figure measures the head alone.
    """
    images = random_images(batch, size, seed)
    torch_feats = torch_functional.resnet_features(torch_parts["encoder"], torch.from_numpy(images).permute(0, 3, 1, 2))
    feats, _ = pc_model.features(params, state, images, train=False)
    result = {"features": max_relative_difference(feats, torch_feats.numpy())}
    if "head" in torch_parts and "head" in params:
        expected = torch_functional.head_outputs(torch_parts["head"], torch_feats)
        outputs, _ = pc_model.head_apply(params, state, torch_feats.numpy(), train=False)
        result["head"] = max(max_relative_difference(outputs[k], expected[k].numpy()) for k in expected)
    return result
