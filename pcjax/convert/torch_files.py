"""Reading torch checkpoint files safely, and recognising which kind of checkpoint they hold, by content.

Supported layouts (``identify`` returns the first name):
  moco-v1 / moco-v2   MoCo releases: {"state_dict": {"module.encoder_q.…", "module.encoder_k.…", "module.queue", …}}
  posecontrast-moco   the PoseContrast repository's re-saved MoCo: {"model": {"conv1.weight", …, "fc.…"}, "__author__"}
  torchvision         a plain ResNet state_dict ("conv1.weight", …), optionally "module."-prefixed, or under
                      "state_dict" / "model" (training scripts' wrappers)
  posecontrast        PoseContrast training checkpoints: {"net_feat": ResNet state_dict, "net_vp": head, "epoch": …}
"""

import io
import os
import pickle
import re
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import torch

from pcjax.convert.errors import NotACheckpointError, UnknownFormatError, UnsafeCheckpointError

# Encoder sub-modules that are not part of the backbone: torchvision's classifier, MoCo's projection (fc),
# SwAV's projection head and prototypes. They are dropped, and listed in the report.
ENCODER_HEADS = ("fc.", "projection_head.", "prototypes.")
MOCO_QUERY = "encoder_q."
MOCO_DROPPED = ("encoder_k.", "queue", "queue_ptr")


@dataclass
class Checkpoint:
    """What a torch checkpoint holds, in torch names and layout.

    encoder: ResNet state_dict without prefixes or classifier; head: BaselineEstimator state_dict or None;
    prefix: where each part sits in the file ("module.encoder_q.", "net_vp.", …), to name keys as the file does;
    dropped: keys deliberately left out; stray: keys that belong to no part (reported as unexpected);
    format: one of the names in this module's doc.
    """

    format: str
    encoder: dict
    head: dict | None = None
    prefix: dict = field(default_factory=lambda: {"encoder": "", "head": ""})
    dropped: list = field(default_factory=list)
    stray: list = field(default_factory=list)


def read_torch_file(path):
    """torch.load(path) with weights_only=True on CPU (memory-mapped when the file allows). Raises ConversionError."""
    path = Path(path)
    if not path.is_file():
        raise NotACheckpointError(f"{path}: no such file")
    if path.stat().st_size == 0:
        raise NotACheckpointError(f"{path}: empty file")
    mmap = zipfile.is_zipfile(path)
    try:
        return torch.load(path, map_location="cpu", weights_only=True, mmap=mmap)
    except pickle.UnpicklingError as err:
        found = re.search(r"GLOBAL ([\w.]+)", f"{err} {err.__context__}")
        if found:
            raise UnsafeCheckpointError(
                f"{path}: refused: the file stores a pickled Python object ({found.group(1)}), and loading it would "
                "run arbitrary code; only tensors and plain containers are accepted (weights_only=True). If you "
                "trust the file, load it yourself in PyTorch and re-save just its state_dict of tensors"
            ) from None
        raise NotACheckpointError(f"{path}: not a torch checkpoint (unreadable pickle data)") from None
    except EOFError:
        raise NotACheckpointError(f"{path}: not a torch checkpoint, or truncated (file ends early)") from None
    except RuntimeError as err:
        reason = "truncated or corrupted zip archive" if "zip archive" in str(err) else _first_line(err)
        raise NotACheckpointError(f"{path}: not a readable torch checkpoint ({reason})") from None
    except Exception as err:  # the legacy loader raises KeyError, ValueError, … on foreign bytes
        raise NotACheckpointError(
            f"{path}: not a torch checkpoint ({type(err).__name__}: {_first_line(err)})"
        ) from None


def write_torch_file(path, obj) -> None:
    """torch.save(obj) to path atomically (temporary file in the same folder, then rename)."""
    from pcjax.files import atomic_write_bytes

    buffer = io.BytesIO()
    torch.save(obj, buffer)
    atomic_write_bytes(os.fspath(path), buffer.getvalue())


def _first_line(err) -> str:
    text = str(err).strip()
    return text.splitlines()[0] if text else "no details"


def _strip_prefix(sd: Mapping, prefix: str):
    """(sd without ``prefix``, prefix) when every key carries it (DataParallel's "module."), else (sd, "")."""
    if sd and all(isinstance(k, str) and k.startswith(prefix) for k in sd):
        return {k[len(prefix) :]: v for k, v in sd.items()}, prefix
    return dict(sd), ""


def _without_heads(sd: dict, where: str):
    """(backbone state_dict, dropped names as in the file) with classifier / projection heads removed."""
    kept = {k: v for k, v in sd.items() if not str(k).startswith(ENCODER_HEADS)}
    return kept, [where + k for k in sd if str(k).startswith(ENCODER_HEADS)]


def _looks_like_resnet(sd) -> bool:
    return isinstance(sd, Mapping) and "conv1.weight" in sd and any(str(k).startswith("layer1.") for k in sd)


def _moco(sd: Mapping, where: str) -> Checkpoint:
    """MoCo v1/v2 release: keep encoder_q minus its projection; drop the key encoder and the queue."""
    sd, module = _strip_prefix(sd, "module.")
    where += module
    query = {k[len(MOCO_QUERY) :]: v for k, v in sd.items() if k.startswith(MOCO_QUERY)}
    others = [k for k in sd if not k.startswith(MOCO_QUERY)]
    encoder, dropped = _without_heads(query, where + MOCO_QUERY)
    dropped += [where + k for k in others if k.startswith(MOCO_DROPPED)]
    stray = [where + k for k in others if not k.startswith(MOCO_DROPPED)]
    version = "moco-v2" if "fc.0.weight" in query else "moco-v1" if "fc.weight" in query else "moco"
    return Checkpoint(version, encoder, None, {"encoder": where + MOCO_QUERY, "head": ""}, dropped, stray)


def _plain(sd: Mapping, name: str, where: str) -> Checkpoint:
    sd, module = _strip_prefix(sd, "module.")
    encoder, dropped = _without_heads(sd, where + module)
    return Checkpoint(name, encoder, None, {"encoder": where + module, "head": ""}, dropped)


def _posecontrast(obj: Mapping, path) -> Checkpoint:
    """PoseContrast training checkpoint: net_feat (ResNet with a 128-way fc, dropped) and net_vp (the head)."""
    encoder, module = _strip_prefix(_as_dict(obj["net_feat"], path, "net_feat"), "module.")
    encoder, dropped = _without_heads(encoder, "net_feat." + module)
    prefix = {"encoder": "net_feat." + module, "head": "net_vp."}
    head = None
    if obj.get("net_vp") is not None:
        head, head_module = _strip_prefix(_as_dict(obj["net_vp"], path, "net_vp"), "module.")
        prefix["head"] += head_module
    return Checkpoint("posecontrast", encoder, head, prefix, dropped)


def identify(obj, path="checkpoint") -> Checkpoint:
    """Recognise a loaded checkpoint object by its content. Raises UnknownFormatError naming what it found."""
    if not isinstance(obj, Mapping):
        raise UnknownFormatError(f"{path}: holds a {type(obj).__name__}, not a dict of tensors")
    if "net_feat" in obj:
        return _posecontrast(obj, path)
    for key in ("state_dict", "model"):
        inner = obj.get(key)
        if not isinstance(inner, Mapping):
            continue
        if key == "state_dict" and any(str(k).startswith(("module." + MOCO_QUERY, MOCO_QUERY)) for k in inner):
            return _moco(inner, "state_dict.")
        if _looks_like_resnet(_strip_prefix(inner, "module.")[0]):
            moco = key == "model" and obj.get("__author__") == "MOCO"
            return _plain(inner, "posecontrast-moco" if moco else "torchvision", key + ".")
    if _looks_like_resnet(_strip_prefix(obj, "module.")[0]):
        return _plain(obj, "torchvision", "")
    keys = ", ".join(sorted(map(str, obj))[:8]) + (", …" if len(obj) > 8 else "")
    raise UnknownFormatError(
        f"{path}: no ResNet weights found (top-level keys: {keys or 'none'}); expected a MoCo release, a torchvision "
        "ResNet state_dict, or a PoseContrast checkpoint with net_feat/net_vp"
    )


def _as_dict(value, path, key) -> dict:
    if not isinstance(value, Mapping):
        raise UnknownFormatError(f"{path}: '{key}' holds a {type(value).__name__}, not a state_dict")
    return dict(value)
