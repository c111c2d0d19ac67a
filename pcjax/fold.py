"""Batch norm folded into the convolutions of an encoder, for evaluation.

In eval mode a BatchNorm after a bias-free conv is the affine map y·s + (β − μ·s), s = γ / sqrt(σ² + ε), per output
channel; folded, it becomes the conv with kernel w·s and bias β − μ·s. `fold_model` returns (params, state) that
`pcjax.model.apply(..., train=False)` runs unchanged (a backbone's apply reads a folded pair as conv + bias): one
conv and one add per layer instead of a conv, a multiply and an add. Which BatchNorm follows which conv is the
backbone's fold map (`Backbone.bn_after`, pcjax/backbones.py). The head's BatchNorm1d layers are left as they
are (a few small matrix products). Folded trees serve evaluation only: they cannot train.
"""

import jax.numpy as jnp
import numpy as np

from pcjax import model
from pcjax.nn import BN_EPS


def fold_conv_bn(weight, bn_params, bn_state, eps: float = BN_EPS):
    """Conv kernel (kH, kW, C_in, C_out) and the eval-mode BN after it -> (kernel, bias (C_out,)) float32, computed
    in float64 so that folding adds no rounding of its own."""
    scale = np.asarray(bn_params["weight"], np.float64) / np.sqrt(np.asarray(bn_state["running_var"], np.float64) + eps)
    bias = np.asarray(bn_params["bias"], np.float64) - np.asarray(bn_state["running_mean"], np.float64) * scale
    kernel = np.asarray(weight, np.float64) * scale
    return jnp.asarray(kernel, jnp.float32), jnp.asarray(bias, jnp.float32)


def _is_conv(node) -> bool:
    return isinstance(node, dict) and np.ndim(node.get("weight")) == 4 and "bias" not in node


def fold_tree(params, state, bn_after: dict):
    """Encoder (params, state) -> the same trees with every conv+BN pair folded: the conv gets "weight" and "bias",
    the BN entries disappear from both trees (state keeps its nesting, e.g. empty "downsample" dicts).
    bn_after: {conv name: the BatchNorm after it}, siblings in one dict at any depth."""
    folded_params, folded_state = {}, {}
    pairs = {name: bn_after[name] for name in params if _is_conv(params[name]) and bn_after.get(name) in params}
    for name, child in params.items():
        if name in pairs.values():
            continue
        if name in pairs:
            weight, bias = fold_conv_bn(child["weight"], params[pairs[name]], state[pairs[name]])
            folded_params[name] = {"weight": weight, "bias": bias}
        elif isinstance(child, dict):
            folded_params[name], folded_state[name] = fold_tree(child, state.get(name, {}), bn_after)
        else:
            folded_params[name] = child
    return folded_params, folded_state


def fold_model(params, state):
    """Model (params, state) -> (params, state) with the encoder's batch norms folded into its convolutions."""
    bn_after = model.backbone(model.encoder_arch(params["encoder"])).bn_after
    encoder_params, encoder_state = fold_tree(params["encoder"], state["encoder"], bn_after)
    return {**params, "encoder": encoder_params}, {**state, "encoder": encoder_state}
