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

# Encoder architectures: name -> module with init(key, arch), apply(params, state, x, *, train, axis_name),
# feature_dim(arch) and arch_of(params) (None for a tree of another family). A new backbone is one entry here.
BACKBONES = {arch: resnet for arch in resnet.ARCHS}


def backbone(arch: str):
    """The module implementing encoder `arch`; ValueError naming the known ones."""
    if arch not in BACKBONES:
        raise ValueError(f"unknown architecture {arch!r}; expected one of {', '.join(BACKBONES)}")
    return BACKBONES[arch]


def encoder_arch(encoder_params) -> str:
    """Name of the architecture an encoder params tree holds; ValueError when no backbone recognises it."""
    for module in dict.fromkeys(BACKBONES.values()):
        try:
            arch = module.arch_of(encoder_params)
        except (KeyError, TypeError):
            continue
        if arch is not None:
            return arch
    raise ValueError("encoder weights of no known architecture")


def init(key, arch: str = "resnet50"):
    """Random encoder (reference init) + head sized to the encoder's feature width. Returns (params, state)."""
    module = backbone(arch)
    ekey, hkey = jax.random.split(key)
    enc_params, enc_state = module.init(ekey, arch)
    head_params, head_state = head.init(hkey, module.feature_dim(arch))
    return {"encoder": enc_params, "head": head_params}, {"encoder": enc_state, "head": head_state}


def features(params, state, images, *, train: bool = False, axis_name=None):
    """images (N, H, W, 3) -> (encoder features (N, D), new_state with the encoder entry updated)."""
    module = BACKBONES[encoder_arch(params["encoder"])]
    feats, enc_state = module.apply(params["encoder"], state["encoder"], images, train=train, axis_name=axis_name)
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


def tree_mismatch(have: dict, want: dict, exact_dtype: bool = True) -> str | None:
    """First difference between two flat {dotted key: array} dicts (key set, shape, dtype), as text; or None.

    exact_dtype False compares only the kind of dtype (float / int), e.g. torch's int64 counters against int32.
    """
    missing, unexpected = sorted(set(want) - set(have)), sorted(set(have) - set(want))
    if missing or unexpected:
        found = (("missing", missing), ("unexpected", unexpected))
        return ", ".join(f"{label} {names[:5]}" + (f" (+{len(names) - 5} more)" if len(names) > 5 else "")
                         for label, names in found if names)  # fmt: skip
    for key, ref in want.items():
        value = have[key]
        have_dtype, want_dtype = np.dtype(value.dtype), np.dtype(ref.dtype)
        same = have_dtype == want_dtype if exact_dtype else have_dtype.kind == want_dtype.kind
        if np.shape(value) != np.shape(ref) or not same:
            return f"{key} is {have_dtype}{list(np.shape(value))}, expected {want_dtype}{list(np.shape(ref))}"
    return None


def check_tree(have: dict, want: dict, source: str, exact_dtype: bool = True) -> None:
    """Raise ValueError naming `source` and the first bad entry unless the flat dicts match (see tree_mismatch)."""
    problem = tree_mismatch(have, want, exact_dtype)
    if problem is not None:
        raise ValueError(f"{source}: entries do not match the model: {problem}")


def template(arch: str):
    """(params, state) of `arch` as shape/dtype structs, without computing anything."""
    return jax.eval_shape(lambda: init(jax.random.key(0), arch))


def save(path, params, state, metadata: dict | None = None) -> None:
    """Write params and state to a safetensors weights file atomically. metadata: extra str -> str entries."""
    from safetensors.numpy import save

    tensors = {k: np.asarray(v) for k, v in flatten({"params": params, "state": state}).items()}
    meta = {"format": FORMAT, "arch": encoder_arch(params["encoder"]) if "encoder" in params else ""}
    meta.update({k: v if isinstance(v, str) else json.dumps(v) for k, v in (metadata or {}).items()})
    atomic_write_bytes(path, save(tensors, metadata=meta))


def read_metadata(path) -> dict:
    """The string metadata of a safetensors weights file."""
    from safetensors import safe_open

    with safe_open(str(path), framework="numpy") as f:
        return dict(f.metadata() or {})


def load(path):
    """Read a weights file written by save (or by `python -m convert`). Returns (params, state) of jnp arrays.

    Checked before anything runs, each error naming the file and the first bad entry: top-level keys; the parts
    (encoder and/or head, state only for parts with params); every entry of each part, key by key, shape by shape
    and float or integer as the model's (encoder: the architecture its keys show, which must be the stored one;
    head alone: the width of its first layer); finite floats. Floats are cast to the model's float32.
    """
    from safetensors.numpy import load_file

    try:
        flat = load_file(str(path))
    except Exception as err:  # safetensors raises several types for bad headers
        raise ValueError(f"{path}: not a readable safetensors weights file ({err})") from err
    tree = unflatten(flat)
    unknown = sorted(set(tree) - {"params", "state"})
    if unknown or "params" not in tree:
        raise ValueError(f"{path}: expected top-level keys 'params' and 'state', found {sorted(tree)}")
    params, state = tree["params"], tree.get("state", {})
    for name, parts in (("params", params), ("state", state)):
        stray = sorted(set(parts) - {"encoder", "head"} if name == "params" else set(parts) - set(params))
        if stray:
            raise ValueError(f"{path}: unexpected part {name}.{stray[0]} (expected encoder and/or head, with params)")
    want = _expected(path, params, read_metadata(path).get("arch"))
    have = {"params": params, "state": {part: state.get(part, {}) for part in params}}
    check_tree(flatten(have), flatten(want), str(path), exact_dtype=False)
    for key, value in flatten(have).items():
        if np.issubdtype(value.dtype, np.floating) and not np.isfinite(value).all():
            raise ValueError(f"{path}: {key} holds non-finite values (NaN or infinity)")
    as_model = lambda value, ref: jnp.asarray(value, dtype=ref.dtype)
    return jax.tree.map(as_model, have["params"], want["params"]), jax.tree.map(as_model, have["state"], want["state"])


def _expected(path, params, stored_arch) -> dict:
    """{"params": …, "state": …} shape/dtype structs of the parts present in `params`."""
    if "encoder" in params:
        try:
            arch = encoder_arch(params["encoder"])
        except ValueError:
            known = ", ".join(BACKBONES)
            raise ValueError(f"{path}: the encoder weights are of no known architecture ({known})") from None
        if stored_arch and stored_arch != arch:
            raise ValueError(f"{path}: metadata says arch {stored_arch!r} but the encoder weights are {arch}")
        want_params, want_state = template(arch)
    else:
        first = params["head"].get("compress", {}).get("0", {}).get("weight")
        if first is None or np.ndim(first) != 2:
            raise ValueError(f"{path}: params.head.compress.0.weight missing or not a matrix")
        head_params, head_state = jax.eval_shape(lambda: head.init(jax.random.key(0), int(np.shape(first)[0])))
        want_params, want_state = {"head": head_params}, {"head": head_state}
    return {
        "params": {part: want_params[part] for part in params},
        "state": {part: want_state[part] for part in params},
    }
