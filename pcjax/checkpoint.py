"""Training checkpoints: params, state and optimiser state as safetensors, plus a JSON of where the run stands.

Layout under a run folder:  OUT/checkpoints/step-000001234/{arrays.safetensors, meta.json}
- arrays.safetensors: flat keys `params.<dotted>`, `state.<dotted>` (as pcjax.model.save) and `opt.<path>` for
  the leaves of the optax state, flattened in tree order with their key paths.
- meta.json: {"step", "epoch", "step_in_epoch", "rng", "config", ...} (whatever the caller passes).
A checkpoint is written into a hidden temporary folder beside its final name and renamed into place, so a
reader (or a run killed mid-write) never sees half of one. Only the newest `keep` checkpoints are kept.
"""

import json
import os
import re
import shutil

import jax
import numpy as np

from pcjax.files import atomic_folder, space_reported, write_synced
from pcjax.model import check_tree, flatten, unflatten

ARRAYS = "arrays.safetensors"
META = "meta.json"
_NAME = re.compile(r"^step-(\d{9})$")


def checkpoint_dir(out_dir) -> str:
    return os.path.join(str(out_dir), "checkpoints")


def _opt_key(path) -> str:
    return "opt" + jax.tree_util.keystr(path)


def flatten_opt_state(opt_state) -> dict:
    """optax state -> {"opt<key path>": numpy array}, one entry per leaf."""
    leaves = jax.tree_util.tree_flatten_with_path(opt_state)[0]
    return {_opt_key(path): np.asarray(leaf) for path, leaf in leaves}


def unflatten_opt_state(flat: dict, template, source: str = "checkpoint"):
    """Rebuild an optax state shaped like `template` (e.g. optimizer.init(params)) from flatten_opt_state output."""
    paths_leaves, treedef = jax.tree_util.tree_flatten_with_path(template)
    leaves = []
    for path, ref in paths_leaves:
        key = _opt_key(path)
        if key not in flat:
            raise ValueError(
                f"{source}: optimiser state entry {key!r} missing (was the optimiser configured differently?)"
            )
        value = flat[key]
        if value.shape != np.shape(ref) or value.dtype != np.asarray(ref).dtype:
            raise ValueError(
                f"{source}: optimiser state entry {key!r} is {value.dtype}{list(value.shape)}, "
                f"expected {np.asarray(ref).dtype}{list(np.shape(ref))}"
            )
        leaves.append(value)
    extra = sorted(set(k for k in flat if k.startswith("opt")) - {_opt_key(p) for p, _ in paths_leaves})
    if extra:
        raise ValueError(f"{source}: unexpected optimiser state entries {extra[:5]}")
    return jax.tree_util.tree_unflatten(treedef, leaves)


def save(out_dir, *, params, state, opt_state, meta: dict, keep: int = 2) -> str:
    """Write a checkpoint for meta["step"] atomically; prune to the newest `keep`. Returns its folder.

    params/state/opt_state: host (or single-device) trees. meta must be JSON-serialisable and hold "step".
    An old checkpoint is pruned by renaming it to a hidden temporary name first, so a kill mid-deletion never
    leaves a folder that looks complete; the checkpoint just written is never pruned.
    """
    from safetensors.numpy import save as save_tensors

    step = int(meta["step"])
    root = checkpoint_dir(out_dir)
    final = os.path.join(root, f"step-{step:09d}")
    tensors = {k: np.asarray(v) for k, v in flatten({"params": params, "state": state}).items()}
    tensors.update(flatten_opt_state(opt_state))
    arrays = save_tensors(tensors, metadata={"format": "pcjax-train-checkpoint-v1"})
    meta_text = json.dumps(meta, indent=1, sort_keys=True).encode()
    with space_reported(final, len(arrays) + len(meta_text)), atomic_folder(final) as tmp:
        write_synced(os.path.join(tmp, ARRAYS), arrays)
        write_synced(os.path.join(tmp, META), meta_text)
    older = [path for path in list_checkpoints(out_dir) if path != final]
    for old in older[: max(len(older) - (keep - 1), 0)]:
        _remove(old)
    for name in os.listdir(root):  # leftovers of runs killed mid-write or mid-prune
        if name.startswith(".tmp-"):
            shutil.rmtree(os.path.join(root, name), ignore_errors=True)
    return final


def _remove(folder: str) -> None:
    """Delete a checkpoint folder: first renamed out of the listing (atomic), then removed."""
    doomed = os.path.join(os.path.dirname(folder), f".tmp-old-{os.path.basename(folder)}")
    os.rename(folder, doomed)
    shutil.rmtree(doomed, ignore_errors=True)


def list_checkpoints(out_dir) -> list:
    """Complete checkpoint folders (both files present) under out_dir, oldest first."""
    root = checkpoint_dir(out_dir)
    if not os.path.isdir(root):
        return []
    complete = lambda name: all(os.path.isfile(os.path.join(root, name, file)) for file in (ARRAYS, META))
    return [os.path.join(root, n) for n in sorted(os.listdir(root)) if _NAME.match(n) and complete(n)]


def latest(out_dir) -> str | None:
    """The newest complete checkpoint folder under out_dir, or None."""
    found = list_checkpoints(out_dir)
    return found[-1] if found else None


def read_meta(path) -> dict:
    """meta.json of a checkpoint folder: a dict with a non-negative integer "step". ValueError naming the file."""
    file = os.path.join(str(path), META)
    try:
        with open(file, encoding="utf-8") as f:
            meta = json.load(f)
    except (OSError, ValueError) as err:  # UnicodeDecodeError and JSONDecodeError are ValueErrors
        raise ValueError(f"{file}: unreadable checkpoint metadata ({err})") from err
    step = meta.get("step") if isinstance(meta, dict) else None
    if type(step) is not int or step < 0:
        raise ValueError(f"{file}: not checkpoint metadata (expected a JSON object with a non-negative integer 'step')")
    return meta


def _match_template(flat: dict, template, prefix: str, source: str):
    """Rebuild `template`'s tree (keys, shapes, dtypes) from flat `prefix.<dotted>` entries; clear errors."""
    want = {f"{prefix}.{k}": v for k, v in flatten(template).items()}
    have = {k: v for k, v in flat.items() if k == prefix or k.startswith(prefix + ".")}
    check_tree(have, want, source)
    dotted = lambda path: ".".join([prefix, *(str(k.key) for k in path)])
    return jax.tree_util.tree_map_with_path(lambda path, _: flat[dotted(path)], template)


def load(path, opt_state_template=None, like=None):
    """Read a checkpoint folder. Returns (params, state, opt_state or None, meta), arrays as numpy.

    opt_state_template: a tree shaped like the optimiser state (optimizer.init(params)); without it the
    optimiser state is not rebuilt (e.g. for evaluation). like: optional (params, state) of the model being
    resumed; the checkpoint must match it key by key, shape by shape (empty subtrees are kept).
    """
    from safetensors.numpy import load_file

    file = os.path.join(str(path), ARRAYS)
    try:
        flat = load_file(file)
    except Exception as err:  # safetensors raises several types for bad files
        raise ValueError(f"{file}: not a readable checkpoint ({err})") from err
    if like is not None:
        params = _match_template(flat, like[0], "params", file)
        state = _match_template(flat, like[1], "state", file)
    else:
        tree = unflatten({k: v for k, v in flat.items() if not k.startswith("opt")}, file)
        if "params" not in tree:
            raise ValueError(f"{file}: no 'params.*' entries")
        params, state = tree["params"], tree.get("state", {})
    opt_state = None if opt_state_template is None else unflatten_opt_state(flat, opt_state_template, file)
    return params, state, opt_state, read_meta(path)
