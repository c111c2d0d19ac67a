"""Predicted viewpoints drawn on images: the object's 3-D axes at each box, with the annotations' camera model.

The rotation R = euler_to_matrix(azimuth, elevation, in-plane) takes object coordinates to camera coordinates after
the in-plane rotation (x right, y up, z towards the viewer; docs/conventions.md). Object axis k therefore points
along (R[0, k], R[1, k]) on screen (y up), drawn from the box centre scaled to the box; axes pointing away from the
viewer are drawn first, so nearer ones stay on top. Colours: x red, y green, z blue (RGB).
"""

import cv2
import numpy as np

AXIS_COLOURS = ((230, 40, 40), (40, 200, 40), (50, 90, 240))  # RGB of the object's x, y, z axes


def rotation_matrix(angles_deg) -> np.ndarray:
    """(3,) azimuth, elevation, in-plane degrees -> (3, 3) float64 R = Rz(i)·Rx(e − 90°)·Rz(−a) (numpy twin of
    pcjax.euler_to_matrix, for drawing without JAX)."""
    a, e, i = np.radians(np.asarray(angles_deg, np.float64))
    t = e - np.pi / 2

    def rz(x):
        return np.array([[np.cos(x), -np.sin(x), 0.0], [np.sin(x), np.cos(x), 0.0], [0.0, 0.0, 1.0]])

    rx = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(t), -np.sin(t)], [0.0, np.sin(t), np.cos(t)]])
    return rz(i) @ rx @ rz(-a)


def axis_endpoints(box, angles_deg, scale: float = 0.4):
    """Box (left, upper, right, lower) pixels and angles (degrees) -> (centre (2,), ends (3, 2), depths (3,)).

    ends[k]: pixel (x right, y down) of the tip of object axis k, of length scale·min(box width, height);
    depths[k] > 0 when the axis points towards the viewer.
    """
    left, upper, right, lower = (float(v) for v in box)
    centre = np.array([(left + right) / 2.0, (upper + lower) / 2.0])
    length = scale * min(right - left, lower - upper)
    rotation = rotation_matrix(angles_deg)
    ends = centre + length * np.stack([rotation[0], -rotation[1]], axis=1)
    return centre, ends, rotation[2]


def draw_viewpoint(image_rgb, box, angles_deg, label: str | None = None, thickness: int | None = None):
    """Draw the box, the object's axes and an optional label on a copy of an (H, W, 3) uint8 RGB image."""
    out = np.ascontiguousarray(image_rgb).copy()
    left, upper, right, lower = (int(round(float(v))) for v in box)
    thickness = thickness or max(1, round(min(right - left, lower - upper) / 60))
    cv2.rectangle(out, (left, upper), (right - 1, lower - 1), (255, 255, 0), thickness, cv2.LINE_AA)
    centre, ends, depths = axis_endpoints(box, angles_deg)
    start = tuple(int(round(v)) for v in centre)
    for k in np.argsort(depths):  # farthest first
        end = tuple(int(round(v)) for v in ends[k])
        cv2.arrowedLine(out, start, end, AXIS_COLOURS[k], thickness + 1, cv2.LINE_AA, tipLength=0.15)
    if label:
        scale = max(0.35, min(right - left, 400) / 500)
        origin = (left + 2, max(upper - 4, 12))
        cv2.putText(out, label, origin, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), thickness + 2, cv2.LINE_AA)
        cv2.putText(out, label, origin, cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), thickness, cv2.LINE_AA)
    return out


def draw_viewpoints(image_rgb, boxes, angles_deg):
    """All objects of one image: boxes (K, 4), angles (K, 3) degrees -> annotated copy (labels "a/e/i")."""
    out = np.asarray(image_rgb)
    for box, angles in zip(boxes, angles_deg, strict=True):
        label = "a {:.0f} e {:.0f} i {:.0f}".format(*np.asarray(angles, np.float64))
        out = draw_viewpoint(out, box, angles, label)
    return out
