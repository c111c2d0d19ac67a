"""MoCo v2 self-supervised pretraining (He et al. 2020; Chen et al. 2020, "Improved Baselines with Momentum
Contrastive Learning") as pure functions, with the semantics of the official code (facebookresearch/moco).

Trees, named like the official checkpoint's `state_dict` without its "module." prefix:
- params = {"encoder_q": …, "encoder_k": …}: each a ResNet (pcjax.resnet layout) plus "fc": {"0", "2"}, the
  2-layer projection MLP D -> D -> dim (D = 2048 for ResNet-50/101, 512 for ResNet-18/34). Only encoder_q is
  trained by gradient; encoder_k follows it by `momentum_update`.
- state = {"encoder_q": …, "encoder_k": …} batch-norm running statistics, "queue": (K, dim) L2-normalised keys
  (the official (dim, K) buffer transposed, as conversion transposes every 2-D array), "queue_ptr": int32 ().

One step, as the official `MoCo.forward` + `main_moco.train` (docs/pretraining.md):
1. encoder_k <- m·encoder_k + (1 - m)·encoder_q (the query weights before this step's update);
2. q = normalize(encoder_q(query images)), batch norm over this device's samples only;
3. shuffle-BN: the key images are gathered over the device axis, permuted by one permutation shared by all
   devices, each device encodes its slice (per-device batch norm), and the keys are gathered and un-permuted;
4. loss = cross-entropy of [q·k, q·queue] / τ with the positive at index 0, no gradient to keys or queue;
5. gradients averaged over devices (as DistributedDataParallel), SGD with momentum and L2 weight decay;
6. the keys of the global batch, in device order, replace the oldest ones of the queue.
Batch-norm statistics of device 0 are kept on every device (DistributedDataParallel broadcasts rank 0's buffers
before each forward). Floats follow the inputs' dtype (float64 for checks against float64 references).
"""

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from pcjax import model, nn
from pcjax.train_step import global_norm, pmean

AXIS = "batch"
# Defaults of MoCo v2 (Chen et al. 2020; the official main_moco.py flags --mlp --aug-plus --cos --moco-t 0.2)
DIM = 128
QUEUE = 65536
KEY_MOMENTUM = 0.999
TAU = 0.2
LR_PER_256 = 0.03  # lr 0.03 at batch 256, scaled linearly with the batch (the official README)
SGD_MOMENTUM = 0.9
WEIGHT_DECAY = 1e-4
NORMALIZE_EPS = 1e-12  # torch.nn.functional.normalize


# ----------------------------------------------------------------------------------------- the three functions


def normalize(x, eps: float = NORMALIZE_EPS):
    """Rows of x (N, D) divided by max(‖row‖₂, eps), as torch.nn.functional.normalize(x, dim=1)."""
    norm = jnp.sqrt(jnp.sum(jnp.square(x), axis=-1, keepdims=True))
    return x / jnp.maximum(norm, eps)


def _logits(q, k, queue, tau: float):
    """(N, 1 + K) logits of normalised q, k (N, dim) against queue (K, dim): [q_i·k_i, q_i·queue_j] / τ."""
    k, queue = jax.lax.stop_gradient(k), jax.lax.stop_gradient(queue)
    positive = jnp.sum(q * k, axis=1, keepdims=True)
    negative = q @ queue.astype(q.dtype).T
    return jnp.concatenate([positive, negative], axis=1) / tau


def _cross_entropy_at_0(logits):
    return jnp.mean(jax.nn.logsumexp(logits, axis=1) - logits[:, 0])


def contrastive_loss(q, k, queue, tau: float = TAU):
    """InfoNCE of queries q (N, dim) with one positive key each, k (N, dim), and the queue (K, dim) as negatives
    -> scalar, the mean over the N queries of the cross-entropy with the positive at index 0.

    q and k are L2-normalised here; the queue's rows are used as given (the keys `enqueue` stored, normalised).
    No gradient flows to k or the queue (the official keys come from torch.no_grad())."""
    return _cross_entropy_at_0(_logits(normalize(q), normalize(k), queue, tau))


def momentum_update(online, target, m: float = KEY_MOMENTUM):
    """target <- m·target + (1 - m)·online, leaf by leaf (trees of the same structure). No gradient flows."""
    online, target = jax.lax.stop_gradient(online), jax.lax.stop_gradient(target)
    return jax.tree.map(lambda o, t: t * m + o * (1.0 - m), online, target)


def enqueue(queue, ptr, keys):
    """FIFO: keys (N, dim) overwrite rows ptr .. ptr + N - 1 of queue (K, dim) -> (queue, (ptr + N) mod K).

    K must be a multiple of N (the official code asserts the same), so a batch never wraps around the end."""
    size, n = queue.shape[0], keys.shape[0]
    if size % n:
        raise ValueError(f"queue of {size} keys is not a multiple of the {n} keys enqueued per step")
    keys = jax.lax.stop_gradient(keys).astype(queue.dtype)
    ptr = jnp.asarray(ptr, jnp.int32)
    return jax.lax.dynamic_update_slice(queue, keys, (ptr, jnp.zeros((), jnp.int32))), (ptr + n) % size


# -------------------------------------------------------------------------------------------------- shuffle-BN


def _gather(x, axis_name):
    """x (b, ...) of every device along axis_name, concatenated in device order -> (D·b, ...); x itself if None."""
    return x if axis_name is None else jax.lax.all_gather(x, axis_name, tiled=True)


def _this_device(indices, b: int, axis_name):
    """Slice k of length b of indices (D·b,) on device k (all of them without an axis)."""
    if axis_name is None:
        return indices
    return jax.lax.dynamic_slice_in_dim(indices, jax.lax.axis_index(axis_name) * b, b)


def shuffle_permutation(key, n: int):
    """The permutation of the global batch of n samples shuffle-BN draws from key (the same on every device)."""
    return jax.random.permutation(key, n)


def batch_shuffle(x, key, axis_name=None):
    """Gather x (b, ...) over axis_name, permute the global batch by `shuffle_permutation(key, D·b)`, keep this
    device's slice -> (x_shuffled (b, ...), unshuffle (D·b,) int indices for `batch_unshuffle`)."""
    gathered = _gather(x, axis_name)
    perm = shuffle_permutation(key, gathered.shape[0])
    return gathered[_this_device(perm, x.shape[0], axis_name)], jnp.argsort(perm)


def batch_unshuffle(y, unshuffle, axis_name=None):
    """Inverse of `batch_shuffle` on outputs y (b, ...) of the shuffled samples: this device's samples back."""
    return _gather(y, axis_name)[_this_device(unshuffle, y.shape[0], axis_name)]


# --------------------------------------------------------------------------------------------------- the model


def projection_init(key, in_features: int, dim: int = DIM):
    """The MoCo v2 projection MLP fc = Linear(in, in), ReLU, Linear(in, dim), torch's default initialisation.
    Returns params {"0": …, "2": …} (the torch Sequential's indices)."""
    k0, k2 = jax.random.split(key)
    return {"0": nn.linear_init(k0, in_features, in_features)[0], "2": nn.linear_init(k2, in_features, dim)[0]}


def encoder_init(key, arch: str = "resnet50", dim: int = DIM):
    """One MoCo encoder: a random ResNet (reference init) with the projection MLP as "fc". Returns (params, state)."""
    backbone = model.backbone(arch)
    bkey, fkey = jax.random.split(key)
    params, state = backbone.init(bkey, arch)
    return {**params, "fc": projection_init(fkey, backbone.feature_dim(arch), dim)}, state


def init(key, arch: str = "resnet50", *, dim: int = DIM, queue_size: int = QUEUE):
    """MoCo v2 as the official constructor builds it: encoder_k a copy of encoder_q, fresh batch-norm statistics
    for both, a queue of random unit keys, pointer 0. Returns (params, state)."""
    ekey, qkey = jax.random.split(key)
    encoder, bn_state = encoder_init(ekey, arch, dim)
    params = {"encoder_q": encoder, "encoder_k": jax.tree.map(jnp.copy, encoder)}
    state = {
        "encoder_q": bn_state,
        "encoder_k": jax.tree.map(jnp.copy, bn_state),
        "queue": normalize(jax.random.normal(qkey, (queue_size, dim), jnp.float32)),
        "queue_ptr": jnp.zeros((), jnp.int32),
    }
    return params, state


def backbone_of(encoder_params) -> dict:
    """An encoder's params without the projection "fc": a pcjax.model encoder."""
    return {name: value for name, value in encoder_params.items() if name != "fc"}


def encode(params, state, images, *, train: bool = False, axis_name=None):
    """images (N, H, W, 3) -> (projections (N, dim), not normalised; new batch-norm state). Batch norm sees this
    device's images only unless axis_name is given (MoCo passes none: per-device batch norm)."""
    backbone = backbone_of(params)
    module = model.BACKBONES[model.encoder_arch(backbone)]
    feats, new_state = module.apply(backbone, state, images, train=train, axis_name=axis_name)
    hidden = nn.relu(nn.linear(params["fc"]["0"], feats))
    return nn.linear(params["fc"]["2"], hidden), new_state


# ------------------------------------------------------------------------------------------------- optimiser


def cosine_lr(base_lr, steps_per_epoch, epochs):
    """The official cosine schedule, per epoch: lr(count) = base_lr · ½(1 + cos(π · epoch / epochs)) with
    epoch = count // steps_per_epoch, computed in float32 (the same value on the host and in the step)."""

    def lr(count):
        base = jnp.asarray(base_lr, jnp.float32)
        epoch = (jnp.asarray(count) // steps_per_epoch).astype(jnp.float32)
        return base * 0.5 * (1.0 + jnp.cos(jnp.float32(math.pi) * epoch / jnp.asarray(epochs, jnp.float32)))

    return lr


class CosineState(NamedTuple):
    """Update count and the schedule's values, kept in the optimiser state (not compiled into the step)."""

    count: jnp.ndarray  # int32 (), updates done
    base_lr: jnp.ndarray  # float32 ()
    steps_per_epoch: jnp.ndarray  # int32 ()
    epochs: jnp.ndarray  # int32 ()


def scale_by_cosine_lr(base_lr: float, steps_per_epoch: int, epochs: int) -> optax.GradientTransformation:
    """Multiply updates by -cosine_lr(...)(count)."""

    def init_fn(params):
        del params
        return CosineState(
            jnp.zeros((), jnp.int32),
            jnp.asarray(base_lr, jnp.float32),
            jnp.asarray(steps_per_epoch, jnp.int32),
            jnp.asarray(epochs, jnp.int32),
        )

    def update_fn(updates, state, params=None):
        del params
        lr = cosine_lr(state.base_lr, state.steps_per_epoch, state.epochs)(state.count)
        return jax.tree.map(lambda u: -lr.astype(u.dtype) * u, updates), state._replace(
            count=optax.safe_increment(state.count)
        )

    return optax.GradientTransformation(init_fn, update_fn)


def sgd(base_lr: float, steps_per_epoch: int, epochs: int, *, momentum=SGD_MOMENTUM, weight_decay=WEIGHT_DECAY):
    """torch.optim.SGD(lr, momentum, weight_decay) with the cosine schedule: g += wd·p; buf = momentum·buf + g
    (buf = g at the first step); p -= lr·buf. The rate, steps per epoch and epochs live in the state."""
    return optax.chain(
        optax.add_decayed_weights(weight_decay),
        optax.trace(decay=momentum, nesterov=False),
        scale_by_cosine_lr(base_lr, steps_per_epoch, epochs),
    )


def momentum_buffers(opt_state):
    """The SGD momentum buffers (torch's `momentum_buffer`) of an `sgd` state: a tree like params["encoder_q"]."""
    for part in opt_state:
        if isinstance(part, optax.TraceState):
            return part.trace
    raise ValueError("optimiser state holds no momentum buffers (not an sgd(...) state)")


def learning_rate(opt_state) -> float:
    """The rate of the next update of an `sgd` state, on the host."""
    for part in opt_state:
        if isinstance(part, CosineState):
            return float(cosine_lr(part.base_lr, part.steps_per_epoch, part.epochs)(part.count))
    raise ValueError("optimiser state holds no cosine schedule (not an sgd(...) state)")


# ------------------------------------------------------------------------------------------------------ the step


class StepConfig(NamedTuple):
    """Static options of the pretraining step (hashable: part of the compiled function)."""

    tau: float = TAU
    m: float = KEY_MOMENTUM


def loss_fn(q_params, k_params, state, batch, key, config: StepConfig = StepConfig(), axis_name=None):
    """Loss of one (per-device) batch {"query", "key"}: (b, S, S, 3) images, with key encoder weights k_params
    (already momentum-updated) and the shuffle-BN permutation from key.

    Returns (loss, (q_state, k_state, keys (b, dim) normalised, logits (b, 1 + K))). The loss is this device's
    mean; the pmean of its gradient is the gradient of the global batch's mean."""
    q, q_state = encode(q_params, state["encoder_q"], batch["query"], train=True)
    shuffled, unshuffle = batch_shuffle(batch["key"], key, axis_name)
    k, k_state = encode(jax.lax.stop_gradient(k_params), state["encoder_k"], shuffled, train=True)
    keys = batch_unshuffle(normalize(jax.lax.stop_gradient(k)), unshuffle, axis_name)
    logits = _logits(normalize(q), keys, state["queue"], config.tau)
    return _cross_entropy_at_0(logits), (q_state, k_state, keys, logits)


def _from_first_device(tree, axis_name):
    return tree if axis_name is None else jax.tree.map(lambda x: jax.lax.all_gather(x, axis_name)[0], tree)


def train_step(params, state, opt_state, batch, key, *, optimizer, config: StepConfig = StepConfig(), axis_name=None):
    """One MoCo v2 update (the module docstring's steps 1-6). key: the shuffle-BN key, the same on every device.

    Returns (params, state, opt_state, metrics); metrics: "loss", "acc1" and "acc5" (the (1 + K)-way contrast
    accuracy the official code prints, percent), "grad_norm", "finite" (1.0 when loss and gradient are finite)."""
    k_params = momentum_update(params["encoder_q"], params["encoder_k"], config.m)
    (loss, (q_state, k_state, keys, logits)), grads = jax.value_and_grad(loss_fn, has_aux=True)(
        params["encoder_q"], k_params, state, batch, key, config, axis_name
    )
    grads = pmean(grads, axis_name)
    updates, new_opt_state = optimizer.update(grads, opt_state, params["encoder_q"])
    q_params = optax.apply_updates(params["encoder_q"], updates)
    queue, ptr = enqueue(state["queue"], state["queue_ptr"], _gather(keys, axis_name))
    bn = _from_first_device({"encoder_q": q_state, "encoder_k": k_state}, axis_name)
    top5 = jax.lax.top_k(logits, min(5, logits.shape[1]))[1]
    metrics = pmean(
        {
            "loss": loss,
            "acc1": 100.0 * jnp.mean((top5[:, 0] == 0).astype(jnp.float32)),
            "acc5": 100.0 * jnp.mean(jnp.any(top5 == 0, axis=1).astype(jnp.float32)),
        },
        axis_name,
    )
    grad_norm = global_norm(grads)
    finite = jnp.isfinite(metrics["loss"]) & jnp.isfinite(grad_norm)
    metrics = {**metrics, "grad_norm": grad_norm, "finite": finite.astype(jnp.float32)}
    new_params = {"encoder_q": q_params, "encoder_k": k_params}
    return new_params, {**bn, "queue": queue, "queue_ptr": ptr}, new_opt_state, metrics


def pmap_train_step(optimizer, config: StepConfig = StepConfig()):
    """train_step pmapped over the local devices (axis AXIS); params, state and opt_state are donated.

    Arguments carry a leading device axis (pcjax.train_step.replicate / shard); key is raw key data (D, 2) uint32,
    the same row on every device (`step_key`)."""

    def step(params, state, opt_state, batch, key_data):
        key = jax.random.wrap_key_data(key_data)
        return train_step(params, state, opt_state, batch, key, optimizer=optimizer, config=config, axis_name=AXIS)

    return jax.pmap(step, axis_name=AXIS, donate_argnums=(0, 1, 2))


@functools.cache
def shared_pmap_step(momentum: float, weight_decay: float, config: StepConfig):
    """(optimizer template, pmapped step) shared by every run with the same SGD momentum, weight decay and config:
    the rate, steps per epoch and epochs reach the step through the optimiser state."""
    optimizer = sgd(1.0, 1, 1, momentum=momentum, weight_decay=weight_decay)
    return pmap_train_step(optimizer, config)


def step_key(seed: int, step: int):
    """Raw key data (2,) uint32 of the shuffle-BN permutation of step `step` (0-based) of a run with `seed`."""
    return np.asarray(jax.random.key_data(jax.random.fold_in(jax.random.key(seed), step)))


def device_batch(query, key, num_devices: int, dtype=np.float32) -> dict:
    """Two views (B, S, S, 3) of B images -> {"query", "key"} (D, B/D, S, S, 3) of dtype, slice k for device k."""
    b = query.shape[0]
    if b % num_devices:
        raise ValueError(f"batch of {b} images does not split evenly over {num_devices} devices")
    split = lambda x: np.asarray(x, dtype).reshape(num_devices, b // num_devices, *x.shape[1:])
    return {"query": split(query), "key": split(key)}


def default_lr(batch_size: int) -> float:
    """0.03 · B / 256: the official rate at batch 256, scaled linearly."""
    return LR_PER_256 * batch_size / 256


def check_sizes(queue_size: int, batch_size: int) -> None:
    """ValueError unless the queue holds a whole number of global batches."""
    if queue_size % batch_size:
        raise ValueError(f"--queue {queue_size} must be a multiple of --bs {batch_size} (a batch never wraps)")
