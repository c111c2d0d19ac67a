"""pcjax.detections: COCO-style results files, IoU and the matching of ground-truth objects, on hand-worked cases."""

import json

import numpy as np
import pytest

from pcjax import detections


def test_iou_of_hand_worked_boxes():
    gt = [[0, 0, 10, 10]]
    dets = [[0, 0, 10, 10], [5, 0, 15, 10], [0, 0, 5, 5], [20, 20, 30, 30], [10, 0, 20, 10]]
    # identical; half overlap: 50 / 150; inside: 25 / 100; apart; touching at an edge
    np.testing.assert_allclose(detections.box_iou(gt, dets), [[1.0, 1 / 3, 0.25, 0.0, 0.0]])


def by_image(entries):
    parsed = detections.parse_detections(entries)
    return detections.group_by_image(parsed, [d["image"] for d in parsed])


def test_matching_takes_the_highest_iou_and_breaks_ties_by_score_then_file_order():
    groups = by_image(
        [
            {"file_name": "a.jpg", "bbox": [5, 0, 10, 10], "score": 0.9},  # IoU 1/3 with object 0
            {"file_name": "a.jpg", "bbox": [0, 0, 8, 10], "score": 0.2},  # IoU 0.8 with object 0: best
            {"file_name": "b.jpg", "bbox": [5, 0, 10, 10], "score": 0.5},  # object 1: IoU 1/3 ...
            {"file_name": "b.jpg", "bbox": [-5, 0, 10, 10], "score": 0.7},  # ... 1/3 too, higher score: taken
            {"file_name": "c.jpg", "bbox": [0, 0, 10, 5], "score": 0.4},  # object 2: IoU 0.5 ...
            {"file_name": "c.jpg", "bbox": [0, 5, 10, 10], "score": 0.4},  # ... 0.5, same score: the earlier one
            {"file_name": "e.jpg", "bbox": [0, 0, 10, 10], "score": 1.0},  # an image without objects: ignored
            {"file_name": "f.jpg", "bbox": [50, 50, 60, 60], "score": 1.0},  # object 4 is elsewhere: IoU 0
        ]
    )
    gt = [[0, 0, 10, 10]] * 5
    got = detections.match_objects(gt, ["a.jpg", "b.jpg", "c.jpg", "d.jpg", "f.jpg"], groups)
    np.testing.assert_allclose(got["iou"], [0.8, 1 / 3, 0.5, 0.0, 0.0])
    assert got["entry"].tolist() == [1, 3, 4, -1, -1]
    assert got["matched"].tolist() == [True, True, True, False, False]  # d.jpg has no detection
    np.testing.assert_allclose(got["boxes"][1], [-5, 0, 5, 10])  # x, y, w, h -> left, upper, right, lower
    assert np.isnan(got["boxes"][3]).all() and np.isnan(got["score"][3])
    assert detections.detection_accuracy(got["iou"]) == pytest.approx(1 / 5)  # > 0.5: object 0 only


def test_one_detection_may_serve_several_objects():
    groups = by_image([{"image_id": "a", "bbox": [0, 0, 10, 10], "score": 0.5}])
    got = detections.match_objects([[0, 0, 10, 10], [0, 0, 10, 8]], ["a", "a"], groups)
    assert got["entry"].tolist() == [0, 0]
    np.testing.assert_allclose(got["iou"], [1.0, 0.8])


def test_images_are_found_by_path_name_file_name_or_stem():
    parsed = detections.parse_detections(
        [
            {"file_name": "img/bed/0001.png", "bbox": [0, 0, 1, 1], "score": 1},
            {"image_id": "2008_000001", "bbox": [0, 0, 1, 1], "score": 1},
            {"file_name": "0002.png", "bbox": [0, 0, 1, 1], "score": 1},
            {"image_id": 3, "bbox": [0, 0, 1, 1], "score": 1},
        ]
    )
    images = ["img/bed/0001.png", "img/chair/0001.png", "voc/2008_000001.jpg", "img/bed/0002.png", "x/3.jpg"]
    names = ["0001", "0001", "2008_000001", "0002", "3"]
    assert detections.resolve_images(parsed, images, names) == [
        "img/bed/0001.png",
        "voc/2008_000001.jpg",
        "img/bed/0002.png",
        "x/3.jpg",
    ]
    ambiguous = detections.parse_detections([{"file_name": "0001.png", "bbox": [0, 0, 1, 1], "score": 1}])
    with pytest.raises(ValueError, match=r"entry 0: image '0001.png' fits 2 images.*give its path"):
        detections.resolve_images(ambiguous, images, names, path="det.json")


def test_a_detection_of_an_unknown_image_names_the_file_and_the_entry():
    parsed = detections.parse_detections(
        [{"file_name": "a.jpg", "bbox": [0, 0, 1, 1], "score": 1}, {"image_id": 7, "bbox": [0, 0, 1, 1], "score": 1}]
    )
    with pytest.raises(ValueError, match=r"^det.json: entry 1: image '7' is not among the 1 images$"):
        detections.resolve_images(parsed, ["a.jpg"], path="det.json")


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("[{", r"not valid JSON \(line 1 column 3"),
        ('{"bbox": [0, 0, 1, 1]}', "expected a JSON list of detections, got a dict"),
        ("[3]", "entry 0: expected an object"),
        ('[{"bbox": [0, 0, 1, 1], "score": 1}]', "entry 0: missing key 'image_id' or 'file_name'"),
        (
            '[{"image_id": 1, "bbox": [0, 0, 1, 1], "score": 1}, {"image_id": 1, "score": 1}]',
            "entry 1: missing key 'bbox'",
        ),
        ('[{"image_id": 1, "bbox": [0, 0, 1, 1]}]', "entry 0: missing key 'score'"),
        ('[{"image_id": 1, "bbox": [0, 0, -3, 1], "score": 1}]', "entry 0: bbox .* negative or zero width"),
        ('[{"image_id": 1, "bbox": [0, 0, 3, 0], "score": 1}]', "entry 0: bbox .* negative or zero height"),
        ('[{"image_id": 1, "bbox": [0, 0, 3], "score": 1}]', r"entry 0: bbox must be 4 numbers \[x, y, w, h\]"),
        ('[{"image_id": 1, "bbox": [0, 0, 3, "a"], "score": 1}]', "entry 0: bbox must be 4 numbers"),
        ('[{"image_id": 1, "bbox": [0, 0, 3, 3], "score": "high"}]', "entry 0: score must be a finite number"),
    ],
)
def test_malformed_detection_files_give_one_line_errors_naming_file_and_entry(tmp_path, content, message):
    path = tmp_path / "det.json"
    path.write_text(content)
    with pytest.raises(ValueError, match=message) as error:
        detections.read_detections(path)
    assert str(error.value).startswith(f"{path}: ") and "\n" not in str(error.value)


def test_a_missing_detections_file_is_named(tmp_path):
    with pytest.raises(ValueError, match=r"nope.json: cannot read detections"):
        detections.read_detections(tmp_path / "nope.json")


def test_boxes_are_coco_xywh_converted_to_left_upper_right_lower():
    parsed = detections.parse_detections([{"image_id": "a", "bbox": [2, 3, 4, 5], "score": 0.25}])
    assert parsed == [{"entry": 0, "image": "a", "box": (2.0, 3.0, 6.0, 8.0), "score": 0.25}]
    assert json.loads(json.dumps(parsed[0]["box"])) == [2.0, 3.0, 6.0, 8.0]
