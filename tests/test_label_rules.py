"""The pose-variant augmentations' label rules (docs/conventions.md, sections 3-4), proven on rendered images.

An image rendered at pose p and transformed by pcjax.data.augment (rotate / hflip) must look like the rendering at
the label the augmentation returns. Object centred at the principal point = image centre ((S − 1)/2, (S − 1)/2),
black background, S = 256. Two views "match" when both:
  - no mask pixel of either view lies more than 1 pixel from the other mask (STRAY_PIXELS = 0): nearest-neighbour
    rotation and rasterisation move edges by up to a pixel, no more. There is no area bar such as IoU on top: a
    one-pixel edge shift costs IoU in proportion to perimeter/area, so correct labels of thin silhouettes (an
    airplane head-on, wings ~6 pixels thick) fall to IoU 0.905, below wrong labels of compact ones (up to 0.914),
  - tolerant PSNR > MIN_PSNR_DB (28 dB) over the eroded intersection of the masks, where each pixel's error is its
    smallest max-channel difference to the other image's 3×3 neighbourhood (so 1-pixel edge shifts are forgiven
    but a wrong colour, i.e. a wrong face, is not).
Measured on 10 000 random and axis-aligned poses, 3 000 chosen for faces seen nearly edge-on and a grid of the values
hypothesis favours (7 200 rotations, 864 flips): correct labels give 0 stray pixels and PSNR ≥ 29.1 dB (a house at 0°
elevation, the underside of its eaves a pixel wide and shown in one view only); a wrong rotation sign gives ≥ 1879
stray pixels, the flip of an asymmetric shape ≥ 279. The renderer faults pinned below gave 18.6 to 28.3 dB.
"""

import cv2
import numpy as np
from hypothesis import example, given, settings
from hypothesis import strategies as st

from pcjax.data import augment, procedural
from pcjax.data.render import render_mesh
from pcjax.data.synthetic import MIRROR_SYMMETRIC, SHAPES, render
from tests.support.examples import examples

SIZE = 256
SCALE = 0.9  # bounding-sphere radius 0.405·SIZE: stays inside the image under any rotation about the centre
STRAY_PIXELS = 0
MIN_PSNR_DB = 28.0
ASYMMETRIC = tuple(s for s in SHAPES if s not in MIRROR_SYMMETRIC)
_NEIGHBOURHOOD = np.ones((3, 3), np.uint8)

poses = st.tuples(
    st.floats(0.0, 359.99),  # azimuth
    st.floats(-30.0, 65.0),  # elevation (the dataset's range)
    st.floats(-180.0, 179.99),  # in-plane
).map(np.array)


# Procedural classes (pcjax.data.procedural, all mirror-symmetric), named "class/instance".
_PROCEDURAL_KEPT, _ = procedural.generate(0, 10)
PROCEDURAL = tuple(f"{c.name}/{k}" for c, k in zip(_PROCEDURAL_KEPT, (0, 11, 3, 8, 5, 1, 9, 4, 10, 2), strict=True))


def _render(shape, angles):
    if "/" in shape:
        name, instance = shape.split("/")
        template = next(c.template for c in _PROCEDURAL_KEPT if c.name == name)
        return render_mesh(procedural.instance_mesh(template, int(instance)), angles, size=SIZE, scale=SCALE)
    return render(shape, angles, size=SIZE, scale=SCALE)


def _with_mask(image, mask):
    """RGBA array carrying the mask in the alpha channel, so one augmentation call moves both identically."""
    return np.dstack([image, mask.astype(np.uint8) * 255])


def _split(rgba):
    return rgba[..., :3], rgba[..., 3] >= 128


def _stray(mask_a, mask_b):
    """Pixels of either mask farther than 1 pixel (3×3 neighbourhood) from the other mask."""
    near_a = cv2.dilate(mask_a.astype(np.uint8), _NEIGHBOURHOOD).astype(bool)
    near_b = cv2.dilate(mask_b.astype(np.uint8), _NEIGHBOURHOOD).astype(bool)
    return int((mask_a & ~near_b).sum() + (mask_b & ~near_a).sum())


def _nearest_colour_error(image_a, image_b):
    """(H, W) smallest max-channel |a − b'| over b' in the 3×3 neighbourhood of each pixel of b."""
    a = image_a.astype(np.int16)
    padded = np.pad(image_b.astype(np.int16), ((1, 1), (1, 1), (0, 0)), mode="edge")
    best = np.full(a.shape[:2], 255, np.int16)
    for dy in range(3):
        for dx in range(3):
            shifted = padded[dy : dy + a.shape[0], dx : dx + a.shape[1]]
            best = np.minimum(best, np.abs(a - shifted).max(axis=-1))
    return best


def _compare(image_a, mask_a, image_b, mask_b):
    """dict stray (pixels), psnr (tolerant, dB) between two views."""
    region = cv2.erode((mask_a & mask_b).astype(np.uint8), _NEIGHBOURHOOD).astype(bool)
    error = np.maximum(_nearest_colour_error(image_a, image_b), _nearest_colour_error(image_b, image_a))
    mse = float((error[region].astype(np.float64) ** 2).mean()) if region.any() else 255.0**2
    psnr = 10.0 * np.log10(255.0**2 / max(mse, 1e-10))
    return {"stray": _stray(mask_a, mask_b), "psnr": psnr}


def _matches(metrics):
    return metrics["stray"] <= STRAY_PIXELS and metrics["psnr"] > MIN_PSNR_DB


def _rotated_view(shape, angles, phi):
    rgba, new_angles = augment.rotate(_with_mask(*_render(shape, angles)), angles, phi)
    return (*_split(rgba), new_angles)


def _flipped_view(shape, angles):
    rgba, new_angles = augment.hflip(_with_mask(*_render(shape, angles)), angles)
    return (*_split(rgba), new_angles)


@settings(max_examples=examples(30), deadline=None)
@given(shape=st.sampled_from(SHAPES), angles=poses, phi=st.sampled_from([-15.0, 15.0]) | st.floats(-180.0, 180.0))
# The mug seen from just below the plane of its rim: the paint order once came from screen boxes, so it changed with
# the in-plane angle and the coffee (a thin part on top) was painted over the body at some angles only.
@example(shape="mug", angles=np.array([100.0, 5.0, 0.0]), phi=-15.0)
@example(shape="mug", angles=np.array([121.6728811579386, 6.384243222387823, 71.13872893903255]), phi=15.0)
@example(shape="mug", angles=np.array([37.57991017943653, 4.928618713636965, -165.47081575690632]), phi=-15.0)
# An airplane head-on, its wings edge-on: correct labels that failed the former IoU bar (0.905, 0.918).
@example(shape="airplane", angles=np.array([180.0, 0.0, 0.0]), phi=45.0)
@example(shape="airplane", angles=np.array([0.0, 0.0, -180.0]), phi=-135.3273458943694)
# Seen from the side at 65°: with a part's faces painted most oblique first, its neighbours took the edges of the
# strip of fuselage above the wing root, thinning it below a pixel in one view only (27.1 dB).
@example(shape="airplane", angles=np.array([270.0, 65.0, -180.0]), phi=-135.0)
@example(shape="airplane", angles=np.array([90.0, 65.0, 0.0]), phi=45.0)
# From the front at 65°: the hidden root faces of the wings, painted last of their parts, leaked (28.3 dB).
@example(shape="airplane", angles=np.array([0.0, 65.0, 179.99]), phi=45.0)
def test_rotated_rendering_matches_rendering_at_inplane_plus_phi(shape, angles, phi):
    image, mask, new_angles = _rotated_view(shape, angles, phi)
    expected_inplane = (angles[2] + phi + 180.0) % 360.0 - 180.0
    np.testing.assert_allclose(new_angles, [angles[0], angles[1], expected_inplane], atol=1e-9)
    metrics = _compare(image, mask, *_render(shape, new_angles))
    assert _matches(metrics), (shape, angles, phi, metrics)


def test_rotation_with_the_opposite_sign_does_not_match():
    """Negative control: the label i − φ (the wrong direction) is detected for every shape."""
    rng = np.random.default_rng(11)
    for shape in SHAPES:
        angles = np.array([rng.uniform(0, 360), rng.uniform(-30, 65), rng.uniform(-180, 180)])
        for phi in (-15.0, 15.0):
            image, mask, _ = _rotated_view(shape, angles, phi)
            wrong = angles - [0.0, 0.0, phi]
            metrics = _compare(image, mask, *_render(shape, wrong))
            assert not _matches(metrics), (shape, angles, phi, metrics)


@settings(max_examples=examples(30), deadline=None)
@given(shape=st.sampled_from(MIRROR_SYMMETRIC), angles=poses)
# Side views with the fuselage upright: the faces of a part were once painted in index order, so the pixels of an
# edge two faces share went to the other face in the mirror image, and a 1-pixel face seen edge-on changed colour.
@example(shape="airplane", angles=np.array([90.0, 30.0, 90.0]))
@example(shape="airplane", angles=np.array([270.0, 30.0, -90.0]))
def test_flipped_mirror_symmetric_rendering_matches_rendering_at_flipped_labels(shape, angles):
    image, mask, new_angles = _flipped_view(shape, angles)
    np.testing.assert_allclose(new_angles, [(360.0 - angles[0]) % 360.0, angles[1], -angles[2]], atol=1e-9)
    metrics = _compare(image, mask, *_render(shape, new_angles))
    assert _matches(metrics), (shape, angles, metrics)


@settings(max_examples=examples(20), deadline=None)
@given(shape=st.sampled_from(ASYMMETRIC), angles=poses)
def test_flipped_asymmetric_rendering_does_not_match(shape, angles):
    """The flip rule holds only for mirror-symmetric objects: the comparison can tell the mirror image apart."""
    image, mask, new_angles = _flipped_view(shape, angles)
    metrics = _compare(image, mask, *_render(shape, new_angles))
    assert not _matches(metrics), (shape, angles, metrics)


def test_flip_needs_both_azimuth_and_inplane_changes():
    """Negative controls on symmetric shapes: keeping either the azimuth or the in-plane label is detected."""
    rng = np.random.default_rng(12)
    for shape in MIRROR_SYMMETRIC:
        angles = np.array([rng.uniform(20, 160), rng.uniform(-30, 65), rng.uniform(10, 170) * rng.choice([-1, 1])])
        image, mask, new_angles = _flipped_view(shape, angles)
        keep_azimuth = np.array([angles[0], new_angles[1], new_angles[2]])
        keep_inplane = np.array([new_angles[0], new_angles[1], angles[2]])
        for wrong in (keep_azimuth, keep_inplane):
            metrics = _compare(image, mask, *_render(shape, wrong))
            assert not _matches(metrics), (shape, angles, wrong, metrics)


@settings(max_examples=examples(20), deadline=None)
@given(shape=st.sampled_from(PROCEDURAL), angles=poses, phi=st.sampled_from([-15.0, 15.0]) | st.floats(-180.0, 180.0))
def test_rotation_rule_holds_on_procedural_classes(shape, angles, phi):
    image, mask, new_angles = _rotated_view(shape, angles, phi)
    assert _matches(_compare(image, mask, *_render(shape, new_angles))), (shape, angles, phi)
    if 10.0 <= abs(phi) <= 170.0:  # the wrong sign (i − φ) is then a different view
        wrong = angles - [0.0, 0.0, phi]
        assert not _matches(_compare(image, mask, *_render(shape, wrong))), (shape, angles, phi)


@settings(max_examples=examples(20), deadline=None)
@given(shape=st.sampled_from(PROCEDURAL), angles=poses)
def test_flip_rule_holds_on_procedural_classes(shape, angles):
    image, mask, new_angles = _flipped_view(shape, angles)
    assert _matches(_compare(image, mask, *_render(shape, new_angles))), (shape, angles)
