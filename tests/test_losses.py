"""pcjax.losses against plain float64 numpy versions of the formulas (and torch for the reference's exact losses)."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from pcjax.losses import WEIGHTINGS, angle_loss, pose_nce
from pcjax.pose import NUM_BINS

NAMES = ("azi", "ele", "inp")
jitted_angle_loss = jax.jit(angle_loss)


# ---------------------------------------------------------------- angle loss


def random_outputs(rng, n):
    return {
        f"{kind}_{name}": rng.normal(scale=2.0, size=(n, NUM_BINS[name])).astype(np.float32)
        for kind in ("cls", "reg")
        for name in NAMES
    }


def random_angles(rng, n):
    return np.stack([rng.uniform(0, 360, n), rng.uniform(-90, 90, n), rng.uniform(-180, 180, n)], -1)


def numpy_angle_loss(outputs, angles_deg):
    """Float64 transcription of the angle loss (docs/conventions.md, section 5, for the bins): CE on the GT bin +
    SmoothL1(5·δ̂, 5·δ) averaged over N x 3."""
    a, e, i = np.asarray(angles_deg, np.float64).T
    coordinates = np.stack([np.mod(360.0 - a, 360.0), e + 90.0, np.mod(i + 180.0, 360.0)], -1)
    gt_bins = np.floor(coordinates / 15.0).astype(int)
    offsets = np.mod(coordinates, 15.0) / 15.0
    rows = np.arange(len(a))
    cross_entropy, predicted = 0.0, []
    for column, name in enumerate(NAMES):
        scores = outputs[f"cls_{name}"].astype(np.float64)
        top = scores.max(axis=1, keepdims=True)
        log_softmax = scores - top - np.log(np.sum(np.exp(scores - top), axis=1, keepdims=True))
        cross_entropy -= np.mean(log_softmax[rows, gt_bins[:, column]])
        predicted.append(outputs[f"reg_{name}"].astype(np.float64)[rows, gt_bins[:, column]])
    x = 5.0 * np.stack(predicted, -1) - 5.0 * offsets
    return cross_entropy + np.mean(np.where(np.abs(x) < 1.0, 0.5 * x * x, np.abs(x) - 0.5))


def test_angle_loss_matches_numpy():
    rng = np.random.default_rng()
    outputs, angles = random_outputs(rng, 16), random_angles(rng, 16).astype(np.float32)
    # Offsets near the truth so both branches of the smooth-L1 are exercised.
    for name in NAMES:
        outputs[f"reg_{name}"] = rng.uniform(-0.3, 1.3, outputs[f"reg_{name}"].shape).astype(np.float32)
    got = float(jitted_angle_loss(outputs, angles))
    assert got == pytest.approx(numpy_angle_loss(outputs, angles.astype(np.float64)), rel=1e-5)


def test_angle_loss_equals_reference_torch_losses_on_integer_labels():
    """With integer-degree labels (where the reference's truncation changes nothing) it is the reference's loss."""
    rng = np.random.default_rng()
    outputs = random_outputs(rng, 12)
    angles = np.stack([rng.integers(0, 360, 12), rng.integers(-89, 90, 12), rng.integers(-180, 181, 12)], -1)
    labels = torch.from_numpy(np.stack([(360 - angles[:, 0]) % 360, angles[:, 1] + 90, (angles[:, 2] + 180) % 360], -1))
    torch_out = {key: torch.from_numpy(value) for key, value in outputs.items()}
    expected = sum(
        torch.nn.CrossEntropyLoss()(torch_out[f"cls_{name}"], labels[:, c] // 15) for c, name in enumerate(NAMES)
    )
    rows = torch.arange(12)
    predicted = torch.stack([torch_out[f"reg_{name}"][rows, labels[:, c] // 15] for c, name in enumerate(NAMES)], 1)
    expected = expected + torch.nn.SmoothL1Loss()(5.0 * predicted, 5.0 * ((labels.float() % 15) / 15))
    assert float(jitted_angle_loss(outputs, angles.astype(np.float32))) == pytest.approx(float(expected), rel=1e-5)


def test_angle_loss_gradient_is_finite_and_matches_finite_differences():
    rng = np.random.default_rng()
    outputs, angles = random_outputs(rng, 4), random_angles(rng, 4).astype(np.float32)
    gradient = jax.jit(jax.grad(angle_loss))(outputs, angles)
    assert all(np.all(np.isfinite(np.asarray(g))) for g in gradient.values())
    h = 1e-4
    for key in ("cls_ele", "reg_inp"):
        index = (1, int(np.argmax(np.abs(np.asarray(gradient[key][1])))))
        plus, minus = dict(outputs), dict(outputs)
        plus[key], minus[key] = outputs[key].astype(np.float64).copy(), outputs[key].astype(np.float64).copy()
        plus[key][index] += h
        minus[key][index] -= h
        angles64 = angles.astype(np.float64)
        numeric = (numpy_angle_loss(plus, angles64) - numpy_angle_loss(minus, angles64)) / (2 * h)
        assert float(gradient[key][index]) == pytest.approx(numeric, rel=1e-3, abs=1e-5)


# ---------------------------------------------------------------- PoseNCE


def numpy_weights(rotations, weighting):
    """(N, 3, 3) float64 -> (N, N) negative weights of PoseNCE, d = geodesic / π from scipy, self at 0."""
    r = Rotation.from_matrix(rotations)
    n = len(r)
    delta = np.array([[(r[i].inv() * r[k]).magnitude() for k in range(n)] for i in range(n)])
    np.fill_diagonal(delta, 0.0)
    d = delta / np.pi
    if weighting == "uniform":
        return 1.0 - np.eye(n)
    return {
        "linear": d,
        "sqrt": np.sqrt(d),
        "square": d**2,
        "sin": np.abs(np.sin(np.pi * d)),
        "sinsin": np.sin(np.pi * d) ** 2,
    }[weighting]


def numpy_pose_nce(query, positive, rotations, tau, weighting, weights=None):
    """Float64 ratio form: mean_i -log(e^{q_i·p_i/τ} / (e^{q_i·p_i/τ} + Σ_k w_ik e^{q_i·q_k/τ}))."""
    weights = numpy_weights(rotations, weighting) if weights is None else weights
    q = query / np.linalg.norm(query, axis=1, keepdims=True)
    p = positive / np.linalg.norm(positive, axis=1, keepdims=True)
    positive_term = np.exp(np.sum(q * p, axis=1) / tau)
    negative_terms = weights * np.exp(q @ q.T / tau)
    return float(np.mean(-np.log(positive_term / (positive_term + negative_terms.sum(axis=1)))))


def random_rotations(rng, n):
    return Rotation.random(n, random_state=rng).as_matrix()


def random_batch(rng, n=8, dim=16):
    return rng.normal(size=(n, dim)), rng.normal(size=(n, dim)), random_rotations(rng, n)


def as_f32(*arrays):
    return tuple(np.asarray(a, np.float32) for a in arrays)


@functools.cache
def jitted_pose_nce(weighting):
    """pose_nce(query, positive, rotations, tau) jitted for one weighting (tau traced, so one compile each)."""
    return jax.jit(lambda query, positive, rotations, tau: pose_nce(query, positive, rotations, tau, weighting))


@pytest.mark.parametrize("weighting", WEIGHTINGS)
@pytest.mark.parametrize("tau", [0.5, 0.05])
def test_pose_nce_matches_numpy(weighting, tau):
    rng = np.random.default_rng()
    query, positive, rotations = (a.astype(np.float32).astype(np.float64) for a in random_batch(rng))
    got = float(jitted_pose_nce(weighting)(*as_f32(query, positive, rotations), tau))
    assert got == pytest.approx(numpy_pose_nce(query, positive, rotations, tau, weighting), rel=2e-5, abs=1e-5)


def test_pose_nce_gradient_matches_finite_differences_of_numpy():
    rng = np.random.default_rng()
    tau, weighting = 0.2, "sqrt"
    query, positive, rotations = (a.astype(np.float32).astype(np.float64) for a in random_batch(rng, n=6, dim=5))
    grad_fn = jax.jit(jax.grad(functools.partial(pose_nce, tau=tau, weighting=weighting), argnums=(0, 1)))
    grad_q, grad_p = grad_fn(*as_f32(query, positive, rotations))
    weights = numpy_weights(rotations, weighting)
    h = 1e-6
    for argument, got in ((0, grad_q), (1, grad_p)):
        numeric = np.zeros_like(query)
        for index in np.ndindex(query.shape):
            plus, minus = [query.copy(), positive.copy()], [query.copy(), positive.copy()]
            plus[argument][index] += h
            minus[argument][index] -= h
            numeric[index] = (
                numpy_pose_nce(*plus, rotations, tau, weighting, weights)
                - numpy_pose_nce(*minus, rotations, tau, weighting, weights)
            ) / (2 * h)
        np.testing.assert_allclose(np.asarray(got), numeric, rtol=1e-3, atol=2e-5)


def test_uniform_weighting_is_textbook_info_nce():
    """InfoNCE as cross-entropy over logits [q_i·q_k]_k with the self column replaced by q_i·p_i (torch)."""
    rng = np.random.default_rng()
    query, positive, _ = random_batch(rng, n=10, dim=12)
    rotations = random_rotations(rng, 10)
    tau = 0.1
    q = torch.nn.functional.normalize(torch.from_numpy(query), dim=1)
    p = torch.nn.functional.normalize(torch.from_numpy(positive), dim=1)
    eye = torch.eye(10, dtype=torch.float64)
    logits = (1 - eye) * (q @ q.T) + eye * (q * p).sum(1, keepdim=True)
    expected = torch.nn.functional.cross_entropy(logits / tau, torch.arange(10))
    got = float(jitted_pose_nce("uniform")(*as_f32(query, positive, rotations), tau))
    assert got == pytest.approx(float(expected), rel=1e-5)


def test_values_and_gradients_finite_for_duplicates_small_tau_bf16():
    rng = np.random.default_rng()
    query, positive, _ = random_batch(rng, n=8, dim=16)
    rotations = np.repeat(random_rotations(rng, 2), 4, axis=0)  # four copies each: d = 0 off the diagonal too
    tau = 0.05

    @jax.jit
    def values_and_grads(q, p, r):
        return {w: jax.value_and_grad(pose_nce, argnums=(0, 1))(q, p, r, tau, w) for w in WEIGHTINGS}

    for dtype in (jnp.float32, jnp.bfloat16):
        q, p = jnp.asarray(query * 30.0, dtype), jnp.asarray(positive * 30.0, dtype)
        for weighting, (value, grads) in values_and_grads(q, p, jnp.asarray(rotations, dtype)).items():
            assert value.dtype == jnp.float32 and np.isfinite(float(value)), weighting
            assert all(np.all(np.isfinite(np.asarray(g, np.float32))) for g in grads), weighting
    inputs = as_f32(query, positive, rotations)
    for weighting, (value, _) in values_and_grads(*inputs).items():
        reference = numpy_pose_nce(*(np.asarray(a, np.float64) for a in inputs), tau, weighting)
        assert float(value) == pytest.approx(reference, rel=2e-5, abs=1e-5), weighting


def test_all_equal_rotations_leave_only_the_positive():
    """Every weight is 0 when all rotations are equal, so the loss is exactly 0 and so is its gradient."""
    rng = np.random.default_rng()
    query, positive, _ = random_batch(rng)
    rotations = np.repeat(random_rotations(rng, 1), 8, axis=0)
    grad_fn = jax.jit(jax.value_and_grad(functools.partial(pose_nce, tau=0.05), argnums=(0, 1)))
    value, grads = grad_fn(*as_f32(query, positive, rotations))
    assert float(value) == 0.0
    assert all(float(jnp.max(jnp.abs(g))) == 0.0 for g in grads)


def test_bf16_inputs_equal_float32_of_the_rounded_values():
    rng = np.random.default_rng()
    query, positive, rotations = random_batch(rng)
    bf16 = [jnp.asarray(a, jnp.bfloat16) for a in (query, positive)]
    loss = jitted_pose_nce("linear")
    got = float(loss(*bf16, jnp.asarray(rotations, jnp.float32), 0.1))
    expected = float(loss(*(b.astype(jnp.float32) for b in bf16), jnp.asarray(rotations, jnp.float32), 0.1))
    assert got == pytest.approx(expected, rel=1e-6)


def test_vmap_over_groups_and_unknown_weighting():
    rng = np.random.default_rng()
    batches = [as_f32(*random_batch(rng, n=4, dim=8)) for _ in range(3)]
    stacked = [np.stack(parts) for parts in zip(*batches, strict=True)]
    got = np.asarray(jax.jit(jax.vmap(functools.partial(pose_nce, tau=0.3)))(*stacked))
    np.testing.assert_allclose(got, [float(jitted_pose_nce("linear")(*b, 0.3)) for b in batches], rtol=1e-6)
    with pytest.raises(ValueError, match="weighting"):
        pose_nce(*batches[0], weighting="cosine")


@pytest.mark.parametrize("weighting", ["linear", "uniform"])
def test_pmap_with_axis_name_equals_single_device_on_whole_batch(weighting):
    devices = jax.local_devices()
    assert len(devices) == 2, "tests/conftest.py forces 2 host devices"
    rng = np.random.default_rng()
    query, positive, rotations = as_f32(*random_batch(rng, n=8, dim=16))
    tau = 0.1
    local = functools.partial(pose_nce, tau=tau, weighting=weighting, axis_name="devices")
    shard = lambda x: x.reshape(2, 4, *x.shape[1:])

    pmeaned = jax.pmap(lambda q, p, r: jax.lax.pmean(local(q, p, r), "devices"), axis_name="devices")
    whole = float(jitted_pose_nce(weighting)(query, positive, rotations, tau))
    np.testing.assert_allclose(np.asarray(pmeaned(shard(query), shard(positive), shard(rotations))), whole, atol=1e-5)

    # Gradients through all_gather: each device's gradient of its local loss, / device count = the global gradient.
    local_grads = jax.pmap(jax.grad(local, argnums=(0, 1)), axis_name="devices")(
        shard(query), shard(positive), shard(rotations)
    )
    global_grads = jax.jit(jax.grad(functools.partial(pose_nce, tau=tau, weighting=weighting), argnums=(0, 1)))(
        query, positive, rotations
    )
    for got, expected in zip(local_grads, global_grads, strict=True):
        np.testing.assert_allclose(np.asarray(got).reshape(8, 16) / 2, np.asarray(expected), atol=1e-5)
