"""pcjax.nn primitives against torch: conv, batch norm (train/eval, running update, pmap), pools, linear."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from pcjax import nn
from tests.support.examples import examples

RTOL = 1e-5  # float32 primitives, relative to the output scale
ATOL = 1e-5


def _nchw(x):
    return torch.from_numpy(np.ascontiguousarray(x.transpose(0, 3, 1, 2)))


def _nhwc(t):
    return t.detach().numpy().transpose(0, 2, 3, 1)


@pytest.mark.parametrize("hw", [(13, 11), (2, 2), (4, 3)])  # small maps take the patches + matmul path on CPU
@pytest.mark.parametrize("stride,padding,k", [(1, 0, 1), (2, 3, 7), (2, 1, 3), (1, 1, 3)])
def test_conv2d_matches_torch(stride, padding, k, hw):
    rng = np.random.default_rng(k * 10 + stride)
    x = rng.normal(size=(2, *hw, 5)).astype(np.float32)
    w = rng.normal(size=(7, 5, k, k)).astype(np.float32)  # torch OIHW
    want = torch.nn.functional.conv2d(_nchw(x), torch.from_numpy(w), stride=stride, padding=padding)
    got = nn.conv2d(jnp.asarray(x), jnp.asarray(w.transpose(2, 3, 1, 0)), stride=stride, padding=padding)
    np.testing.assert_allclose(np.asarray(got), _nhwc(want), rtol=RTOL, atol=ATOL)


def test_max_pool_matches_torch_including_negative_inputs():
    x = np.random.default_rng(1).normal(loc=-3.0, size=(2, 9, 10, 4)).astype(np.float32)
    want = torch.nn.functional.max_pool2d(_nchw(x), 3, stride=2, padding=1)
    np.testing.assert_array_equal(np.asarray(nn.max_pool_3x3_s2(jnp.asarray(x))), _nhwc(want))


@settings(max_examples=examples(30), deadline=None)
@given(
    n=st.integers(1, 3),
    h=st.integers(1, 12),
    w=st.integers(1, 12),
    c=st.integers(1, 5),
    levels=st.sampled_from([3, 1000]),
    seed=st.integers(0, 2**32 - 1),
)
def test_max_pool_gradient_matches_torch_ties_included(n, h, w, c, levels, seed):
    """Both max-pool paths against torch's MaxPool2d backward. With 3 value levels most windows hold several equal
    maxima: the gradient must go to the first of them in row-major order, as torch's. Tolerance: 1e-6 of the largest
    gradient (where windows overlap, two or four output gradients are summed in another order)."""
    rng = np.random.default_rng(seed)
    x = (rng.integers(0, levels, size=(n, h, w, c)) / levels - 0.5).astype(np.float32)
    xt = _nchw(x).requires_grad_()
    yt = torch.nn.functional.max_pool2d(xt, 3, stride=2, padding=1)
    dy = rng.normal(size=_nhwc(yt).shape).astype(np.float32)
    (want,) = torch.autograd.grad(yt, xt, _nchw(dy))
    for impl in ("xla", "masks"):
        y, vjp = jax.vjp(lambda a, impl=impl: nn.max_pool_3x3_s2(a, impl=impl), jnp.asarray(x))
        np.testing.assert_array_equal(np.asarray(y), _nhwc(yt))
        got = np.asarray(vjp(jnp.asarray(dy))[0])
        np.testing.assert_allclose(got, _nhwc(want), rtol=0, atol=1e-6 * np.abs(dy).max() * 4)


def test_max_pool_refuses_an_unknown_impl():
    with pytest.raises(ValueError, match="unknown max-pool impl"):
        nn.max_pool_3x3_s2(jnp.ones((1, 4, 4, 1)), impl="sort")


def test_linear_matches_torch():
    rng = np.random.default_rng(2)
    layer = torch.nn.Linear(6, 4)
    x = rng.normal(size=(3, 6)).astype(np.float32)
    params = {"weight": jnp.asarray(layer.weight.detach().numpy().T), "bias": jnp.asarray(layer.bias.detach().numpy())}
    want = layer(torch.from_numpy(x)).detach().numpy()
    np.testing.assert_allclose(np.asarray(nn.linear(params, jnp.asarray(x))), want, rtol=RTOL, atol=ATOL)


def _random_bn(torch_bn, rng):
    c = torch_bn.num_features
    with torch.no_grad():
        torch_bn.weight.copy_(torch.from_numpy(rng.uniform(0.5, 1.5, c).astype(np.float32)))
        torch_bn.bias.copy_(torch.from_numpy(rng.normal(0, 0.3, c).astype(np.float32)))
        torch_bn.running_mean.copy_(torch.from_numpy(rng.normal(0, 0.3, c).astype(np.float32)))
        torch_bn.running_var.copy_(torch.from_numpy(rng.uniform(0.5, 1.5, c).astype(np.float32)))
    params = {
        "weight": jnp.asarray(torch_bn.weight.detach().numpy()),
        "bias": jnp.asarray(torch_bn.bias.detach().numpy()),
    }
    state = {
        "running_mean": jnp.asarray(torch_bn.running_mean.numpy()),
        "running_var": jnp.asarray(torch_bn.running_var.numpy()),
        "num_batches_tracked": jnp.asarray(3, jnp.int32),
    }
    return params, state


@pytest.mark.parametrize("train", [True, False])
@pytest.mark.parametrize("dims", [2, 4])
def test_batch_norm_matches_torch(train, dims):
    rng = np.random.default_rng(3 + dims + train)
    c = 5
    torch_bn = torch.nn.BatchNorm2d(c) if dims == 4 else torch.nn.BatchNorm1d(c)
    params, state = _random_bn(torch_bn, rng)
    shape = (4, 6, 7, c) if dims == 4 else (9, c)
    x = rng.normal(loc=1.5, scale=2.0, size=shape).astype(np.float32)
    torch_bn.train(train)
    tx = _nchw(x) if dims == 4 else torch.from_numpy(x)
    want = torch_bn(tx).detach()
    want = _nhwc(want) if dims == 4 else want.numpy()
    got, new_state = nn.batch_norm(params, state, jnp.asarray(x), train=train)
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(
        np.asarray(new_state["running_mean"]), torch_bn.running_mean.numpy(), rtol=1e-5, atol=1e-6
    )
    np.testing.assert_allclose(np.asarray(new_state["running_var"]), torch_bn.running_var.numpy(), rtol=1e-5, atol=1e-6)
    assert int(new_state["num_batches_tracked"]) == 3 + int(train)


def test_batch_norm_gradient_matches_torch():
    rng = np.random.default_rng(7)
    torch_bn = torch.nn.BatchNorm2d(3).train()
    params, state = _random_bn(torch_bn, rng)
    x = rng.normal(size=(2, 4, 5, 3)).astype(np.float32)
    g = rng.normal(size=x.shape).astype(np.float32)
    tx = _nchw(x).requires_grad_(True)
    (torch_bn(tx) * _nchw(g)).sum().backward()

    def loss(xx):
        y, _ = nn.batch_norm(params, state, xx, train=True)
        return jnp.sum(y * g)

    got = jax.grad(loss)(jnp.asarray(x))
    np.testing.assert_allclose(np.asarray(got), _nhwc(tx.grad), rtol=1e-4, atol=1e-5)


def test_batch_norm_pmap_equals_whole_batch():
    devices = jax.local_devices()
    assert len(devices) >= 2, "conftest should provide 2 CPU devices"
    rng = np.random.default_rng(11)
    torch_bn = torch.nn.BatchNorm2d(4)
    params, state = _random_bn(torch_bn, rng)
    x = rng.normal(loc=0.7, scale=1.3, size=(6, 3, 5, 4)).astype(np.float32)
    whole, whole_state = nn.batch_norm(params, state, jnp.asarray(x), train=True)

    def step(xs):
        return nn.batch_norm(params, state, xs, train=True, axis_name="d")

    sharded, sharded_state = jax.pmap(step, axis_name="d", devices=devices[:2])(jnp.asarray(x).reshape(2, 3, 3, 5, 4))
    np.testing.assert_allclose(np.asarray(sharded).reshape(x.shape), np.asarray(whole), rtol=1e-5, atol=1e-5)
    for key in ("running_mean", "running_var"):
        for d in range(2):
            np.testing.assert_allclose(
                np.asarray(sharded_state[key][d]), np.asarray(whole_state[key]), rtol=1e-5, atol=1e-6
            )


def test_init_statistics():
    params, _ = nn.conv2d_init(jax.random.PRNGKey(0), 64, 128, 3)
    std = float(jnp.std(params["weight"]))
    assert abs(std - np.sqrt(2.0 / (9 * 128))) / np.sqrt(2.0 / (9 * 128)) < 0.05
    lin, _ = nn.linear_init(jax.random.PRNGKey(1), 400, 300)
    bound = 1 / np.sqrt(400)
    assert float(jnp.max(jnp.abs(lin["weight"]))) <= bound
    assert float(jnp.max(jnp.abs(lin["weight"]))) > 0.95 * bound
