"""Training losses: the angle loss of the viewpoint head and PoseNCE, PoseContrast's pose-aware contrastive loss."""

import jax
import jax.numpy as jnp

from pcjax.geometry import geodesic_distance
from pcjax.pose import ANGLE_NAMES, encode_bins

DELTA_SCALE = 5.0
_WEIGHT_OF_DISTANCE = {
    "linear": lambda d: d,
    "sqrt": jnp.sqrt,
    "square": jnp.square,
    "sin": lambda d: jnp.abs(jnp.sin(jnp.pi * d)),
    "sinsin": lambda d: jnp.square(jnp.sin(jnp.pi * d)),
}
WEIGHTINGS = (*_WEIGHT_OF_DISTANCE, "uniform")


def _smooth_l1(x):
    """Elementwise smooth-L1 (Huber with beta = 1, torch's default): 0.5 x² if |x| < 1 else |x| - 0.5."""
    absolute = jnp.abs(x)
    return jnp.where(absolute < 1.0, 0.5 * x * x, absolute - 0.5)


def angle_loss(outputs, angles_deg):
    """Head outputs dict and (N, 3) dataset degrees -> scalar float32 loss.

    Sum over the three angles of the mean cross-entropy on the ground-truth bin, plus
    SmoothL1(5 · offset predicted in the ground-truth bin, 5 · true offset) averaged over N x 3 (the reference's loss).
    """
    bins, offsets = encode_bins(angles_deg)
    cross_entropy = 0.0
    predicted_offsets = []
    for column, name in enumerate(ANGLE_NAMES):
        scores = outputs[f"cls_{name}"].astype(jnp.float32)
        gt_bin = bins[:, column, None]
        gt_score = jnp.take_along_axis(scores, gt_bin, axis=-1)[:, 0]
        cross_entropy = cross_entropy + jnp.mean(jax.nn.logsumexp(scores, axis=-1) - gt_score)
        reg = outputs[f"reg_{name}"].astype(jnp.float32)
        predicted_offsets.append(jnp.take_along_axis(reg, gt_bin, axis=-1)[:, 0])
    delta = DELTA_SCALE * (jnp.stack(predicted_offsets, -1) - offsets)
    return cross_entropy + jnp.mean(_smooth_l1(delta))


def _normalize(x, eps=1e-12):
    """L2-normalise rows of (N, D) as torch's F.normalize (norm clamped at eps), with finite gradients at 0."""
    return x * jax.lax.rsqrt(jnp.maximum(jnp.sum(x * x, axis=-1, keepdims=True), eps * eps))


def _log_weights(distance, weighting, is_self):
    """(n, K) normalised pose distance d = Δ/π in [0, 1] -> (n, K) log of the negative weights (-inf where 0)."""
    if weighting == "uniform":
        return jnp.where(is_self, -jnp.inf, 0.0)
    weight = _WEIGHT_OF_DISTANCE[weighting](distance)
    positive = weight > 0
    return jnp.where(positive, jnp.log(jnp.where(positive, weight, 1.0)), -jnp.inf)


def pose_nce(query, positive, rotations, tau=0.5, weighting="linear", axis_name=None):
    """PoseNCE: (N, D) queries, (N, D) positives, (N, 3, 3) rotations of the queries -> scalar float32.

    L = mean_i -log( e^{q_i·p_i/τ} / (e^{q_i·p_i/τ} + Σ_k w(d(R_i, R_k)) e^{q_i·q_k/τ}) ), features L2-normalised,
    k over all queries of the (global) batch, d = geodesic angle / π (exactly 0 for equal rotations, so the query
    itself never counts). weighting: w = d ("linear"), √d, d², |sin πd|, sin² πd, or "uniform" (w = 1 for k ≠ i:
    InfoNCE with the other queries as negatives). Computed in float32 log space (logsumexp with log-weights).

    Under pmap pass axis_name: queries and rotations are gathered over the axis as keys, and the result is the mean
    over this device's queries, so its pmean over devices equals the one-device value on the whole batch.
    """
    if weighting not in WEIGHTINGS:
        raise ValueError(f"pose_nce: unknown weighting {weighting!r}, expected one of {WEIGHTINGS}")
    query = _normalize(jnp.asarray(query, jnp.float32))
    positive = _normalize(jnp.asarray(positive, jnp.float32))
    rotations = jnp.asarray(rotations, jnp.float32)
    local_count = query.shape[0]
    if axis_name is None:
        keys, key_rotations, first_index = query, rotations, 0
    else:
        keys = jax.lax.all_gather(query, axis_name, tiled=True)
        key_rotations = jax.lax.all_gather(rotations, axis_name, tiled=True)
        first_index = jax.lax.axis_index(axis_name) * local_count

    positive_logit = jnp.sum(query * positive, axis=-1) / tau
    key_logits = jnp.matmul(query, keys.T, precision=jax.lax.Precision.HIGHEST) / tau
    distance = geodesic_distance(rotations[:, None], key_rotations[None, :]) / jnp.pi
    is_self = (first_index + jnp.arange(local_count))[:, None] == jnp.arange(keys.shape[0])[None, :]
    # -log(e^pos / (e^pos + Σ_k w_k e^{l_k})) = log(1 + Σ_k e^{log w_k + l_k - pos}): exactly 0 without negatives.
    relative_terms = _log_weights(distance, weighting, is_self) + key_logits - positive_logit[:, None]
    all_terms = jnp.concatenate([jnp.zeros((local_count, 1), jnp.float32), relative_terms], axis=-1)
    return jnp.mean(jax.nn.logsumexp(all_terms, axis=-1))
