"""MoCo v2's augmentations (the official main_moco.py with --aug-plus) in OpenCV/numpy, as pcjax.data.augment does
the reference's: torchvision semantics on uint8 RGB images (H, W, 3), randomness from a ``np.random.Generator``.

One view: RandomResizedCrop(size, scale 0.2-1, ratio 3/4-4/3), ColorJitter(0.4, 0.4, 0.4, 0.1) with p 0.8,
RandomGrayscale p 0.2, Gaussian blur σ ~ U(0.1, 2) with p 0.5, horizontal flip p 0.5, ImageNet normalisation.
Two independent views of each image are the query and the key (the official TwoCropsTransform).
"""

import math

import cv2
import numpy as np

from pcjax.data import augment

SCALE = (0.2, 1.0)
RATIO = (3.0 / 4.0, 4.0 / 3.0)
JITTER = (0.4, 0.4, 0.4, 0.1)  # brightness, contrast, saturation, hue
JITTER_P, GRAY_P, BLUR_P, FLIP_P = 0.8, 0.2, 0.5, 0.5
BLUR_SIGMA = (0.1, 2.0)


def resized_crop_box(height: int, width: int, rng, scale=SCALE, ratio=RATIO):
    """torchvision RandomResizedCrop.get_params -> (top, left, h, w): up to 10 draws of an area fraction in `scale`
    and a log-uniform aspect ratio in `ratio` that fit the image, else the centred crop of the ratio nearest the
    image's."""
    area = height * width
    log_ratio = (math.log(ratio[0]), math.log(ratio[1]))
    for _ in range(10):
        target = area * rng.uniform(*scale)
        aspect = math.exp(rng.uniform(*log_ratio))
        w, h = int(round(math.sqrt(target * aspect))), int(round(math.sqrt(target / aspect)))
        if 0 < w <= width and 0 < h <= height:
            return int(rng.integers(0, height - h + 1)), int(rng.integers(0, width - w + 1)), h, w
    image_ratio = width / height
    if image_ratio < ratio[0]:
        w, h = width, int(round(width / ratio[0]))
    elif image_ratio > ratio[1]:
        w, h = int(round(height * ratio[1])), height
    else:
        w, h = width, height
    return (height - h) // 2, (width - w) // 2, h, w


def random_resized_crop(image, size: int, rng):
    """A random region (`resized_crop_box`) resized to (size, size): area averaging when it shrinks, bilinear else."""
    top, left, h, w = resized_crop_box(image.shape[0], image.shape[1], rng)
    region = np.ascontiguousarray(image[top : top + h, left : left + w])
    interpolation = cv2.INTER_AREA if h > size or w > size else cv2.INTER_LINEAR
    return cv2.resize(region, (size, size), interpolation=interpolation)


def adjust_hue(image, factor: float):
    """torchvision's PIL hue shift: the 8-bit hue channel (full range) rotated by int(factor·255) levels, mod 256.
    OpenCV's full-range HSV stands in for PIL's (their rounding differs by a level here and there)."""
    hsv = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2HSV_FULL)
    hsv[..., 0] = ((hsv[..., 0].astype(np.int32) + int(factor * 255)) % 256).astype(np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB_FULL)


_ADJUSTMENTS = (augment.adjust_brightness, augment.adjust_contrast, augment.adjust_saturation, adjust_hue)


def color_jitter(image, rng, strengths=JITTER, p=JITTER_P):
    """RandomApply([ColorJitter(b, c, s, h)], p): factors U[max(0, 1 - x), 1 + x] for brightness, contrast and
    saturation and U[-h, h] for hue, applied in a random order (PIL ImageEnhance semantics)."""
    if rng.random() >= p:
        return image
    order = rng.permutation(len(_ADJUSTMENTS))
    brightness, contrast, saturation, hue = strengths
    factors = [rng.uniform(max(0.0, 1.0 - x), 1.0 + x) for x in (brightness, contrast, saturation)]
    factors.append(rng.uniform(-hue, hue))
    for k in order:
        image = _ADJUSTMENTS[k](image, factors[k])
    return image


def random_blur(image, rng, sigma=BLUR_SIGMA, p=BLUR_P):
    """RandomApply([GaussianBlur(σ ~ U(sigma))], p), edges replicated (PIL's GaussianBlur(radius=σ))."""
    if rng.random() >= p:
        return image
    return augment.blur_image(image, rng.uniform(*sigma))


def random_flip(image, rng, p=FLIP_P):
    """RandomHorizontalFlip(p)."""
    return cv2.flip(np.ascontiguousarray(image), 1) if rng.random() < p else image


def moco_view(image, rng, size: int = 224, out=None):
    """One MoCo v2 view of a uint8 RGB image -> (size, size, 3) float32, ImageNet-normalised (into out if given)."""
    view = random_resized_crop(image, size, rng)
    view = augment.random_grayscale(color_jitter(view, rng), rng, p=GRAY_P)
    view = random_flip(random_blur(view, rng), rng)
    return augment.normalize(view, out=out)
