"""Data: annotation tables, raw-dataset builders, OpenCV augmentations, the loader, the synthetic renderer."""


def preprocess_crop(image_rgb_uint8, box_xyxy, size: int = 224):
    """Crop box (left, upper, right, lower), resize-and-pad to (size, size, 3), ImageNet-normalise -> float32."""
    from pcjax.data.augment import preprocess_crop as _preprocess_crop

    return _preprocess_crop(image_rgb_uint8, box_xyxy, size)
