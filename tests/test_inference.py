"""pcjax.inference: image + boxes -> angles and confidences, against model.predict and a numpy softmax."""

import jax
import numpy as np
import pytest

from pcjax import inference, model
from pcjax.data import preprocess_crop


@pytest.fixture(scope="module")
def weights():
    params, state = model.init(jax.random.key(7), "resnet18")
    # random batch-norm statistics so that eval mode is not the identity
    rng = np.random.default_rng(0)
    state = jax.tree.map(lambda x: np.abs(rng.normal(1.0, 0.3, np.shape(x))).astype(np.asarray(x).dtype), state)
    return params, state


def test_objects_get_the_angles_of_model_predict_and_the_softmax_of_their_bins(weights):
    params, state = weights
    rng = np.random.default_rng(1)
    image = rng.integers(0, 256, (90, 120, 3), dtype=np.uint8)
    boxes = np.array([[3, 5, 60, 70], [40, 10, 119, 89], [-10, -5, 30, 40]], np.float64)  # the last one sticks out
    got = inference.predict_objects(params, state, image, boxes, image_size=32)
    crops = np.stack([preprocess_crop(image, box, size=32) for box in boxes])
    want = np.asarray(model.predict(params, state, crops))
    np.testing.assert_allclose(got["angles"], want, atol=1e-3)  # same crops, different batch padding
    outputs, _ = model.apply(params, state, crops, train=False)
    for k, name in enumerate(("azi", "ele", "inp")):
        scores = np.asarray(outputs[f"cls_{name}"], np.float64)
        softmax = np.exp(scores - scores.max(-1, keepdims=True))
        softmax /= softmax.sum(-1, keepdims=True)
        np.testing.assert_allclose(got["confidence"][:, k], softmax.max(-1), rtol=1e-4)
    assert np.all((got["confidence"] > 0) & (got["confidence"] <= 1))


def test_no_boxes_means_the_whole_image(weights):
    params, state = weights
    image = np.random.default_rng(2).integers(0, 256, (40, 64, 3), dtype=np.uint8)
    got = inference.predict_objects(params, state, image, image_size=32)
    np.testing.assert_array_equal(got["boxes"], [[0, 0, 64, 40]])
    whole = inference.predict_objects(params, state, image, [[0, 0, 64, 40]], image_size=32)
    np.testing.assert_array_equal(got["angles"], whole["angles"])


@pytest.mark.parametrize(
    ("box", "message"),
    [([5, 5, 5, 20], "empty"), ([np.nan, 0, 10, 10], "not finite"), ([70, 0, 90, 10], "outside the 64x40 image")],
)
def test_bad_boxes_are_named(weights, box, message):
    params, state = weights
    image = np.zeros((40, 64, 3), np.uint8)
    with pytest.raises(ValueError, match=rf"boxes\[1\]: .*{message}"):
        inference.predict_objects(params, state, image, [[0, 0, 10, 10], box], image_size=32)


def test_batches_are_padded_to_few_shapes():
    assert [inference.padded_batch(n, 32) for n in (1, 2, 3, 5, 17, 32, 40)] == [1, 2, 4, 8, 32, 32, 32]
