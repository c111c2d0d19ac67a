"""Image augmentations of the reference training pipeline, in OpenCV/numpy.

Images are numpy arrays (H, W, 3) RGB uint8 unless stated; normalised images are float32.
Every random augmentation is a pure function of (image, rng) with rng a ``np.random.Generator``.
Boxes are (left, upper, right, lower) pixels, right/lower exclusive; angles are degrees
[azimuth, elevation, inplane_rotation] in the dataset convention (docs/conventions.md, section 1).

Behaviour follows the reference (PIL + torchvision): PIL crop (outside = black, float boxes
rounded), torchvision resize of the shorter side then centred black padding, PIL ImageEnhance
colour jitter in a random order (torchvision ColorJitter), PIL's "L" grayscale, PIL rotate
(nearest neighbour, counter-clockwise, same size, black corners), ImageNet normalisation and
AlexNet-style PCA lighting noise added after normalisation.
"""

import math

import cv2
import numpy as np

from pcjax import pose

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)
# Principal components of ImageNet RGB pixels (values in [0, 1]): eigenvalues and eigenvectors (columns).
IMAGENET_EIGVAL = np.array([0.2175, 0.0188, 0.0045])
IMAGENET_EIGVEC = np.array(
    [
        [-0.5675, 0.7192, 0.4009],
        [-0.5808, -0.0045, -0.8140],
        [-0.5836, -0.6948, 0.4203],
    ]
)
# The reference blurs only objects whose ground-truth box has both sides larger than this (pixels).
BLUR_MIN_BOX_SIDE = 224

_PIL_GRAY_MATRIX = np.array([[19595.0, 38470.0, 7471.0]]) / 65536.0
_TRUNCATE = -0.5 + 1e-4
# Per-channel affine map of cv2.transform: [x, 1] -> x / (255 std) - mean / std.
_NORMALIZE_MATRIX = np.concatenate(
    [np.diag(1.0 / (255.0 * IMAGENET_STD.astype(np.float64))), (-IMAGENET_MEAN / IMAGENET_STD)[:, None]], axis=1
)


def _pixel_box(box):
    """(left, upper, right, lower) rounded to integer pixels as PIL's crop does (Python round)."""
    return tuple(int(round(float(value))) for value in box)


def crop(image, box):
    """Region box (left, upper, right, lower) of image (H, W, C) -> (lower - upper, right - left, C).

    Float coordinates are rounded; the parts of the box outside the image are black (zeros), as PIL's crop.
    """
    left, upper, right, lower = _pixel_box(box)
    if right <= left or lower <= upper:
        raise ValueError(f"empty crop box {tuple(box)}")
    height, width = image.shape[:2]
    if left >= 0 and upper >= 0 and right <= width and lower <= height:
        return image[upper:lower, left:right]
    out = np.zeros((lower - upper, right - left, *image.shape[2:]), dtype=image.dtype)
    x0, y0, x1, y1 = max(left, 0), max(upper, 0), min(right, width), min(lower, height)
    if x1 > x0 and y1 > y0:
        out[y0 - upper : y1 - upper, x0 - left : x1 - left] = image[y0:y1, x0:x1]
    return out


def jitter_box(box, image_hw, rng, fraction=0.1):
    """Randomly jittered box, the reference's rule -> (4,) float64 integer pixels (left, upper, right, lower).

    With w, h the box size: left += trunc(u·w), upper += trunc(u·h) for u ~ U(-fraction, fraction), then clamped
    to >= 0; right = left0 + trunc(v·w), lower = upper0 + trunc(v·h) for v ~ U(1 - fraction, 1 + fraction),
    clamped to the image. At least one pixel wide and high.
    """
    left, upper, right, lower = (float(value) for value in box)
    width, height = right - left, lower - upper
    low = np.array([-fraction, -fraction, 1.0 - fraction, 1.0 - fraction])
    u = rng.uniform(low, low + 2.0 * fraction)
    new_left = max(0.0, left + math.trunc(u[0] * width))
    new_upper = max(0.0, upper + math.trunc(u[1] * height))
    new_right = min(float(image_hw[1]), left + math.trunc(u[2] * width))
    new_lower = min(float(image_hw[0]), upper + math.trunc(u[3] * height))
    new_left, new_upper, new_right, new_lower = _pixel_box((new_left, new_upper, new_right, new_lower))
    return np.array(
        [new_left, new_upper, max(new_right, new_left + 1), max(new_lower, new_upper + 1)], dtype=np.float64
    )


def resized_shape(height: int, width: int, size: int):
    """(new_height, new_width) of the reference's resize before padding to size x size.

    The shorter side becomes s = int(size·short/long), the longer int(s·long/short): it can land under size (one
    pixel typically, up to long/short + 1). Both are kept in [1, size] (the reference fails on a zero side).
    """
    short, long = min(height, width), max(height, width)
    new_short = max(1, int(size * short / long))
    new_long = min(size, max(1, int(new_short * long / short)))
    return (new_short, new_long) if height <= width else (new_long, new_short)


def pad_amounts(height: int, width: int, size: int):
    """(top, bottom, left, right) black padding of an (height, width) image to size x size: ⌈slack/2⌉ first."""
    slack_h, slack_w = size - height, size - width
    return (slack_h + 1) // 2, slack_h // 2, (slack_w + 1) // 2, slack_w // 2


def resize_pad(image, size: int):
    """(H, W, C) uint8 -> (size, size, C): resize keeping the aspect ratio (`resized_shape`), pad with black.

    Downscaling uses area averaging (antialiased, like PIL's bilinear resize), upscaling bilinear interpolation.
    """
    height, width, channels = image.shape[0], image.shape[1], image.shape[2:]
    new_height, new_width = resized_shape(height, width, size)
    if (new_height, new_width) != (height, width):
        shrink = new_height < height or new_width < width
        image = cv2.resize(image, (new_width, new_height), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    top, bottom, left, right = pad_amounts(new_height, new_width, size)
    padded = cv2.copyMakeBorder(np.ascontiguousarray(image), top, bottom, left, right, cv2.BORDER_CONSTANT, value=0)
    return padded.reshape(size, size, *channels)


def hflip(image, angles_deg):
    """Horizontal flip -> (flipped image, labels by `pose.flip_angles`)."""
    return cv2.flip(np.ascontiguousarray(image), 1), pose.flip_angles(np.asarray(angles_deg, dtype=np.float64))


def rotate_image(image, phi_deg: float):
    """Image rotated counter-clockwise on screen by phi_deg about its centre, same size, corners black.

    Nearest neighbour, as PIL's ``Image.rotate(phi)`` that the reference uses.
    """
    height, width = image.shape[:2]
    matrix = cv2.getRotationMatrix2D(((width - 1) / 2.0, (height - 1) / 2.0), float(phi_deg), 1.0)
    return cv2.warpAffine(
        np.ascontiguousarray(image),
        matrix,
        (width, height),
        flags=cv2.INTER_NEAREST,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0,
    )


def rotate(image, angles_deg, phi_deg: float):
    """Rotation by phi_deg counter-clockwise -> (rotated image, labels by `pose.rotate_angles`)."""
    angles = pose.rotate_angles(np.asarray(angles_deg, dtype=np.float64), float(phi_deg))
    return rotate_image(image, phi_deg), angles


def gray_levels(image):
    """(H, W, 3) RGB uint8 -> (H, W) uint8 luminance, PIL's "L" conversion (R·19595 + G·38470 + B·7471) / 2¹⁶
    rounded (OpenCV's rounding differs by one level on about 1e-5 of the colours, at exact ties)."""
    return cv2.transform(np.ascontiguousarray(image), _PIL_GRAY_MATRIX)


def _blend(degenerate, image, factor: float):
    """PIL's Image.blend(degenerate, image, factor) for uint8: degenerate + factor·(image - degenerate), clipped to
    [0, 255] and truncated. degenerate: a number or an image like `image`."""
    # OpenCV rounds to nearest: shifting by just under half a level turns that into PIL's truncation.
    if np.ndim(degenerate) == 0:
        return cv2.addWeighted(image, factor, image, 0.0, (1.0 - factor) * float(degenerate) + _TRUNCATE)
    return cv2.addWeighted(image, factor, degenerate, 1.0 - factor, _TRUNCATE)


def adjust_brightness(image, factor: float):
    """PIL ImageEnhance.Brightness: blend with black."""
    return _blend(0.0, image, factor)


def adjust_contrast(image, factor: float):
    """PIL ImageEnhance.Contrast: blend with the rounded mean gray level of the image."""
    return _blend(int(cv2.mean(gray_levels(image))[0] + 0.5), image, factor)


def adjust_saturation(image, factor: float):
    """PIL ImageEnhance.Color: blend with the image's own gray levels."""
    return _blend(cv2.cvtColor(gray_levels(image), cv2.COLOR_GRAY2RGB), image, factor)


_ADJUSTMENTS = (adjust_brightness, adjust_contrast, adjust_saturation)


def color_jitter(image, rng, brightness=0.5, contrast=0.5, saturation=0.5, p=0.8):
    """torchvision ``RandomApply([ColorJitter(brightness, contrast, saturation)], p)`` on a uint8 RGB image.

    With probability p: factors drawn uniformly in [max(0, 1 - x), 1 + x] for each of brightness, contrast,
    saturation, applied in a random order (PIL ImageEnhance semantics).
    """
    if rng.random() >= p:
        return image
    order = rng.permutation(len(_ADJUSTMENTS))
    strengths = np.array([brightness, contrast, saturation], dtype=np.float64)
    factors = rng.uniform(np.maximum(0.0, 1.0 - strengths), 1.0 + strengths)
    for k in order:
        image = _ADJUSTMENTS[k](image, factors[k])
    return image


def random_grayscale(image, rng, p=0.2):
    """With probability p, the image's "L" gray levels repeated on 3 channels (torchvision RandomGrayscale)."""
    if rng.random() >= p:
        return image
    return cv2.cvtColor(gray_levels(image), cv2.COLOR_GRAY2RGB)


def blur_image(image, sigma: float):
    """Gaussian blur of standard deviation sigma pixels, edges replicated (as PIL's GaussianBlur(radius=sigma))."""
    return cv2.GaussianBlur(np.ascontiguousarray(image), (0, 0), float(sigma), borderType=cv2.BORDER_REPLICATE)


def gaussian_blur(image, rng, p=0.5, max_sigma=4):
    """With probability p, Gaussian blur with an integer sigma drawn uniformly in [1, max_sigma] pixels.

    The reference applies it to the whole image before cropping, only for large boxes (`BLUR_MIN_BOX_SIDE`).
    """
    if rng.random() >= p:
        return image
    return blur_image(image, int(rng.integers(1, max_sigma + 1)))


def _normalize_into(image_uint8, shift, out=None):
    """(H, W, 3) uint8 -> float32 (x / 255 - mean) / std + shift (3,) per channel, written into out if given."""
    matrix = _NORMALIZE_MATRIX.copy()
    matrix[:, 3] += shift
    pixels = np.ascontiguousarray(image_uint8).astype(np.float32)
    if out is None:
        return cv2.transform(pixels, matrix)
    cv2.transform(pixels, matrix, dst=out)
    return out


def normalize(image_uint8, out=None):
    """(H, W, 3) uint8 RGB -> float32 (x / 255 - IMAGENET_MEAN) / IMAGENET_STD (written into out if given)."""
    return _normalize_into(image_uint8, np.zeros(3), out)


def lighting_shift(rng, std=0.1):
    """(3,) float64 PCA lighting offset of the normalised channels: eigvec · (alpha ⊙ eigval), alpha ~ N(0, std²)."""
    alpha = rng.normal(0.0, std, size=3)
    return IMAGENET_EIGVEC @ (alpha * IMAGENET_EIGVAL)


def lighting_noise(image_f32, rng, std=0.1):
    """PCA lighting noise on a normalised image: adds `lighting_shift` to each channel."""
    return image_f32 + lighting_shift(rng, std).astype(np.float32)


def appearance_jitter(image_uint8, rng, out=None):
    """The reference's pose-invariant transform of a resized-and-padded view -> normalised float32 image.

    Colour jitter (p = 0.8), grayscale (p = 0.2), ImageNet normalisation, PCA lighting noise (std 0.1); the last
    two fused in one pass. Written into out ((H, W, 3) float32) if given.
    """
    image = random_grayscale(color_jitter(image_uint8, rng), rng)
    return _normalize_into(image, lighting_shift(rng), out)


def preprocess_crop(image_rgb_uint8, box_xyxy, size=224):
    """Evaluation preprocessing: crop box, resize-and-pad to (size, size, 3), ImageNet-normalise -> float32."""
    return normalize(resize_pad(crop(image_rgb_uint8, box_xyxy), size))
