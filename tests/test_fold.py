"""pcjax.fold: batch norm folded into the convolutions gives the unfolded eval forward."""

import jax
import numpy as np
import pytest

from pcjax import fold, model


def random_statistics(state, seed):
    """Batch-norm statistics far from the identity (running mean ~ N(0, 0.5), variance in [0.25, 2.25])."""
    rng = np.random.default_rng(seed)

    def draw(path, leaf):
        name = path[-1].key
        if name == "running_mean":
            return rng.normal(0.0, 0.5, leaf.shape).astype(np.float32)
        if name == "running_var":
            return rng.uniform(0.25, 2.25, leaf.shape).astype(np.float32)
        return leaf

    return jax.tree_util.tree_map_with_path(draw, state)


def random_affine(params, seed):
    """BN weight ~ U(0.5, 1.5) and bias ~ N(0, 0.2), so that folding has something to fold."""
    rng = np.random.default_rng(seed)

    def draw(path, leaf):
        keys = [p.key for p in path]
        is_bn = len(keys) >= 2 and (keys[-2].startswith("bn") or keys[-2] == "1" and keys[-3] == "downsample")
        if is_bn and keys[-1] == "weight":
            return rng.uniform(0.5, 1.5, leaf.shape).astype(np.float32)
        if is_bn and keys[-1] == "bias":
            return rng.normal(0.0, 0.2, leaf.shape).astype(np.float32)
        return leaf

    return jax.tree_util.tree_map_with_path(draw, params)


@pytest.mark.parametrize(
    ("arch", "size"), [("resnet18", 32), ("resnet18", 64), pytest.param("resnet50", 32, marks=pytest.mark.slow)]
)
def test_folded_forward_equals_the_unfolded_one(arch, size):
    params, state = model.init(jax.random.key(3), arch)
    params, state = random_affine(params, 1), random_statistics(state, 2)
    images = np.random.default_rng(4).normal(0.0, 1.0, (3, size, size, 3)).astype(np.float32)
    want, _ = jax.jit(lambda p, s, x: model.apply(p, s, x, train=False))(params, state, images)
    folded_params, folded_state = fold.fold_model(params, state)
    got, _ = jax.jit(lambda p, s, x: model.apply(p, s, x, train=False))(folded_params, folded_state, images)
    for name, value in want.items():
        value = np.asarray(value)
        np.testing.assert_allclose(np.asarray(got[name]), value, rtol=1e-5, atol=1e-5 * np.abs(value).max())


def test_folded_trees_hold_no_batch_norm_and_keep_the_architecture():
    params, state = model.init(jax.random.key(0), "resnet18")
    folded_params, folded_state = fold.fold_model(params, state)
    keys = model.flatten(folded_params["encoder"])
    assert not any(".bn" in f".{k}" or k.endswith("downsample.1.weight") for k in keys)
    assert keys["conv1.bias"].shape == (64,) and keys["layer2.0.downsample.0.bias"].shape == (128,)
    assert model.flatten(folded_state["encoder"]) == {}
    assert model.encoder_arch(folded_params["encoder"]) == "resnet18"
    assert folded_params["head"] is params["head"] and folded_state["head"] is state["head"]


def test_folding_is_exact_on_a_hand_worked_channel():
    weight = np.ones((1, 1, 1, 2), np.float32)
    bn_params = {"weight": np.array([2.0, 1.0]), "bias": np.array([1.0, 0.0])}
    bn_state = {"running_mean": np.array([3.0, 0.0]), "running_var": np.array([4.0, 1.0])}
    kernel, bias = fold.fold_conv_bn(weight, bn_params, bn_state, eps=0.0)
    np.testing.assert_allclose(np.asarray(kernel).ravel(), [1.0, 1.0])  # 2 / sqrt(4), 1 / sqrt(1)
    np.testing.assert_allclose(np.asarray(bias), [1.0 - 3.0, 0.0])
