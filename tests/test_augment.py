"""Augmentations against independent references: PIL (the reference pipeline's own library), plain numpy
formulas, scipy's Gaussian filter, and the label rules of pcjax.pose."""

import math

import numpy as np
import pytest
import scipy.ndimage
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image, ImageEnhance, ImageFilter

from pcjax import pose
from pcjax.data import augment
from tests.support.examples import examples


def random_image(rng, height, width):
    return rng.integers(0, 256, size=(height, width, 3), dtype=np.uint8)


def smooth_image(rng, height, width):
    """Random low-frequency image (resampling filters agree on it up to a few gray levels)."""
    coarse = rng.uniform(0, 255, size=(max(2, height // 16), max(2, width // 16), 3)).astype(np.float32)
    zoom = (height / coarse.shape[0], width / coarse.shape[1], 1)
    return np.clip(scipy.ndimage.zoom(coarse, zoom, order=3), 0, 255).astype(np.uint8)[:height, :width]


# ------------------------------------------------------------------ crop and box jitter


def test_crop_inside_and_outside_matches_pil():
    rng = np.random.default_rng(0)
    image = random_image(rng, 37, 53)
    boxes = [
        (3, 4, 20, 30),
        (-5, -7, 10, 12),
        (40, 30, 70, 50),
        (-3, -3, 60, 45),
        (60, 40, 70, 50),
        (2.5, 3.5, 9.4, 8.6),
    ]
    for box in boxes:
        expected = np.asarray(Image.fromarray(image).crop(box))
        got = augment.crop(image, box)
        assert got.shape == expected.shape, box
        np.testing.assert_array_equal(got, expected, err_msg=str(box))


def test_crop_outside_is_black():
    image = np.full((10, 10, 3), 200, np.uint8)
    out = augment.crop(image, (-4, -2, 6, 12))
    assert out.shape == (14, 10, 3)
    assert (out[:2] == 0).all() and (out[12:] == 0).all() and (out[:, :4] == 0).all()
    assert (out[2:12, 4:] == 200).all()


def test_crop_rejects_empty_box():
    with pytest.raises(ValueError, match="empty crop box"):
        augment.crop(np.zeros((5, 5, 3), np.uint8), (3, 1, 3, 4))


def reference_jitter(box, image_hw, u):
    """The reference rule written out for given uniforms u (4,), int() truncation toward zero."""
    x, y, w, h = box[0], box[1], box[2] - box[0], box[3] - box[1]
    return (
        max(0, x + int(u[0] * w)),
        max(0, y + int(u[1] * h)),
        min(image_hw[1], x + int(u[2] * w)),
        min(image_hw[0], y + int(u[3] * h)),
    )


def test_jitter_box_follows_reference_rule():
    rng = np.random.default_rng(1)
    for _ in range(200):
        height, width = rng.integers(50, 400, size=2)
        left, upper = rng.integers(0, width - 10), rng.integers(0, height - 10)
        box = (left, upper, rng.integers(left + 5, width + 1), rng.integers(upper + 5, height + 1))
        seed = int(rng.integers(1 << 30))
        got = augment.jitter_box(box, (height, width), np.random.default_rng(seed))
        u = np.random.default_rng(seed).uniform([-0.1, -0.1, 0.9, 0.9], [0.1, 0.1, 1.1, 1.1])
        assert tuple(got) == reference_jitter(box, (height, width), u)
        # within the 10 % envelope and the image
        w, h = box[2] - box[0], box[3] - box[1]
        assert max(0, box[0] - 0.1 * w) - 1 <= got[0] < got[2] <= min(width, box[2] + 0.1 * w) + 1
        assert max(0, box[1] - 0.1 * h) - 1 <= got[1] < got[3] <= min(height, box[3] + 0.1 * h) + 1


def test_jitter_box_never_empty():
    rng = np.random.default_rng(2)
    for _ in range(100):
        box = augment.jitter_box((10, 10, 11, 11), (20, 20), rng)
        assert box[2] > box[0] and box[3] > box[1]


# ------------------------------------------------------------------ resize and pad


def torchvision_resize_shape(height, width, size):
    """torchvision.transforms.functional.resize(img, int(size * short / long)) output (h, w), written out."""
    requested = int(size * min(width, height) / max(width, height))
    short, long = (width, height) if width <= height else (height, width)
    new_short, new_long = requested, int(requested * long / short)
    return (new_long, new_short) if width <= height else (new_short, new_long)


@settings(max_examples=examples(300), deadline=None)
@given(st.integers(1, 2000), st.integers(1, 2000), st.sampled_from([32, 64, 224, 227]))
def test_resized_shape_matches_torchvision_rule(height, width, size):
    got = augment.resized_shape(height, width, size)
    expected = torchvision_resize_shape(height, width, size)
    if min(expected) > 0:  # torchvision fails on a zero side; we keep one pixel
        assert got == expected
    else:
        assert min(got) == 1
    aspect = max(height, width) / min(height, width)
    assert size - aspect - 1 < max(got) <= size and min(got) >= 1


def test_one_pixel_under_case_is_padded_ceil_first():
    # 224·93/151 = 137.96 -> s = 137, long = int(137·151/93) = 222: two pixels short; find a one-pixel-under case
    cases = [(h, w) for h in range(50, 300) for w in range(50, 300) if max(augment.resized_shape(h, w, 224)) == 223]
    assert cases, "no one-pixel-under aspect ratio found"
    height, width = cases[0]
    image = np.full((height, width, 3), 255, np.uint8)
    out = augment.resize_pad(image, 224)
    new_h, new_w = augment.resized_shape(height, width, 224)
    top, bottom, left, right = augment.pad_amounts(new_h, new_w, 224)
    assert (top, bottom, left, right) == (
        math.ceil((224 - new_h) / 2),
        math.floor((224 - new_h) / 2),
        math.ceil((224 - new_w) / 2),
        math.floor((224 - new_w) / 2),
    )
    rows = np.flatnonzero(out[:, :, 0].max(axis=1) > 0)
    cols = np.flatnonzero(out[:, :, 0].max(axis=0) > 0)
    assert (rows[0], 224 - 1 - rows[-1]) == (top, bottom)
    assert (cols[0], 224 - 1 - cols[-1]) == (left, right)
    assert (out[rows[0] : rows[-1] + 1, cols[0] : cols[-1] + 1] == 255).all()


@pytest.mark.parametrize("height,width", [(375, 500), (120, 80), (50, 300), (224, 224), (223, 100), (17, 400), (3, 2)])
def test_resize_pad_matches_pil_bilinear_up_to_filter(height, width):
    """Same geometry as torchvision's resize + pad on a PIL image; pixel values within a few gray levels."""
    rng = np.random.default_rng(height * 1000 + width)
    image = smooth_image(rng, height, width)
    new_h, new_w = augment.resized_shape(height, width, 224)
    resized = np.asarray(Image.fromarray(image).resize((new_w, new_h), Image.BILINEAR), dtype=np.float32)
    top, bottom, left, right = augment.pad_amounts(new_h, new_w, 224)
    expected = np.pad(resized, ((top, bottom), (left, right), (0, 0)))
    got = augment.resize_pad(image, 224).astype(np.float32)
    assert got.shape == expected.shape == (224, 224, 3)
    mask = np.zeros((224, 224), bool)
    mask[top : 224 - bottom, left : 224 - right] = True
    assert (got[~mask] == 0).all()
    assert np.abs(got - expected)[mask].mean() < 3.0


# ------------------------------------------------------------------ flip and rotation


def test_hflip_image_and_labels():
    rng = np.random.default_rng(3)
    image = random_image(rng, 20, 31)
    angles = np.array([[30.0, 10.0, 20.0], [0.0, -5.0, -180.0], [359.5, 89.0, 179.0]])
    for angle in angles:
        flipped, new_angles = augment.hflip(image, angle)
        np.testing.assert_array_equal(flipped, image[:, ::-1])
        np.testing.assert_allclose(new_angles, pose.flip_angles(angle))
    # flipping twice restores labels (modulo the 360 wrap of azimuth)
    _, once = augment.hflip(image, angles[0])
    _, twice = augment.hflip(image, once)
    np.testing.assert_allclose(twice, angles[0])
    np.testing.assert_allclose(once, [330.0, 10.0, -20.0])


@pytest.mark.parametrize("phi", [15.0, -15.0, 40.0])
@pytest.mark.parametrize("height,width", [(40, 60), (51, 33)])
def test_rotate_matches_pil_rotate(phi, height, width):
    """PIL's Image.rotate(phi) (nearest, counter-clockwise): the reference's rotation."""
    rng = np.random.default_rng(4)
    image = random_image(rng, height, width)
    expected = np.asarray(Image.fromarray(image).rotate(phi))
    got, _ = augment.rotate(image, [10.0, 0.0, 0.0], phi)
    assert got.shape == expected.shape
    mismatch = np.any(got != expected, axis=2).mean()
    assert mismatch < 0.002  # nearest-neighbour ties at pixel boundaries only (w/2 as centre gives ~0.2)


def test_rotate_is_counter_clockwise_on_screen():
    image = np.zeros((101, 101, 3), np.uint8)
    image[50, 80:] = 255  # a bar pointing right (east) from the centre
    rotated = augment.rotate_image(image, 90.0)
    ys, xs = np.nonzero(rotated[..., 0])
    # counter-clockwise by 90° on screen (y down): east -> north, i.e. above the centre
    assert np.all(ys < 50) and np.all(np.abs(xs - 50) <= 1)


def test_rotate_labels():
    angles = np.array([100.0, 20.0, 170.0])
    _, plus = augment.rotate(np.zeros((5, 5, 3), np.uint8), angles, 15.0)
    _, minus = augment.rotate(np.zeros((5, 5, 3), np.uint8), angles, -15.0)
    np.testing.assert_allclose(plus, [100.0, 20.0, -175.0])
    np.testing.assert_allclose(minus, [100.0, 20.0, 155.0])
    np.testing.assert_allclose(plus, pose.rotate_angles(angles, 15.0))


# ------------------------------------------------------------------ colour


def test_gray_levels_match_pil():
    image = random_image(np.random.default_rng(5), 256, 256)
    difference = augment.gray_levels(image).astype(int) - np.asarray(Image.fromarray(image).convert("L"))
    assert np.abs(difference).max() <= 1 and (difference != 0).mean() < 1e-4  # rounding ties only


@pytest.mark.parametrize("factor", [0.5, 0.77, 1.0, 1.31, 1.5])
@pytest.mark.parametrize(
    "ours,theirs",
    [
        (augment.adjust_brightness, ImageEnhance.Brightness),
        (augment.adjust_contrast, ImageEnhance.Contrast),
        (augment.adjust_saturation, ImageEnhance.Color),
    ],
)
def test_adjustments_match_pil_image_enhance(ours, theirs, factor):
    image = random_image(np.random.default_rng(int(factor * 100)), 40, 56)
    expected = np.asarray(theirs(Image.fromarray(image)).enhance(factor)).astype(int)
    got = ours(image, factor).astype(int)
    assert np.abs(got - expected).max() <= 1
    assert (got != expected).mean() < 1e-3  # OpenCV float rounding at integer ties: ~1e-4 of the pixels


def numpy_color_jitter(image, rng, strength=0.5, p=0.8):
    """Straightforward float64 version of RandomApply(ColorJitter(b, c, s), p) with PIL blend semantics."""
    if rng.random() >= p:
        return image
    order = rng.permutation(3)
    factors = rng.uniform(np.full(3, 1 - strength), np.full(3, 1 + strength))
    out = image.astype(np.float64)
    for k in order:
        gray = np.floor(out @ np.array([19595, 38470, 7471]) / 65536 + 0.5)
        degenerate = [0.0, np.floor(gray.mean() + 0.5), gray[..., None]][k]
        out = np.floor(np.clip(degenerate + factors[k] * (out - degenerate), 0, 255))
    return out


def test_color_jitter_matches_numpy_formula_and_rng():
    """Same draws, same result up to float rounding: off by one level on ~1e-4 of the pixels per operation, which a
    later factor <= 1.5 can stretch to two."""
    rng = np.random.default_rng(6)
    applied, mismatches = 0, []
    for trial in range(40):
        image = random_image(rng, 24, 30)
        got = augment.color_jitter(image, np.random.default_rng(trial)).astype(int)
        expected = numpy_color_jitter(image, np.random.default_rng(trial)).astype(int)
        assert np.abs(got - expected).max() <= 2
        mismatches.append((got != expected).mean())
        applied += int((got != image).any())
    assert np.mean(mismatches) < 2e-3
    assert 25 <= applied <= 39  # p = 0.8 of 40


def test_color_jitter_factor_range_and_order_cover():
    """Factors in [0.5, 1.5], all 6 orders occur."""
    orders, factors = set(), []
    for seed in range(300):
        rng = np.random.default_rng(seed)
        if rng.random() >= 0.8:
            continue
        orders.add(tuple(rng.permutation(3)))
        factors.append(rng.uniform([0.5] * 3, [1.5] * 3))
    assert len(orders) == 6
    assert 0.5 <= np.min(factors) and np.max(factors) <= 1.5


def test_random_grayscale():
    image = random_image(np.random.default_rng(7), 16, 16)
    outs = [augment.random_grayscale(image, np.random.default_rng(seed)) for seed in range(200)]
    gray = [out for out in outs if out is not image]
    assert 20 <= len(gray) <= 60  # p = 0.2 of 200
    expected = np.asarray(Image.fromarray(image).convert("L").convert("RGB"))
    for out in gray:
        np.testing.assert_array_equal(out, expected)


# ------------------------------------------------------------------ blur


@pytest.mark.parametrize("sigma", [1, 2, 4])
def test_blur_matches_scipy_gaussian(sigma):
    image = random_image(np.random.default_rng(8), 60, 70)
    expected = scipy.ndimage.gaussian_filter(image.astype(np.float64), (sigma, sigma, 0), mode="nearest", truncate=3.0)
    error = np.abs(augment.blur_image(image, sigma) - expected)
    # OpenCV's 8-bit blur uses a fixed-point kernel: under a gray level on average, 1.5 at most
    assert error.mean() < 0.5 and error.max() <= 1.5


@pytest.mark.parametrize("sigma", [1, 3])
def test_blur_close_to_pil_gaussian_blur(sigma):
    image = smooth_image(np.random.default_rng(9), 64, 80)
    expected = np.asarray(Image.fromarray(image).filter(ImageFilter.GaussianBlur(sigma)), dtype=np.float64)
    assert np.abs(augment.blur_image(image, sigma) - expected).mean() < 1.0


def test_gaussian_blur_probability_and_sigma():
    image = random_image(np.random.default_rng(10), 32, 32)
    blurred = 0
    for seed in range(200):
        out = augment.gaussian_blur(image, np.random.default_rng(seed))
        if out is not image:
            blurred += 1
            rng = np.random.default_rng(seed)
            rng.random()
            np.testing.assert_array_equal(out, augment.blur_image(image, int(rng.integers(1, 5))))
    assert 70 <= blurred <= 130


# ------------------------------------------------------------------ normalisation and lighting


def test_normalize_formula():
    image = random_image(np.random.default_rng(11), 9, 7)
    expected = (image / 255.0 - np.array([0.485, 0.456, 0.406])) / np.array([0.229, 0.224, 0.225])
    got = augment.normalize(image)
    assert got.dtype == np.float32
    np.testing.assert_allclose(got, expected, atol=2e-6)


def test_lighting_noise_formula():
    """TransLightning: eigvec scaled column-wise by alpha·eigval, summed over columns, added per channel."""
    image = np.random.default_rng(12).normal(size=(5, 6, 3)).astype(np.float32)
    got = augment.lighting_noise(image, np.random.default_rng(13))
    alpha = np.random.default_rng(13).normal(0, 0.1, size=3)
    eigval = np.array([0.2175, 0.0188, 0.0045])
    eigvec = np.array([[-0.5675, 0.7192, 0.4009], [-0.5808, -0.0045, -0.8140], [-0.5836, -0.6948, 0.4203]])
    shift = (eigvec * alpha[None, :] * eigval[None, :]).sum(axis=1)
    np.testing.assert_allclose(got, image + shift, atol=1e-6)
    assert got.dtype == np.float32


def test_preprocess_crop_composes_crop_resize_pad_normalize():
    rng = np.random.default_rng(14)
    image = random_image(rng, 120, 150)
    box = (20.0, 10.0, 130.0, 70.0)
    out = augment.preprocess_crop(image, box, size=64)
    assert out.shape == (64, 64, 3) and out.dtype == np.float32
    np.testing.assert_array_equal(out, augment.normalize(augment.resize_pad(image[10:70, 20:130], 64)))
    # the padding is black before normalisation
    np.testing.assert_allclose(out[0, 0], -augment.IMAGENET_MEAN / augment.IMAGENET_STD, rtol=1e-6)


# ------------------------------------------------------------------ determinism


def test_appearance_jitter_deterministic_from_seed():
    image = random_image(np.random.default_rng(15), 32, 32)
    a = augment.appearance_jitter(image, np.random.default_rng(99))
    b = augment.appearance_jitter(image, np.random.default_rng(99))
    c = augment.appearance_jitter(image, np.random.default_rng(100))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_appearance_jitter_is_the_composition_of_its_parts():
    """Fused normalisation + lighting equals jitter -> grayscale -> normalize -> lighting_noise with the same draws."""
    image = random_image(np.random.default_rng(16), 40, 40)
    for seed in range(10):
        rng = np.random.default_rng(seed)
        expected = augment.lighting_noise(
            augment.normalize(augment.random_grayscale(augment.color_jitter(image, rng), rng)), rng
        )
        out = np.empty((40, 40, 3), np.float32)
        got = augment.appearance_jitter(image, np.random.default_rng(seed), out=out)
        np.testing.assert_allclose(got, expected, atol=1e-5)
        np.testing.assert_array_equal(out, got)
