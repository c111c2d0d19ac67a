"""pcjax.mcap's Foxglove output: ImageAnnotations over the source topic and FrameTransforms from a calibration, read
back with the official readers and the official Foxglove protobuf classes; poses checked against rotations built
with scipy alone (docs/conventions.md, "Poses in a camera's optical frame")."""

import json

import numpy as np
import pytest
from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation
from mcap_ros2.writer import Writer as Ros2Writer
from scipy.spatial.transform import Rotation

from pcjax import mcap as pcjax_mcap
from pcjax.drawing import AXIS_COLOURS
from tests.support.mcap_recordings import (
    ANGLES,
    BOXES_TOPIC,
    CALIBRATION_TOPIC,
    FOXGLOVE_BOXES,
    IMAGE_TOPIC,
    ROS_COMPRESSED,
    ROS_HEADER,
    K,
    boxes_channel,
    detections,
    known_image,
    optical_rotation_scipy,
    png,
    read_output,
    ros_header,
    run,
    stamp,
    write_foxglove,
)

DEPTH_M = 2.5

ROS_CAMERA_INFO = (
    """std_msgs/Header header
uint32 height
uint32 width
string distortion_model
float64[] d
float64[9] k
float64[9] r
float64[12] p
uint32 binning_x
uint32 binning_y
sensor_msgs/RegionOfInterest roi
================================================================================
MSG: sensor_msgs/RegionOfInterest
uint32 x_offset
uint32 y_offset
uint32 height
uint32 width
bool do_rectify
"""
    + ROS_HEADER
)


def write_ros2(path, calibration_at):
    """The same frames and detections as ROS 2 CompressedImage, with a sensor_msgs/msg/CameraInfo."""
    with open(path, "wb") as f:
        writer = Ros2Writer(f)
        image_schema = writer.register_msgdef("sensor_msgs/msg/CompressedImage", ROS_COMPRESSED + ROS_HEADER)
        info_schema = writer.register_msgdef("sensor_msgs/msg/CameraInfo", ROS_CAMERA_INFO)
        boxes = boxes_channel(writer._writer, "detections")  # a JSON topic beside the CDR ones
        items = [(stamp(k), "image", k) for k in range(3)] + [(stamp(k) + 5_000_000, "boxes", k) for k in range(3)]
        items.append((calibration_at, "info", None))
        for t, what, k in sorted(items, key=lambda m: m[0]):
            if what == "image":
                message = {"header": ros_header(k), "format": "png", "data": png(known_image(k))}
                writer.write_message(IMAGE_TOPIC, image_schema, message, log_time=t, publish_time=t)
            elif what == "boxes":
                writer._writer.add_message(boxes, log_time=t, publish_time=t, data=detections(k))
            else:
                header = {"stamp": {"sec": t // 10**9, "nanosec": t % 10**9}, "frame_id": "camera"}
                info = {"header": header, "height": 48, "width": 64, "distortion_model": "plumb_bob", "d": [0.0] * 5,
                        "k": np.ravel(K).tolist(), "r": np.eye(3).ravel().tolist(), "p": [0.0] * 12,
                        "binning_x": 0, "binning_y": 0, "roi": {"x_offset": 0, "y_offset": 0, "height": 0,
                                                                 "width": 0, "do_rectify": False}}  # fmt: skip
                writer.write_message(CALIBRATION_TOPIC, info_schema, info, log_time=t, publish_time=t)
        writer.finish()


def colour_axis(colour) -> int:
    """Index of the object axis drawn in this foxglove.Color."""
    rgb = np.array([colour.r, colour.g, colour.b]) * 255
    return int(np.argmin([np.abs(rgb - np.array(c)).sum() for c in AXIS_COLOURS]))


def test_image_annotations_overlay_the_source_frames(weights, tmp_path):
    source, out = tmp_path / "in.mcap", tmp_path / "out.mcap"
    write_foxglove(source)
    report = run(weights, source, out, boxes_topic=BOXES_TOPIC)
    assert report.exit_code == pcjax_mcap.EXIT_OK and report.frames == 3
    messages, _, summary = read_output(out)
    topics = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    assert topics == {
        pcjax_mcap.VIEWPOINTS_TOPIC: "pcjax.ObjectViewpoints",
        "/pcjax/annotations/camera/image": "foxglove.ImageAnnotations",
    }
    annotations = messages["/pcjax/annotations/camera/image"]
    viewpoints = messages[pcjax_mcap.VIEWPOINTS_TOPIC]
    for k, ((_, message, found), (_, _, decoded)) in enumerate(zip(annotations, viewpoints, strict=True)):
        assert message.log_time == stamp(k) and found.timestamp.ToNanoseconds() == stamp(k)
        assert (
            len(found.points) == 2 * len(FOXGLOVE_BOXES[k])
            and len(found.texts) == len(FOXGLOVE_BOXES[k])
            and not found.circles
        )
        for j, ((x, y, w, h), item) in enumerate(zip(FOXGLOVE_BOXES[k], decoded["objects"], strict=True)):
            outline, axes, text = found.points[2 * j], found.points[2 * j + 1], found.texts[j]
            assert all(a.timestamp.ToNanoseconds() == stamp(k) for a in (outline, axes, text))
            assert outline.type == PointsAnnotation.LINE_LOOP
            assert [(p.x, p.y) for p in outline.points] == [(x, y), (x + w, y), (x + w, y + h), (x, y + h)]
            assert axes.type == PointsAnnotation.LINE_LIST and len(axes.points) == 6 and len(axes.outline_colors) == 3
            optical = optical_rotation_scipy([item[name] for name in ANGLES])
            centre, length = np.array([x + w / 2, y + h / 2]), 0.4 * min(w, h)
            drawn = [colour_axis(c) for c in axes.outline_colors]
            assert sorted(drawn) == [0, 1, 2]  # one segment, in its own colour, per axis
            for segment, axis in enumerate(drawn):
                start, end = axes.points[2 * segment], axes.points[2 * segment + 1]
                np.testing.assert_allclose([start.x, start.y], centre, atol=1e-9)
                # an optical-frame axis (x right, y down) seen on the image: its first two coordinates, in pixels
                np.testing.assert_allclose([end.x, end.y], centre + length * optical[:2, axis], atol=1e-6)
            assert list(optical[2, drawn]) == sorted(optical[2, drawn], reverse=True)  # farthest first
            assert text.text.startswith(f"thing{j} {0.5 + 0.25 * j:.2f} a {item['azimuth']:.0f}° ")
            assert (text.position.x, text.position.y) == (x, max(y - 2, text.font_size))


@pytest.mark.parametrize("kind", ["foxglove", "ros2"])
def test_frame_transforms_put_each_object_on_its_box_ray(weights, tmp_path, kind):
    source, out = tmp_path / "in.mcap", tmp_path / "out.mcap"
    # logged after frame 0, with frame 1's stamp: frame 0 has no calibration, 1 matches it exactly, 2 follows it
    (write_foxglove if kind == "foxglove" else write_ros2)(source, calibration_at=stamp(1))
    report = run(weights, source, out, boxes_topic=BOXES_TOPIC, calibration_topic=CALIBRATION_TOPIC, depth_m=DEPTH_M)
    assert report.exit_code == pcjax_mcap.EXIT_OK and report.frames_without_calibration == 1
    messages, metadata, _ = read_output(out)
    assert metadata["pcjax.run"]["frames_without_calibration"] == "1" and metadata["pcjax.run"]["depth_m"] == "2.5"
    transforms = messages[pcjax_mcap.TRANSFORMS_TOPIC]
    assert [m.log_time for _, m, _ in transforms] == [stamp(1), stamp(2)]
    viewpoints = {m.log_time: decoded for _, m, decoded in messages[pcjax_mcap.VIEWPOINTS_TOPIC]}
    for schema, message, found in transforms:
        assert schema == "foxglove.FrameTransforms"
        k = (message.log_time - stamp(0)) // (stamp(1) - stamp(0))
        objects = viewpoints[message.log_time]["objects"]
        assert len(found.transforms) == len(FOXGLOVE_BOXES[k]) == len(objects)
        for j, (transform, item, (x, y, w, h)) in enumerate(
            zip(found.transforms, objects, FOXGLOVE_BOXES[k], strict=True)
        ):
            assert transform.timestamp.ToNanoseconds() == stamp(k)
            assert (transform.parent_frame_id, transform.child_frame_id) == ("camera", f"camera/pcjax_object_{j}")
            t = np.array([transform.translation.x, transform.translation.y, transform.translation.z])
            assert t[2] == pytest.approx(DEPTH_M)
            pixel = np.array(K) @ (t / t[2])  # projects back onto the box centre (pixel centres on integers)
            np.testing.assert_allclose(pixel[:2], [x + w / 2 - 0.5, y + h / 2 - 0.5], atol=1e-9)
            q = [transform.rotation.x, transform.rotation.y, transform.rotation.z, transform.rotation.w]
            assert q == pytest.approx([item["orientation"][c] for c in "xyzw"])
            optical = optical_rotation_scipy([item[name] for name in ANGLES])
            np.testing.assert_allclose(Rotation.from_quat(q).as_matrix(), optical, atol=1e-6)


def test_optical_rotation_is_a_half_turn_about_x_of_the_viewer_rotation():
    rng = np.random.default_rng(11)
    for angles in [*rng.uniform([0, -90, -180], [360, 90, 180], (50, 3)), [0, 0, 0], [90, 45, 180]]:
        np.testing.assert_allclose(pcjax_mcap.optical_rotation(angles), optical_rotation_scipy(angles), atol=1e-12)
    # at a = e = i = 0 the camera looks at the object's -y side with its up axis z pointing up on the image: in the
    # optical frame (y down, z forward) z maps to -y and -y (towards the camera) to -z
    np.testing.assert_allclose(pcjax_mcap.optical_rotation([0, 0, 0]), [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-12)


def test_calibration_messages_are_parsed_and_checked():
    from mcap.records import Channel, Message, Schema

    parse = pcjax_mcap.MessageParser([IMAGE_TOPIC], CALIBRATION_TOPIC)
    schema = Schema(id=1, name="foxglove.CameraCalibration", encoding="jsonschema", data=b"{}")
    channel = Channel(id=1, topic=CALIBRATION_TOPIC, message_encoding="json", schema_id=1, metadata={})

    def message(body):
        return Message(
            channel_id=1, sequence=0, log_time=stamp(0), publish_time=stamp(0), data=json.dumps(body).encode()
        )

    good = {"timestamp": {"sec": 5, "nsec": 7}, "frame_id": "camera", "width": 64, "height": 48,
            "K": np.ravel(K).tolist()}  # fmt: skip
    found = parse(schema, channel, message(good))
    assert (found.stamp, found.frame_id, found.width, found.height) == (5 * 10**9 + 7, "camera", 64, 48)
    np.testing.assert_array_equal(found.k, K)
    for bad, reason in [({"K": [0.0] * 9}, "not a pinhole camera matrix"), ({"K": [1.0] * 8}, "K must be 9"),
                        ({"width": 0}, "for a 0x48 image")]:  # fmt: skip
        with pytest.raises(pcjax_mcap.MessageError, match="undecodable calibration") as raised:
            parse(schema, channel, message({**good, **bad}))
        assert reason in str(raised.value)
