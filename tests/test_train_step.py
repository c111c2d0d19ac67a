"""The training step against a PyTorch version of the reference recipe (reference/torch_recipe.py), across devices,
frozen and in bf16."""

import functools

import jax
import numpy as np
import optax
import pytest
import torch

from pcjax import moco, model, onednn, pose
from pcjax import train_step as ts
from pcjax.data import loader
from reference.torch_models import random_head, random_resnet
from reference.torch_recipe import torch_batch, torch_step, torch_trees
from tests.support.conv_checks import needs_onednn, needs_onednn_bf16
from tests.support.jaxprs import PRODUCTS, all_eqns

ARCH, SIZE, B = "resnet18", 32, 4
LR, LR_FEAT = 1e-3, 5e-4
# Tolerances of the two-step comparison, which runs both networks in float64 (the losses stay float32 on the pcjax
# side). Loss and gradient norm: relative. Parameters after each of two Adam steps: 1e-6 absolute (0.1 % of one
# update, lr = 1e-3) plus Adam's sensitivity to a gradient error of GRAD_EPS · rms (see assert_params_close); the
# second update m̂/√v̂ mixes two gradients, so it checks their values, not only their signs. Batch-norm running
# statistics: relative to each tensor's scale. Why float64: in float32 the gradients of this ResNet-18 are
# themselves ~1e-3 · rms away from the exact ones in layer4 (torch and pcjax alike, measured against float64),
# and a pre-activation within float32 rounding of a ReLU kink (one was at -8e-7 here) can take either branch,
# moving one channel's gradient by 5 % of rms; Adam turns such noise on near-zero components into whole-step
# differences. In float64 neither happens, so the comparison checks the recipe, not rounding luck; the float32 step
# is compared on loss and gradient norm (test_float32_step_matches_torch_loss_and_gradient_norm).
LOSS_RTOL, GRAD_NORM_RTOL, PARAM_ATOL, STATE_RTOL, GRAD_EPS = 2e-5, 1e-4, 1e-6, 1e-4, 1e-4
PRE_BN_BIASES = ("head.compress.0.bias", "head.compress.3.bias", "head.compress.6.bias")


def torch_gradient_scales(encoder, head, params_before):
    """Per component of the last torch backward: (|g + wd·p|, rms of g's nonzero entries in its tensor, g == 0)."""
    before = model.flatten(params_before)
    flat = {}
    for name, module in (("encoder", encoder), ("head", head)):
        for key, p in module.named_parameters():
            if key.startswith("fc."):
                continue
            g = np.zeros(p.shape, np.float32) if p.grad is None else p.grad.numpy().copy()
            g = g.transpose(2, 3, 1, 0) if g.ndim == 4 else g.T if g.ndim == 2 else g
            rms = np.sqrt(np.mean(np.square(g[g != 0], dtype=np.float64))) if g.any() else 0.0
            flat[f"{name}.{key}"] = (np.abs(g + 5e-4 * before[f"{name}.{key}"]), np.full(g.shape, rms), g == 0)
    return {k: v for k, v in flat.items()}


def merge_scales(old, new):
    """Scales over several steps: largest |g_total| and rms, zero only if zero at every step."""
    if old is None:
        return new
    return {k: (np.maximum(old[k][0], v[0]), np.maximum(old[k][1], v[1]), old[k][2] & v[2]) for k, v in new.items()}


def torch_models(seed=0, dtype=torch.float32):
    encoder = random_resnet(ARCH, seed=seed).to(dtype)
    head = random_head(encoder.feature_dim, seed=seed + 1).to(dtype)
    return (encoder, head, *torch_trees(encoder, head))


def torch_batch64(batch):
    return {k: v.double() if v.is_floating_point() else v for k, v in torch_batch(batch).items()}


def torch_optimizers(encoder, head, *, frozen=False):
    opts = [torch.optim.Adam(head.parameters(), lr=LR, betas=(0.9, 0.999), eps=1e-8, weight_decay=5e-4)]
    if frozen:
        for p in encoder.parameters():
            p.requires_grad_(False)
    else:
        opts.append(torch.optim.Adam(encoder.parameters(), lr=LR_FEAT, betas=(0.9, 0.999), eps=1e-8, weight_decay=5e-4))
    return opts


# -------------------------------------------------------------------------------------------------- helpers


def random_batch(rng, b=B, size=SIZE, views=3):
    low, high = np.array([0.0, -85.0, -175.0]), np.array([360.0, 85.0, 175.0])
    return {
        "views": rng.normal(size=(views, b, size, size, 3)).astype(np.float32),
        "angles": rng.uniform(low, high, size=(views, b, 3)).astype(np.float32),
        "positive": rng.normal(size=(b, size, size, 3)).astype(np.float32),
    }


@functools.cache
def jitted_step(lr_feat=LR_FEAT, precision="f32"):
    optimizer = ts.make_optimizer(lr=LR, lr_feat=lr_feat, decay_step=100)
    config = ts.StepConfig(freeze_encoder=lr_feat == 0, precision=precision)
    step = jax.jit(lambda p, s, o, b: ts.train_step(p, s, o, b, optimizer=optimizer, config=config))
    return optimizer, step


def assert_trees_close(got, want, *, atol=0.0, rtol_scale=0.0, what=""):
    flat_got, flat_want = model.flatten(got), model.flatten(want)
    assert flat_got.keys() == flat_want.keys()
    for key in flat_want:
        g, w = np.asarray(flat_got[key], np.float64), np.asarray(flat_want[key], np.float64)
        assert g.shape == w.shape, key
        bound = atol + rtol_scale * max(np.max(np.abs(w)), 1e-12)
        err = np.max(np.abs(g - w))
        assert err <= bound, f"{what}{key}: max difference {err:.3g} > {bound:.3g}"


def assert_params_close(got, want, scales, lrs):
    """Parameters within PARAM_ATOL plus Adam's float32 sensitivity, which is large only for rare components.

    Adam's update lr · m̂ / (√v̂ + eps) is scale-free in the gradient g: an error δg moves it by about
    lr · δg / |g|. With backward passes that agree to GRAD_EPS · rms(g) per tensor (float32, different kernels),
    a component may differ by PARAM_ATOL + lr · GRAD_EPS · rms / |g|; that bound is loose (> lr / 10) only for
    components whose gradient is within 1e-3·rms of 0, which must stay rare (< 1 %). Components with g exactly 0
    (e.g. off-centre taps of 3x3 kernels on 1x1 maps) get the deterministic weight-decay update: PARAM_ATOL.
    The head's Linear biases feeding batch norm have no true gradient (batch norm in train mode cancels them),
    only rounding noise next to the weight-decay term, so Adam moves them by noise-driven amounts: they are only
    held to one step's worth of movement (2·lr); the loss, which they cannot change, is compared instead.
    """
    flat_got, flat_want = model.flatten(got), model.flatten(want)
    assert flat_got.keys() == flat_want.keys() == scales.keys()
    loose = total = 0
    for key, w in flat_want.items():
        g_total, rms, zero = scales[key]
        lr = lrs[key.split(".")[0]]
        bound = PARAM_ATOL + np.where(zero, 0.0, lr * GRAD_EPS * rms / np.maximum(g_total, 1e-30))
        if key in PRE_BN_BIASES:  # gradient 0 analytically (batch norm removes the mean): only rounding noise
            bound = np.maximum(bound, 2 * lr)
        err = np.abs(np.asarray(flat_got[key], np.float64) - w)
        worst = np.argmax(err - bound)
        assert err.flat[worst] <= bound.flat[worst], (
            f"params.{key}: difference {err.flat[worst]:.3g} > {bound.flat[worst]:.3g}"
        )
        loose, total = loose + np.sum(bound > max(0.1 * lr, PARAM_ATOL)), total + w.size
    assert loose < 1e-2 * total, f"{loose} of {total} components have a loose bound"


# ---------------------------------------------------------------------------------------------------- tests


def test_schedule_follows_reference_epoch_rule():
    # reference: at the start of 0-based epoch e, if (e + 1) % lr_step == 0 set lr = base / 10 (and it stays)
    lr_step, epochs, per_epoch = 12, 15, 7
    low, want = False, []
    for epoch in range(epochs):
        low = low or (epoch + 1) % lr_step == 0
        want += [0.1 if low else 1.0] * per_epoch
    schedule = ts.step_lr(1.0, ts.decay_step_of(lr_step, per_epoch))
    got = [float(schedule(count)) for count in range(epochs * per_epoch)]
    np.testing.assert_allclose(got, want, rtol=1e-7)


@pytest.mark.parametrize("lr_feat", [2e-3, 0.0])
def test_optimizer_matches_torch_adam_with_l2_and_step_decay(lr_feat):
    rng = np.random.default_rng(1)
    shapes = {"encoder": {"conv": (3, 3, 2, 4), "bn": (4,)}, "head": {"fc": (4, 5), "b": (5,)}}
    params = jax.tree.map(
        lambda s: rng.normal(size=s).astype(np.float32), shapes, is_leaf=lambda x: isinstance(x, tuple)
    )
    torch_params = {k: {n: torch.tensor(v, requires_grad=True) for n, v in sub.items()} for k, sub in params.items()}
    lr, decay_step, steps = 1e-2, 3, 6
    groups = [("head", lr)] + ([("encoder", lr_feat)] if lr_feat else [])
    torch_opts = [torch.optim.Adam(torch_params[g].values(), lr=r, weight_decay=5e-4) for g, r in groups]
    optimizer = ts.make_optimizer(lr=lr, lr_feat=lr_feat, decay_step=decay_step)
    opt_state = optimizer.init(params)
    for step in range(steps):
        grads = jax.tree.map(lambda p: rng.normal(size=p.shape).astype(np.float32), params)
        if step == decay_step:  # the reference's adjust_learning_rate
            for opt, (_, r) in zip(torch_opts, groups, strict=True):
                for group in opt.param_groups:
                    group["lr"] = r * 0.1
        for opt, (g, _) in zip(torch_opts, groups, strict=True):
            for name, tensor in torch_params[g].items():
                tensor.grad = torch.from_numpy(grads[g][name])
            opt.step()
        updates, opt_state = optimizer.update(grads, opt_state, params)
        params = jax.tree.map(lambda p, u: np.asarray(p + u), params, updates)
    want = {k: {n: t.detach().numpy() for n, t in sub.items()} for k, sub in torch_params.items()}
    assert_trees_close(params, want, atol=1e-6)
    if not lr_feat:
        assert all(
            np.array_equal(params["encoder"][n], torch_params["encoder"][n].detach().numpy()) for n in shapes["encoder"]
        )


@pytest.mark.slow
@pytest.mark.parametrize("frozen", [False, True])
def test_two_steps_match_torch_recipe(frozen):
    """Two steps of the recipe, pcjax (precision "f64") against torch in float64, on the same weights and batches."""
    rng = np.random.default_rng(2)
    with jax.enable_x64(True):
        encoder, head, params, state = torch_models(seed=3, dtype=torch.float64)
        optimizers = torch_optimizers(encoder, head, frozen=frozen)
        optimizer, step = jitted_step(lr_feat=0.0 if frozen else LR_FEAT, precision="f64")
        opt_state = optimizer.init(params)
        start_encoder = jax.tree.map(np.array, (params["encoder"], state["encoder"]))
        scales = None
        for _ in range(2):
            batch = random_batch(rng)
            before = jax.tree.map(np.array, params)
            want_loss, want_acc, want_grad_norm = torch_step(
                encoder, head, optimizers, torch_batch64(batch), frozen=frozen
            )
            params, state, opt_state, metrics = step(params, state, opt_state, batch)
            np.testing.assert_allclose(float(metrics["loss"]), want_loss, rtol=LOSS_RTOL)
            np.testing.assert_allclose(float(metrics["grad_norm"]), want_grad_norm, rtol=GRAD_NORM_RTOL)
            assert float(metrics["acc30"]) == pytest.approx(want_acc, abs=1e-6)
            assert float(metrics["finite"]) == 1.0

            scales = merge_scales(scales, torch_gradient_scales(encoder, head, before))
            want_params, want_state = torch_trees(encoder, head)
            assert_params_close(params, want_params, scales, {"encoder": 0.0 if frozen else LR_FEAT, "head": LR})
            assert_trees_close(state, want_state, rtol_scale=STATE_RTOL, what="state.")
            # continue both from torch's parameters, so that the few noise-level components cannot compound
            params = jax.tree.map(jax.numpy.asarray, want_params)
        if frozen:  # no update, no weight decay, eval-mode batch norm: bit-identical encoder
            for got, start in zip(
                jax.tree.leaves((params["encoder"], state["encoder"])), jax.tree.leaves(start_encoder), strict=True
            ):
                np.testing.assert_array_equal(np.asarray(got), start)


@pytest.mark.slow
def test_float32_step_matches_torch_loss_and_gradient_norm():
    """The float32 step (the default, fast conv paths included) against torch in float32: loss, accuracy and total
    gradient norm, which float32 rounding moves by far less than their tolerances."""
    rng = np.random.default_rng(2)
    encoder, head, params, state = torch_models(seed=3)
    optimizers = torch_optimizers(encoder, head)
    optimizer, step = jitted_step()
    batch = random_batch(rng)
    want_loss, want_acc, want_grad_norm = torch_step(encoder, head, optimizers, torch_batch(batch))
    metrics = step(params, state, optimizer.init(params), batch)[3]
    np.testing.assert_allclose(float(metrics["loss"]), want_loss, rtol=LOSS_RTOL)
    np.testing.assert_allclose(float(metrics["grad_norm"]), want_grad_norm, rtol=GRAD_NORM_RTOL)
    assert float(metrics["acc30"]) == pytest.approx(want_acc, abs=1e-6)


# The two-device comparison runs in float64 (the losses stay float32), where it is a check of the logic alone:
# measured, every tensor's gradient within 5.5e-9 of its largest component of the one-device one, and the loss within
# 3.3e-8. In float32 the same comparison gave up to 3.1e-5 (head.fc_reg_inp.bias), with oneDNN's convolutions and
# with XLA's alike: batch norm over the small maps of layer4 and over the head's 64 samples amplifies the rounding
# of kernels that block a batch of 32 differently from one of 64, which no reordering of one batch shows (an earlier
# bound of 4x the reversed-batch noise failed at 1.2x without oneDNN). A wrong collective moves some tensor's gradient
# by far more, in both precisions (measured): PoseNCE keys of one device only, 1.6e-2 of its largest component;
# batch-norm statistics of one device, 2.0. So: float64 to 1e-6 of each tensor's largest gradient component, and
# float32, the default paths, to 1e-3.
TWO_DEVICE_SIZE = 64
TWO_DEVICE_RTOL = {"f64": 1e-6, "f32": 1e-3}


@pytest.mark.slow
@pytest.mark.parametrize("precision", ["f64", "f32"])
def test_two_devices_take_the_one_device_step(precision):
    """pmap over 2 devices (global batch norm, gathered PoseNCE keys, pmean'd gradients) = 1 device, whole batch.

    Plain SGD with lr 1 makes the parameter change equal to the gradient, so parameters compare gradients (Adam
    would hide them behind its sign-like first update). Tolerance per tensor: TWO_DEVICE_RTOL of its largest
    gradient component. The head's Linear biases feeding batch norm have an analytic gradient of 0 (pure rounding
    noise) and are left out. Metrics and batch-norm statistics: the same relative tolerance, at least 1e-5.
    """
    assert jax.local_device_count() >= 2, "conftest should give two CPU devices"
    rtol = TWO_DEVICE_RTOL[precision]
    with jax.enable_x64(precision == "f64"):
        rng = np.random.default_rng(4)
        _, _, params, state = torch_models(seed=5, dtype=torch.float64 if precision == "f64" else torch.float32)
        optimizer, config = optax.sgd(1.0), ts.StepConfig(precision=precision)
        opt_state = optimizer.init(params)
        batch = random_batch(rng, size=TWO_DEVICE_SIZE)
        one = jax.jit(lambda p, s, o, b: ts.train_step(p, s, o, b, optimizer=optimizer, config=config))
        want_params, want_state, _, want_metrics = jax.tree.map(np.asarray, one(params, state, opt_state, batch))

        views = ("original", "flipped", "rotated")
        loader_like = {name: batch["views"][k] for k, name in enumerate(views)}
        loader_like.update({f"angles_{name}": batch["angles"][k] for k, name in enumerate(views)})
        loader_like["positive"] = batch["positive"]
        devices = jax.local_devices()[:2]
        two = ts.pmap_train_step(optimizer, config)
        got = two(*ts.replicate((params, state, opt_state), devices), ts.device_batch(loader_like, 2))
        got_params, got_state, _, got_metrics = ts.unreplicate(got)
    for name in ("loss", "loss_angle", "loss_nce", "acc30", "grad_norm"):
        np.testing.assert_allclose(got_metrics[name], want_metrics[name], rtol=max(rtol, 1e-5), err_msg=name)
    start = model.flatten(jax.tree.map(np.asarray, params))
    got_flat, want_flat = model.flatten(got_params), model.flatten(want_params)
    for key in start:
        if key in PRE_BN_BIASES:
            continue
        want_grad = start[key] - want_flat[key]
        err = np.max(np.abs(got_flat[key] - want_flat[key]))
        bound = rtol * np.max(np.abs(want_grad))
        assert err <= bound, f"gradient of {key}: 2 devices differ by {err:.3g} > {bound:.3g} ({precision})"
    assert_trees_close(got_state, want_state, rtol_scale=max(rtol, 1e-5), what="state.")


@pytest.mark.slow
def test_bf16_runs_the_network_in_bf16_and_keeps_float32_params_and_optimiser():
    rng = np.random.default_rng(6)
    _, _, params, state = torch_models(seed=7)
    batch = random_batch(rng)
    optimizer, step32 = jitted_step()
    opt_state = optimizer.init(params)
    config16 = ts.StepConfig(precision="bf16")

    # every convolution (lax convolution, oneDNN's ffi_call where the CPU has native bf16, or dot_general for the
    # CPU's 1x1 and small-map paths) and every linear layer of the network sees bf16 operands; the only float32
    # products are PoseNCE's similarities
    jaxpr = jax.make_jaxpr(lambda p, s, b: ts.loss_fn(p, s, b, config16))(params, state, batch)
    products = [e for e in all_eqns(jaxpr.jaxpr) if e.primitive.name in PRODUCTS]
    in_bf16 = [e for e in products if all(v.aval.dtype == jax.numpy.bfloat16 for v in e.invars)]
    assert len(in_bf16) == 2 * 20 + 9  # resnet18's 20 convolutions in both passes, the head's 9 linear layers
    assert all(v.aval.dtype == np.float32 for e in products if e not in in_bf16 for v in e.invars)
    # the step's outputs: float32 params, state and optimiser moments (traced only, not compiled)
    shapes = jax.eval_shape(
        lambda *a: ts.train_step(*a, optimizer=optimizer, config=config16), params, state, opt_state, batch
    )
    for leaf in jax.tree.leaves(shapes[:3]):
        assert leaf.dtype in (np.float32, np.int32), leaf.dtype
    assert shapes[3]["loss"].dtype == np.float32
    # bf16 keeps 8 bits of mantissa: the loss agrees with float32 to about 1 %
    loss16, _ = jax.jit(lambda p, s, b: ts.loss_fn(p, s, b, config16))(params, state, batch)
    loss32 = step32(params, state, opt_state, batch)[3]["loss"]
    np.testing.assert_allclose(float(loss16), float(loss32), rtol=2e-2)


# bfloat16 keeps 8 significant bits, and at a random initialisation on noise images this ResNet-18's gradient is a
# sum of large cancelling terms: torch's own autocast step lands at a cosine of about 0.82 (convolutions), 0.84
# (batch norm) and 0.90 (head) from its float32 gradient. pcjax's bf16 step must be as close to the float32 gradient
# as that, within BF16_COSINE_MARGIN (measured: 0.01 better to 0.03 worse, XLA or oneDNN convolutions), and its
# loss within BF16_LOSS_RTOL of torch's autocast loss (measured 2e-3).
BF16_COSINE_MARGIN, BF16_LOSS_RTOL = 0.06, 1e-2
GRADIENT_GROUPS = {"convolutions": ".conv", "batch norm": ".bn", "head": "head."}


def torch_gradients(encoder, head):
    """The .grad of every parameter after a torch backward, flat and in pcjax's layout (float64)."""
    flat = {}
    for name, module in (("encoder", encoder), ("head", head)):
        for key, p in module.named_parameters():
            if p.grad is not None and not key.startswith("fc."):
                g = p.grad.double().numpy()
                flat[f"{name}.{key}"] = g.transpose(2, 3, 1, 0) if g.ndim == 4 else g.T if g.ndim == 2 else g
    return flat


def torch_loss_and_gradients(batch, *, bf16):
    encoder, head, _, _ = torch_models(seed=9)
    loss, _, _ = torch_step(encoder, head, torch_optimizers(encoder, head), torch_batch(batch), bf16=bf16)
    return loss, torch_gradients(encoder, head)


def group_cosines(got, want):
    """{group: cosine between got's and want's gradients of that group's tensors, concatenated} (GRADIENT_GROUPS;
    the head's Linear biases before batch norm, whose true gradient is 0, left out)."""
    cosines = {}
    for group, part in GRADIENT_GROUPS.items():
        keys = [k for k in sorted(want) if part in k and k not in PRE_BN_BIASES]
        a, b = (np.concatenate([np.ravel(g[k]) for k in keys]) for g in (got, want))
        cosines[group] = float(a @ b / np.sqrt((a @ a) * (b @ b)))
    return cosines


@pytest.mark.slow
@pytest.mark.parametrize("convolutions", ["default", pytest.param("onednn", marks=[needs_onednn, needs_onednn_bf16])])
def test_bf16_step_matches_torch_autocast_on_loss_and_gradient_directions(convolutions, monkeypatch):
    """pcjax's bf16 gradient against torch's CPU bf16 autocast step (reference/torch_recipe.torch_step) on the same
    weights and batch, with bf16 convolutions on this machine's default path or forced onto oneDNN's bf16 kernels
    (emulated where the CPU lacks AVX512-BF16/AMX: the same arithmetic, slower)."""
    if convolutions == "onednn":
        monkeypatch.setattr(onednn, "bf16_isa", lambda: "forced by the test")
    rng = np.random.default_rng(8)
    _, _, params, state = torch_models(seed=9)
    batch = random_batch(rng)
    config16 = ts.StepConfig(precision="bf16")
    grad_fn = jax.jit(jax.value_and_grad(lambda p: ts.loss_fn(p, state, batch, config16), has_aux=True))
    jaxpr = jax.make_jaxpr(lambda p: ts.loss_fn(p, state, batch, config16))(params)
    assert any(e.primitive.name == "ffi_call" for e in all_eqns(jaxpr.jaxpr)) == onednn.runs(jax.numpy.bfloat16)
    (loss16, _), grads16 = grad_fn(params)
    grads16 = {k: np.asarray(v, np.float64) for k, v in model.flatten(grads16).items()}
    torch16_loss, torch16 = torch_loss_and_gradients(batch, bf16=True)
    _, torch32 = torch_loss_and_gradients(batch, bf16=False)
    np.testing.assert_allclose(float(loss16), torch16_loss, rtol=BF16_LOSS_RTOL)
    ours, theirs = group_cosines(grads16, torch32), group_cosines(torch16, torch32)
    for group in GRADIENT_GROUPS:
        assert ours[group] >= theirs[group] - BF16_COSINE_MARGIN, (group, ours, theirs)


def test_device_batch_splits_each_view_per_device():
    rng = np.random.default_rng(8)
    names = ("original", "flipped", "rotated", "positive")
    batch = {n: rng.normal(size=(6, 4, 4, 3)).astype(np.float32) for n in names}
    batch.update({f"angles_{n}": rng.normal(size=(6, 3)).astype(np.float32) for n in names[:3]})
    del batch["flipped"], batch["angles_flipped"]  # the loader's batch with flip off: the views are the batch's
    out = ts.device_batch(batch, 2)
    assert out["views"].shape == (2, 2, 3, 4, 4, 3)
    np.testing.assert_array_equal(out["views"][1, 0], batch["original"][3:])
    np.testing.assert_array_equal(out["views"][1, 1], batch["rotated"][3:])
    np.testing.assert_array_equal(out["angles"][0, 1], batch["angles_rotated"][:3])
    np.testing.assert_array_equal(out["positive"][1], batch["positive"][3:])


def test_the_batch_size_split_is_checked_once_naming_the_flag():
    assert loader.local_batch(12, 2, 3) == 6
    with pytest.raises(ValueError, match=r"^--bs 6 must split evenly over 1 processes x 4 local devices$"):
        loader.local_batch(6, 1, 4)


def test_replicate_roundtrip():
    tree = {"a": np.arange(6.0, dtype=np.float32).reshape(2, 3), "b": {"c": np.int32(7)}}
    replicated = ts.replicate(tree)
    assert replicated["a"].shape == (jax.local_device_count(), 2, 3)
    back = ts.unreplicate(replicated)
    np.testing.assert_array_equal(back["a"], tree["a"])
    assert back["b"]["c"] == 7


@pytest.mark.parametrize("frozen", [False, True])
def test_the_carry_and_batch_shapes_are_those_of_the_arrays_the_step_gets(frozen):
    """recipe_carry_shapes and device_batch_shapes (what training.setup loads the exported step for, before any
    array exists): the shapes, dtypes and shardings of replicate's and device_batch's results."""
    devices = jax.local_devices()[:1]
    params, state = jax.jit(model.init, static_argnums=1)(jax.random.key(3), "resnet18")
    lr_feat = 0.0 if frozen else 1e-3
    optimizer, _ = ts.recipe_step(lr=1e-3, lr_feat=lr_feat, decay_step=7, config=ts.StepConfig())
    arrays = ts.replicate((params, state, optimizer.init(params)), devices)
    shapes = ts.recipe_carry_shapes(params, state, lr_feat=lr_feat, devices=devices)
    assert jax.tree.structure(shapes) == jax.tree.structure(arrays)
    for got, want in zip(jax.tree.leaves(shapes), jax.tree.leaves(arrays), strict=True):
        assert (got.shape, got.dtype, got.sharding) == (want.shape, want.dtype, want.sharding)

    rng = np.random.default_rng(3)
    for flip, rot in ((True, 15.0), (False, 15.0), (True, 0.0), (False, 0.0)):
        views = pose.pose_views(flip=flip, rot=rot)
        batch = {n: rng.normal(size=(4, 24, 24, 3)).astype(np.float32) for n in (*views, "positive")}
        batch.update({f"angles_{n}": rng.normal(size=(4, 3)).astype(np.float32) for n in views})
        want = ts.device_batch(batch, 2)
        got = ts.device_batch_shapes(4, 24, views, 2)
        assert {k: (v.shape, v.dtype) for k, v in got.items()} == {k: (v.shape, v.dtype) for k, v in want.items()}


def test_global_norm_is_the_norm_of_all_leaves_together():
    """Against numpy in float64 over leaves of several shapes and dtypes (float32 reduction: rtol 1e-6)."""
    rng = np.random.default_rng(7)
    tree = {
        "w": rng.normal(size=(3, 3, 8, 16)).astype(np.float32),
        "b": [rng.normal(size=(16,)).astype(np.float32), np.float32(rng.normal())],
        "h": jax.numpy.asarray(rng.normal(size=(5, 7)), jax.numpy.bfloat16),
    }
    want = np.sqrt(sum(np.sum(np.square(np.asarray(x, np.float64))) for x in jax.tree.leaves(tree)))
    got = jax.jit(ts.global_norm)(tree)
    assert got.dtype == np.float32
    np.testing.assert_allclose(float(got), want, rtol=1e-6)


@pytest.mark.parametrize(
    "optimizer",
    [
        ts.make_optimizer(lr=1e-3, lr_feat=5e-4, decay_step=37),
        ts.make_optimizer(lr=2e-3, lr_feat=0.0, decay_step=ts.NEVER),
        moco.sgd(0.03, steps_per_epoch=11, epochs=5),
    ],
    ids=["recipe", "frozen-encoder", "moco-sgd"],
)
def test_initial_opt_state_equals_the_optimisers_own_init(optimizer):
    """The host-built state has optimizer.init's tree, shapes, dtypes and values (random, nonzero parameters)."""
    params = jax.tree.map(np.asarray, model.init(jax.random.key(3), ARCH)[0])
    got, want = ts.initial_opt_state(optimizer, params), jax.jit(optimizer.init)(params)
    got_leaves, got_tree = jax.tree.flatten(got)
    want_leaves, want_tree = jax.tree.flatten(want)
    assert got_tree == want_tree
    for a, b in zip(got_leaves, want_leaves, strict=True):
        assert isinstance(a, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape
        np.testing.assert_array_equal(a, np.asarray(b))
