"""Data: annotation tables, raw-dataset builders, OpenCV augmentations, the loader, the synthetic renderer."""

from pcjax.data.augment import preprocess_crop

__all__ = ["preprocess_crop"]
