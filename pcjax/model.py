"""The full viewpoint model: ResNet encoder + PoseContrast head, prediction, and weights files.

params = {"encoder": resnet params, "head": head params}; state likewise (batch-norm statistics).
Weights files are safetensors with flat dotted keys (`params.encoder.layer1.0.conv1.weight`,
`state.head.compress.1.running_mean`), arrays in JAX layout, and string metadata.
"""

import json

import jax
import jax.numpy as jnp
import numpy as np

from pcjax import head, resnet
from pcjax.files import atomic_write_bytes
from pcjax.pose import decode_bins

FORMAT = "pcjax-weights-v1"


def init(key, arch: str = "resnet50"):
    """Random encoder (reference init) + head sized to the encoder's feature width. Returns (params, state)."""
    ekey, hkey = jax.random.split(key)
    enc_params, enc_state = resnet.init(ekey, arch)
    head_params, head_state = head.init(hkey, resnet.feature_dim(arch))
    return {"encoder": enc_params, "head": head_params}, {"encoder": enc_state, "head": head_state}


def features(params, state, images, *, train: bool = False, axis_name=None):
    """images (N, H, W, 3) -> (encoder features (N, D), new_state with the encoder entry updated)."""
    feats, enc_state = resnet.apply(params["encoder"], state["encoder"], images, train=train, axis_name=axis_name)
    return feats, {**state, "encoder": enc_state}


def head_apply(params, state, feats, *, train: bool = False, axis_name=None):
    """feats (N, D) -> (head outputs dict, new_state with the head entry updated)."""
    outputs, head_state = head.apply(params["head"], state["head"], feats, train=train, axis_name=axis_name)
    return outputs, {**state, "head": head_state}


def apply(params, state, images, *, train: bool = False, axis_name=None):
    """images (N, H, W, 3) ImageNet-normalised float -> (head outputs dict, new_state)."""
    feats, state = features(params, state, images, train=train, axis_name=axis_name)
    return head_apply(params, state, feats, train=train, axis_name=axis_name)


@jax.jit
def predict(params, state, images):
    """images (N, H, W, 3) preprocessed crops -> (N, 3) degrees (azimuth, elevation, in-plane), dataset convention."""
    outputs, _ = apply(params, state, images, train=False)
    return decode_bins(outputs)


def flatten(tree, prefix: str = "") -> dict:
    """Nested dict of arrays -> {dotted key: array}."""
    flat = {}
    for key, value in tree.items():
        name = f"{prefix}.{key}" if prefix else str(key)
        if isinstance(value, dict):
            flat.update(flatten(value, name))
        else:
            flat[name] = value
    return flat


def unflatten(flat: dict) -> dict:
    """{dotted key: array} -> nested dict; inverse of flatten."""
    tree = {}
    for name, value in flat.items():
        node = tree
        *parents, leaf = name.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return tree


def save(path, params, state, metadata: dict | None = None) -> None:
    """Write params and state to a safetensors weights file atomically. metadata: extra str -> str entries."""
    from safetensors.numpy import save

    tensors = {k: np.asarray(v) for k, v in flatten({"params": params, "state": state}).items()}
    meta = {"format": FORMAT, "arch": resnet.arch_of(params["encoder"]) if "encoder" in params else ""}
    meta.update({k: v if isinstance(v, str) else json.dumps(v) for k, v in (metadata or {}).items()})
    atomic_write_bytes(path, save(tensors, metadata=meta))


def read_metadata(path) -> dict:
    """The string metadata of a safetensors weights file."""
    from safetensors import safe_open

    with safe_open(str(path), framework="numpy") as f:
        return dict(f.metadata() or {})


def load(path):
    """Read a weights file written by save (or by `python -m convert`). Returns (params, state) of jnp arrays."""
    from safetensors.numpy import load_file

    try:
        flat = load_file(str(path))
    except Exception as err:  # safetensors raises several types for bad headers
        raise ValueError(f"{path}: not a readable safetensors weights file ({err})") from err
    tree = unflatten({k: jnp.asarray(v) for k, v in flat.items()})
    unknown = sorted(set(tree) - {"params", "state"})
    if unknown or "params" not in tree:
        raise ValueError(f"{path}: expected top-level keys 'params' and 'state', found {sorted(tree)}")
    return tree["params"], tree.get("state", {})
