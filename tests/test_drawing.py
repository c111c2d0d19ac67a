"""Viewpoint drawing: the drawn axes point where the renderer's camera model projects the object's axes."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

import pcjax
from pcjax import drawing
from pcjax.data import render
from tests.support.examples import examples

angles = st.tuples(st.floats(0, 359.9), st.floats(-85, 85), st.floats(-180, 180)).map(np.array)


@settings(max_examples=examples(50), deadline=None)
@given(angles=angles)
def test_rotation_matches_pcjax(angles):
    np.testing.assert_allclose(drawing.rotation_matrix(angles), np.asarray(pcjax.euler_to_matrix(angles)), atol=1e-5)


@settings(max_examples=examples(50), deadline=None)
@given(angles=angles)
def test_axes_point_along_the_projected_object_axes(angles):
    box = (10.0, 20.0, 110.0, 140.0)
    centre, ends, depths = drawing.axis_endpoints(box, angles)
    for k in range(3):
        tip = np.zeros((2, 3))
        tip[1, k] = 1e-4  # a short step along object axis k, projected by the renderer's camera
        pixels, depth = render.project(tip, angles, focal=1e6, distance=5.0, principal_point=centre)
        projected = pixels[1] - pixels[0]
        drawn = ends[k] - centre
        if np.linalg.norm(drawn) < 1e-3 * 40:  # axis seen end-on: nothing to compare
            continue
        np.testing.assert_allclose(projected / np.linalg.norm(projected), drawn / np.linalg.norm(drawn), atol=1e-3)
        if abs(depths[k]) > 1e-3:
            assert (depth[1] < depth[0]) == (depths[k] > 0)  # towards the viewer = smaller depth


def test_drawing_changes_pixels_inside_the_box_only():
    image = np.full((120, 160, 3), 128, np.uint8)
    out = drawing.draw_viewpoints(image, [(40, 30, 120, 100)], [(30.0, 10.0, 5.0)])
    changed = np.any(out != image, axis=-1)
    assert changed[30:100, 40:120].sum() > 100
    assert not changed[:, :30].any() and not changed[110:, :].any()
    assert image.max() == 128  # the input is not modified
