"""Independent checks of the renderer (pcjax.data.render): the camera model of docs/conventions.md section 3 written
with scipy rotations and a homogeneous projection matrix, a ray caster, and a mirror-symmetry test of meshes."""

import math

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from pcjax.data import render as rendering


def design_camera(angles_deg, distance):
    """(R_cam, C): R_cam = Rx(e − 90°)·Rz(−a) as scipy's extrinsic z-then-x rotation; C on the viewing sphere."""
    a, e = np.radians(angles_deg[0]), np.radians(angles_deg[1])
    rotation = Rotation.from_euler("zx", [-angles_deg[0], angles_deg[1] - 90.0], degrees=True).as_matrix()
    centre = distance * np.array([np.cos(e) * np.sin(a), -np.cos(e) * np.cos(a), np.sin(e)])
    return rotation, centre


def design_projection(points, angles_deg, focal, distance, principal_point):
    """Pixels of (N, 3) points: P = diag(f, f, −1)·[R | −R·C], divide, rotate by i CCW (y up), flip y, shift."""
    rotation, centre = design_camera(angles_deg, distance)
    matrix = np.diag([focal, focal, -1.0]) @ np.hstack([rotation, -rotation @ centre[:, None]])
    homogeneous = matrix @ np.vstack([points.T, np.ones(len(points))])
    xy = homogeneous[:2] / homogeneous[2]
    i = np.radians(angles_deg[2])
    xy = np.array([[np.cos(i), -np.sin(i)], [np.sin(i), np.cos(i)]]) @ xy
    return np.stack([xy[0] + principal_point[0], principal_point[1] - xy[1]], axis=1)


def ray_cast_face_ids(shape_mesh, angles_deg, size, scale, distance):
    """(size, size) index of the nearest face hit by each pixel centre's ray (−1: background)."""
    focal = scale * rendering.FILL_FRACTION * size * math.sqrt(distance**2 - 1.0)
    rotation, centre = design_camera(angles_deg, distance)
    cy = cx = (size - 1) / 2.0
    py, px = np.mgrid[0:size, 0:size].astype(np.float64)
    x, y = px - cx, cy - py
    i = np.radians(angles_deg[2])
    u, v = np.cos(i) * x + np.sin(i) * y, -np.sin(i) * x + np.cos(i) * y  # undo the in-plane rotation
    directions = np.stack([u / focal, v / focal, -np.ones_like(u)], axis=-1) @ rotation  # R_camᵀ·dir
    best = np.full((size, size), np.inf)
    ids = np.full((size, size), -1)
    for index, face in enumerate(shape_mesh.faces):
        corners = shape_mesh.vertices[face]
        normal = np.cross(corners[1] - corners[0], corners[2] - corners[0])
        denominator = directions @ normal
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((corners[0] - centre) @ normal) / denominator
        hit = centre + t[..., None] * directions
        inside = (t > 0) & (t < best)
        for j in range(len(corners)):
            edge = corners[(j + 1) % len(corners)] - corners[j]
            inside &= (np.cross(edge, hit - corners[j]) @ normal) >= 0
        best = np.where(inside, t, best)
        ids = np.where(inside, index, ids)
    return ids


def mirror_invariant(shape_mesh):
    """True when reflecting x -> −x maps every face (centroid, colour) onto a face of the mesh."""
    key = lambda centre, colour: (*np.round(centre, 6), *np.round(colour, 3))
    faces = list(zip(shape_mesh.centres, shape_mesh.colours, strict=True))
    keys = {key(centre, colour) for centre, colour in faces}
    return all(key(centre * [-1.0, 1.0, 1.0], colour) in keys for centre, colour in faces)


def assert_renders_like_ray_casting(shape_mesh, image, mask, angles, *, scale: float, distance: float):
    """The painter's image (size, size, 3) and mask of `shape_mesh` at `angles` (degrees), centred, agree with the ray
    caster: the right face colour on > 99.5 % of the pixels inside one face's 3x3 neighbourhood, no hit pixel
    outside the mask, and at most 3 mask pixels more than a pixel from a hit (sub-pixel slivers seen edge-on)."""
    size = image.shape[0]
    ids = ray_cast_face_ids(shape_mesh, angles, size, scale, distance)
    colours = rendering.shaded_colours(shape_mesh, angles[0], angles[1])
    expected = np.where((ids >= 0)[..., None], colours[np.maximum(ids, 0)], 0)
    padded = np.pad(ids, 1, mode="edge")
    window = np.stack([padded[dy : dy + size, dx : dx + size] for dy in range(3) for dx in range(3)])
    interior = (window == ids).all(axis=0) & (ids >= 0)
    agree = (image[interior] == expected[interior]).all(axis=1).mean()
    assert agree > 0.995, (angles, agree)
    hit = ids >= 0
    assert not (hit & ~mask).any(), angles
    near_hit = cv2.dilate(hit.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    assert (mask & ~near_hit).sum() <= 3, angles
