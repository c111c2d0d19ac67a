"""pcjax: PoseContrast class-agnostic 3D viewpoint estimation as pure JAX functions.

Submodules load on first use, so `import pcjax` stays light (no OpenCV or torch until needed).

Importing pcjax makes two process-wide settings before JAX starts its backend, each only where the user left it
unset (pcjax.platform has the details): on a CPU-only JAX, XLA_FLAGS gets the flag that sends convolutions to XLA's
own kernels rather than YNNPACK's (faster here; any XLA_FLAGS of the user's, even an empty one, is kept as it is),
and JAX's persistent compilation cache goes to ~/.cache/pcjax/jax (PCJAX_COMPILATION_CACHE=DIR moves it, =0 turns
it off; JAX_COMPILATION_CACHE_DIR of the user's wins).
"""

import importlib

from pcjax import platform as _platform

_platform.configure()

_FUNCTIONS = {
    "euler_to_matrix": "geometry",
    "geodesic_distance": "geometry",
    "rotation_error_deg": "geometry",
    "pose_nce": "losses",
    "angle_loss": "losses",
    "encode_bins": "pose",
    "decode_bins": "pose",
}
_MODULES = (
    "nn",
    "resnet",
    "backbones",
    "head",
    "model",
    "geometry",
    "pose",
    "losses",
    "moco",
    "metrics",
    "data",
    "train_step",
    "checkpoint",
    "config",
    "datasets",
    "evaluation",
    "inference",
    "report",
    "runlog",
    "training",
    "platform",
    "onednn",
)

__all__ = [*_FUNCTIONS, *_MODULES]


def __getattr__(name):
    if name in _FUNCTIONS:
        return getattr(importlib.import_module(f"pcjax.{_FUNCTIONS[name]}"), name)
    if name in _MODULES:
        return importlib.import_module(f"pcjax.{name}")
    raise AttributeError(f"module 'pcjax' has no attribute {name!r}")
