"""Viewpoints of the objects in an image: image + boxes in, angles (degrees) and bin confidences out.

For users' own code, `evaluate.py --images` and the MCAP tools. Crops go through the evaluation preprocessing
(pcjax.data.preprocess_crop) and are predicted in batches of a fixed size (the last one padded), so one compiled
program serves every call with the same batch size and crop size. Test-time flip aggregation (the reference's
--AggFlip): `aggregate_flip`.
"""

import cv2
import jax
import numpy as np

from pcjax import limits, model
from pcjax.data import augment, preprocess_crop
from pcjax.pose import bin_confidences, decode_bins, flip_angles


@jax.jit
def predict_with_confidence(params, state, images):
    """images (N, S, S, 3) preprocessed crops -> (angles (N, 3) degrees, dataset convention; confidences (N, 3),
    the softmax probability of the chosen bin of azimuth, elevation and in-plane rotation). The network runs in the
    parameters' dtype (model.infer), the bins are decoded in float32."""
    outputs, _ = model.infer(params, state, images)
    return decode_bins(outputs), bin_confidences(outputs)


@jax.jit
def predict_with_features(params, state, images):
    """images (N, S, S, 3) preprocessed crops -> (angles (N, 3) degrees, confidences (N, 3), encoder features
    (N, D) float32): predict_with_confidence plus the pooled features (for t-SNE plots)."""
    outputs, feats = model.infer(params, state, images)
    return decode_bins(outputs), bin_confidences(outputs), feats


def aggregate_flip(angles, confidence, angles_mirror, confidence_mirror):
    """Test-time flip aggregation, as the reference's --AggFlip.

    angles, confidence: (N, 3) degrees and bin confidences predicted on the crops; *_mirror: the same on their
    horizontal mirrors. The mirror's angles are un-flipped with (360 − a, e, −i) (pose.flip_angles); per object the
    prediction whose azimuth bin has the higher softmax probability is kept (the original on a tie). Returns
    (angles (N, 3) degrees, confidence (N, 3), mirrored (N,) bool: True where the mirror's prediction was kept).
    """
    angles, confidence = np.asarray(angles, np.float32), np.asarray(confidence, np.float32)
    unflipped = flip_angles(np.asarray(angles_mirror, np.float64)).astype(np.float32)
    confidence_mirror = np.asarray(confidence_mirror, np.float32)
    mirrored = confidence_mirror[:, 0] > confidence[:, 0]
    pick = mirrored[:, None]
    return np.where(pick, unflipped, angles), np.where(pick, confidence_mirror, confidence), mirrored


def mirrored_crop(image_rgb_uint8, box, size: int = 224):
    """Evaluation crop of the horizontal mirror of a box: crop, flip, resize-and-pad, normalise (as the loader's
    "images_flipped": flipped before the padding) -> (size, size, 3) float32."""
    region = cv2.flip(np.ascontiguousarray(augment.crop(image_rgb_uint8, box)), 1)
    return augment.normalize(augment.resize_pad(region, size))


def whole_image_box(image) -> tuple:
    """(left, upper, right, lower) of the whole image, pixels, right/lower exclusive."""
    height, width = image.shape[:2]
    return (0.0, 0.0, float(width), float(height))


def check_boxes(boxes, image_shape, where: str = "boxes"):
    """(K, 4) boxes (left, upper, right, lower) -> the boxes clipped to the image, (K, 4) float64; ValueError naming
    the first bad one (limits.check_box: not finite, empty, not overlapping the image, or more than
    limits.MAX_BOX_AREA_RATIO times its area)."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    clipped = [limits.check_box(box, image_shape, f"{where}[{k}]") for k, box in enumerate(boxes)]
    return np.array(clipped, np.float64).reshape(-1, 4)


def predict_crops(params, state, crops, *, batch_size: int = 32):
    """(N, S, S, 3) preprocessed crops -> (angles (N, 3) degrees, confidences (N, 3)) as numpy, in fixed-size
    batches (the last one zero-padded)."""
    crops = np.asarray(crops, np.float32)
    n = len(crops)
    angles, confidences = np.zeros((n, 3), np.float32), np.zeros((n, 3), np.float32)
    for start in range(0, n, batch_size):
        batch = crops[start : start + batch_size]
        count = len(batch)
        if count < batch_size:
            batch = np.concatenate([batch, np.zeros((batch_size - count, *batch.shape[1:]), np.float32)])
        got_angles, got_confidences = predict_with_confidence(params, state, batch)
        angles[start : start + count] = np.asarray(got_angles)[:count]
        confidences[start : start + count] = np.asarray(got_confidences)[:count]
    return angles, confidences


def padded_batch(count: int, batch_size: int) -> int:
    """Batch size for `count` crops: the next power of two, at most batch_size (few compiled shapes, little
    padding)."""
    return min(batch_size, 1 << max(count - 1, 0).bit_length())


def predict_objects(
    params,
    state,
    image_rgb_uint8,
    boxes=None,
    *,
    image_size: int = 224,
    batch_size: int = 32,
    flip_aggregation: bool = False,
):
    """Viewpoints of the objects of one image.

    image_rgb_uint8: (H, W, 3) RGB. boxes: (K, 4) (left, upper, right, lower) pixels, right/lower exclusive, clipped
    to the image (`check_boxes`); None: the whole image is one object. flip_aggregation: also predict on each crop's
    mirror and keep the more confident azimuth (`aggregate_flip`). Returns {"boxes": (K, 4) as cropped, "angles":
    (K, 3) degrees (azimuth, elevation, in-plane; dataset convention), "confidence": (K, 3) softmax probability of
    each chosen bin, "mirrored": (K,) bool, True where the mirror's prediction was kept}.
    """
    image = np.asarray(image_rgb_uint8)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"image must be (H, W, 3) uint8 RGB, got {image.shape} {image.dtype}")
    boxes = check_boxes([whole_image_box(image)] if boxes is None else boxes, image.shape)
    count = len(boxes)
    if count == 0:
        empty = np.zeros((0, 3), np.float32)
        return {"boxes": boxes, "angles": empty, "confidence": empty, "mirrored": np.zeros(0, bool)}
    crops = [preprocess_crop(image, box, size=image_size) for box in boxes]
    if flip_aggregation:
        crops += [mirrored_crop(image, box, size=image_size) for box in boxes]
    angles, confidence = predict_crops(params, state, np.stack(crops), batch_size=padded_batch(len(crops), batch_size))
    mirrored = np.zeros(count, bool)
    if flip_aggregation:
        angles, confidence, mirrored = aggregate_flip(
            angles[:count], confidence[:count], angles[count:], confidence[count:]
        )
    return {"boxes": boxes, "angles": angles, "confidence": confidence, "mirrored": mirrored}
