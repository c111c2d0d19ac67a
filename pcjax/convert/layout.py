"""Torch <-> JAX tensor layouts, and the tensors each architecture expects (read off pcjax's own init).

A torch name ``layer1.0.conv1.weight`` is the JAX leaf ``params["encoder"]["layer1"]["0"]["conv1"]["weight"]``;
batch-norm running statistics go to ``state``. An encoder family whose torch module names differ from its pcjax
keys says how in its record (`Backbone.torch_prefixes`, pcjax/backbones.py); the ResNets' are the same. Conv
kernels OIHW <-> HWIO, linear weights (out, in) <-> (in, out); nothing else changes (no dtype change).
"""

import functools

import jax
import numpy as np
import torch

from pcjax import head as pc_head
from pcjax import model as pc_model
from pcjax.convert.errors import ArchitectureError, KeyMismatchError
from pcjax.model import flatten, unflatten

STATE_LEAVES = ("running_mean", "running_var", "num_batches_tracked")
# Registration order of the torch modules (what torch's state_dict() follows), and of a module's tensors.
_MODULE_RANK = {
    name: rank
    for rank, name in enumerate(
        ("conv1", "bn1", "conv2", "bn2", "conv3", "bn3", "downsample", "layer1", "layer2", "layer3", "layer4")
        + ("compress", "fc_cls_azi", "fc_cls_ele", "fc_cls_inp", "fc_reg_azi", "fc_reg_ele", "fc_reg_inp")
    )
}
_LEAF_RANK = {
    leaf: rank for rank, leaf in enumerate(("weight", "bias", "running_mean", "running_var", "num_batches_tracked"))
}
PARTS = ("encoder", "head")


def torch_to_jax(array: np.ndarray) -> np.ndarray:
    """OIHW conv kernel -> HWIO, (out, in) linear weight -> (in, out), other arrays unchanged. A fresh copy."""
    if array.ndim == 4:
        array = array.transpose(2, 3, 1, 0)
    elif array.ndim == 2:
        array = array.T
    return np.array(array, order="C", copy=True)


def jax_to_torch(array: np.ndarray) -> np.ndarray:
    """Inverse of torch_to_jax: HWIO -> OIHW, (in, out) -> (out, in). A fresh C-contiguous copy."""
    if array.ndim == 4:
        array = array.transpose(3, 2, 0, 1)
    elif array.ndim == 2:
        array = array.T
    return np.array(array, order="C", copy=True)


def _torch_shape(shape) -> tuple:
    if len(shape) == 4:
        return (shape[3], shape[2], shape[0], shape[1])
    if len(shape) == 2:
        return (shape[1], shape[0])
    return tuple(shape)


@functools.lru_cache(maxsize=16)
def expected_layout(part: str, arch: str) -> dict:
    """{torch name: ("params" | "state", torch shape, pcjax dotted key)} of pcjax's encoder or head for ``arch``."""
    family = pc_model.backbone(arch)
    if part == "encoder":
        build, torch_name = lambda: family.init(jax.random.key(0), arch), family.torch_name
    else:
        build, torch_name = lambda: pc_head.init(jax.random.key(0), family.feature_dim(arch)), str
    params, state = jax.eval_shape(build)
    groups = {"params": flatten(params), "state": flatten(state)}
    return {
        torch_name(key): (group, _torch_shape(leaf.shape), key) for group, leaves in groups.items()
        for key, leaf in leaves.items()
    }  # fmt: skip


def _skeleton(names) -> dict:
    """Dotted names -> nested dicts of their parts (leaves {}): the structure a family's arch_of reads."""
    tree = {}
    for name in names:
        node = tree
        for part in name.split("."):
            node = node.setdefault(part, {})
    return tree


def infer_arch(names) -> str:
    """The architecture encoder state_dict names show, each family reading them as its pcjax keys; ValueError
    saying what they hold when no registered architecture has them (pcjax.model.first_arch)."""
    names = [str(name) for name in names]
    families = pc_model.families()
    return pc_model.first_arch((family, _skeleton(map(family.pcjax_name, names))) for family in families)


def resolve_arch(names, arch, path) -> str:
    """The architecture to convert to: inferred from the names, checked against ``arch`` when given."""
    known = ", ".join(pc_model.BACKBONES)
    if arch is not None and arch not in pc_model.BACKBONES:
        raise ArchitectureError(f"{path}: unsupported architecture {arch!r}; choose one of {known}")
    try:
        inferred = infer_arch(names)
    except ValueError as err:
        if arch is None:
            raise ArchitectureError(
                f"{path}: cannot tell the architecture ({err}); pass arch= / --arch to check its tensors against "
                f"one of {known}"
            ) from None
        inferred = None
    if arch is not None and inferred is not None and inferred != arch:
        raise ArchitectureError(f"{path}: the checkpoint holds a {inferred}, not the requested {arch}")
    return arch or inferred


def tree_arch(encoder_params: dict, path) -> str:
    """The architecture of a pcjax encoder tree (pcjax.model.encoder_arch); ArchitectureError naming ``path``."""
    try:
        return pc_model.encoder_arch(encoder_params)
    except ValueError as err:
        raise ArchitectureError(f"{path}: {err}") from None


def check_part(sd: dict, layout: dict, where: str) -> tuple:
    """(missing, unexpected, wrong) names, as the file spells them, of a torch state_dict against a layout."""
    missing = [where + name for name in sorted(layout, key=_torch_sort_key) if name not in sd]
    unexpected = [where + str(name) for name in sd if name not in layout]
    wrong = []
    for name, value in sd.items():
        if name not in layout:
            continue
        if not isinstance(value, torch.Tensor):
            wrong.append(f"{where}{name} (a {type(value).__name__}, not a tensor)")
        elif tuple(value.shape) != layout[name][1]:
            wrong.append(f"{where}{name} (shape {tuple(value.shape)}, expected {layout[name][1]})")
    return missing, unexpected, wrong


def fill_num_batches_tracked(sd: dict, layout: dict) -> bool:
    """Add num_batches_tracked = 0 (as torch's BatchNorm does) when the file has none at all (torch < 0.4.1 files).

    Returns whether it filled them; ``sd`` is changed in place.
    """
    wanted = [name for name in layout if name.endswith(".num_batches_tracked")]
    if not wanted or any(name in sd for name in wanted):
        return False
    sd.update({name: torch.zeros((), dtype=torch.int64) for name in wanted})
    return True


def check_parts(parts: dict, layouts: dict, prefixes: dict, path, stray=()) -> None:
    """Check every part against its layout; one KeyMismatchError listing every problem at once."""
    missing, unexpected, wrong = [], [], list()
    for part, sd in parts.items():
        m, u, w = check_part(sd, layouts[part], prefixes.get(part, ""))
        missing += m
        unexpected += u
        wrong += w
    unexpected += list(stray)
    if missing or unexpected or wrong:
        raise KeyMismatchError(path, missing, unexpected, wrong)


def torch_to_pytrees(parts: dict, layouts: dict) -> tuple:
    """{part: torch state_dict} (checked) -> (params, state) nested dicts of numpy arrays in JAX layout."""
    flat = {"params": {}, "state": {}}
    for part, sd in parts.items():
        for name, (group, _, key) in layouts[part].items():
            flat[group][f"{part}.{key}"] = torch_to_jax(sd[name].detach().numpy())
    return unflatten(flat["params"]), unflatten(flat["state"])


def _torch_sort_key(name: str):
    """Sort key putting names in torch's state_dict order (module registration order, numeric indices)."""
    *modules, leaf = name.split(".")
    module_key = tuple(
        (0, int(p), "") if p.isdigit() else (1 + _MODULE_RANK.get(p, len(_MODULE_RANK)), 0, p) for p in modules
    )
    return module_key, _LEAF_RANK.get(leaf, len(_LEAF_RANK)), leaf


def torch_order(sd: dict) -> dict:
    """sd re-keyed in the order torch's state_dict() lists a torchvision ResNet / BaselineEstimator."""
    return {name: sd[name] for name in sorted(sd, key=_torch_sort_key)}


def pytrees_to_torch(params: dict, state: dict, arch: str) -> dict:
    """(params, state) in JAX layout -> {part: torch state_dict} for each part present ("encoder", "head"), the
    encoder's names those of ``arch``'s family.

    Tensors are fresh CPU tensors in torch layout and dtype (num_batches_tracked int64, as torch keeps it).
    """
    names = {"encoder": pc_model.backbone(arch).torch_name, "head": str}
    parts = {}
    for part in PARTS:
        if part not in params:
            continue
        flat = {**flatten(params[part]), **flatten(state.get(part, {}))}
        sd = {}
        for key, value in flat.items():
            array = jax_to_torch(np.asarray(value))
            if key.endswith(".num_batches_tracked"):
                array = array.astype(np.int64)
            sd[names[part](key)] = torch.from_numpy(array)
        parts[part] = sd
    return parts
