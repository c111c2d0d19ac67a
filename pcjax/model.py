"""The full viewpoint model: a registered encoder (ResNet) + PoseContrast head, prediction, and weights files.

params = {"encoder": encoder params, "head": head params}; state likewise (batch-norm statistics).
Weights files are safetensors with flat dotted keys (`params.encoder.layer1.0.conv1.weight`,
`state.head.compress.1.running_mean`), arrays in JAX layout, and string metadata.
"""

import functools
import json

import jax
import jax.numpy as jnp
import numpy as np

from pcjax import head, resnet
from pcjax.backbones import Backbone
from pcjax.files import atomic_write_bytes
from pcjax.pose import decode_bins

FORMAT = "pcjax-weights-v1"

# Encoder architectures: name -> the Backbone record of its family (pcjax.backbones: init, apply, feature_dim,
# arch_of, the batch-norm fold map, the torch names). A new backbone is a record and its entries here.
BACKBONES = {arch: resnet.BACKBONE for arch in resnet.ARCHS}


def backbone(arch: str) -> Backbone:
    """The record of encoder `arch`'s family; ValueError naming the known architectures."""
    if arch not in BACKBONES:
        raise ValueError(f"unknown architecture {arch!r}; expected one of {', '.join(BACKBONES)}")
    return BACKBONES[arch]


def families() -> tuple:
    """The distinct Backbone records of BACKBONES, in registration order."""
    return tuple(dict.fromkeys(BACKBONES.values()))


def encoder_arch(encoder_params) -> str:
    """Name of the architecture an encoder params tree holds. ValueError: what the tree holds when a family
    recognises it but has no such architecture, else that no family recognises it."""
    return first_arch((family, encoder_params) for family in families())


def first_arch(candidates) -> str:
    """The architecture the first family recognising its tree names, over (Backbone, tree) pairs; ValueError as
    encoder_arch's."""
    unnamed = []
    for family, tree in candidates:
        try:
            return family.arch_of(tree)
        except (KeyError, TypeError, IndexError, AttributeError):  # a tree of another family
            continue
        except ValueError as err:  # this family, a variant it does not build
            unnamed.append(str(err))
    raise ValueError(f"encoder weights of no known architecture{f': {unnamed[0]}' if unnamed else ''}")


def init(key, arch: str = "resnet50"):
    """Random encoder (reference init) + head sized to the encoder's feature width. Returns (params, state)."""
    family = backbone(arch)
    ekey, hkey = jax.random.split(key)
    enc_params, enc_state = family.init(ekey, arch)
    head_params, head_state = head.init(hkey, family.feature_dim(arch))
    return {"encoder": enc_params, "head": head_params}, {"encoder": enc_state, "head": head_state}


def features(params, state, images, *, train: bool = False, axis_name=None):
    """images (N, H, W, 3) -> (encoder features (N, D), new_state with the encoder entry updated)."""
    family = BACKBONES[encoder_arch(params["encoder"])]
    feats, enc_state = family.apply(params["encoder"], state["encoder"], images, train=train, axis_name=axis_name)
    return feats, {**state, "encoder": enc_state}


def head_apply(params, state, feats, *, train: bool = False, axis_name=None):
    """feats (N, D) -> (head outputs dict, new_state with the head entry updated)."""
    outputs, head_state = head.apply(params["head"], state["head"], feats, train=train, axis_name=axis_name)
    return outputs, {**state, "head": head_state}


def apply(params, state, images, *, train: bool = False, axis_name=None):
    """images (N, H, W, 3) ImageNet-normalised float -> (head outputs dict, new_state)."""
    feats, state = features(params, state, images, train=train, axis_name=axis_name)
    return head_apply(params, state, feats, train=train, axis_name=axis_name)


def infer(params, state, images):
    """Eval-mode forward in the parameters' dtype (compute_dtype: bfloat16 parameters run a bfloat16 network):
    images (N, H, W, 3) preprocessed crops -> (head outputs dict, encoder features (N, D)), both float32."""
    feats, _ = features(params, state, images.astype(compute_dtype(params)), train=False)
    outputs, _ = head_apply(params, state, feats, train=False)
    return cast_floats(outputs, jnp.float32), feats.astype(jnp.float32)


@jax.jit
def predict(params, state, images):
    """images (N, H, W, 3) preprocessed crops -> (N, 3) degrees (azimuth, elevation, in-plane), dataset convention."""
    return decode_bins(infer(params, state, images)[0])


# the compute dtypes of the --precision options; "f64" is for numerical checks against a float64 reference (needs
# jax_enable_x64)
PRECISIONS = {"f32": jnp.float32, "bf16": jnp.bfloat16, "f64": jnp.float64}


def cast_floats(tree, dtype):
    """The tree with every floating-point leaf in `dtype` (integer leaves, e.g. batch counts, unchanged)."""
    return jax.tree.map(lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, tree)


def compute_dtype(params):
    """The dtype a forward pass on `params` runs in: that of the encoder's first floating-point parameter."""
    return next(x.dtype for x in jax.tree.leaves(params["encoder"]) if jnp.issubdtype(x.dtype, jnp.floating))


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


def unflatten(flat: dict, source: str = "tensors") -> dict:
    """{dotted key: array} -> nested dict; inverse of flatten. ValueError naming `source` and the key for a layout
    no tree has: a key with an empty part, or a key that is a tensor and also the group of others
    (`params.encoder` beside `params.encoder.conv1.weight`)."""
    tree = {}
    for name, value in flat.items():
        node = tree
        *parents, leaf = str(name).split(".")
        if "" in (*parents, leaf):
            raise ValueError(f"{source}: tensor name {name!r} has an empty part")
        for depth, part in enumerate(parents):
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                group = ".".join(parents[: depth + 1])
                raise ValueError(f"{source}: {group!r} is a tensor, and also the group of the tensor {name!r}")
        if isinstance(node.get(leaf), dict):
            raise ValueError(f"{source}: {name!r} is a tensor, and also a group of tensors ({name}.…)")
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
    """(params, state) of `arch` as shape/dtype structs, without computing anything: init traced once per process
    and arch (ResNet-18: 0.1-0.3 s), every call a fresh tree of the same structs."""
    return jax.tree.map(lambda leaf: leaf, _traced_template(arch))


@functools.cache
def _traced_template(arch: str):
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
    """Read a weights file written by save (or by `pcjax-convert`). Returns (params, state) of jnp arrays.

    Checked before anything runs by `check_parameters`, each error naming the file and the first bad entry.
    Floats are cast to the model's float32.
    """
    from safetensors.numpy import load_file

    try:
        flat = load_file(str(path))
    except Exception as err:  # safetensors raises several types for bad headers
        raise ValueError(f"{path}: not a readable safetensors weights file ({err})") from err
    tree = unflatten(flat, str(path))
    unknown = sorted(set(tree) - {"params", "state"})
    if unknown or "params" not in tree:
        raise ValueError(f"{path}: expected top-level keys 'params' and 'state', found {sorted(tree)}")
    return check_parameters(tree["params"], tree.get("state", {}), path, read_metadata(path).get("arch"))


def check_parameters(params, state, source, stored_arch: str | None = None, *, cast: bool = True):
    """The one check of a loaded (params, state), whatever held it: a weights file (`load`), a training checkpoint
    folder (evaluation.load_weights), a converted torch file (pcjax.convert). Raises ValueError naming `source` and the
    first bad entry: params and state groups of tensors; the parts (encoder and/or head, state only for parts with
    params); every entry of each part, key by key, shape by shape and float or integer as the model's (encoder:
    the architecture its keys show, which must be `stored_arch` when given; head alone: the width of its first
    layer); finite floats.

    Returns (params, state) of the parts present (a part's absent state as {}), cast to the model's dtypes as jnp
    arrays when `cast`, else as given.
    """
    for name, group in (("params", params), ("state", state)):
        if not isinstance(group, dict):
            raise ValueError(f"{source}: {name!r} is a tensor, expected a group of tensors ({name}.<part>.…)")
    for name, parts in (("params", params), ("state", state)):
        stray = sorted(set(parts) - {"encoder", "head"} if name == "params" else set(parts) - set(params))
        if stray:
            raise ValueError(f"{source}: unexpected part {name}.{stray[0]} (expected encoder and/or head, with params)")
        flat_part = next((part for part, value in parts.items() if not isinstance(value, dict)), None)
        if flat_part is not None:
            raise ValueError(f"{source}: {name}.{flat_part} is a tensor, expected a group of tensors")
    if not params:
        raise ValueError(f"{source}: no parameters (expected params.encoder.… and/or params.head.…)")
    want = _expected(source, params, stored_arch)
    have = {"params": params, "state": {part: state.get(part, {}) for part in params}}
    check_tree(flatten(have), flatten(want), str(source), exact_dtype=False)
    for key, value in flatten(have).items():
        if np.issubdtype(value.dtype, np.floating) and not np.isfinite(value).all():
            raise ValueError(f"{source}: {key} holds non-finite values (NaN or infinity)")
    if not cast:
        return have["params"], have["state"]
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
        first = _get(params["head"], "compress", "0", "weight")
        if first is None or isinstance(first, dict) or np.ndim(first) != 2:
            raise ValueError(f"{path}: params.head.compress.0.weight missing or not a matrix")
        head_params, head_state = jax.eval_shape(lambda: head.init(jax.random.key(0), int(np.shape(first)[0])))
        want_params, want_state = {"head": head_params}, {"head": head_state}
    return {
        "params": {part: want_params[part] for part in params},
        "state": {part: want_state[part] for part in params},
    }


def _get(tree, *keys):
    """tree[k0][k1]… or None where a key is absent or a level is not a group."""
    for key in keys:
        if not isinstance(tree, dict) or key not in tree:
            return None
        tree = tree[key]
    return tree
