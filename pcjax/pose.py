"""Viewpoint labels: bin encoding and decoding for the head, and label changes under flips and in-plane rotations.

Dataset convention (degrees): azimuth a in [0, 360), elevation e in [-90, 90], in-plane i in [-180, 180].
Bin coordinates of the reference head: a' = (360 - a) mod 360, e' = e + 90, i' = (i + 180) mod 360;
bin = floor(x' / 15), offset = (x' mod 15) / 15.
"""

import jax
import jax.numpy as jnp
import numpy as np

BIN_SIZE_DEG = 15
NUM_BINS = {"azi": 24, "ele": 12, "inp": 24}
ANGLE_NAMES = ("azi", "ele", "inp")


def _namespace(x):
    """jnp for JAX arrays (and tracers), numpy otherwise: the label rules serve both pipelines."""
    return jnp if isinstance(x, jax.Array) else np


def _wrap(xp, x, low):
    """Degrees wrapped into [low, low + 360); guards the float rounding that lands on low + 360."""
    wrapped = xp.mod(x - low, 360.0) + low
    return xp.where(wrapped >= low + 360.0, wrapped - 360.0, wrapped)


def to_bin_coordinates(angles_deg):
    """(..., 3) dataset degrees -> (..., 3) bin-coordinate degrees [a', e', i'] (see module docstring)."""
    angles = jnp.asarray(angles_deg, dtype=jnp.result_type(float))
    azimuth = _wrap(jnp, -angles[..., 0], 0.0)
    elevation = angles[..., 1] + 90.0
    inplane = _wrap(jnp, angles[..., 2] + 180.0, 0.0)
    return jnp.stack([azimuth, elevation, inplane], -1)


def from_bin_coordinates(coords_deg):
    """(..., 3) bin-coordinate degrees -> (..., 3) dataset degrees; wraps a and i circularly, clips e to [-90, 90]."""
    coords = jnp.asarray(coords_deg)
    azimuth = _wrap(jnp, -coords[..., 0], 0.0)
    elevation = jnp.clip(coords[..., 1] - 90.0, -90.0, 90.0)
    inplane = _wrap(jnp, coords[..., 2], 0.0) - 180.0
    return jnp.stack([azimuth, elevation, inplane], -1)


def encode_bins(angles_deg):
    """(N, 3) dataset degrees -> (bins int32 (N, 3), offsets float32 (N, 3) in [0, 1]).

    Labels stay floats (no truncation). A coordinate on the upper edge of the last bin (e = 90°, or rounding that
    lands on 360°) is kept in the last bin with offset 1, so bins are always valid indices and decoding inverts it.
    """
    coords = to_bin_coordinates(angles_deg)
    remainder = jnp.mod(coords, BIN_SIZE_DEG)
    raw_bins = jnp.round((coords - remainder) / BIN_SIZE_DEG)
    last_bin = jnp.asarray([NUM_BINS[name] - 1 for name in ANGLE_NAMES], dtype=coords.dtype)
    bins = jnp.clip(raw_bins, 0, last_bin)
    offsets = (remainder + BIN_SIZE_DEG * (raw_bins - bins)) / BIN_SIZE_DEG
    return bins.astype(jnp.int32), offsets


def decode_bins(outputs):
    """Head outputs dict (cls_* scores and reg_* offsets, (N, 24) / (N, 12) / (N, 24)) -> (N, 3) dataset degrees.

    Each angle is (j + reg[j]) · 15° in bin coordinates with j = argmax of its scores, then mapped back.
    """
    coords = []
    for name in ANGLE_NAMES:
        scores, offsets = outputs[f"cls_{name}"], outputs[f"reg_{name}"]
        best = jnp.argmax(scores, axis=-1)
        offset = jnp.take_along_axis(offsets, best[..., None], axis=-1)[..., 0]
        coords.append((best + offset.astype(jnp.float32)) * BIN_SIZE_DEG)
    return from_bin_coordinates(jnp.stack(coords, -1))


def flip_angles(angles_deg):
    """(..., 3) degrees -> (..., 3) labels of the horizontally flipped image: a -> (360 - a) mod 360, i -> -i."""
    xp = _namespace(angles_deg)
    angles = xp.asarray(angles_deg)
    azimuth = _wrap(xp, -angles[..., 0], 0.0)
    return xp.stack([azimuth, angles[..., 1], -angles[..., 2]], -1)


def rotate_angles(angles_deg, phi_deg):
    """(..., 3) degrees, image rotated counter-clockwise by phi_deg (scalar or (...,)) -> (..., 3) labels.

    In-plane becomes i + phi wrapped to [-180, 180); azimuth and elevation are unchanged.
    """
    xp = _namespace(angles_deg)
    angles = xp.asarray(angles_deg)
    inplane = _wrap(xp, angles[..., 2] + phi_deg, -180.0)
    return xp.stack([angles[..., 0], angles[..., 1], inplane], -1)


POSE_VIEWS = ("original", "flipped", "rotated")  # the pose-variant training views, in the reference's order


def pose_views(*, flip: bool, rot: float) -> tuple:
    """The training views the angle loss sees, in the order of POSE_VIEWS: original, flipped (if flip), rotated (if
    the rotation `rot`, degrees, is not 0)."""
    return tuple(v for v in POSE_VIEWS if v == "original" or (v == "flipped" and flip) or (v == "rotated" and rot))


def bin_confidences(outputs):
    """Head outputs dict -> (N, 3) softmax probability of the chosen (argmax) bin of azimuth, elevation, in-plane."""
    return jnp.stack([jnp.max(jax.nn.softmax(outputs[f"cls_{name}"], axis=-1), axis=-1) for name in ANGLE_NAMES], -1)
