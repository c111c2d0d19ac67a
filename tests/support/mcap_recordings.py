"""Recordings for the tests of pcjax.mcap (tests/test_mcap*.py), written with the official writers (mcap,
mcap-ros2-support, mcap-protobuf-support with the Foxglove protobuf schemas), and its output read back with the
official readers."""

import json

import cv2
import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from mcap.reader import make_reader
from mcap.writer import Writer
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory
from mcap_protobuf.schema import register_schema
from scipy.spatial.transform import Rotation

from pcjax import mcap as pcjax_mcap

T0 = 1_700_000_000 * 10**9  # ns
FRAME_NS = 100_000_000  # 10 frames/s
IMAGE_TOPIC = "/camera/image"
BOXES_TOPIC = "/detections"
ANGLES = ("azimuth", "elevation", "inplane_rotation")
ROS_HEADER = """
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
"""
ROS_COMPRESSED = "std_msgs/Header header\nstring format\nuint8[] data\n"
CALIBRATION_TOPIC = "/camera/calibration"
K = [[80.0, 0.0, 31.5], [0.0, 75.0, 23.5], [0.0, 0.0, 1.0]]  # for the 64x48 frames of known_image
FOXGLOVE_BOXES = [[[2, 3, 28, 37], [20, 10, 40, 35]], [[10, 8, 30, 30]], [[0, 0, 64, 48]]]  # x, y, w, h per frame


def known_image(k: int, height: int = 48, width: int = 64) -> np.ndarray:
    """(H, W, 3) uint8 RGB, different for every k: a colour gradient and a bright rectangle."""
    y, x = np.mgrid[:height, :width]
    image = np.stack([(x * 4 + 20 * k) % 256, (y * 5) % 256, (x + y + 40 * k) % 256], -1).astype(np.uint8)
    image[5 + k % 7 : 25 + k % 7, 10 : 30 + 2 * k % 20] = (250, 250, 40)
    return image


def png(image_rgb) -> bytes:
    ok, data = cv2.imencode(".png", cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR))
    assert ok
    return data.tobytes()


def stamp(k: int) -> int:
    return T0 + k * FRAME_NS


def foxglove_image(k: int, image=None) -> CompressedImage:
    message = CompressedImage(frame_id="camera", data=png(known_image(k) if image is None else image), format="png")
    message.timestamp.FromNanoseconds(stamp(k))
    return message


def image_messages(frames: int) -> list:
    """(log time, "image", foxglove.CompressedImage protobuf bytes) of PNG frames at 10 frames/s."""
    return [(stamp(k), "image", foxglove_image(k).SerializeToString()) for k in range(frames)]


def boxes_channel(writer, kind: str):
    """Channel id of BOXES_TOPIC: JSON detections, or foxglove.ImageAnnotations in protobuf or JSON."""
    if kind == "detections":
        schema = writer.register_schema(
            "pcjax.Detections", "jsonschema", json.dumps(pcjax_mcap.DETECTIONS_SCHEMA).encode()
        )
        return writer.register_channel(BOXES_TOPIC, "json", schema)
    if kind == "annotations-json":
        schema = writer.register_schema("foxglove.ImageAnnotations", "jsonschema", b'{"type": "object"}')
        return writer.register_channel(BOXES_TOPIC, "json", schema)
    return writer.register_channel(BOXES_TOPIC, "protobuf", register_schema(writer, ImageAnnotations))


def write_foxglove_protobuf(path, messages, boxes_kind=None, **writer_options):
    """messages: (log time, "image" or "boxes", data), written in log-time order; images on IMAGE_TOPIC as
    foxglove.CompressedImage (protobuf, publish time 1 µs before the log time), boxes as boxes_kind."""
    with open(path, "wb") as f:
        writer = Writer(f, **writer_options)
        writer.start()
        channels = {"image": writer.register_channel(IMAGE_TOPIC, "protobuf", register_schema(writer, CompressedImage))}
        if boxes_kind is not None:
            channels["boxes"] = boxes_channel(writer, boxes_kind)
        for t, what, data in sorted(messages, key=lambda m: m[0]):
            writer.add_message(channels[what], log_time=t, publish_time=t - 1000, data=data)
        writer.finish()


def ros_header(k: int) -> dict:
    t = stamp(k)
    return {"stamp": {"sec": t // 10**9, "nanosec": t % 10**9}, "frame_id": "camera"}


OFFICIAL_PROTOBUF = {m.DESCRIPTOR.full_name: m for m in (CompressedImage, ImageAnnotations, FrameTransforms)}


def read_output(path):
    """(messages {topic: [(schema name, message, decoded)]}, metadata {name: dict}, summary) via the official
    readers."""
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[ProtobufDecoderFactory()])
        summary = reader.get_summary()
        messages = {}
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            if channel.message_encoding == "json":
                decoded = json.loads(message.data)
            else:  # the official Foxglove classes: a message that does not fit its schema fails here
                assert channel.message_encoding == "protobuf" and schema.encoding == "protobuf"
                decoded = OFFICIAL_PROTOBUF[schema.name].FromString(message.data)
            messages.setdefault(channel.topic, []).append((schema.name, message, decoded))
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    return messages, metadata, summary


def run(weights, source, out, **kwargs):
    path, params, state = weights
    kwargs.setdefault("image_topics", [IMAGE_TOPIC])
    return pcjax_mcap.annotate_recording(params, state, str(source), str(out), image_size=32, batch_size=4, **kwargs)


def optical_rotation_scipy(angles_deg) -> np.ndarray:
    """(3, 3) rotation of an object in the camera's optical frame, built with scipy alone: a half turn about x (the
    viewer frame, y up and z towards the viewer, to the optical one, y down and z forward) after
    R = Rz(i)·Rx(e − 90°)·Rz(−a) (scipy's intrinsic "ZXZ" composes left to right)."""
    a, e, i = angles_deg
    viewer = Rotation.from_euler("ZXZ", [i, e - 90, -a], degrees=True)
    return (Rotation.from_euler("x", 180, degrees=True) * viewer).as_matrix()


def detections(k: int) -> bytes:
    """JSON detections of frame k of write_foxglove: FOXGLOVE_BOXES[k], scores 0.5, 0.75, labels thing0, thing1."""
    t = stamp(k)
    found = [{"bbox": b, "score": 0.5 + 0.25 * j, "label": f"thing{j}"} for j, b in enumerate(FOXGLOVE_BOXES[k])]
    return json.dumps({"timestamp": {"sec": t // 10**9, "nsec": t % 10**9}, "detections": found}).encode()


def calibration_protobuf(t: int) -> bytes:
    message = CameraCalibration(frame_id="camera", width=64, height=48, distortion_model="plumb_bob")
    message.timestamp.FromNanoseconds(t)
    message.K.extend(np.ravel(K).tolist())
    return message.SerializeToString()


def write_foxglove(path, calibration_at=None):
    """Three PNG frames with detections; one foxglove.CameraCalibration logged (and stamped) at calibration_at."""
    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start()
        images = writer.register_channel(IMAGE_TOPIC, "protobuf", register_schema(writer, CompressedImage))
        boxes = boxes_channel(writer, "detections")
        calibration = writer.register_channel(CALIBRATION_TOPIC, "protobuf", register_schema(writer, CameraCalibration))
        messages = [(stamp(k), images, foxglove_image(k).SerializeToString()) for k in range(3)]
        messages += [(stamp(k) + 5_000_000, boxes, detections(k)) for k in range(3)]
        if calibration_at is not None:
            messages.append((calibration_at, calibration, calibration_protobuf(calibration_at)))
        for t, channel, data in sorted(messages, key=lambda m: m[0]):
            writer.add_message(channel, log_time=t, publish_time=t, data=data)
        writer.finish()
