"""Rotations from the datasets' Euler angles and the geodesic distance between them.

Convention (StarMap / PoseContrast): R = Rz(i) · Rx(e − 90°) · Rz(−a) for azimuth a, elevation e and in-plane
rotation i in degrees. All functions are pure jnp and work under jit, grad and vmap.
"""

import jax
import jax.numpy as jnp


def _rot_z(theta_rad):
    """(...,) radians -> (..., 3, 3) rotation about z (counter-clockwise, active)."""
    c, s = jnp.cos(theta_rad), jnp.sin(theta_rad)
    zero, one = jnp.zeros_like(c), jnp.ones_like(c)
    rows = [jnp.stack([c, -s, zero], -1), jnp.stack([s, c, zero], -1), jnp.stack([zero, zero, one], -1)]
    return jnp.stack(rows, -2)


def _rot_x(theta_rad):
    """(...,) radians -> (..., 3, 3) rotation about x (counter-clockwise, active)."""
    c, s = jnp.cos(theta_rad), jnp.sin(theta_rad)
    zero, one = jnp.zeros_like(c), jnp.ones_like(c)
    rows = [jnp.stack([one, zero, zero], -1), jnp.stack([zero, c, -s], -1), jnp.stack([zero, s, c], -1)]
    return jnp.stack(rows, -2)


def euler_to_matrix(angles_deg):
    """(..., 3) degrees [azimuth, elevation, in-plane] -> (..., 3, 3) R = Rz(i) · Rx(e − 90°) · Rz(−a)."""
    angles = jnp.deg2rad(jnp.asarray(angles_deg, dtype=jnp.result_type(float)))
    azimuth, elevation, inplane = angles[..., 0], angles[..., 1], angles[..., 2]
    matmul = lambda x, y: jnp.matmul(x, y, precision=jax.lax.Precision.HIGHEST)
    return matmul(_rot_z(inplane), matmul(_rot_x(elevation - jnp.pi / 2), _rot_z(-azimuth)))


def _safe_norm(v):
    """Euclidean norm over the last axis with a zero (not NaN) gradient at v = 0."""
    squared = jnp.sum(v * v, axis=-1)
    positive = squared > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, squared, 1.0)), 0.0)


def geodesic_distance(rotation_a, rotation_b):
    """(..., 3, 3) x2 -> (...,) angle of Raᵀ·Rb in radians, in [0, π].

    Computed as atan2(‖skew part‖, symmetric part) of M = Raᵀ·Rb, i.e. atan2(2 sin θ, 2 cos θ): accurate to float
    rounding of the matrices over the whole range (plain arccos of the trace loses ~1e-4 rad near 0 and π in float32)
    and exactly 0 for equal rotations, because M is then exactly symmetric.
    """
    # M_jk = sum_l Ra_lj Rb_lk, summed in the same order for every (j, k) so that M is exactly symmetric when Ra == Rb.
    m = jnp.sum(rotation_a[..., :, :, None] * rotation_b[..., :, None, :], axis=-3)
    skew = jnp.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1)
    two_sin = _safe_norm(skew)
    two_cos = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2] - 1.0
    return jnp.arctan2(two_sin, two_cos)


def rotation_error_deg(pred_deg, gt_deg):
    """(..., 3) x2 Euler angles in degrees -> (...,) geodesic angle between the two rotations in degrees."""
    return jnp.rad2deg(geodesic_distance(euler_to_matrix(pred_deg), euler_to_matrix(gt_deg)))
