"""pcjax.mcap: recordings written with the official writers (mcap, mcap-ros2-support, mcap-protobuf-support with
the Foxglove protobuf schemas) in every supported encoding, processed, and read back with the official readers."""

import base64
import json

import cv2
import numpy as np
import pytest
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation
from mcap.reader import make_reader
from mcap.records import Message
from mcap.writer import Writer
from mcap_protobuf.schema import register_schema
from mcap_ros2.writer import Writer as Ros2Writer
from scipy.spatial.transform import Rotation

from pcjax import inference
from pcjax import mcap as pcjax_mcap
from pcjax.geometry import euler_to_matrix
from pcjax.mcap.__main__ import main as mcap_main
from tests.support.mcap_recordings import (
    ANGLES,
    BOXES_TOPIC,
    IMAGE_TOPIC,
    ROS_COMPRESSED,
    ROS_HEADER,
    foxglove_image,
    image_messages,
    known_image,
    optical_rotation_scipy,
    png,
    read_output,
    ros_header,
    run,
    stamp,
    write_foxglove_protobuf,
)

ROS_IMAGE = "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\n"
ROS_IMAGE += "uint8[] data\n"


def write_foxglove_json(path, frames: int):
    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start()
        schema = writer.register_schema("foxglove.CompressedImage", "jsonschema", b'{"type": "object"}')
        channel = writer.register_channel(IMAGE_TOPIC, "json", schema)
        for k in range(frames):
            t = stamp(k)
            message = {"timestamp": {"sec": t // 10**9, "nsec": t % 10**9}, "frame_id": "camera", "format": "png",
                       "data": base64.b64encode(png(known_image(k))).decode()}  # fmt: skip
            writer.add_message(channel, log_time=t, publish_time=t - 1000, data=json.dumps(message).encode())
        writer.finish()


def raw_ros_image(k: int, encoding: str) -> dict:
    image = known_image(k)
    pixels = {"rgb8": image, "bgr8": image[..., ::-1], "mono8": image[..., :1]}[encoding]
    height, width, channels = pixels.shape
    step = width * channels + 3  # padded rows
    rows = np.zeros((height, step), np.uint8)
    rows[:, : width * channels] = pixels.reshape(height, -1)
    return {"header": ros_header(k), "height": height, "width": width, "encoding": encoding, "is_bigendian": 0,
            "step": step, "data": rows.tobytes()}  # fmt: skip


def write_ros2(path, frames: int, kind: str):
    with open(path, "wb") as f:
        writer = Ros2Writer(f)
        if kind == "compressed":
            schema = writer.register_msgdef("sensor_msgs/msg/CompressedImage", ROS_COMPRESSED + ROS_HEADER)
        else:
            schema = writer.register_msgdef("sensor_msgs/msg/Image", ROS_IMAGE + ROS_HEADER)
        for k in range(frames):
            if kind == "compressed":
                message = {"header": ros_header(k), "format": "png", "data": png(known_image(k))}
            else:
                message = raw_ros_image(k, kind)
            writer.write_message(IMAGE_TOPIC, schema, message, log_time=stamp(k), publish_time=stamp(k) - 1000)
        writer.finish()


def expected_image(k: int, kind: str) -> np.ndarray:
    return known_image(k)[..., :1].repeat(3, -1) if kind == "mono8" else known_image(k)


def assert_angles_of(weights, viewpoints, image, boxes=None):
    """The output objects hold predict_objects' angles, confidences and the quaternion of their rotation in the
    optical frame."""
    _, params, state = weights
    want = inference.predict_objects(params, state, image, boxes, image_size=32)
    objects = viewpoints["objects"]
    assert len(objects) == len(want["boxes"])
    got = np.array([[o[name] for name in ANGLES] for o in objects]).reshape(-1, 3)
    np.testing.assert_allclose(got, want["angles"], atol=1e-3)
    confidence = np.array([[o["confidence"][name] for name in ANGLES] for o in objects]).reshape(-1, 3)
    np.testing.assert_allclose(confidence, want["confidence"], rtol=1e-4)
    for o, box in zip(objects, want["boxes"], strict=True):
        assert [o["box"][k] for k in ("x", "y", "width", "height")] == [
            box[0],
            box[1],
            box[2] - box[0],
            box[3] - box[1],
        ]
        quaternion = [o["orientation"][k] for k in "xyzw"]
        assert quaternion[3] >= 0
        rotation = optical_rotation_scipy([o[name] for name in ANGLES])
        np.testing.assert_allclose(Rotation.from_quat(quaternion).as_matrix(), rotation, atol=1e-5)


@pytest.mark.parametrize("kind", ["foxglove-protobuf", "foxglove-json", "compressed", "rgb8", "bgr8", "mono8"])
def test_each_encoding_gives_the_predictions_of_its_frames(weights, tmp_path, kind):
    source, out, frames = tmp_path / "in.mcap", tmp_path / "out.mcap", 3
    if kind == "foxglove-protobuf":
        write_foxglove_protobuf(source, image_messages(frames))
    elif kind == "foxglove-json":
        write_foxglove_json(source, frames)
    else:
        write_ros2(source, frames, kind)
    with_jpeg = kind in ("foxglove-protobuf", "rgb8")  # the annotated JPEGs are optional (off by default)
    report = run(weights, source, out, metadata={"pcjax.command": {"argv": "test"}}, annotated_images=with_jpeg)
    assert (report.frames, report.objects, report.exit_code) == (frames, frames, pcjax_mcap.EXIT_OK)
    messages, metadata, summary = read_output(out)
    viewpoints = messages[pcjax_mcap.VIEWPOINTS_TOPIC]
    annotations = messages[pcjax_mcap.annotations_topic(IMAGE_TOPIC)]
    assert len(viewpoints) == len(annotations) == frames
    schemas = {"pcjax.ObjectViewpoints", "foxglove.ImageAnnotations", *(["foxglove.CompressedImage"] * with_jpeg)}
    assert {s.name for s in summary.schemas.values()} == schemas
    assert summary.statistics.message_count == (2 + with_jpeg) * frames and summary.chunk_indexes
    assert set(metadata) == {"pcjax.command", "pcjax.run", "pcjax.skipped"}
    assert metadata["pcjax.skipped"] == {"total": "0"} and metadata["pcjax.run"]["frames"] == str(frames)
    assert metadata["pcjax.run"]["exit_code"] == "0" and metadata["pcjax.run"]["interrupted"] == "false"
    for k, ((schema, message, decoded), (_, annotation_message, annotation)) in enumerate(
        zip(viewpoints, annotations, strict=True)
    ):
        t = {"sec": stamp(k) // 10**9, "nsec": stamp(k) % 10**9}
        assert schema == "pcjax.ObjectViewpoints"
        assert message.log_time == annotation_message.log_time == stamp(k)
        assert message.publish_time == annotation_message.publish_time == stamp(k) - 1000
        assert decoded["log_time"] == decoded["timestamp"] == t and decoded["frame_id"] == "camera"
        assert decoded["header"] == {"stamp": t, "frame_id": "camera"}
        assert decoded["topic"] == IMAGE_TOPIC
        assert annotation.timestamp.ToNanoseconds() == stamp(k)
        assert_angles_of(weights, decoded, expected_image(k, kind))
    if with_jpeg:
        for k, (_, image_message, image) in enumerate(messages[pcjax_mcap.annotated_topic(IMAGE_TOPIC)]):
            assert image_message.log_time == stamp(k)
            assert image.format == "jpeg" and image.timestamp.ToNanoseconds() == stamp(k)
            assert cv2.imdecode(np.frombuffer(image.data, np.uint8), cv2.IMREAD_COLOR).shape == (48, 64, 3)
    else:
        assert pcjax_mcap.annotated_topic(IMAGE_TOPIC) not in {c.topic for c in summary.channels.values()}


# Boxes per frame (x, y, width, height), when (ms after the frame) they are logged, and their stamp: "exact" (the
# frame's), None (none: the log time counts) or an offset in ms. Frame 2 has none; frame 4's are 70 ms off.
BOXES = {
    0: ([[2, 3, 28, 37], [20, 10, 40, 35]], 5, "exact"),
    1: ([[10, 8, 30, 30]], 30, None),  # late, matched within the skew
    3: ([[0, 0, 64, 48]], 250, "exact"),  # logged after the next frame, matched exactly
    4: ([[5, 5, 20, 20]], 5, 70),  # beyond --max-skew-ms 50
}
OBJECTS_PER_FRAME = [2, 1, 0, 1, 0]


def boxes_stamp(k: int, when):
    return stamp(k) if when == "exact" else None if when is None else stamp(k) + when * 10**6


def detections_json(k: int) -> bytes:
    boxes, _, when = BOXES[k]
    message = {"frame_id": "camera", "detections": [{"bbox": b, "score": 0.5 + 0.1 * j, "label": f"thing{j}"}
                                                    for j, b in enumerate(boxes)]}  # fmt: skip
    if (t := boxes_stamp(k, when)) is not None:
        message["timestamp"] = {"sec": t // 10**9, "nsec": t % 10**9}
    return json.dumps(message).encode()


def rectangle_points(x, y, w, h, polygon: bool):
    """A box as foxglove points: a 4-point LINE_LOOP, or a 5-point polygon (a point in the middle of the top)."""
    corners = [(x, y), (x + w, y), (x + w, y + h), (x, y + h)]
    return corners + [(x + w / 2, y)] if polygon else corners


def annotations(k: int) -> ImageAnnotations:
    boxes, _, when = BOXES[k]
    message = ImageAnnotations()
    for j, (x, y, w, h) in enumerate(boxes):
        points = PointsAnnotation(type=PointsAnnotation.LINE_LOOP, thickness=1)
        for px, py in rectangle_points(x, y, w, h, polygon=j == 1):
            points.points.add(x=px, y=py)
        if (t := boxes_stamp(k, when)) is not None:
            points.timestamp.FromNanoseconds(t)
        message.points.append(points)
    return message


def annotations_json(k: int) -> bytes:
    boxes, _, when = BOXES[k]
    t = boxes_stamp(k, when)
    time = {} if t is None else {"timestamp": {"sec": t // 10**9, "nsec": t % 10**9}}
    points = [{**time, "type": 2, "points": [{"x": px, "y": py} for px, py in rectangle_points(*b, polygon=j == 1)]}
              for j, b in enumerate(boxes)]  # fmt: skip
    return json.dumps({"circles": [], "points": points, "texts": []}).encode()


def boxes_messages(kind: str) -> list:
    """(log time, "boxes", data) of BOXES in the encoding of `kind`."""
    encode = {"detections": detections_json, "annotations-json": annotations_json,
              "annotations-protobuf": lambda k: annotations(k).SerializeToString()}[kind]  # fmt: skip
    return [(stamp(k) + logged_after_ms * 10**6, "boxes", encode(k)) for k, (_, logged_after_ms, _) in BOXES.items()]


@pytest.mark.parametrize("kind", ["detections", "annotations-protobuf", "annotations-json"])
def test_boxes_are_matched_to_frames_by_timestamp(weights, tmp_path, kind):
    source, out = tmp_path / "in.mcap", tmp_path / "out.mcap"
    write_foxglove_protobuf(source, image_messages(5) + boxes_messages(kind), boxes_kind=kind)
    report = run(weights, source, out, boxes_topic=BOXES_TOPIC, max_skew_ms=50)
    assert report.exit_code == pcjax_mcap.EXIT_OK and report.unmatched_detections == 1
    messages, metadata, _ = read_output(out)
    viewpoints = [decoded for _, _, decoded in messages[pcjax_mcap.VIEWPOINTS_TOPIC]]
    assert [len(v["objects"]) for v in viewpoints] == OBJECTS_PER_FRAME
    for k, found in enumerate(viewpoints):
        boxes = [_xywh_box(*b) for b in BOXES[k][0]] if OBJECTS_PER_FRAME[k] else np.zeros((0, 4))
        assert_angles_of(weights, found, known_image(k), boxes)
        if kind == "detections":
            assert [(o["score"], o["label"]) for o in found["objects"]] == [
                (0.5 + 0.1 * j, f"thing{j}") for j in range(len(boxes))
            ]
        else:
            assert all("score" not in o and "label" not in o for o in found["objects"])
    assert metadata["pcjax.run"]["unmatched_detections"] == "1"


def _xywh_box(x, y, w, h):
    return [x, y, x + w, y + h]


def chunked_recording(path, frames: int):
    """A foxglove.CompressedImage recording of `frames` frames in 5 or more chunks -> its chunk indexes, file order."""
    write_foxglove_protobuf(path, image_messages(frames), chunk_size=8000)
    with open(path, "rb") as f:
        chunks = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    assert len(chunks) >= 5
    return chunks


def zero_bytes_inside(data: bytearray, chunk, count: int = 64) -> None:
    middle = chunk.chunk_start_offset + chunk.chunk_length // 2
    data[middle : middle + count] = bytes(count)


@pytest.mark.parametrize(
    ("damage", "message"),
    [("cut", "the recording ends inside a record at byte"), ("corrupt", "the recording is corrupt at byte")],
)
def test_a_recording_without_summary_cut_or_corrupt_keeps_the_frames_before_it(
    weights, tmp_path, capsys, damage, message
):
    whole, source, out = tmp_path / "whole.mcap", tmp_path / "damaged.mcap", tmp_path / "out.mcap"
    chunks = chunked_recording(whole, 24)
    bad = chunks[len(chunks) // 2]
    data = bytearray(whole.read_bytes())
    if damage == "cut":
        data = data[: bad.chunk_start_offset + bad.chunk_length // 2]
    else:  # a corrupt chunk, and no summary (cut after the last chunk): nothing after the bad chunk can be trusted
        zero_bytes_inside(data, bad)
        data = data[: chunks[-1].chunk_start_offset + chunks[-1].chunk_length]
    source.write_bytes(data)
    status = mcap_main(["--weights", weights[0], "--mcap", str(source), "--image-topic", IMAGE_TOPIC,
                        "--out", str(out), "--batch-size", "4"])  # fmt: skip
    assert status == pcjax_mcap.EXIT_CUT
    stderr = capsys.readouterr().err
    assert f"input cut: {message}" in stderr
    assert f"the last message read was {IMAGE_TOPIC} message" in stderr and "foxglove.CompressedImage" in stderr
    messages, metadata, summary = read_output(out)  # a finished, indexed file
    before = [t for t in (stamp(k) for k in range(24)) if t < bad.message_start_time]
    assert [m.log_time for _, m, _ in messages[pcjax_mcap.VIEWPOINTS_TOPIC]] == before
    assert summary.statistics.message_count == 2 * len(before)
    assert metadata["pcjax.run"]["cut"].startswith(message)
    assert metadata["pcjax.run"]["exit_code"] == str(pcjax_mcap.EXIT_CUT)
    assert json.loads(metadata["pcjax.weights"]["image_size"]) == 32 and metadata["pcjax.weights"]["arch"] == "resnet18"
    assert "--image-topic /camera/image" in metadata["pcjax.command"]["argv"]


def test_a_corrupt_chunk_of_an_indexed_recording_is_skipped_and_the_rest_kept(weights, tmp_path, capsys):
    whole, source, out = tmp_path / "whole.mcap", tmp_path / "damaged.mcap", tmp_path / "out.mcap"
    chunks = chunked_recording(whole, 40)
    bad = chunks[2]  # the third of five or more; the summary and the other chunks are intact
    data = bytearray(whole.read_bytes())
    zero_bytes_inside(data, bad)
    source.write_bytes(data)
    status = mcap_main(["--weights", weights[0], "--mcap", str(source), "--image-topic", IMAGE_TOPIC,
                        "--out", str(out), "--batch-size", "4"])  # fmt: skip
    assert status == pcjax_mcap.EXIT_SKIPPED
    lost = [stamp(k) for k in range(40) if bad.message_start_time <= stamp(k) <= bad.message_end_time]
    kept = [stamp(k) for k in range(40) if stamp(k) not in lost]
    assert lost and kept[-1] == stamp(39)  # frames after the bad chunk are there
    stderr = capsys.readouterr().err
    assert f"skipped: chunk 3 of {len(chunks)} (bytes {bad.chunk_start_offset} to " in stderr
    assert f"{len(lost)} messages of the requested topics) is corrupt" in stderr
    assert f"the skipped chunks held {len(lost)} messages of the requested topics" in stderr
    assert "Traceback" not in stderr
    messages, metadata, _ = read_output(out)
    assert [m.log_time for _, m, _ in messages[pcjax_mcap.VIEWPOINTS_TOPIC]] == kept
    assert metadata["pcjax.run"]["chunks_skipped"] == "1" and metadata["pcjax.run"]["cut"] == ""
    assert metadata["pcjax.run"]["exit_code"] == str(pcjax_mcap.EXIT_SKIPPED)
    assert metadata["pcjax.skipped"]["corrupt chunk"] == "1"
    assert metadata["pcjax.skipped"]["corrupt chunk (first)"].startswith("chunk 3 of")


def test_bad_messages_are_skipped_named_and_counted(weights, tmp_path, capsys):
    source, out = tmp_path / "in.mcap", tmp_path / "out.mcap"
    with open(source, "wb") as f:
        writer = Writer(f)
        writer.start()
        good = writer.register_channel(IMAGE_TOPIC, "protobuf", register_schema(writer, CompressedImage))
        other = writer.register_channel("/other", "json", writer.register_schema("acme.Picture", "jsonschema", b"{}"))
        for k in range(3):
            image = foxglove_image(k)
            if k == 1:
                image.data = b"not an image"
            writer.add_message(good, log_time=stamp(k), publish_time=stamp(k), data=image.SerializeToString())
            writer.add_message(other, log_time=stamp(k) + 1, publish_time=stamp(k), data=b"{}")
        writer.finish()
    status = mcap_main(["--weights", weights[0], "--mcap", str(source), "--image-topic", IMAGE_TOPIC,
                           "--image-topic", "/other", "--out", str(out)])  # fmt: skip
    assert status == pcjax_mcap.EXIT_SKIPPED
    stderr = capsys.readouterr().err
    assert (f"skipped: {IMAGE_TOPIC} message 1 (schema 'foxglove.CompressedImage', log time 1700000000.100000000 s): "
            "undecodable image: cannot decode 12 bytes of png image data") in stderr  # fmt: skip
    assert (
        "skipped: /other message 0 (schema 'acme.Picture', log time 1700000000.000000001 s): unknown schema" in stderr
    )
    messages, metadata, _ = read_output(out)
    assert [m.log_time for _, m, _ in messages[pcjax_mcap.VIEWPOINTS_TOPIC]] == [stamp(0), stamp(2)]
    skipped = metadata["pcjax.skipped"]
    assert skipped["total"] == "4"
    assert skipped[f"{IMAGE_TOPIC}: undecodable image"] == "1"
    assert skipped["/other: unknown schema or encoding"] == "3"
    assert "/other message 0" in skipped["/other: unknown schema or encoding (first)"]


def test_missing_topics_and_non_mcap_input_fail_before_writing(weights, tmp_path, capsys):
    source, out = tmp_path / "in.mcap", tmp_path / "out.mcap"
    write_foxglove_protobuf(source, image_messages(1))
    args = ["--weights", weights[0], "--out", str(out)]
    assert mcap_main([*args, "--mcap", str(source), "--image-topic", "/nope"]) == pcjax_mcap.EXIT_FAILED
    assert "no topic /nope in the recording; its topics: /camera/image (1)" in capsys.readouterr().err
    text = tmp_path / "notes.mcap"
    text.write_text("hello, not a recording")
    assert mcap_main([*args, "--mcap", str(text), "--image-topic", IMAGE_TOPIC]) == pcjax_mcap.EXIT_FAILED
    assert "not an MCAP file" in capsys.readouterr().err
    assert not out.exists() and not list(tmp_path.glob(".tmp-*"))


def test_quaternions_are_those_of_scipy():
    rng = np.random.default_rng(5)
    angles = np.concatenate([rng.uniform([0, -90, -180], [360, 90, 180], (200, 3)),
                             [[0, 90, 0], [180, 0, 0], [0, 0, 180], [90, 0, 180], [0, -90, 0]]])  # fmt: skip
    rotations = np.asarray(euler_to_matrix(angles), np.float64)
    got = pcjax_mcap.matrix_to_quaternion(rotations)
    want = Rotation.from_matrix(rotations).as_quat()  # (x, y, z, w)
    want *= np.where(want[:, 3:] < 0, -1, 1)
    assert np.all(got[:, 3] >= 0)
    np.testing.assert_allclose(np.abs(np.sum(got * want, -1)), 1.0, atol=1e-6)  # same rotation (q or -q at w = 0)
    np.testing.assert_allclose(Rotation.from_quat(got).as_matrix(), rotations, atol=1e-6)


def test_merge_orders_neighbouring_chunks_by_log_time():
    def batch(*times):
        return [(None, None, Message(channel_id=1, sequence=0, log_time=t, publish_time=t, data=b"")) for t in times]

    merged = pcjax_mcap.merge_in_log_time([batch(1, 5, 3), batch(4, 9), batch(8, 10)])
    assert [m.log_time for _, _, m in merged] == [1, 3, 4, 5, 8, 9, 10]

    def cut():
        yield batch(2, 1)
        raise pcjax_mcap.RecordingCut("cut")

    merged = pcjax_mcap.merge_in_log_time(cut())
    assert [next(merged)[2].log_time, next(merged)[2].log_time] == [1, 2]
    with pytest.raises(pcjax_mcap.RecordingCut):
        next(merged)


def test_boxes_go_to_their_nearest_frame():
    def frame(k, t_ms):
        position = pcjax_mcap.Position(IMAGE_TOPIC, "", k, t_ms * 10**6)
        return pcjax_mcap.FrameMessage(position, t_ms * 10**6, t_ms * 10**6, "camera", None)

    def boxes(t_ms, frame_id=""):
        position = pcjax_mcap.Position(BOXES_TOPIC, "", 0, t_ms * 10**6)
        return pcjax_mcap.Detections(position, t_ms * 10**6, frame_id, np.zeros((1, 4)))

    matcher = pcjax_mcap.BoxMatcher(max_skew_ns=50 * 10**6, delay_ns=100 * 10**6)
    for item in (frame(0, 0), boxes(35), frame(1, 30), frame(2, 60), boxes(61, "other camera")):
        (matcher.add_frame if isinstance(item, pcjax_mcap.FrameMessage) else matcher.add_detections)(item)
    matched = {f.position.index: d.stamp // 10**6 for f, d in matcher.ready(1000 * 10**6) if len(d.boxes)}
    assert matched == {1: 35}  # 35 ms is within 50 ms of frame 0 too, but nearer to frame 1
    assert matcher.unmatched == 1


# The resident memory of one annotating process moves in steps of 16-68 MiB, down as often as up and whatever the
# recording's length: anonymous mappings the runtime maps and unmaps (/proc/self/smaps between samples; the 150-frame
# run steps too), and the same run starts at 345-610 MiB in different processes. So neither one sample against
# another nor one process's peak against another's measures growth. What does: the lower of the last two samples
# against the higher of the first two (after 300 and 1200 frames), below 32 MiB (the largest seen without a leak:
# 16 MiB). Keeping every decoded 320x240 frame would add 207 MB between them.
@pytest.mark.slow
def test_memory_stays_flat_as_the_recording_grows(tmp_path):
    from benchmarks.bench_mcap import measure

    long = measure(1200, tmp_path, width=320, height=240)
    assert long["frames"] == 1200
    rss = [mib for _, mib in long["samples"]]
    assert min(rss[-2:]) - max(rss[:2]) < 32, long["samples"]
