"""pcjax: PoseContrast class-agnostic 3D viewpoint estimation as pure JAX functions.

Submodules load on first use, so `import pcjax` stays light (no OpenCV or torch until needed).
"""

import importlib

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
    "head",
    "model",
    "geometry",
    "pose",
    "losses",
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
)

__all__ = [*_FUNCTIONS, *_MODULES]


def __getattr__(name):
    if name in _FUNCTIONS:
        return getattr(importlib.import_module(f"pcjax.{_FUNCTIONS[name]}"), name)
    if name in _MODULES:
        return importlib.import_module(f"pcjax.{name}")
    raise AttributeError(f"module 'pcjax' has no attribute {name!r}")
