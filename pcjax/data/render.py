"""Numpy + OpenCV renderer of assembled 3-D shapes with the annotations' camera model (docs/conventions.md, section 3).

Object frame: x is the object's left-right axis (mirror-symmetric shapes are symmetric about the plane x = 0),
y front-back, z up. Every mesh is centred on its bounding-box centre and scaled to a bounding sphere of radius 1
about the origin, so the origin projects to the principal point.

Camera (Pascal3D+'s projection): centre C = d·(cos e·sin a, −cos e·cos a, sin e), R_cam = Rx(e − 90°)·Rz(−a),
P = diag(f, f, −1)·[R_cam | −R_cam·C], divide by depth, rotate the 2-D point by the in-plane angle i
counter-clockwise (y up), flip y and add the principal point. Pixel coordinates put pixel centres on integers
(OpenCV's convention), so the image centre is ((W − 1)/2, (H − 1)/2).

Shapes are unions of convex parts (boxes, prisms, frusta). Faces inside a face of a touching part (a table leg's top, a
wing's root) are never seen and left out. Within a part, back-face culling leaves faces that never overlap, painted most
face-on first so that the pixels of an edge they share (which both rasterise) go to the more oblique face: a face seen
nearly edge-on keeps its whole rasterised outline, about a pixel wide, at any in-plane angle and in mirror-image views
alike; parts are painted in a topological order of "may hide" constraints between parts whose bounding polygons overlap
in the image plane before the in-plane rotation (so the order does not depend on the in-plane angle), each read off a
separating plane found when the mesh is built (the part on the camera's side of the plane may hide the other, never the
reverse). Checked pixel by pixel against a ray caster in tests/test_synthetic.py. Shading is Lambertian with the light
fixed in the camera frame before the in-plane rotation, so that it is unchanged by in-plane rotation and
mirror-symmetric under a flip.
"""

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np

MIRROR_SYMMETRIC = ("airplane", "car", "chair", "house", "sofa", "table")
ASYMMETRIC = ("arrow", "lshape", "mug", "stairs")
SHAPES = tuple(sorted(MIRROR_SYMMETRIC + ASYMMETRIC))
NUM_VARIANTS = 3  # CAD variants per shape: anisotropic stretches of the base mesh (variant 0 is the base)

FILL_FRACTION = 0.45  # at scale 1 the bounding sphere projects to a radius of FILL_FRACTION · size pixels
_SHIFT = 4  # sub-pixel bits of cv2.fillConvexPoly
_AMBIENT, _DIFFUSE = 0.45, 0.55
_LIGHT_CAMERA = np.array([0.0, 0.5, 1.0]) / math.sqrt(1.25)  # camera frame (x right, y up, z towards the viewer)
_EPS = 1e-9
_OVERLAP_DIRECTIONS = np.array(  # (2, 8) unit directions 22.5° apart: parts' bounding polygons have 16 sides
    [np.cos(np.arange(8) * math.pi / 8), np.sin(np.arange(8) * math.pi / 8)]
)

# Colour tints (RGB added to a part's colour) by the dominant axis of a face's outward normal. Mirror-symmetric
# shapes share one tint for both sides so that their colouring stays symmetric; asymmetric shapes get distinct
# left and right tints so that a view and its mirror image differ.
_TINTS = {
    "+x": (45.0, -25.0, -10.0),
    "-x": (-25.0, 20.0, 45.0),
    "side": (10.0, 10.0, -20.0),
    "+y": (-35.0, -35.0, -35.0),
    "-y": (30.0, 30.0, 30.0),
    "+z": (20.0, 5.0, 25.0),
    "-z": (-50.0, -45.0, -40.0),
}


@dataclass(frozen=True)
class Part:
    """A convex polyhedron: vertices (V, 3), faces as vertex-index tuples, one RGB colour (0-255)."""

    vertices: np.ndarray
    faces: tuple
    colour: tuple


@dataclass(frozen=True)
class Mesh:
    """Renderable union of convex parts, every face array aligned with `faces` (a part's faces that lie inside a face
    of a touching part, such as a table leg's top, are never seen and left out).

    vertices (V, 3); faces: tuple of int arrays (vertex indices, counter-clockwise seen from outside);
    normals (F, 3) outward unit normals; centres (F, 3) face centroids; colours (F, 3) RGB floats;
    part_faces: tuple of (start, stop) face ranges per part; face_parts (F,) each face's part index;
    part_vertex_starts (P,) first vertex of each part (a part's vertices are contiguous); part_centres (P, 3);
    separators (P, P, 4): plane (n, c) with n·x ≥ c on part p's side and n·x ≤ c on part q's side.
    """

    vertices: np.ndarray
    faces: tuple
    normals: np.ndarray
    centres: np.ndarray
    colours: np.ndarray
    part_faces: tuple
    face_parts: np.ndarray
    part_vertex_starts: np.ndarray
    part_centres: np.ndarray
    separators: np.ndarray


# ----------------------------------------------------------------------------------------------
# Camera


def camera_rotation(azimuth_deg: float, elevation_deg: float):
    """R_cam = Rx(e − 90°)·Rz(−a), (3, 3)."""
    a, t = math.radians(-azimuth_deg), math.radians(elevation_deg - 90.0)
    rz = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, math.cos(t), -math.sin(t)], [0.0, math.sin(t), math.cos(t)]])
    return rx @ rz


def camera_centre(azimuth_deg: float, elevation_deg: float, distance: float):
    """C = d·(cos e·sin a, −cos e·cos a, sin e), (3,) in object units."""
    a, e = math.radians(azimuth_deg), math.radians(elevation_deg)
    return distance * np.array([math.cos(e) * math.sin(a), -math.cos(e) * math.cos(a), math.sin(e)])


def focal_for(size: int, scale: float, distance: float) -> float:
    """Focal length (pixels) putting the unit bounding sphere at `distance` at radius scale·FILL_FRACTION·size."""
    if distance <= 1.0:
        raise ValueError(f"camera distance must exceed the bounding radius 1, got {distance}")
    return scale * FILL_FRACTION * size * math.sqrt(distance * distance - 1.0)


def image_plane(points, azimuth_deg: float, elevation_deg: float, *, focal: float, distance: float):
    """(N, 3) object points -> ((N, 2) image-plane points in pixels (x right, y up) before the in-plane rotation,
    centred on the principal point; (N,) depths in object units)."""
    rotation = camera_rotation(azimuth_deg, elevation_deg)
    centre = camera_centre(azimuth_deg, elevation_deg, distance)
    camera = (np.asarray(points, dtype=np.float64) - centre) @ rotation.T
    depth = -camera[:, 2]
    return focal * camera[:, :2] / depth[:, None], depth


def to_pixels(plane_points, inplane_deg: float, principal_point):
    """(N, 2) image-plane points (x right, y up) -> (N, 2) pixels (x right, y down): rotate by the in-plane angle
    counter-clockwise, flip y, add the principal point."""
    c, s = math.cos(math.radians(inplane_deg)), math.sin(math.radians(inplane_deg))
    return plane_points @ np.array([[c, -s], [-s, -c]]) + np.asarray(principal_point, dtype=np.float64)


def project(points, angles_deg, *, focal: float, distance: float, principal_point):
    """(N, 3) object points -> ((N, 2) pixel coordinates (x right, y down), (N,) depths), angles in degrees."""
    azimuth, elevation, inplane = (float(v) for v in angles_deg)
    plane, depth = image_plane(points, azimuth, elevation, focal=focal, distance=distance)
    return to_pixels(plane, inplane, principal_point), depth


# ----------------------------------------------------------------------------------------------
# Parts


def _polygon_in_plane(polygon, axis: str, position: float):
    """(k, 2) polygon in the plane perpendicular to `axis` at `position` -> (k, 3) points."""
    polygon = np.asarray(polygon, dtype=np.float64)
    level = np.full((len(polygon), 1), float(position))
    source = {"x": [2, 0, 1], "y": [0, 2, 1], "z": [0, 1, 2]}[axis]  # column of (p0, p1, level) for x, y, z
    return np.concatenate([polygon, level], axis=1)[:, source]


def _newell_normal(points):
    """(k, 3) planar polygon -> (3,) unnormalised normal, right-handed with the vertex order (Newell's method, in
    Python floats: faster than numpy for a handful of vertices)."""
    corners = np.asarray(points, dtype=np.float64).tolist()
    nx = ny = nz = 0.0
    for (x, y, z), (x1, y1, z1) in zip(corners, corners[1:] + corners[:1], strict=True):
        nx += y * z1 - z * y1
        ny += z * x1 - x * z1
        nz += x * y1 - y * x1
    return np.array([nx, ny, nz])


def loft(polygon_low, polygon_high, axis: str, low: float, high: float, colour):
    """Convex part between two convex polygons (same vertex count) in planes ⟂ `axis` at `low` < `high`."""
    bottom = _polygon_in_plane(polygon_low, axis, low)
    top = _polygon_in_plane(polygon_high, axis, high)
    k = len(bottom)
    vertices = np.concatenate([bottom, top])
    faces = [tuple(range(k)), tuple(range(k, 2 * k))]
    faces += [(j, (j + 1) % k, k + (j + 1) % k, k + j) for j in range(k)]
    centre = vertices.mean(axis=0)
    oriented = []
    for face in faces:
        points = vertices[list(face)]
        outward = float(_newell_normal(points) @ (points.mean(axis=0) - centre)) > 0
        oriented.append(face if outward else tuple(reversed(face)))
    return Part(vertices, tuple(oriented), tuple(float(c) for c in colour))


def prism(polygon, axis: str, low: float, high: float, colour):
    """Convex polygon (k, 2) extruded along `axis` from `low` to `high`."""
    return loft(polygon, polygon, axis, low, high, colour)


def box(x0, x1, y0, y1, z0, z1, colour):
    """Axis-aligned box [x0, x1] × [y0, y1] × [z0, z1]."""
    return prism([(x0, y0), (x1, y0), (x1, y1), (x0, y1)], "z", z0, z1, colour)


def regular_polygon(sides: int, radius: float, centre=(0.0, 0.0)):
    """(sides, 2) regular polygon (circumradius `radius`) with an edge, not a vertex, facing the +first axis."""
    angles = math.pi / sides + 2.0 * math.pi * np.arange(sides) / sides
    return np.stack([centre[0] + radius * np.cos(angles), centre[1] + radius * np.sin(angles)], axis=1)


def mirrored(part: Part) -> Part:
    """The part reflected through the plane x = 0 (faces reversed to stay outward)."""
    vertices = part.vertices * np.array([-1.0, 1.0, 1.0])
    return Part(vertices, tuple(tuple(reversed(f)) for f in part.faces), part.colour)


def with_mirror(part: Part):
    """[part, its mirror image through x = 0]."""
    return [part, mirrored(part)]


# ----------------------------------------------------------------------------------------------
# Shape classes (object units; normalised later). Colours RGB.


def _airplane():
    radius = 0.16
    apothem = radius * math.cos(math.pi / 8)
    section = regular_polygon(8, radius)  # (x, z), flat faces on the axes
    fuselage = prism(section, "y", -0.8, 1.0, (200, 200, 210))
    nose = loft(section * 0.25, section, "y", -1.1, -0.8, (220, 60, 50))
    wing = prism([(apothem, -0.25), (1.05, 0.12), (1.05, 0.3), (apothem, 0.2)], "z", -0.03, 0.03, (60, 110, 200))
    tail_wing = prism([(apothem, 0.7), (0.45, 0.9), (0.45, 1.0), (apothem, 1.0)], "z", -0.02, 0.02, (60, 110, 200))
    fin = prism([(0.62, apothem), (1.0, apothem), (1.0, 0.6), (0.86, 0.6)], "x", -0.02, 0.02, (230, 170, 40))
    return [fuselage, nose, *with_mirror(wing), *with_mirror(tail_wing), fin]


def _arrow():
    shaft = box(-0.8, 0.2, -0.1, 0.1, -0.15, 0.15, (230, 120, 40))
    head = prism([(0.2, -0.42), (0.85, 0.0), (0.2, 0.42)], "y", -0.1, 0.1, (240, 200, 60))
    post = box(-0.55, -0.43, -0.06, 0.06, -1.0, -0.15, (120, 120, 130))
    return [shaft, head, post]


def _car():
    body = box(-0.45, 0.45, -1.0, 1.0, 0.16, 0.55, (200, 40, 40))
    cabin = prism([(-0.5, 0.55), (0.55, 0.55), (0.35, 0.88), (-0.25, 0.88)], "x", -0.38, 0.38, (150, 200, 230))
    wheels = []
    for y in (-0.6, 0.6):
        wheel = prism(regular_polygon(8, 0.19, centre=(y, 0.19)), "x", 0.45, 0.58, (40, 40, 45))
        wheels += with_mirror(wheel)
    return [body, cabin, *wheels]


def _chair():
    width, depth, height, seat, leg = 0.9, 0.85, 0.75, 0.1, 0.1
    parts = [box(-width / 2, width / 2, -depth / 2, depth / 2, height, height + seat, (170, 110, 60))]
    for y in (-depth / 2, depth / 2 - leg):
        parts += with_mirror(box(width / 2 - leg, width / 2, y, y + leg, 0.0, height, (90, 60, 40)))
    parts.append(
        box(-width / 2, width / 2, depth / 2 - 0.1, depth / 2, height + seat, height + seat + 0.9, (190, 140, 80))
    )
    return parts


def _house():
    walls = box(-0.6, 0.6, -0.5, 0.5, 0.0, 0.75, (230, 220, 180))
    roof = prism([(-0.72, 0.75), (0.72, 0.75), (0.0, 1.25)], "y", -0.6, 0.6, (170, 50, 40))
    door = box(-0.14, 0.14, -0.53, -0.5, 0.0, 0.42, (110, 70, 40))
    window = box(0.6, 0.62, -0.22, 0.22, 0.3, 0.55, (90, 160, 220))
    return [walls, roof, door, *with_mirror(window)]


def _lshape():
    upright = box(-0.5, -0.1, -0.3, 0.3, 0.0, 1.2, (60, 170, 90))
    foot = box(-0.1, 0.7, -0.3, 0.3, 0.0, 0.4, (80, 120, 200))
    return [upright, foot]


def _mug():
    radius, height = 0.45, 1.0
    apothem = radius * math.cos(math.pi / 12)
    body = prism(regular_polygon(12, radius), "z", 0.0, height, (235, 235, 225))
    top = prism(regular_polygon(12, radius * 0.85), "z", height, height + 0.01, (60, 40, 30))  # the coffee
    grip = (180, 40, 60)
    upper = box(apothem, apothem + 0.25, -0.06, 0.06, 0.72, 0.84, grip)
    lower = box(apothem, apothem + 0.25, -0.06, 0.06, 0.16, 0.28, grip)
    side = box(apothem + 0.25, apothem + 0.37, -0.06, 0.06, 0.16, 0.84, grip)
    return [body, top, upper, lower, side]


def _sofa():
    parts = [box(-0.8, 0.8, -0.4, 0.4, 0.12, 0.42, (70, 90, 160))]
    parts.append(box(-0.8, 0.8, 0.22, 0.4, 0.42, 0.95, (90, 110, 180)))
    parts += with_mirror(box(0.62, 0.8, -0.4, 0.22, 0.42, 0.62, (60, 75, 140)))
    for y in (-0.38, 0.3):
        parts += with_mirror(box(0.66, 0.76, y, y + 0.08, 0.0, 0.12, (50, 35, 25)))
    return parts


def _stairs():
    colours = [(200, 160, 120), (160, 200, 120), (120, 160, 200)]
    return [box(-0.6 + 0.4 * k, 0.6, -0.4, 0.4, 0.3 * k, 0.3 * (k + 1), colour) for k, colour in enumerate(colours)]


def _table():
    width, depth, height, top, leg = 1.4, 0.8, 0.7, 0.08, 0.09
    parts = [box(-width / 2, width / 2, -depth / 2, depth / 2, height, height + top, (150, 100, 60))]
    for y in (-depth / 2, depth / 2 - leg):
        parts += with_mirror(box(width / 2 - leg, width / 2, y, y + leg, 0.0, height, (100, 70, 45)))
    parts.append(box(-0.3, 0.3, -depth / 2, -depth / 2 + 0.35, height - 0.14, height, (200, 170, 90)))  # drawer
    return parts


_BUILDERS = {
    "airplane": _airplane,
    "arrow": _arrow,
    "car": _car,
    "chair": _chair,
    "house": _house,
    "lshape": _lshape,
    "mug": _mug,
    "sofa": _sofa,
    "stairs": _stairs,
    "table": _table,
}


# ----------------------------------------------------------------------------------------------
# Mesh assembly


def _tint_key(normal, symmetric: bool) -> str:
    axis = int(np.argmax(np.abs(normal)))
    if axis == 0 and symmetric:
        return "side"
    return ("+" if normal[axis] > 0 else "-") + "xyz"[axis]


def _face_planes(part_vertices, faces):
    """Outward unit normals (F, 3) and offsets (F,) of a convex part's faces."""
    normals, offsets = [], []
    for face in faces:
        points = part_vertices[list(face)]
        normal = _newell_normal(points)
        normal = normal / np.linalg.norm(normal)
        normals.append(normal)
        offsets.append(float(normal @ points.mean(axis=0)))
    return np.array(normals), np.array(offsets)


def _edges(faces):
    return {tuple(sorted((f[j], f[(j + 1) % len(f)]))) for f in faces for j in range(len(f))}


def _separator(plane_p, plane_q, tolerance: float, where: str):
    """Plane (n, c), ‖n‖ = 1, with part p in n·x ≥ c and part q in n·x ≤ c; raises if the parts interpenetrate.
    plane_p, plane_q: (part, (F, 3) outward face normals, (F,) offsets) as `_face_planes` gives them."""
    part_p, normals_p, offsets_p = plane_p
    part_q, normals_q, offsets_q = plane_q
    vp, vq = part_p.vertices, part_q.vertices
    normals = np.concatenate([normals_q, -normals_p])  # faces of q (q on the negative side already), then of p
    offsets = np.concatenate([offsets_q, -offsets_p])
    fits = np.all(vp @ normals.T >= offsets - tolerance, axis=0) & np.all(vq @ normals.T <= offsets + tolerance, axis=0)
    if fits.any():
        k = int(np.argmax(fits))
        return np.append(normals[k], offsets[k])
    for a0, a1 in _edges(part_p.faces):
        for b0, b1 in _edges(part_q.faces):
            n = np.cross(vp[a1] - vp[a0], vq[b1] - vq[b0])
            norm = np.linalg.norm(n)
            if norm < 1e-9:
                continue
            n = n / norm
            c = float(n @ vp[a0])
            if np.all(vp @ n >= c - tolerance) and np.all(vq @ n <= c + tolerance):
                return np.append(n, c)
            if np.all(vp @ n <= c + tolerance) and np.all(vq @ n >= c - tolerance):
                return np.append(-n, -c)
    raise ValueError(f"{where} interpenetrate: no separating plane between the two convex parts")


def _contains(corners, outward, points, tolerance: float) -> bool:
    """True when the convex polygon `corners` (m, 3), counter-clockwise about its unit normal `outward`, contains
    the (k, 3) points of its plane (boundary included)."""
    edges = np.roll(corners, -1, axis=0) - corners  # the inside is on the left of every edge
    return bool(np.all(np.cross(edges[:, None], points[None] - corners[:, None]) @ outward >= -tolerance))


def _covered(points, normal, offset: float, others, tolerance: float) -> bool:
    """True when a face of another convex part covers the face polygon `points` (k, 3) of plane (normal, offset):
    lies in the same plane, facing it, and contains it. That part touches the face there and hides it from every
    camera it faces, so painting it could only rasterise slivers along its edges. others: ((G, 3) face normals,
    (G,) offsets, list of the G faces' (m, 3) corners) of the other parts' faces together."""
    other_normals, other_offsets, corners = others
    facing = (other_normals @ normal < tolerance - 1.0) & (np.abs(other_offsets + offset) < tolerance)
    return any(_contains(corners[g], other_normals[g], points, tolerance) for g in np.flatnonzero(facing))


def _variant_stretch(shape: str, variant: int):
    """(3,) per-axis stretch of CAD variant `variant` (1 for variant 0)."""
    if not 0 <= variant < NUM_VARIANTS:
        raise ValueError(f"variant must be in [0, {NUM_VARIANTS}), got {variant}")
    if variant == 0:
        return np.ones(3)
    rng = np.random.default_rng([SHAPES.index(shape), variant])
    return rng.uniform(0.78, 1.28, size=3)


def assemble(parts, *, symmetric: bool, name: str) -> Mesh:
    """The renderable mesh of a union of convex parts (object units), centred on its bounding-box centre and scaled
    to a bounding sphere of radius 1. symmetric: mirror-symmetric about x = 0 (both x sides get one tint).
    Raises ValueError naming `name` when two parts interpenetrate."""
    everything = np.concatenate([p.vertices for p in parts])
    middle = (everything.min(axis=0) + everything.max(axis=0)) / 2.0
    radius = np.linalg.norm(everything - middle, axis=1).max()
    parts = [Part((p.vertices - middle) / radius, p.faces, p.colour) for p in parts]

    vertices, faces, normals, centres, colours, ranges = [], [], [], [], [], []
    base = 0
    planes = [(part, *_face_planes(part.vertices, part.faces)) for part in parts]
    all_normals = np.concatenate([normals for _, normals, _ in planes])
    all_offsets = np.concatenate([offsets for _, _, offsets in planes])
    all_corners = [part.vertices[list(face)] for part in parts for face in part.faces]
    owners = np.repeat(np.arange(len(parts)), [len(part.faces) for part in parts])
    for index, (part, part_normals, part_offsets) in enumerate(planes):
        start = len(faces)
        other = np.flatnonzero(owners != index)
        others = (all_normals[other], all_offsets[other], [all_corners[g] for g in other])
        for face, normal, offset in zip(part.faces, part_normals, part_offsets, strict=True):
            points = part.vertices[list(face)]
            if _covered(points, normal, offset, others, tolerance=1e-7):
                continue
            faces.append(np.array(face, dtype=np.intp) + base)
            normals.append(normal)
            centres.append(points.mean(axis=0))
            colours.append(np.clip(np.array(part.colour) + _TINTS[_tint_key(normal, symmetric)], 0.0, 255.0))
        ranges.append((start, len(faces)))
        vertices.append(part.vertices)
        base += len(part.vertices)

    count = len(parts)
    separators = np.zeros((count, count, 4))
    for p in range(count):
        for q in range(p + 1, count):
            plane = _separator(planes[p], planes[q], tolerance=1e-7, where=f"shape {name!r} parts {p} and {q}")
            separators[p, q], separators[q, p] = plane, -plane
    return Mesh(
        vertices=np.concatenate(vertices),
        faces=tuple(faces),
        normals=np.array(normals),
        centres=np.array(centres),
        colours=np.array(colours),
        part_faces=tuple(ranges),
        face_parts=np.repeat(np.arange(count), [stop - start for start, stop in ranges]),
        part_vertex_starts=np.cumsum([0] + [len(p.vertices) for p in parts[:-1]]),
        part_centres=np.array([p.vertices.mean(axis=0) for p in parts]),
        separators=separators,
    )


@functools.cache
def mesh(shape: str, variant: int = 0) -> Mesh:
    """The normalised mesh of `shape` (one of SHAPES), CAD variant `variant` in [0, NUM_VARIANTS)."""
    if shape not in _BUILDERS:
        raise ValueError(f"unknown shape {shape!r}; expected one of {SHAPES}")
    stretch = _variant_stretch(shape, variant)
    parts = [Part(p.vertices * stretch, p.faces, p.colour) for p in _BUILDERS[shape]()]
    return assemble(parts, symmetric=shape in MIRROR_SYMMETRIC, name=shape)


# ----------------------------------------------------------------------------------------------
# Rendering


def _overlapping(shape_mesh: Mesh, plane_points):
    """(P, P) bool: the parts' bounding polygons overlap, the polygons bounding each part's image-plane vertices
    (V, 2) between pairs of parallel lines on _OVERLAP_DIRECTIONS (touching counts as overlapping)."""
    extent = plane_points @ _OVERLAP_DIRECTIONS
    low = np.minimum.reduceat(extent, shape_mesh.part_vertex_starts, axis=0)
    high = np.maximum.reduceat(extent, shape_mesh.part_vertex_starts, axis=0)
    return np.all((low[:, None] <= high[None, :]) & (low[None, :] <= high[:, None]), axis=-1)


def paint_order(shape_mesh: Mesh, camera_position, plane_points):
    """Part indices far to near for a camera at `camera_position` (3,), vertices at `plane_points` (V, 2), the
    image plane before the in-plane rotation (`image_plane`).

    Part p must be painted after part q when their bounding polygons overlap (`_overlapping`) and the camera lies
    strictly on p's side of their separating plane (then p may hide q, never the reverse). The order is a
    topological sort of these constraints taking the farthest available part first; should the constraints form a
    cycle (possible in principle with several mutually overlapping parts), the farthest remaining part goes next.
    Testing overlap before the in-plane rotation makes the order, like what is visible, independent of the in-plane
    angle (screen boxes were not: a box overlap that came and went with the angle could close a cycle); the
    16-sided polygons, tighter than boxes, make the spurious constraints that could close a cycle rare.
    """
    sides = shape_mesh.separators[..., :3] @ camera_position - shape_mesh.separators[..., 3]
    after = (sides > _EPS) & _overlapping(shape_mesh, plane_points)  # after[p, q]: p painted after q
    waiting = after.sum(axis=1)
    far_first = np.argsort(-np.linalg.norm(shape_mesh.part_centres - camera_position, axis=1), kind="stable")
    done = np.zeros(len(waiting), dtype=bool)
    order = []
    for _ in range(len(waiting)):
        ready = far_first[(waiting[far_first] == 0) & ~done[far_first]]
        part = ready[0] if len(ready) else far_first[~done[far_first]][0]
        done[part] = True
        order.append(part)
        waiting -= after[:, part]
    return order


def face_cosines(shape_mesh: Mesh, camera_position):
    """(F,) cosine of the angle between each face's outward normal and its direction to the camera at
    `camera_position` (3,): > 0 for faces facing the camera, near 0 seen edge-on. A 3-D quantity, so unchanged by
    in-plane rotation and equal for mirror-image faces in mirror-image views."""
    towards = camera_position - shape_mesh.centres
    return np.einsum("fk,fk->f", shape_mesh.normals, towards) / np.linalg.norm(towards, axis=1)


def shaded_colours(shape_mesh: Mesh, azimuth_deg: float, elevation_deg: float):
    """(F, 3) uint8 RGB face colours under the camera-fixed light (independent of the in-plane angle and distance)."""
    camera_normals = shape_mesh.normals @ camera_rotation(azimuth_deg, elevation_deg).T
    shade = _AMBIENT + _DIFFUSE * np.maximum(camera_normals @ _LIGHT_CAMERA, 0.0)
    return np.clip(shape_mesh.colours * shade[:, None], 0, 255).round().astype(np.uint8)


def render(shape: str, angles_deg, *, variant: int = 0, **options):
    """Render hand-made `shape` (one of SHAPES), CAD variant `variant` in [0, NUM_VARIANTS), at (azimuth,
    elevation, in-plane) degrees -> (image uint8 (size, size, 3) RGB, mask bool); options as `render_mesh`."""
    return render_mesh(mesh(shape, variant), angles_deg, **options)


def render_mesh(
    shape_mesh: Mesh,
    angles_deg,
    *,
    size: int = 128,
    scale: float = 1.0,
    center=None,
    background=None,
    distance: float = 5.0,
):
    """Render a mesh (`mesh`, `assemble`) at (azimuth, elevation, in-plane) degrees -> (image uint8 (size, size, 3)
    RGB, mask bool).

    scale: the bounding sphere projects to a radius of scale·FILL_FRACTION·size pixels.
    center: principal point (x, y) in pixels, where the object's origin lands; default the image centre
    ((size − 1)/2, (size − 1)/2). background: (size, size, 3) uint8 RGB (copied) or None for black.
    distance: camera distance d in bounding radii (> 1).
    """
    if center is None:
        center = ((size - 1) / 2.0, (size - 1) / 2.0)
    if background is None:
        image = np.zeros((size, size, 3), dtype=np.uint8)
    else:
        if background.shape != (size, size, 3) or background.dtype != np.uint8:
            raise ValueError(f"background must be ({size}, {size}, 3) uint8, got {background.shape} {background.dtype}")
        image = background.copy()
    mask = np.zeros((size, size), dtype=np.uint8)

    azimuth, elevation = float(angles_deg[0]), float(angles_deg[1])
    focal = focal_for(size, scale, distance)
    plane, _ = image_plane(shape_mesh.vertices, azimuth, elevation, focal=focal, distance=distance)
    pixels = to_pixels(plane, float(angles_deg[2]), center)
    fixed = np.round(pixels * (1 << _SHIFT)).astype(np.int32)

    position = camera_centre(azimuth, elevation, distance)
    cosines = face_cosines(shape_mesh, position)
    seen = (cosines > _EPS).tolist()
    ranked = np.argsort(4.0 * shape_mesh.face_parts - cosines).tolist()  # by part, most face-on first within one
    colours = shaded_colours(shape_mesh, azimuth, elevation).tolist()

    for part in paint_order(shape_mesh, position, plane):
        start, stop = shape_mesh.part_faces[part]
        for f in ranked[start:stop]:
            if seen[f]:
                points = fixed[shape_mesh.faces[f]]
                cv2.fillConvexPoly(image, points, colours[f], lineType=cv2.LINE_8, shift=_SHIFT)
                cv2.fillConvexPoly(mask, points, 1, lineType=cv2.LINE_8, shift=_SHIFT)
    return image, mask.astype(bool)


def mask_box(mask):
    """Tight box (left, upper, right, lower) of a bool mask, right/lower exclusive; raises on an empty mask."""
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    if len(rows) == 0:
        raise ValueError("empty mask has no box")
    return int(cols[0]), int(rows[0]), int(cols[-1]) + 1, int(rows[-1]) + 1
