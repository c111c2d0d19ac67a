"""Test-time flip aggregation (the reference's --AggFlip) on hand-computed cases and on a real image."""

import jax
import numpy as np

from pcjax import inference, model
from pcjax.data import preprocess_crop


def test_the_more_confident_azimuth_wins_and_the_mirror_is_unflipped():
    angles = [[30.0, 10.0, 20.0], [100.0, -5.0, -40.0], [50.0, 0.0, 0.0], [10.0, 1.0, 2.0]]
    confidence = [[0.6, 0.1, 0.1], [0.3, 0.9, 0.9], [0.5, 0.5, 0.5], [0.2, 0.2, 0.2]]
    mirror = [[200.0, 12.0, 15.0], [250.0, 0.0, 170.0], [70.0, 3.0, 4.0], [0.0, -20.0, -180.0]]
    mirror_confidence = [[0.4, 0.8, 0.8], [0.8, 0.2, 0.1], [0.5, 0.9, 0.9], [0.7, 0.3, 0.4]]
    got, got_confidence, mirrored = inference.aggregate_flip(angles, confidence, mirror, mirror_confidence)
    # object 0: the original (0.6 > 0.4), although the mirror's elevation and in-plane are more confident;
    # object 1: the mirror (0.8 > 0.3), un-flipped to (360 - 250, 0, -170); object 2: a tie keeps the original;
    # object 3: the mirror at azimuth 0 stays 0, in-plane -180 becomes 180
    np.testing.assert_allclose(got, [[30, 10, 20], [110, 0, -170], [50, 0, 0], [0, -20, 180]])
    np.testing.assert_allclose(got_confidence, [[0.6, 0.1, 0.1], [0.8, 0.2, 0.1], [0.5, 0.5, 0.5], [0.7, 0.3, 0.4]])
    assert mirrored.tolist() == [False, True, False, True]


def test_predict_objects_aggregates_the_crop_and_its_mirror():
    params, state = model.init(jax.random.key(5), "resnet18")
    rng = np.random.default_rng(3)
    image = rng.integers(0, 256, (60, 80, 3), dtype=np.uint8)
    boxes = np.array([[0, 0, 50, 40], [20, 10, 80, 60], [5, 5, 35, 55]], np.float64)
    got = inference.predict_objects(params, state, image, boxes, image_size=32, flip_aggregation=True)
    plain = inference.predict_objects(params, state, image, boxes, image_size=32)
    assert not plain["mirrored"].any()
    mirrored_boxes = [[80 - right, upper, 80 - left, lower] for left, upper, right, lower in boxes]
    mirrors = np.stack([preprocess_crop(image[:, ::-1], box, size=32) for box in mirrored_boxes])
    mirror_angles, mirror_confidence = inference.predict_crops(params, state, mirrors, batch_size=4)
    want = inference.aggregate_flip(plain["angles"], plain["confidence"], mirror_angles, mirror_confidence)
    np.testing.assert_allclose(got["angles"], want[0], atol=1e-3)
    np.testing.assert_allclose(got["confidence"], want[1], rtol=1e-4)
    np.testing.assert_array_equal(got["mirrored"], want[2])
