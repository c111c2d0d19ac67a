"""One PoseContrast training step as a pure function, its optimiser, and the pmap plumbing around it.

The step follows the reference recipe: one encoder pass over the V·B views [original, flipped, rotated] (V = 3
when both pose-variant augmentations are on), the angle loss on all of them, a second encoder pass over the B
positives (batch norm in the same mode as the first pass), and PoseNCE between the pooled encoder features of
the originals and of the positives (L2-normalised inside `pose_nce`), keyed by the originals' rotations.
Total loss L_ang + κ·L_PoseNCE. Under `pmap` (axis name `AXIS`) batch norm and PoseNCE see the global batch and
gradients are averaged, so N devices take the same step as one device with the whole batch.

Batches handed to the step (per device): "views" (V, b, S, S, 3) float32, "angles" (V, b, 3) degrees (dataset
convention), "positive" (b, S, S, 3). `device_batch` builds them from a loader batch, already split per device.
"""

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from pcjax import model
from pcjax.geometry import euler_to_matrix, rotation_error_deg
from pcjax.losses import angle_loss, pose_nce
from pcjax.pose import POSE_VIEWS, decode_bins

AXIS = "batch"
PRECISIONS = model.PRECISIONS  # the losses stay float32 at every precision


class StepConfig(NamedTuple):
    """Static options of the training step (hashable: part of the compiled function)."""

    pose_nce: float = 1.0  # κ, weight of the contrastive term; 0 skips the positive pass entirely
    tau: float = 0.5  # PoseNCE temperature
    weighting: str = "linear"  # PoseNCE weighting of the pose distance (see pcjax.losses.pose_nce)
    freeze_encoder: bool = False  # encoder in eval mode, no encoder gradient (the reference's --lr_feat 0)
    precision: str = "f32"  # "bf16": bf16 activations and weights in the forward, f32 master params and loss
    # ("f64": everything in float64 but the losses, for checks against float64 references; needs jax_enable_x64)


# ----------------------------------------------------------------------------------------------- optimiser


def step_lr(base_lr, decay_step):
    """Schedule: base_lr for updates 0 .. decay_step-1, base_lr / 10 from update `decay_step` on (jnp or floats)."""
    return lambda count: jnp.where(count >= decay_step, base_lr * 0.1, base_lr)


class StepLRState(NamedTuple):
    """Update count and the schedule's values, kept in the optimiser state (not compiled into the step)."""

    count: jnp.ndarray  # int32 (), updates done
    base_lr: jnp.ndarray  # float32 ()
    decay_step: jnp.ndarray  # int32 (), first update at base_lr / 10


def scale_by_step_lr(base_lr: float, decay_step: int) -> optax.GradientTransformation:
    """Multiply updates by -step_lr(base_lr, decay_step)(count). The rate and the decay step live in the state,
    so runs that differ only in them share one compiled step."""

    def init(params):
        del params
        return StepLRState(
            jnp.zeros((), jnp.int32), jnp.asarray(base_lr, jnp.float32), jnp.asarray(decay_step, jnp.int32)
        )

    def update(updates, state, params=None):
        del params
        lr = step_lr(state.base_lr, state.decay_step)(state.count)
        return jax.tree.map(lambda u: -lr * u, updates), state._replace(count=optax.safe_increment(state.count))

    return optax.GradientTransformation(init, update)


def adam_l2(base_lr: float, decay_step: int, *, weight_decay=5e-4, b1=0.9, b2=0.999, eps=1e-8):
    """torch.optim.Adam(lr, betas=(b1, b2), eps, weight_decay) with the step schedule of `step_lr`.

    torch adds weight_decay·param to the gradient before the moment estimates (L2, not AdamW), then
    param -= lr · m̂ / (√v̂ + eps) with bias-corrected moments.
    """
    return optax.chain(
        optax.add_decayed_weights(weight_decay),
        optax.scale_by_adam(b1=b1, b2=b2, eps=eps),
        scale_by_step_lr(base_lr, decay_step),
    )


def make_optimizer(*, lr: float, lr_feat: float, decay_step: int, weight_decay: float = 5e-4):
    """Separate Adam-L2 for params["head"] (lr) and params["encoder"] (lr_feat; 0 freezes it: no update, no decay).

    decay_step: the update index from which both learning rates are divided by 10. The rates and decay_step are
    state (optimizer.init puts them there); only "frozen or not" and weight_decay shape the update function.
    """
    encoder = optax.set_to_zero() if lr_feat == 0 else adam_l2(lr_feat, decay_step, weight_decay=weight_decay)
    transforms = {"encoder": encoder, "head": adam_l2(lr, decay_step, weight_decay=weight_decay)}
    return optax.multi_transform(transforms, _subtree_labels)


def initial_opt_state(optimizer: optax.GradientTransformation, params):
    """optimizer.init(params) as numpy arrays, without compiling a program over every parameter (jit(init) cost
    the demo's start 0.7-1.0 s: benchmarks/README.md). For optimisers whose initial state does not depend on the
    parameters' values, as make_optimizer's and MoCo's (zeros for every moment, counts, rates): the tree and shapes
    come from jax.eval_shape, each leaf's value from init over scalar stand-ins of the parameters, broadcast."""
    shapes = jax.eval_shape(optimizer.init, params)
    scalars = optimizer.init(jax.tree.map(lambda p: np.zeros((), p.dtype), params))

    def fill(shape, value):
        value = np.asarray(value, shape.dtype)
        return np.full(shape.shape, value) if value.any() else np.zeros(shape.shape, shape.dtype)

    return jax.tree.map(fill, shapes, scalars)


def _subtree_labels(params):
    """Label every leaf with the name of its top-level subtree ("encoder" / "head")."""
    return {name: jax.tree.map(lambda _, n=name: n, subtree) for name, subtree in params.items()}


NEVER = 2**31 - 1  # decay step of a run without decay (int32 in the optimiser state)


def decay_step_of(lr_step_epoch: int, steps_per_epoch: int) -> int:
    """First update with lr/10 for the reference's rule `(epoch + 1) % lr_step == 0` (0-based epochs).

    The reference divides the rate at the start of 0-based epoch lr_step - 1 and keeps it there, i.e. epochs
    lr_step .. end counting from 1 (default 12 of 15: the last four epochs). lr_step_epoch 0: never.
    """
    if lr_step_epoch == 0:
        return NEVER
    return (lr_step_epoch - 1) * steps_per_epoch


# ------------------------------------------------------------------------------------------------ the loss


def _restore_dtypes(tree, like):
    return jax.tree.map(lambda x, ref: x.astype(ref.dtype), tree, like)


def loss_fn(params, state, batch, config: StepConfig, axis_name=None):
    """Scalar loss of one (per-device) batch and (new_state, metrics).

    metrics: "loss", "loss_angle", "loss_nce" (0 when κ = 0), "acc30" (fraction of the V·b training views with
    rotation error ≤ 30°). Batch-norm statistics and PoseNCE keys span all devices when axis_name is set.
    """
    dtype = PRECISIONS[config.precision]
    views, angles = batch["views"], batch["angles"]
    num_views, b = views.shape[:2]
    images = views.reshape(num_views * b, *views.shape[2:])
    labels = angles.reshape(num_views * b, 3)
    train_encoder = not config.freeze_encoder
    fwd_params = model.cast_floats(params, dtype)

    feats, new_state = model.features(fwd_params, state, images.astype(dtype), train=train_encoder, axis_name=axis_name)
    outputs, new_state = model.head_apply(fwd_params, new_state, feats, train=True, axis_name=axis_name)
    outputs = model.cast_floats(outputs, jnp.float32)
    loss_angle = angle_loss(outputs, labels)

    if config.pose_nce:
        feats_pos, new_state = model.features(
            fwd_params, new_state, batch["positive"].astype(dtype), train=train_encoder, axis_name=axis_name
        )
        loss_nce = pose_nce(
            feats[:b].astype(jnp.float32),
            feats_pos.astype(jnp.float32),
            euler_to_matrix(angles[0]),
            tau=config.tau,
            weighting=config.weighting,
            axis_name=axis_name,
        )
    else:
        loss_nce = jnp.zeros((), jnp.float32)
    loss = loss_angle + config.pose_nce * loss_nce

    errors = rotation_error_deg(jax.lax.stop_gradient(decode_bins(outputs)), labels)
    metrics = {
        "loss": loss,
        "loss_angle": loss_angle,
        "loss_nce": loss_nce,
        "acc30": jnp.mean((errors <= 30.0).astype(jnp.float32)),
    }
    return loss, (_restore_dtypes(new_state, state), metrics)


def pmean(tree, axis_name):
    """The mean of tree over the devices of `axis_name` (None: tree itself, outside pmap)."""
    return tree if axis_name is None else jax.lax.pmean(tree, axis_name)


def global_norm(tree):
    """The L2 norm of all of tree's leaves together, in float32: one reduction over their concatenation, not one per
    leaf (a ResNet-18 step's program is 135 fusions smaller, and XLA loads it 15 % faster: benchmarks/README.md)."""
    flat = jnp.concatenate([jnp.ravel(x).astype(jnp.float32) for x in jax.tree.leaves(tree)])
    return jnp.sqrt(jnp.sum(jnp.square(flat)))


def train_step(params, state, opt_state, batch, *, optimizer, config: StepConfig, axis_name=None):
    """One optimiser update. Returns (params, state, opt_state, metrics).

    Gradients are pmean'd over `axis_name`. With config.freeze_encoder only the head is differentiated (the encoder
    receives zeros, which the frozen optimiser branch discards). metrics adds "grad_norm" and "finite"
    (1.0 when loss and gradients are finite; the caller decides what to do otherwise).
    """

    if config.freeze_encoder:

        def head_loss(head):
            return loss_fn({**params, "head": head}, state, batch, config, axis_name)

        (_, (new_state, metrics)), head_grads = jax.value_and_grad(head_loss, has_aux=True)(params["head"])
        grads = {**jax.tree.map(jnp.zeros_like, params), "head": pmean(head_grads, axis_name)}
    else:
        (_, (new_state, metrics)), grads = jax.value_and_grad(loss_fn, has_aux=True)(
            params, state, batch, config, axis_name
        )
        grads = pmean(grads, axis_name)
    metrics = pmean(metrics, axis_name)
    updates, new_opt_state = optimizer.update(grads, opt_state, params)
    new_params = optax.apply_updates(params, updates)
    grad_norm = global_norm(grads)
    finite = jnp.isfinite(metrics["loss"]) & jnp.isfinite(grad_norm)
    metrics = {**metrics, "grad_norm": grad_norm, "finite": finite.astype(jnp.float32)}
    return new_params, new_state, new_opt_state, metrics


def pmap_train_step(optimizer, config: StepConfig):
    """train_step pmapped over the local devices (axis AXIS); params, state and opt_state are donated.

    Inputs and outputs carry a leading device axis: `replicate` the trees, `device_batch` the data.
    """

    def step(params, state, opt_state, batch):
        return train_step(params, state, opt_state, batch, optimizer=optimizer, config=config, axis_name=AXIS)

    return jax.pmap(step, axis_name=AXIS, donate_argnums=(0, 1, 2))


def recipe_step(*, lr: float, lr_feat: float, decay_step: int, config: StepConfig, weight_decay: float = 5e-4):
    """(optimizer, pmapped step) of the reference recipe. The compiled step is shared by every call with the same
    config, weight_decay and frozen-or-not: rates and decay step reach it through the optimiser state."""
    optimizer = make_optimizer(lr=lr, lr_feat=lr_feat, decay_step=decay_step, weight_decay=weight_decay)
    return optimizer, _shared_pmap_step(lr_feat == 0, weight_decay, config)


@functools.cache
def _shared_pmap_step(frozen: bool, weight_decay: float, config: StepConfig):
    return jax.pmap(per_device_recipe_step(frozen, weight_decay, config), axis_name=AXIS, donate_argnums=(0, 1, 2))


def exported_recipe_step(*, lr_feat: float, config: StepConfig, folder: str | None, weight_decay: float = 5e-4):
    """recipe_step's step for one local device, as a pcjax.step_export.ExportedStep (traced once, then read from
    `folder` on later starts): same inputs, outputs and donation as the pmapped one on one device."""
    from pcjax import step_export

    frozen = lr_feat == 0
    function = per_device_recipe_step(frozen, weight_decay, config)
    return step_export.ExportedStep(function, AXIS, ("recipe", frozen, weight_decay, config), folder)


def per_device_recipe_step(frozen: bool, weight_decay: float, config: StepConfig):
    """The reference recipe's step(params, state, opt_state, batch) on one device's share, with collectives over
    AXIS: what recipe_step pmaps (and pcjax.step_export exports). Rates and decay step come from the optimiser
    state, so only frozen-or-not and the weight decay shape the optimiser here."""
    optimizer = make_optimizer(lr=1.0, lr_feat=0.0 if frozen else 1.0, decay_step=0, weight_decay=weight_decay)

    def step(params, state, opt_state, batch):
        return train_step(params, state, opt_state, batch, optimizer=optimizer, config=config, axis_name=AXIS)

    return step


# ------------------------------------------------------------------------------------------- device plumbing


def _device_axis_sharding(devices):
    mesh = jax.sharding.Mesh(np.array(devices), (AXIS,))
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(AXIS))


def replicate(tree, devices=None):
    """Copy every leaf onto each local device: leaves get a leading axis of len(devices), sharded along it."""
    devices = list(devices or jax.local_devices())
    sharding = _device_axis_sharding(devices)

    def put(x):
        x = np.asarray(x)
        return jax.device_put(np.broadcast_to(x, (len(devices), *x.shape)), sharding)

    return jax.tree.map(put, tree)


def replicated_shapes(tree, devices=None):
    """jax.ShapeDtypeStruct of each leaf of replicate(tree, devices), its sharding included; nothing is copied."""
    devices = list(devices or jax.local_devices())
    sharding = _device_axis_sharding(devices)
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct((len(devices), *np.shape(x)), x.dtype, sharding=sharding), tree)


def recipe_carry_shapes(params, state, *, lr_feat: float, devices=None, weight_decay: float = 5e-4):
    """replicated_shapes of (params, state, opt_state) for recipe_step's optimiser: the rates and the decay step
    are values in its state, so only frozen-or-not (lr_feat 0) shapes it. Nothing is computed or copied."""
    optimizer = make_optimizer(lr=1.0, lr_feat=lr_feat, decay_step=0, weight_decay=weight_decay)
    return replicated_shapes((params, state, jax.eval_shape(optimizer.init, params)), devices)


def shard(tree, devices=None):
    """Put leaves with a leading device axis (e.g. a `device_batch`) on the local devices, slice k on device k."""
    devices = list(devices or jax.local_devices())
    return jax.device_put(tree, _device_axis_sharding(devices))


def unreplicate(tree):
    """The first local device's copy of a replicated tree, as numpy arrays (no leading device axis)."""
    return jax.tree.map(lambda x: np.asarray(x.addressable_data(0))[0], tree)


def device_batch(batch: dict, num_devices: int) -> dict:
    """Loader batch -> step batch with a leading device axis.

    batch: "original", "positive" and the loader's other pose views ("flipped", "rotated") (b, S, S, 3), with their
    "angles_<view>" (b, 3); b a multiple of num_devices (pcjax.data.loader.local_batch checks it). The pose views
    are the batch's, in the order of pcjax.pose.POSE_VIEWS, as the reference concatenates them.
    Returns "views" (D, V, b/D, S, S, 3), "angles" (D, V, b/D, 3), "positive" (D, b/D, S, S, 3).
    """
    names = [name for name in POSE_VIEWS if name in batch]
    b = batch["original"].shape[0]

    def split(x):
        x = np.asarray(x, np.float32)
        return x.reshape(num_devices, b // num_devices, *x.shape[1:])

    return {
        "views": np.stack([split(batch[n]) for n in names], axis=1),
        "angles": np.stack([split(batch[f"angles_{n}"]) for n in names], axis=1),
        "positive": split(batch["positive"]),
    }


def device_batch_shapes(b: int, image_size: int, views: tuple, num_devices: int) -> dict:
    """jax.ShapeDtypeStruct of each entry of device_batch's result for a loader batch of b samples of
    image_size px with these pose views (pcjax.pose.pose_views), before it reaches the devices."""
    d, per, image = num_devices, b // num_devices, (image_size, image_size, 3)
    return {
        "views": jax.ShapeDtypeStruct((d, len(views), per, *image), np.float32),
        "angles": jax.ShapeDtypeStruct((d, len(views), per, 3), np.float32),
        "positive": jax.ShapeDtypeStruct((d, per, *image), np.float32),
    }
