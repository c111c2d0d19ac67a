"""Torch checkpoints -> pcjax (params, state) and weights files, and back."""

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pcjax import model as pc_model
from pcjax.convert import layout
from pcjax.convert.errors import BadValuesError, NotACheckpointError, UnknownFormatError
from pcjax.convert.torch_files import identify, read_torch_file, write_torch_file

FORMAT_DESCRIPTIONS = {
    "moco-v1": "MoCo v1 release",
    "moco-v2": "MoCo v2 release",
    "moco": "MoCo release",
    "posecontrast-moco": "PoseContrast repository's re-saved MoCo",
    "torchvision": "torchvision ResNet state_dict",
    "posecontrast": "PoseContrast training checkpoint (net_feat + net_vp)",
}
_DROPPED_STEMS = ("fc", "projection_head", "prototypes", "encoder_k", "queue", "queue_ptr")


@dataclass
class Conversion:
    """A checkpoint read into pcjax form, with what the report needs.

    params, state: {"encoder": …[, "head": …]} numpy arrays in JAX layout; torch: {part: torch state_dict} as
    read (torch layout, checked); prefix: {part: where it sits in the file}; dropped: file keys left out on
    purpose; arch; arch_inferred: whether arch came from the keys; notes: remarks for the user.
    """

    path: str
    format: str
    arch: str
    arch_inferred: bool
    params: dict
    state: dict
    torch: dict
    prefix: dict
    dropped: list = field(default_factory=list)
    notes: list = field(default_factory=list)


def read_torch_checkpoint(path, arch: str | None = None) -> Conversion:
    """Read any supported torch checkpoint (recognised by content) and check it tensor by tensor.

    arch: a name of pcjax.model.BACKBONES ("resnet18", …), or None to infer it from the keys (a mismatch between
    the two is an error). Raises a ConversionError subclass whose message names the file and keys.
    """
    path = os.fspath(path)
    checkpoint = identify(read_torch_file(path), path)
    resolved = layout.resolve_arch(checkpoint.encoder, arch, path)
    parts = {"encoder": checkpoint.encoder}
    if checkpoint.head is not None:
        parts["head"] = checkpoint.head
    layouts = {part: layout.expected_layout(part, resolved) for part in parts}
    notes = []
    if layout.fill_num_batches_tracked(parts["encoder"], layouts["encoder"]):
        notes.append("the file has no num_batches_tracked (torch < 0.4.1): set to 0, as torch's BatchNorm does")
    layout.check_parts(parts, layouts, checkpoint.prefix, path, checkpoint.stray)
    params, state = layout.torch_to_pytrees(parts, layouts)
    try:  # the check every loaded tree passes (weights files and checkpoint folders too); dtypes kept as in the file
        pc_model.check_parameters(params, state, path, resolved, cast=False)
    except ValueError as err:
        raise BadValuesError(str(err)) from None
    return Conversion(
        path,
        checkpoint.format,
        resolved,
        arch is None,
        params,
        state,
        parts,
        checkpoint.prefix,
        checkpoint.dropped,
        notes,
    )


def load_torch_checkpoint(path, arch: str | None = None):
    """Torch checkpoint -> (params, state) ready for pcjax.model.apply / features; "head" only when the file has one.

    Leaves are numpy arrays in JAX layout (HWIO kernels, (in, out) linear weights), dtypes as in the file.
    """
    conversion = read_torch_checkpoint(path, arch)
    return conversion.params, conversion.state


def torch_state_dicts(params: dict, state: dict, path="weights") -> tuple:
    """(params, state) in JAX layout -> (arch, {part: torch state_dict in torch's key order}), checked key by key."""
    unknown = sorted(set(params) - set(layout.PARTS))
    if unknown or "encoder" not in params:
        raise UnknownFormatError(f"{path}: expected params 'encoder' and optionally 'head', found {sorted(params)}")
    arch = layout.tree_arch(params["encoder"], path)
    parts = layout.pytrees_to_torch(params, state, arch)
    layouts = {part: layout.expected_layout(part, arch) for part in parts}
    layout.check_parts(parts, layouts, {part: f"{part}." for part in parts}, path)
    return arch, {part: layout.torch_order(sd) for part, sd in parts.items()}


def torch_checkpoint_object(parts: dict) -> dict:
    """What to torch.save: {"net_feat", "net_vp"} (PoseContrast's layout) with a head, else the ResNet state_dict."""
    if "head" in parts:
        return {"net_feat": parts["encoder"], "net_vp": parts["head"]}
    return parts["encoder"]


def save_torch_checkpoint(path, params: dict, state: dict) -> str:
    """Write (params, state) as a torch checkpoint, atomically. Returns the architecture.

    With a head: {"net_feat": ResNet state_dict, "net_vp": BaselineEstimator state_dict}, which PoseContrast's
    code loads; without: a torchvision-style ResNet state_dict. Either way there is no fc (strict loading of a
    torchvision resnet50 succeeds apart from fc.weight and fc.bias).
    """
    arch, parts = torch_state_dicts(params, state, path)
    write_torch_file(path, torch_checkpoint_object(parts))
    return arch


def is_safetensors(path) -> bool:
    """Whether the file starts like a safetensors file (8-byte little-endian header size, then a JSON object)."""
    try:
        with open(path, "rb") as f:
            head = f.read(9)
    except OSError:
        return False
    if len(head) < 9 or head[8:9] != b"{":
        return False
    size = int.from_bytes(head[:8], "little")
    return 0 < size <= Path(path).stat().st_size - 8


def read_weights(path) -> tuple:
    """A pcjax safetensors weights file -> (params, state) of numpy arrays. Raises ConversionError."""
    path = os.fspath(path)
    if not Path(path).is_file():
        raise NotACheckpointError(f"{path}: no such file")
    try:
        params, state = pc_model.load(path)
    except ValueError as err:
        raise NotACheckpointError(str(err).splitlines()[0]) from None
    to_numpy = lambda tree: {k: to_numpy(v) if isinstance(v, dict) else np.asarray(v) for k, v in tree.items()}
    return to_numpy(params), to_numpy(state)


def convert_to_safetensors(src, dst, arch: str | None = None) -> Conversion:
    """Read a torch checkpoint and write a pcjax weights file (atomic), with metadata naming its origin."""
    conversion = read_torch_checkpoint(src, arch)
    metadata = {"source": Path(src).name, "source_format": conversion.format, "converted_by": "pcjax-convert"}
    pc_model.save(dst, conversion.params, conversion.state, metadata)
    return conversion


def count_tensors(params: dict, state: dict) -> tuple:
    """(trained tensors, state tensors, trained scalars) of a (params, state) pair."""
    flat_params, flat_state = pc_model.flatten(params), pc_model.flatten(state)
    return len(flat_params), len(flat_state), int(sum(np.size(v) for v in flat_params.values()))


def summarize_dropped(names) -> str:
    """Short description of dropped keys: 'state_dict.module.encoder_k.* (160), state_dict.module.queue (1)'."""
    stems = {}
    for name in names:
        parts = name.split(".")
        cut = next((i for i, p in enumerate(parts) if p in _DROPPED_STEMS), len(parts) - 1)
        stem = ".".join(parts[: cut + 1]) + (".*" if cut + 1 < len(parts) else "")
        stems[stem] = stems.get(stem, 0) + 1
    return ", ".join(f"{stem} ({count})" for stem, count in stems.items())
