"""Reading the weights `train.py --init` starts from: a pcjax weights file, or a torch checkpoint (the official
MoCo layout that `python -m pcjax.pretrain` writes, MoCo releases, torchvision, PoseContrast) read through
pcjax.convert, which needs torch."""


def is_torch_file(path) -> bool:
    """Whether path is a file that is not safetensors (so a torch checkpoint, if anything pcjax.convert reads)."""
    import os

    if not os.path.isfile(path):
        return False
    with open(path, "rb") as f:
        head = f.read(9)
    return not (len(head) == 9 and head[8:9] == b"{")


def load_init(path):
    """(params, state) of the weights file or torch checkpoint at path, arrays as pcjax.model.load gives them.
    ValueError naming the file when it is neither, or when it is a torch file and torch is not installed."""
    from pcjax import model

    if not is_torch_file(path):
        return model.load(path)
    try:
        from pcjax import convert
    except ImportError as error:
        raise ValueError(
            f"{path} is a torch checkpoint: reading it needs torch ({error}); or convert it where torch is, with "
            "pcjax-convert SRC DST.safetensors"
        ) from None
    import jax.numpy as jnp

    params, state = convert.load_torch_checkpoint(path)
    as_jax = lambda tree: {k: as_jax(v) if isinstance(v, dict) else jnp.asarray(v) for k, v in tree.items()}
    return as_jax(params), as_jax(state)
