"""pcjax.pose: bin coordinates (hand-computed cases, round trip, wrapping) and the flip / rotation label rules."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from pcjax.geometry import euler_to_matrix
from pcjax.pose import BIN_SIZE_DEG, NUM_BINS, decode_bins, encode_bins, flip_angles, rotate_angles
from tests.support.examples import examples

encode = jax.jit(encode_bins)
decode = jax.jit(decode_bins)
euler = jax.jit(euler_to_matrix)

angle_rows = st.lists(
    st.tuples(
        st.floats(0.0, 360.0, exclude_max=True, width=32),
        st.floats(-90.0, 90.0, width=32),
        st.floats(-180.0, 180.0, width=32),
    ),
    min_size=8,
    max_size=8,
).map(lambda rows: np.asarray(rows, np.float32))


def circular_difference(x, y):
    """Smallest absolute difference of two angles in degrees."""
    d = np.mod(np.asarray(x, np.float64) - np.asarray(y, np.float64), 360.0)
    return np.minimum(d, 360.0 - d)


def head_outputs(bins, offsets, rng=None):
    """Head outputs whose argmax is `bins` with offset `offsets` there (other entries random when rng is given)."""
    outputs = {}
    for column, name in enumerate(("azi", "ele", "inp")):
        n, k = bins.shape[0], NUM_BINS[name]
        scores = np.zeros((n, k), np.float32) if rng is None else rng.normal(size=(n, k)).astype(np.float32)
        reg = np.zeros((n, k), np.float32) if rng is None else rng.normal(size=(n, k)).astype(np.float32)
        scores[np.arange(n), bins[:, column]] = 10.0
        reg[np.arange(n), bins[:, column]] = offsets[:, column]
        outputs[f"cls_{name}"], outputs[f"reg_{name}"] = scores, reg
    return outputs


@pytest.mark.parametrize(
    "angles, bins, offsets",
    [
        ([0.0, 0.0, 0.0], [0, 6, 12], [0.0, 0.0, 0.0]),
        ([10.0, -80.0, -170.0], [23, 0, 0], [1 / 3, 2 / 3, 2 / 3]),
        ([359.5, 44.0, 180.0], [0, 8, 0], [1 / 30, 14 / 15, 0.0]),
        ([180.0, -90.0, -180.0], [12, 0, 0], [0.0, 0.0, 0.0]),
        ([100.0, 89.0, 95.0], [17, 11, 18], [1 / 3, 14 / 15, 1 / 3]),
        ([7.5, 90.0, 1e-3], [23, 11, 12], [0.5, 1.0, 1e-3 / 15]),
    ],
)
def test_encode_known_cases(angles, bins, offsets):
    got_bins, got_offsets = encode(np.float32([angles]))
    assert got_bins.dtype == jnp.int32
    np.testing.assert_array_equal(np.asarray(got_bins)[0], bins)
    np.testing.assert_allclose(np.asarray(got_offsets)[0], offsets, atol=2e-6)


def test_encode_keeps_float_labels():
    _, offsets = encode(np.float32([[0.3, 0.3, 0.3]]))
    np.testing.assert_allclose(np.asarray(offsets)[0], [14.7 / 15, 0.3 / 15, 0.3 / 15], atol=2e-6)


@settings(max_examples=examples(80), deadline=None)
@given(angle_rows)
def test_encode_decode_round_trip(angles):
    bins, offsets = encode(angles)
    bins, offsets = np.asarray(bins), np.asarray(offsets)
    for column, name in enumerate(("azi", "ele", "inp")):
        assert np.all((bins[:, column] >= 0) & (bins[:, column] < NUM_BINS[name]))
    assert np.all((offsets >= 0) & (offsets <= 1))
    decoded = np.asarray(decode(head_outputs(bins, offsets, np.random.default_rng())))
    assert np.all(circular_difference(decoded[:, 0], angles[:, 0]) < 1e-3)
    np.testing.assert_allclose(decoded[:, 1], angles[:, 1], atol=1e-3)
    assert np.all(circular_difference(decoded[:, 2], angles[:, 2]) < 1e-3)
    assert np.all((decoded[:, 0] >= 0) & (decoded[:, 0] < 360))
    assert np.all((decoded[:, 2] >= -180) & (decoded[:, 2] < 180))


def test_decode_uses_argmax_bin_and_its_offset():
    rng = np.random.default_rng()
    outputs = {f"{kind}_{name}": rng.normal(size=(32, NUM_BINS[name])).astype(np.float32)
               for kind in ("cls", "reg") for name in ("azi", "ele", "inp")}  # fmt: skip
    coords = []
    for name in ("azi", "ele", "inp"):
        best = np.argmax(outputs[f"cls_{name}"], axis=1)
        coords.append((best + outputs[f"reg_{name}"][np.arange(32), best]) * BIN_SIZE_DEG)
    a, e, i = (np.asarray(c, np.float64) for c in coords)
    expected = np.stack([np.mod(360.0 - a, 360.0), np.clip(e - 90.0, -90.0, 90.0), np.mod(i, 360.0) - 180.0], -1)
    decoded = np.asarray(decode(outputs))
    assert np.all(circular_difference(decoded[:, 0], expected[:, 0]) < 1e-3)
    np.testing.assert_allclose(decoded[:, 1], expected[:, 1], atol=1e-3)
    assert np.all(circular_difference(decoded[:, 2], expected[:, 2]) < 1e-3)


def test_decode_wraps_azimuth_and_inplane_and_clips_elevation():
    bins = np.array([[0, 11, 23], [23, 0, 0]])
    offsets = np.float32([[-0.5, 2.0, 1.5], [1.5, -1.0, -0.5]])
    decoded = np.asarray(decode(head_outputs(bins, offsets)))
    # Row 0: a' = -7.5 -> a = 7.5 (the reference would clamp to 0); e' = 195 -> 90; i' = 367.5 -> 7.5 -> -172.5.
    # Row 1: a' = 367.5 -> 7.5 -> a = 352.5; e' = -15 -> -90; i' = -7.5 -> 352.5 -> 172.5.
    np.testing.assert_allclose(decoded, [[7.5, 90.0, -172.5], [352.5, -90.0, 172.5]], atol=1e-4)


def test_flip_known_cases_and_numpy_type():
    angles = np.array([[30.0, 10.0, 20.0], [0.0, -45.0, -180.0], [359.0, 0.0, 179.0]])
    flipped = flip_angles(angles)
    assert isinstance(flipped, np.ndarray) and flipped.dtype == np.float64
    np.testing.assert_allclose(flipped, [[330.0, 10.0, -20.0], [0.0, -45.0, 180.0], [1.0, 0.0, -179.0]], atol=1e-12)
    assert isinstance(flip_angles(jnp.asarray(angles, jnp.float32)), jax.Array)


@settings(max_examples=examples(80), deadline=None)
@given(angle_rows)
def test_flip_twice_is_identity(angles):
    angles = angles.astype(np.float64)
    np.testing.assert_allclose(flip_angles(flip_angles(angles)), angles, atol=1e-9)
    assert np.all((flip_angles(angles)[:, 0] >= 0) & (flip_angles(angles)[:, 0] < 360))


@settings(max_examples=examples(40), deadline=None)
@given(angle_rows)
def test_flip_is_mirroring_the_rotation(angles):
    """Mirroring x in the image and the object: R(flip(a, e, i)) = S · R(a, e, i) · S with S = diag(-1, 1, 1)."""
    mirror = np.diag([-1.0, 1.0, 1.0])
    expected = mirror @ np.asarray(euler(angles)) @ mirror
    np.testing.assert_allclose(np.asarray(euler(flip_angles(angles))), expected, atol=1e-5)


def test_rotate_known_cases_and_wrap():
    angles = np.array([[10.0, 5.0, 170.0], [10.0, 5.0, -170.0], [10.0, 5.0, 180.0], [10.0, 5.0, 165.0]])
    rotated = rotate_angles(angles, np.array([15.0, -15.0, 0.0, 15.0]))
    assert isinstance(rotated, np.ndarray)
    np.testing.assert_allclose(rotated, [[10, 5, -175], [10, 5, 175], [10, 5, -180], [10, 5, -180]], atol=1e-12)
    np.testing.assert_allclose(rotate_angles(angles[:1], -15.0), [[10.0, 5.0, 155.0]], atol=1e-12)


@settings(max_examples=examples(60), deadline=None)
@given(angle_rows, st.floats(-720.0, 720.0))
def test_rotate_adds_phi_modulo_360(angles, phi):
    angles = angles.astype(np.float64)
    rotated = rotate_angles(angles, phi)
    np.testing.assert_array_equal(rotated[:, :2], angles[:, :2])
    assert np.all((rotated[:, 2] >= -180.0) & (rotated[:, 2] < 180.0))
    assert np.all(circular_difference(rotated[:, 2], angles[:, 2] + phi) < 1e-9)


@settings(max_examples=examples(40), deadline=None)
@given(angle_rows, st.floats(-30.0, 30.0))
def test_rotate_is_a_turn_about_the_optical_axis(angles, phi):
    """An image rotated CCW by phi shows the object rotated by Rz(phi) in the camera frame."""
    turn = Rotation.from_euler("z", phi, degrees=True).as_matrix()
    expected = turn @ np.asarray(euler(angles))
    np.testing.assert_allclose(np.asarray(euler(rotate_angles(angles, phi))), expected, atol=1e-5)
