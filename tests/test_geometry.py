"""pcjax.geometry against scipy's Rotation (composed independently) and geodesic-distance properties (hypothesis)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from pcjax.geometry import euler_to_matrix, geodesic_distance, rotation_error_deg
from tests.support.examples import examples

euler = jax.jit(euler_to_matrix)
distance = jax.jit(geodesic_distance)
PI_F32 = float(np.float32(np.pi))

angle_triples = st.tuples(
    st.floats(0.0, 360.0, exclude_max=True, width=32),
    st.floats(-90.0, 90.0, width=32),
    st.floats(-180.0, 180.0, width=32),
).map(lambda t: np.asarray(t, np.float32))


def scipy_rotation(angles_deg):
    """R = Rz(i) · Rx(e − 90°) · Rz(−a) composed from scipy's elementary rotations (float64)."""
    a, e, i = np.asarray(angles_deg, np.float64).T
    return (
        Rotation.from_euler("z", i[:, None], degrees=True)
        * Rotation.from_euler("x", (e - 90.0)[:, None], degrees=True)
        * Rotation.from_euler("z", -a[:, None], degrees=True)
    )


def random_angles(rng, n):
    return np.stack([rng.uniform(0, 360, n), rng.uniform(-90, 90, n), rng.uniform(-180, 180, n)], -1).astype(np.float32)


def test_euler_to_matrix_matches_scipy_composition():
    rng = np.random.default_rng()
    angles = random_angles(rng, 256)
    expected = scipy_rotation(angles).as_matrix()
    np.testing.assert_allclose(np.asarray(euler(angles)), expected, atol=2e-6)


def test_euler_to_matrix_broadcasts_leading_axes():
    rng = np.random.default_rng()
    angles = random_angles(rng, 24).reshape(2, 3, 4, 3)
    matrices = np.asarray(euler(angles))
    assert matrices.shape == (2, 3, 4, 3, 3)
    np.testing.assert_allclose(matrices[1, 2, 3], np.asarray(euler(angles[1, 2, 3])), atol=1e-7)


def test_camera_looks_at_object_along_optical_axis():
    """The camera model (docs/conventions.md, section 3): with i = 0, R maps the camera centre direction C/d onto
    the optical axis (0, 0, 1)."""
    rng = np.random.default_rng()
    angles = random_angles(rng, 64)
    angles[:, 2] = 0.0
    a, e = np.deg2rad(angles[:, 0].astype(np.float64)), np.deg2rad(angles[:, 1].astype(np.float64))
    centre = np.stack([np.cos(e) * np.sin(a), -np.cos(e) * np.cos(a), np.sin(e)], -1)
    mapped = np.einsum("nij,nj->ni", np.asarray(euler(angles)), centre)
    np.testing.assert_allclose(mapped, np.tile([0.0, 0.0, 1.0], (64, 1)), atol=2e-6)


def test_known_matrices():
    np.testing.assert_allclose(np.asarray(euler(np.float32([0, 90, 0]))), np.eye(3), atol=1e-7)
    # a = 90°, e = 90°: R = Rz(-90°) maps x to -y.
    np.testing.assert_allclose(np.asarray(euler(np.float32([90, 90, 0]))) @ [1, 0, 0], [0, -1, 0], atol=1e-7)


def test_geodesic_distance_matches_scipy_magnitude():
    rng = np.random.default_rng()
    ra, rb = Rotation.random(512, random_state=rng), Rotation.random(512, random_state=rng)
    got = np.asarray(distance(ra.as_matrix().astype(np.float32), rb.as_matrix().astype(np.float32)))
    np.testing.assert_allclose(got, (ra.inv() * rb).magnitude(), atol=1e-6)


def test_rotation_error_deg_matches_scipy():
    rng = np.random.default_rng()
    pred, gt = random_angles(rng, 256), random_angles(rng, 256)
    expected = np.rad2deg((scipy_rotation(pred).inv() * scipy_rotation(gt)).magnitude())
    np.testing.assert_allclose(np.asarray(jax.jit(rotation_error_deg)(pred, gt)), expected, atol=1e-4)


@pytest.mark.parametrize("theta", [1e-4, np.pi - 1e-4])
def test_float32_accuracy_near_zero_and_pi(theta):
    """Pairs exactly theta apart (float64), rounded to float32: error within 3e-7 rad, where plain arccos fails."""
    rng = np.random.default_rng()
    ra = Rotation.random(256, random_state=rng)
    axes = rng.normal(size=(256, 3))
    rb = ra * Rotation.from_rotvec(theta * axes / np.linalg.norm(axes, axis=-1, keepdims=True))
    a32, b32 = ra.as_matrix().astype(np.float32), rb.as_matrix().astype(np.float32)
    got = np.asarray(distance(a32, b32), np.float64)
    np.testing.assert_allclose(got, theta, atol=3e-7)
    # The tolerance is tight enough to reject the plain float32 arccos of the trace.
    cosine = np.clip((np.einsum("nij,nij->n", a32, b32) - np.float32(1)) / np.float32(2), -1, 1)
    assert np.max(np.abs(np.arccos(cosine.astype(np.float32)) - theta)) > 3e-7


@settings(max_examples=examples(60), deadline=None)
@given(angle_triples)
def test_distance_to_itself_is_exactly_zero(angles):
    rotation = euler(angles)
    assert float(distance(rotation, rotation)) == 0.0


@settings(max_examples=examples(60), deadline=None)
@given(angle_triples, angle_triples)
def test_distance_is_symmetric_and_in_range(angles_a, angles_b):
    ra, rb = euler(angles_a), euler(angles_b)
    forward, backward = float(distance(ra, rb)), float(distance(rb, ra))
    assert forward == pytest.approx(backward, abs=1e-7)
    assert 0.0 <= forward <= PI_F32


@settings(max_examples=examples(60), deadline=None)
@given(angle_triples, angle_triples, angle_triples)
def test_distance_invariant_under_common_rotation(angles_a, angles_b, angles_q):
    ra, rb, q = euler(angles_a), euler(angles_b), euler(angles_q)
    reference = float(distance(ra, rb))
    assert float(distance(q @ ra, q @ rb)) == pytest.approx(reference, abs=2e-6)
    assert float(distance(ra @ q, rb @ q)) == pytest.approx(reference, abs=2e-6)


@settings(max_examples=examples(40), deadline=None)
@given(st.lists(st.floats(-1e4, 1e4), min_size=6, max_size=6))
def test_range_for_arbitrary_angles(values):
    angles = np.asarray(values, np.float32).reshape(2, 3)
    d = float(distance(euler(angles[0]), euler(angles[1])))
    assert 0.0 <= d <= PI_F32


def test_range_endpoints():
    rotation = euler(np.float32([37.0, 12.0, -50.0]))
    half_turn = jnp.asarray(Rotation.from_rotvec([0.0, 0.0, np.pi]).as_matrix(), jnp.float32)
    assert float(distance(rotation, rotation @ half_turn)) == pytest.approx(np.pi, abs=3e-7)


def test_vmap_and_gradient_at_equal_rotations():
    rng = np.random.default_rng()
    matrices = euler(random_angles(rng, 8))
    others = euler(random_angles(rng, 8))
    np.testing.assert_array_equal(
        np.asarray(jax.vmap(distance)(matrices, others)), np.asarray(distance(matrices, others))
    )
    gradient = jax.jit(jax.grad(lambda m: jnp.sum(geodesic_distance(m, m))))(matrices)
    assert np.all(np.isfinite(np.asarray(gradient)))
    gradient = jax.jit(jax.grad(lambda m: jnp.sum(geodesic_distance(m, others))))(matrices)
    assert np.all(np.isfinite(np.asarray(gradient)))
