"""pcjax.moco against independent references: the three functions against numpy / torch, and whole MoCo v2 steps
against reference/torch_moco.py (a plain torch version of the official step) on the same weights and inputs,
on one device and with shuffle-BN over two."""

import copy

import jax
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from pcjax import moco, model
from pcjax import train_step as ts
from reference.torch_moco import (
    MoCo,
    moco_sgd,
    moco_step,
    moco_trees,
    momentum_buffer_tree,
    nchw,
    randomize_moco_,
)

ARCH, SIZE, B, K, DIM = "resnet18", 32, 8, 32, 16
TAU, M, LR, EPOCHS = 0.2, 0.9, 0.25, 4
SGD_MOMENTUM, WD = 0.9, 1e-4  # m = 0.9 (not 0.999) so that the key update is far above rounding
# Float64 on both sides: the step is a composition of smooth maps, ReLU kinks aside, so float64 agrees to ~1e-13
# relative; the bounds below leave three orders of magnitude. Gradients and parameter changes: relative to each
# tensor's largest component; loss, logits, queue, statistics: relative.
RTOL = 1e-10


def _rel_err(got, want):
    got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
    return float(np.max(np.abs(got - want)) / max(np.max(np.abs(want)), 1e-300))


def assert_trees_close(got, want, rtol=RTOL, what=""):
    got, want = model.flatten(got), model.flatten(want)
    assert sorted(got) == sorted(want), f"{what}: keys differ"
    for key in want:
        if np.issubdtype(np.asarray(want[key]).dtype, np.integer):
            np.testing.assert_array_equal(np.asarray(got[key]), np.asarray(want[key]), err_msg=f"{what}{key}")
            continue
        err = _rel_err(got[key], want[key])
        assert err <= rtol, f"{what}{key}: relative error {err:.3g} > {rtol:g}"


# ----------------------------------------------------------------------------------------- the three functions


def test_contrastive_loss_is_torch_cross_entropy_with_the_positive_first():
    rng = np.random.default_rng(0)
    q, k = rng.normal(size=(6, 8)) * 3, rng.normal(size=(6, 8))
    queue = rng.normal(size=(10, 8))
    queue /= np.linalg.norm(queue, axis=1, keepdims=True)
    with jax.enable_x64(True):
        got = float(moco.contrastive_loss(q, k, queue, 0.2))
    tq, tk = F.normalize(torch.from_numpy(q), dim=1), F.normalize(torch.from_numpy(k), dim=1)
    logits = torch.cat([(tq * tk).sum(1, keepdim=True), tq @ torch.from_numpy(queue).T], 1) / 0.2
    want = F.cross_entropy(logits, torch.zeros(6, dtype=torch.long)).item()
    assert abs(got - want) <= 1e-12 * abs(want)


def test_contrastive_loss_sends_no_gradient_to_keys_or_queue():
    rng = np.random.default_rng(1)
    q, k, queue = (rng.normal(size=s).astype(np.float32) for s in ((4, 5), (4, 5), (8, 5)))
    grads = jax.grad(moco.contrastive_loss, argnums=(0, 1, 2))(q, k, queue, 0.2)
    assert np.abs(grads[0]).max() > 0
    assert not np.asarray(grads[1]).any() and not np.asarray(grads[2]).any()


def test_momentum_update_leaf_by_leaf():
    rng = np.random.default_rng(2)
    online = {"a": rng.normal(size=(3, 4)), "b": {"c": rng.normal(size=5)}}
    target = {"a": rng.normal(size=(3, 4)), "b": {"c": rng.normal(size=5)}}
    with jax.enable_x64(True):
        got = moco.momentum_update(online, target, 0.99)
    for path in (("a",), ("b", "c")):
        o, t, g = online, target, got
        for p in path:
            o, t, g = o[p], t[p], g[p]
        np.testing.assert_allclose(np.asarray(g), 0.99 * t + 0.01 * o, rtol=1e-14)


def test_enqueue_is_fifo_and_wraps_the_pointer():
    rng = np.random.default_rng(3)
    queue = rng.normal(size=(6, 3)).astype(np.float32)
    keys = rng.normal(size=(2, 3)).astype(np.float32)
    got, ptr = moco.enqueue(queue, 4, keys)
    want = queue.copy()
    want[4:6] = keys
    np.testing.assert_array_equal(np.asarray(got), want)
    assert int(ptr) == 0
    got, ptr = jax.jit(moco.enqueue)(queue, 2, keys)
    want = queue.copy()
    want[2:4] = keys
    np.testing.assert_array_equal(np.asarray(got), want)
    assert int(ptr) == 4
    with pytest.raises(ValueError, match="multiple"):
        moco.enqueue(queue, 0, rng.normal(size=(4, 3)))


def test_shuffle_then_unshuffle_is_the_identity_and_permutes_by_the_shared_key():
    x = np.arange(10.0)[:, None] * np.ones((1, 2))
    key = jax.random.key(5)
    shuffled, unshuffle = moco.batch_shuffle(x, key)
    perm = np.asarray(moco.shuffle_permutation(key, 10))
    np.testing.assert_array_equal(np.asarray(shuffled), x[perm])
    np.testing.assert_array_equal(np.asarray(moco.batch_unshuffle(shuffled, unshuffle)), x)


def test_init_sizes_the_projection_head_and_the_queue_by_the_backbone():
    params, state = jax.eval_shape(lambda: moco.init(jax.random.key(0), "resnet50", queue_size=64))
    assert params["encoder_q"]["fc"]["0"]["weight"].shape == (2048, 2048)
    assert params["encoder_q"]["fc"]["2"]["weight"].shape == (2048, 128)
    assert state["queue"].shape == (64, 128) and state["queue_ptr"].shape == ()
    params, state = jax.eval_shape(lambda: moco.init(jax.random.key(0), "resnet18", dim=8, queue_size=16))
    assert params["encoder_q"]["fc"]["0"]["weight"].shape == (512, 512)
    assert params["encoder_k"]["fc"]["2"]["weight"].shape == (512, 8)


# ------------------------------------------------------------------------------------------ steps against torch


def _torch_moco(seed, ptr):
    torch.manual_seed(seed)
    module = randomize_moco_(MoCo(ARCH, dim=DIM, K=K, m=M, T=TAU), seed).double()
    module.queue_ptr[0] = ptr
    return module


def _images(rng):
    return rng.normal(size=(B, SIZE, SIZE, 3)), rng.normal(size=(B, SIZE, SIZE, 3))


def _step_perm(seed, step, n):
    return np.array(moco.shuffle_permutation(jax.random.wrap_key_data(moco.step_key(seed, step)), n))


def _sgd_gradient(buffer_after, buffer_before, params_before):
    """The gradient an SGD step saw, from its momentum buffers: buf = M·buf_before + g + wd·p (tree in, tree out)."""
    return jax.tree.map(lambda a, b, p: a - SGD_MOMENTUM * b - WD * p, buffer_after, buffer_before, params_before)


@pytest.mark.slow
def test_two_steps_equal_the_official_step_in_torch():
    """Loss, query-encoder gradient (read off the SGD momentum buffers, which the step returns), both encoders
    after the update, batch-norm statistics, momentum buffers, queue and pointer, after each of two steps (the
    second with a non-zero momentum buffer and a cosine-decayed rate), one device. The key encoder gets no
    gradient on either side (torch: .grad stays None; pcjax differentiates encoder_q only)."""
    rng = np.random.default_rng(10)
    reference = _torch_moco(seed=11, ptr=K - B)  # the first enqueue wraps the pointer to 0
    optimizer = moco_sgd(reference, LR)
    config = moco.StepConfig(tau=TAU, m=M)
    with jax.enable_x64(True):
        params, state = moco_trees(reference)
        jax_opt = moco.sgd(LR, 1, EPOCHS)
        opt_state = jax_opt.init(params["encoder_q"])
        step = jax.jit(lambda p, s, o, b, k: moco.train_step(p, s, o, b, k, optimizer=jax_opt, config=config))
        for n in range(2):
            query, keyview = _images(rng)
            key = jax.random.wrap_key_data(moco.step_key(0, n))
            lr = moco.learning_rate(opt_state)
            before_q, before_buffer = params["encoder_q"], moco.momentum_buffers(opt_state)
            out = step(params, state, opt_state, {"query": query, "key": keyview}, key)
            params, state, opt_state, metrics = jax.tree.map(np.asarray, out)

            perm = torch.from_numpy(_step_perm(0, n, B))
            want = moco_step(reference, optimizer, nchw(query), nchw(keyview), perm, lr=lr)
            want_params, want_state = moco_trees(reference)
            assert abs(float(metrics["loss"]) - want["loss"]) <= RTOL * abs(want["loss"]), n
            assert float(metrics["acc1"]) == pytest.approx(want["acc1"])
            torch_grads = moco_trees_like({k: p.grad.numpy() for k, p in reference.encoder_q.named_parameters()})
            got_grads = _sgd_gradient(moco.momentum_buffers(opt_state), before_buffer, before_q)
            assert_trees_close(got_grads, torch_grads, rtol=1e-8, what=f"step {n} gradient of encoder_q.")
            assert all(p.grad is None for p in reference.encoder_k.parameters())
            assert_trees_close(params, want_params, what=f"step {n} params.")
            assert_trees_close(state, want_state, what=f"step {n} state.")
            assert_trees_close(moco.momentum_buffers(opt_state), momentum_buffer_tree(reference, optimizer),
                               what=f"step {n} momentum buffer.")  # fmt: skip
        assert int(state["queue_ptr"]) == B


def moco_trees_like(flat_torch: dict) -> dict:
    """{torch parameter name: array} -> nested tree in pcjax layout."""
    tree = {}
    for name, value in flat_torch.items():
        *path, leaf = name.split(".")
        node = tree
        for part in path:
            node = node.setdefault(part, {})
        node[leaf] = value.transpose(2, 3, 1, 0) if value.ndim == 4 else value.T if value.ndim == 2 else value
    return tree


@pytest.mark.slow
def test_shuffle_bn_on_two_devices_equals_the_official_two_gpu_step():
    """pmap over 2 CPU devices (conftest's): gathered and permuted keys, per-device batch norm for both encoders,
    averaged gradients, the global batch's keys enqueued in device order, device 0's statistics kept on both;
    against the torch step simulating 2 GPUs, whose loss differs from its one-GPU step (batch norm over 4, not 8)."""
    assert jax.local_device_count() >= 2, "conftest should give two CPU devices"
    devices = jax.local_devices()[:2]
    rng = np.random.default_rng(20)
    reference = _torch_moco(seed=21, ptr=B)
    one_gpu = copy.deepcopy(reference)
    optimizer = moco_sgd(reference, LR)
    config = moco.StepConfig(tau=TAU, m=M)
    query, keyview = _images(rng)
    with jax.enable_x64(True):
        params, state = moco_trees(reference)
        jax_opt = moco.sgd(LR, 1, EPOCHS)
        opt_state = jax_opt.init(params["encoder_q"])
        step = moco.pmap_train_step(jax_opt, config)
        key_data = np.stack([moco.step_key(3, 0)] * 2)
        out = step(*ts.replicate((params, state, opt_state), devices), moco.device_batch(query, keyview, 2, np.float64),
                   key_data)  # fmt: skip
        got_params, got_state, got_opt, metrics = ts.unreplicate(out)
        second = jax.tree.map(lambda x: np.asarray(x.addressable_data(1))[0], out[:2])
    assert_trees_close(second[0], got_params, rtol=0.0, what="device 1 params.")
    assert_trees_close(second[1], got_state, rtol=0.0, what="device 1 state.")
    perm = torch.from_numpy(_step_perm(3, 0, B))
    want = moco_step(reference, optimizer, nchw(query), nchw(keyview), perm, devices=2, lr=LR)
    single = moco_step(one_gpu, moco_sgd(one_gpu, LR), nchw(query), nchw(keyview), perm, devices=1, lr=LR)
    assert abs(single["loss"] - want["loss"]) > 1e-4 * abs(want["loss"]), "per-device batch norm made no difference"
    want_params, want_state = moco_trees(reference)
    assert abs(float(metrics["loss"]) - want["loss"]) <= RTOL * abs(want["loss"])
    assert_trees_close(got_params, want_params, what="params.")
    assert_trees_close(got_state, want_state, what="state.")
    assert_trees_close(moco.momentum_buffers(got_opt), momentum_buffer_tree(reference, optimizer), what="momentum.")
