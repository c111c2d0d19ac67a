"""Input messages: the JSON schemas pcjax reads and writes, and the parsers of image, boxes and calibration messages.

Images: foxglove.CompressedImage (protobuf, JSON), ROS 2 sensor_msgs/msg/CompressedImage and sensor_msgs/msg/Image
(rgb8, bgr8, mono8; CDR). Boxes: foxglove.ImageAnnotations (each points annotation is one box, the bounding box of its
points) or a JSON detections topic (DETECTIONS_SCHEMA). Calibrations: foxglove.CameraCalibration (protobuf, JSON) and
ROS 2 sensor_msgs/msg/CameraInfo (CDR), of which the intrinsics K are used. docs/mcap.md lists them with their fields.
"""

import base64
import dataclasses
import functools
import json
from collections import Counter
from collections.abc import Callable

import cv2
import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory

from pcjax.mcap.recording import MessageError, Position, json_time_ns

VIEWPOINTS_SCHEMA_NAME = "pcjax.ObjectViewpoints"
DETECTIONS_SCHEMA_NAME = "pcjax.Detections"

_TIME_SCHEMA = {
    "type": "object",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
    },
    "required": ["sec", "nsec"],
}
_ANGLES = ("azimuth", "elevation", "inplane_rotation")

OBJECT_VIEWPOINTS_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": VIEWPOINTS_SCHEMA_NAME,
    "description": "Predicted 3-D viewpoints of the objects of one image frame (pcjax, PoseContrast).",
    "type": "object",
    "properties": {
        "header": {
            "type": "object",
            "description": "ROS-style header, so that Plot's 'header stamp' axis works: the source image's stamp "
            "and frame_id",
            "properties": {
                "stamp": {**_TIME_SCHEMA, "description": "the frame's header stamp (its log time when it has none)"},
                "frame_id": {"type": "string"},
            },
            "required": ["stamp", "frame_id"],
        },
        "timestamp": {**_TIME_SCHEMA, "description": "the same as header.stamp"},
        "log_time": {**_TIME_SCHEMA, "description": "log time of the source image message"},
        "publish_time": {**_TIME_SCHEMA, "description": "publish time of the source image message"},
        "frame_id": {"type": "string"},
        "topic": {"type": "string", "description": "topic of the source image"},
        "objects": {
            "type": "array",
            "items": {
                "type": "object",
                "properties": {
                    "box": {
                        "type": "object",
                        "description": "pixels: top-left corner, width and height",
                        "properties": {k: {"type": "number"} for k in ("x", "y", "width", "height")},
                        "required": ["x", "y", "width", "height"],
                    },
                    **{k: {"type": "number", "description": "degrees"} for k in _ANGLES},
                    "orientation": {
                        "type": "object",
                        "description": "the object's rotation in the optical frame of frame_id (+x right, +y down, "
                        "+z forward), diag(1, -1, -1)·R with R = Rz(i)·Rx(e - 90°)·Rz(-a), as a unit quaternion "
                        "(w >= 0): it takes object coordinates (x left-right, y back-front, z up) to optical ones",
                        "properties": {k: {"type": "number"} for k in ("x", "y", "z", "w")},
                        "required": ["x", "y", "z", "w"],
                    },
                    "confidence": {
                        "type": "object",
                        "description": "softmax probability of the chosen bin of each angle",
                        "properties": {k: {"type": "number"} for k in _ANGLES},
                        "required": list(_ANGLES),
                    },
                    "score": {"type": "number", "description": "the detector's score, when the boxes had one"},
                    "label": {"type": "string", "description": "the detector's label, when the boxes had one"},
                },
                "required": ["box", *_ANGLES, "orientation", "confidence"],
            },
        },
    },
    "required": ["header", "timestamp", "log_time", "publish_time", "frame_id", "topic", "objects"],
}

DETECTIONS_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": DETECTIONS_SCHEMA_NAME,
    "description": "Object boxes of one image frame, COCO style; matched to frames by timestamp.",
    "type": "object",
    "properties": {
        "timestamp": {**_TIME_SCHEMA, "description": "stamp of the image the boxes belong to (default: log time)"},
        "frame_id": {"type": "string", "description": "when given, only frames with this frame_id match"},
        "detections": {
            "type": "array",
            "items": {
                "type": "object",
                "properties": {
                    "bbox": {
                        "type": "array",
                        "description": "[x, y, width, height] pixels, top-left corner",
                        "items": {"type": "number"},
                        "minItems": 4,
                        "maxItems": 4,
                    },
                    "score": {"type": "number"},
                    "label": {"type": "string"},
                },
                "required": ["bbox", "score"],
            },
        },
    },
    "required": ["detections"],
}


@dataclasses.dataclass
class FrameMessage:
    """An image message, parsed but not decoded. stamp, times: ns. pixels(): (H, W, 3) uint8 RGB."""

    position: Position
    publish_time: int
    stamp: int
    frame_id: str
    pixels: Callable[[], np.ndarray]


@dataclasses.dataclass
class Detections:
    """Boxes of one boxes message: (K, 4) (left, upper, right, lower) pixels, scores (K,) or None, labels or None."""

    position: Position
    stamp: int
    frame_id: str
    boxes: np.ndarray
    scores: np.ndarray | None = None
    labels: list | None = None


@dataclasses.dataclass
class Calibration:
    """A camera's intrinsics from a calibration message: K (3, 3) (pixels; pixel centres on integers, as ROS and
    OpenCV put them), the image size it is for, stamp (ns) and frame_id."""

    position: Position
    stamp: int
    frame_id: str
    width: int
    height: int
    k: np.ndarray


@dataclasses.dataclass
class Frame:
    """A decoded image frame with the boxes matched to it and its camera's calibration (None without one)."""

    message: FrameMessage
    image: np.ndarray
    detections: Detections
    calibration: Calibration | None = None


def decode_compressed(data: bytes, image_format: str) -> np.ndarray:
    """JPEG/PNG/... bytes -> (H, W, 3) uint8 RGB; ValueError when OpenCV cannot decode them."""
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if len(data) else None
    if image is None:
        raise ValueError(f"cannot decode {len(data)} bytes of {image_format or 'unnamed format'} image data")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


RAW_CHANNELS = {"rgb8": 3, "bgr8": 3, "mono8": 1}


def decode_raw(data: bytes, height: int, width: int, step: int, encoding: str) -> np.ndarray:
    """sensor_msgs/Image pixels (rgb8, bgr8, mono8; rows of `step` bytes) -> (H, W, 3) uint8 RGB."""
    if encoding not in RAW_CHANNELS:
        raise ValueError(f"image encoding {encoding!r} is not one of {', '.join(RAW_CHANNELS)}")
    channels = RAW_CHANNELS[encoding]
    if height <= 0 or width <= 0 or step < width * channels or len(data) < step * height:
        raise ValueError(f"{len(data)} bytes do not hold a {width}x{height} {encoding} image with step {step}")
    rows = np.frombuffer(data, np.uint8, count=step * height).reshape(height, step)
    image = rows[:, : width * channels].reshape(height, width, channels)
    if encoding == "mono8":
        return np.repeat(image, 3, axis=2)
    return image[..., ::-1].copy() if encoding == "bgr8" else image.copy()


def _stamp_or(stamp_ns: int, log_time: int) -> int:
    return stamp_ns if stamp_ns > 0 else log_time


def _foxglove_image_protobuf(data, position, message):
    image = CompressedImage.FromString(data)
    stamp = _stamp_or(image.timestamp.ToNanoseconds(), position.log_time)
    pixels = functools.partial(decode_compressed, image.data, image.format)
    return FrameMessage(position, message.publish_time, stamp, image.frame_id, pixels)


def _foxglove_image_json(data, position, message):
    image = json.loads(data)
    if not isinstance(image, dict) or not isinstance(image.get("data"), str):
        raise ValueError("expected a JSON object with base64 'data'")
    stamp = json_time_ns(image["timestamp"], "timestamp") if "timestamp" in image else 0
    pixels = functools.partial(decode_compressed, base64.b64decode(image["data"]), image.get("format", ""))
    return FrameMessage(
        position, message.publish_time, _stamp_or(stamp, position.log_time), str(image.get("frame_id", "")), pixels
    )


def _ros_stamp(header, log_time: int) -> int:
    return _stamp_or(header.stamp.sec * 10**9 + header.stamp.nanosec, log_time)


def _ros_compressed_image(ros, position, message):
    pixels = functools.partial(decode_compressed, bytes(ros.data), ros.format)
    return FrameMessage(
        position, message.publish_time, _ros_stamp(ros.header, position.log_time), ros.header.frame_id, pixels
    )


def _ros_raw_image(ros, position, message):
    pixels = functools.partial(decode_raw, bytes(ros.data), ros.height, ros.width, ros.step, ros.encoding)
    return FrameMessage(
        position, message.publish_time, _ros_stamp(ros.header, position.log_time), ros.header.frame_id, pixels
    )


# (schema name, message encoding) -> parser(payload, position, message); CDR payloads arrive decoded by mcap_ros2
IMAGE_PARSERS = {
    ("foxglove.CompressedImage", MessageEncoding.Protobuf): _foxglove_image_protobuf,
    ("foxglove.CompressedImage", MessageEncoding.JSON): _foxglove_image_json,
    ("sensor_msgs/msg/CompressedImage", MessageEncoding.CDR): _ros_compressed_image,
    ("sensor_msgs/msg/Image", MessageEncoding.CDR): _ros_raw_image,
}


def _xywh_to_box(x, y, w, h) -> list:
    return [x, y, x + w, y + h]


def points_bounding_box(points, what: str) -> list:
    """[(x, y), ...] -> [left, upper, right, lower] of their bounding box; ValueError for fewer than 2 points."""
    points = np.asarray(points, np.float64).reshape(-1, 2)
    if len(points) < 2:
        raise ValueError(f"{what} has {len(points)} point(s); a box needs 2 or more")
    return [*points.min(0), *points.max(0)]


def _annotations_protobuf(data, position, message):
    annotations = ImageAnnotations.FromString(data)
    stamps = [annotations.timestamp.ToNanoseconds()] + [p.timestamp.ToNanoseconds() for p in annotations.points]
    boxes = [
        points_bounding_box([(q.x, q.y) for q in p.points], f"points[{k}]") for k, p in enumerate(annotations.points)
    ]
    return Detections(position, _stamp_or(max(stamps), position.log_time), "", np.asarray(boxes).reshape(-1, 4))


def _annotations_json(data, position, message):
    annotations = json.loads(data)
    if not isinstance(annotations, dict):
        raise ValueError("expected a JSON object")
    points = annotations.get("points", [])
    stamp = max(
        [json_time_ns(v, "timestamp") for v in [annotations.get("timestamp")] if v is not None]
        + [json_time_ns(p["timestamp"], f"points[{k}].timestamp") for k, p in enumerate(points) if "timestamp" in p]
        + [0]
    )
    boxes = [
        points_bounding_box([(q["x"], q["y"]) for q in p.get("points", [])], f"points[{k}]")
        for k, p in enumerate(points)
    ]
    return Detections(position, _stamp_or(stamp, position.log_time), "", np.asarray(boxes).reshape(-1, 4))


def _detections_json(data, position, message):
    """A DETECTIONS_SCHEMA message -> Detections; ValueError naming the first bad field."""
    found = json.loads(data)
    if not isinstance(found, dict) or not isinstance(found.get("detections"), list):
        raise ValueError("expected a JSON object with a 'detections' list")
    boxes, scores, labels = [], [], []
    for k, item in enumerate(found["detections"]):
        bbox = item.get("bbox") if isinstance(item, dict) else None
        if not (isinstance(bbox, list) and len(bbox) == 4 and all(isinstance(v, int | float) for v in bbox)):
            raise ValueError(f"detections[{k}].bbox must be [x, y, width, height] numbers, got {bbox!r}")
        if not isinstance(item.get("score"), int | float):
            raise ValueError(f"detections[{k}].score must be a number, got {item.get('score')!r}")
        boxes.append(_xywh_to_box(*bbox))
        scores.append(item["score"])
        labels.append(str(item.get("label", "")))
    stamp = json_time_ns(found["timestamp"], "timestamp") if "timestamp" in found else 0
    return Detections(
        position,
        _stamp_or(stamp, position.log_time),
        str(found.get("frame_id", "")),
        np.asarray(boxes, np.float64).reshape(-1, 4),
        np.asarray(scores, np.float64),
        labels,
    )


BOXES_PARSERS = {
    ("foxglove.ImageAnnotations", MessageEncoding.Protobuf): _annotations_protobuf,
    ("foxglove.ImageAnnotations", MessageEncoding.JSON): _annotations_json,
}


def boxes_parser(schema_name: str, message_encoding: str):
    """Parser of a boxes topic: foxglove.ImageAnnotations, else any JSON message is read as DETECTIONS_SCHEMA."""
    parser = BOXES_PARSERS.get((schema_name, message_encoding))
    if parser is None and message_encoding == MessageEncoding.JSON:
        return _detections_json
    return parser


def intrinsics(k, width: int, height: int) -> np.ndarray:
    """A calibration's 9 K values (row-major) -> (3, 3) float64; ValueError unless K = [[fx, s, cx], [0, fy, cy],
    [0, 0, 1]] with fx, fy > 0, all finite, for an image of positive size."""
    k = np.asarray(list(k), np.float64)
    if k.shape != (9,) or not np.all(np.isfinite(k)):
        raise ValueError(f"K must be 9 finite numbers, got {k.tolist()}")
    k = k.reshape(3, 3)
    if not (k[0, 0] > 0 and k[1, 1] > 0 and k[1, 0] == k[2, 0] == k[2, 1] == 0 and k[2, 2] == 1):
        raise ValueError(f"K is not a pinhole camera matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]]: {k.tolist()}")
    if width <= 0 or height <= 0:
        raise ValueError(f"the calibration is for a {width}x{height} image")
    return k


def _foxglove_calibration_protobuf(data, position, message):
    found = CameraCalibration.FromString(data)
    stamp = _stamp_or(found.timestamp.ToNanoseconds(), position.log_time)
    k = intrinsics(found.K, found.width, found.height)
    return Calibration(position, stamp, found.frame_id, found.width, found.height, k)


def _foxglove_calibration_json(data, position, message):
    found = json.loads(data)
    if not isinstance(found, dict):
        raise ValueError("expected a JSON object")
    stamp = json_time_ns(found["timestamp"], "timestamp") if "timestamp" in found else 0
    width, height = int(found.get("width", 0)), int(found.get("height", 0))
    k = intrinsics(found.get("K", []), width, height)
    return Calibration(position, _stamp_or(stamp, position.log_time), str(found.get("frame_id", "")), width, height, k)


def _ros_camera_info(ros, position, message):
    k = intrinsics(ros.k, ros.width, ros.height)
    return Calibration(
        position, _ros_stamp(ros.header, position.log_time), ros.header.frame_id, ros.width, ros.height, k
    )


CALIBRATION_PARSERS = {
    ("foxglove.CameraCalibration", MessageEncoding.Protobuf): _foxglove_calibration_protobuf,
    ("foxglove.CameraCalibration", MessageEncoding.JSON): _foxglove_calibration_json,
    ("sensor_msgs/msg/CameraInfo", MessageEncoding.CDR): _ros_camera_info,
}


class MessageParser:
    """Parses messages of the image, boxes and calibration topics into FrameMessage / Detections / Calibration;
    raises MessageError."""

    def __init__(self, image_topics, calibration_topic=None):
        self.image_topics = set(image_topics)
        self.calibration_topic = calibration_topic
        self.ros = Ros2DecoderFactory()
        self.counts = Counter()

    def __call__(self, schema, channel, message):
        schema_name = schema.name if schema is not None else ""
        index = self.counts[channel.topic]
        self.counts[channel.topic] += 1
        position = Position(channel.topic, schema_name, index, message.log_time)
        key = (schema_name, channel.message_encoding)
        if channel.topic in self.image_topics:
            parser, kind = IMAGE_PARSERS.get(key), "image"
        elif channel.topic == self.calibration_topic:
            parser, kind = CALIBRATION_PARSERS.get(key), "calibration"
        else:
            parser, kind = boxes_parser(*key), "boxes"
        if parser is None:
            raise MessageError(
                position,
                "unknown schema or encoding",
                f"{kind} topic with schema {schema_name!r} in {channel.message_encoding!r} encoding "
                f"(supported: {_supported(kind)})",
            )
        try:
            payload = message.data
            if channel.message_encoding == MessageEncoding.CDR:
                if schema is None or schema.encoding != SchemaEncoding.ROS2:
                    raise ValueError("CDR message without a ros2msg schema")
                payload = self.ros.decoder_for(MessageEncoding.CDR, schema)(message.data)
            return parser(payload, position, message)
        except Exception as err:  # protobuf, CDR, JSON and base64 parsers raise many types
            raise MessageError(position, f"undecodable {kind}", repr(err)) from err


def _supported(kind: str) -> str:
    if kind in ("image", "calibration"):
        parsers = IMAGE_PARSERS if kind == "image" else CALIBRATION_PARSERS
        return ", ".join(f"{name} ({encoding})" for name, encoding in parsers)
    return ", ".join(f"{name} ({encoding})" for name, encoding in BOXES_PARSERS) + ", any JSON as pcjax.Detections"
