"""Viewpoints of the objects in robot recordings: MCAP in (ROS 2 or Foxglove images, optional boxes), MCAP out.

    python -m pcjax.mcap_io --weights W --mcap in.mcap --image-topic /camera/image [--boxes-topic /detections] \
        [--max-skew-ms 50] --out out.mcap

Reading (docs/mcap.md has the schemas): messages of the image and boxes topics in log-time order across topics,
through the file's index when it has one, else by streaming its records (a truncated file); memory stays bounded by
a chunk or two and a batch of frames, whatever the length of the recording. Images: foxglove.CompressedImage
(protobuf, JSON), ROS 2 sensor_msgs/msg/CompressedImage and sensor_msgs/msg/Image (rgb8, bgr8, mono8; CDR). Boxes:
foxglove.ImageAnnotations (each points annotation is one box, the bounding box of its points) or a JSON detections
topic (DETECTIONS_SCHEMA), matched to frames by timestamp (header stamp, else log time): exact, else nearest within
max_skew_ms; with no boxes topic the whole frame is one object.

Writing: for every frame a pcjax.ObjectViewpoints JSON message (OBJECT_VIEWPOINTS_SCHEMA) on VIEWPOINTS_TOPIC and a
foxglove.CompressedImage with the predicted axes drawn on ANNOTATED_PREFIX + source topic, at the frame's log and
publish times; metadata records (weights, command line, run summary, skipped messages); the official writer's
defaults (chunked, zstd, indexed, with a summary). The output goes to a temporary file renamed at the end, also
when the run stops early, so it is always a finished MCAP holding what was processed.

Messages that cannot be used are skipped and reported (MessageError: topic, schema, index, log time); a cut or
corrupt input ends the reading (RecordingCut) and the frames before it are still written.
"""

import argparse
import base64
import contextlib
import dataclasses
import functools
import heapq
import itertools
import json
import os
import shlex
import struct
import sys
from collections import Counter, deque
from collections.abc import Callable, Iterable, Iterator

import cv2
import numpy as np
from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, Message, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import LIBRARY_IDENTIFIER as MCAP_LIBRARY
from mcap.writer import Writer

from pcjax import evaluation, model
from pcjax.data import preprocess_crop
from pcjax.drawing import draw_viewpoints, rotation_matrix
from pcjax.files import atomic_stream
from pcjax.inference import check_boxes, predict_crops
from pcjax.runlog import Progress

try:  # the `mcap` extra
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
    from mcap_protobuf.schema import register_schema as register_protobuf_schema
    from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory
except ImportError as err:
    raise ImportError(f"pcjax.mcap_io needs the mcap extra: pip install 'pcjax[mcap]' ({err})") from err

VIEWPOINTS_TOPIC = "/pcjax/viewpoints"
ANNOTATED_PREFIX = "/pcjax/annotated"  # + the source image topic
VIEWPOINTS_SCHEMA_NAME = "pcjax.ObjectViewpoints"
DETECTIONS_SCHEMA_NAME = "pcjax.Detections"
BOX_DELAY_MS = 1000.0  # how long (log time) after a frame its boxes may still arrive
JPEG_QUALITY = 90

EXIT_OK = 0  # every message of the requested topics was processed
EXIT_FAILED = 1  # nothing processed: bad weights, not an MCAP, missing topic, no image messages
EXIT_USAGE = 2  # bad command line (argparse)
EXIT_SKIPPED = 3  # some messages (or boxes) were skipped; the output holds all the others
EXIT_CUT = 4  # the input is truncated or corrupt; the output holds the frames read before the cut

_TIME_SCHEMA = {
    "type": "object",
    "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0}},
    "required": ["sec", "nsec"],
}
_ANGLES = ("azimuth", "elevation", "inplane_rotation")

OBJECT_VIEWPOINTS_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": VIEWPOINTS_SCHEMA_NAME,
    "description": "Predicted 3-D viewpoints of the objects of one image frame (pcjax, PoseContrast).",
    "type": "object",
    "properties": {
        "timestamp": {**_TIME_SCHEMA, "description": "the frame's header stamp (its log time when it has none)"},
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
                        "description": "object-to-camera rotation R = Rz(i)·Rx(e − 90°)·Rz(−a) as a unit quaternion",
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
    "required": ["timestamp", "log_time", "publish_time", "frame_id", "topic", "objects"],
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


# ----------------------------------------------------------------------------------------------------- errors


@dataclasses.dataclass(frozen=True)
class Position:
    """Where a message is: its topic, schema name, index on its topic (0-based, log-time order) and log time (ns)."""

    topic: str
    schema: str
    index: int
    log_time: int

    def __str__(self) -> str:
        return f"{self.topic} message {self.index} (schema {self.schema!r}, log time {format_time(self.log_time)})"


class MessageError(ValueError):
    """A message that cannot be used. kind: short category for the skip summary; str names the position."""

    def __init__(self, position: Position, kind: str, detail: str):
        super().__init__(f"{position}: {kind}: {detail}")
        self.position, self.kind, self.detail = position, kind, detail


class RecordingCut(ValueError):
    """The input ends inside a record, or is corrupt, at some byte: nothing after it can be read."""


def format_time(ns: int) -> str:
    """Nanoseconds -> "1700000000.123456789 s"."""
    return f"{ns // 10**9}.{ns % 10**9:09d} s"


def time_json(ns: int) -> dict:
    """Nanoseconds -> {"sec", "nsec"} (Foxglove's JSON time)."""
    return {"sec": ns // 10**9, "nsec": ns % 10**9}


def json_time_ns(value, what: str) -> int:
    """{"sec", "nsec"} -> nanoseconds; ValueError naming `what` otherwise."""
    if not isinstance(value, dict) or not all(isinstance(value.get(k), int) for k in ("sec", "nsec")):
        raise ValueError(f"{what} must be {{'sec': int, 'nsec': int}}, got {value!r}")
    return value["sec"] * 10**9 + value["nsec"]


# ----------------------------------------------------------------------------------------------------- reading


class Recording:
    """An MCAP file read in log-time order, messages of some topics only, in bounded memory.

    With an index (summary with chunk indexes) the official SeekingReader merges the chunks; without one (a
    recording cut before its summary) the records are streamed in file order and re-ordered across neighbouring
    chunks. A cut or corrupt record raises RecordingCut after every message read before it.
    """

    def __init__(self, file):
        self.file = file
        self.size = os.fstat(file.fileno()).st_size
        self.reader = SeekingReader(file, validate_crcs=True)  # InvalidMagic (McapError) if not an MCAP
        self.summary = self._summary_or_none()

    def _summary_or_none(self):
        try:
            summary = self.reader.get_summary()
        except (McapError, ValueError, OSError, struct.error):  # no footer: cut before the summary
            return None
        return summary if summary is not None and summary.chunk_indexes else None

    def topics(self) -> dict | None:
        """{topic: message count} from the summary, None without one."""
        if self.summary is None:
            return None
        counts = self.summary.statistics.channel_message_counts if self.summary.statistics else {}
        found = Counter()
        for channel_id, channel in self.summary.channels.items():
            found[channel.topic] += counts.get(channel_id, 0)
        return dict(found)

    def fraction_read(self) -> float:
        """Fraction of the file's bytes read so far (for progress without an index)."""
        return min(self.file.tell() / self.size, 1.0) if self.size else 1.0

    def messages(self, topics) -> Iterator[tuple]:
        """(schema or None, channel, message) of the topics in log-time order."""
        topics = list(topics)
        if self.summary is not None:
            return self._indexed(topics)
        return merge_in_log_time(self._streamed_batches(topics))

    def _indexed(self, topics):
        try:
            yield from self.reader.iter_messages(topics, log_time_order=True)
        except Exception as err:  # any failure inside a chunk: corrupt data (zstd, CRC, record layout)
            raise RecordingCut(
                f"the recording is corrupt near byte {self.file.tell()} of {self.size}: {err!r}"
            ) from err

    def _streamed_batches(self, topics):
        """Lists of (schema, channel, message) in file order, one per chunk (or per loose message)."""
        self.file.seek(0)
        schemas, channels = {}, {}

        def keep(record, batch):
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message):
                channel = channels.get(record.channel_id)
                if channel is None:
                    raise RecordingCut(f"message of unknown channel id {record.channel_id}")
                if channel.topic in topics:
                    batch.append((schemas.get(channel.schema_id), channel, record))

        records = StreamReader(self.file, emit_chunks=True, validate_crcs=True).records
        while True:
            try:
                record = next(records, None)
                if record is None:
                    return
                batch = []
                for inner in breakup_chunk(record, validate_crc=True) if isinstance(record, Chunk) else [record]:
                    keep(inner, batch)
            except Exception as err:  # truncated (EndOfFile) or corrupt (zstd, CRC, record layout)
                where = "ends inside a record" if self.file.tell() >= self.size else "is corrupt"
                raise RecordingCut(f"the recording {where} at byte {self.file.tell()} of {self.size}: {err!r}") from err
            if batch:
                yield batch


def merge_in_log_time(batches: Iterable[list]) -> Iterator[tuple]:
    """(schema, channel, message) of consecutive batches (chunks) in log-time order, holding a message only while a
    later batch may still hold an earlier one (each batch's earliest message sets how far the merge can go).
    A RecordingCut from `batches` is raised after every message read before it."""
    heap, order = [], itertools.count()
    try:
        for batch in batches:
            for item in batch:
                heapq.heappush(heap, (item[2].log_time, next(order), item))
            floor = min(item[2].log_time for item in batch)
            while heap and heap[0][0] < floor:
                yield heapq.heappop(heap)[2]
    except RecordingCut:
        while heap:
            yield heapq.heappop(heap)[2]
        raise
    while heap:
        yield heapq.heappop(heap)[2]


# ------------------------------------------------------------------------------------------- decoding messages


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
class Frame:
    """A decoded image frame with the boxes matched to it."""

    message: FrameMessage
    image: np.ndarray
    detections: Detections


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


class MessageParser:
    """Parses messages of the image and boxes topics into FrameMessage / Detections; raises MessageError."""

    def __init__(self, image_topics):
        self.image_topics = set(image_topics)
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
    if kind == "image":
        return ", ".join(f"{name} ({encoding})" for name, encoding in IMAGE_PARSERS)
    return ", ".join(f"{name} ({encoding})" for name, encoding in BOXES_PARSERS) + ", any JSON as pcjax.Detections"


# ------------------------------------------------------------------------------------------- matching boxes


def nearest_frame_stamp(stamp: int, frames: Iterable[FrameMessage], frame_id: str) -> int | None:
    """The stamp among frames (matching frame_id unless it is "") nearest to `stamp` (ties: the earlier)."""
    stamps = [f.stamp for f in frames if not frame_id or f.frame_id == frame_id]
    return min(stamps, key=lambda s: (abs(s - stamp), s)) if stamps else None


def match_detections(frame: FrameMessage, detections: list, frames_around: list, max_skew_ns: int):
    """Index in `detections` of the boxes of `frame`, or None: the one nearest in stamp within max_skew_ns among
    those whose nearest frame (of frames_around, which holds `frame`) is this one (exact matches come first)."""
    best, best_skew = None, None
    for k, found in enumerate(detections):
        skew = abs(found.stamp - frame.stamp)
        if skew > max_skew_ns or (found.frame_id and found.frame_id != frame.frame_id):
            continue
        if nearest_frame_stamp(found.stamp, frames_around, found.frame_id) != frame.stamp:
            continue
        if best_skew is None or skew < best_skew:
            best, best_skew = k, skew
    return best


class BoxMatcher:
    """Holds frames until their boxes can no longer arrive (BOX_DELAY_MS of log time), then hands them out in
    log-time order with the matched Detections (an empty one when none matched)."""

    def __init__(self, max_skew_ns: int, delay_ns: int):
        self.max_skew_ns, self.delay_ns = max_skew_ns, delay_ns
        self.pending: deque = deque()  # frames waiting for boxes
        self.recent: deque = deque()  # frames handed out, still near enough to compete for boxes
        self.detections: list = []
        self.unmatched = 0

    def add_frame(self, frame: FrameMessage):
        self.pending.append(frame)

    def add_detections(self, found: Detections):
        self.detections.append(found)

    def ready(self, now: int, *, flush: bool = False) -> Iterator[tuple]:
        """(FrameMessage, Detections) of every frame whose wait ended by log time `now` (all of them with flush)."""
        while self.pending and (flush or self.pending[0].position.log_time + self.delay_ns < now):
            frame = self.pending.popleft()
            k = match_detections(frame, self.detections, [*self.recent, frame, *self.pending], self.max_skew_ns)
            found = (
                self.detections.pop(k)
                if k is not None
                else Detections(frame.position, frame.stamp, "", np.zeros((0, 4)))
            )
            self.recent.append(frame)
            yield frame, found
        horizon = now - 2 * self.delay_ns
        while self.recent and self.recent[0].position.log_time < horizon:
            self.recent.popleft()
        kept = [d for d in self.detections if not flush and d.position.log_time >= horizon]
        self.unmatched += len(self.detections) - len(kept)
        self.detections = kept


def whole_frame(frame: FrameMessage, image: np.ndarray) -> Detections:
    """The whole image as the one object of a frame."""
    height, width = image.shape[:2]
    return Detections(frame.position, frame.stamp, "", np.array([[0.0, 0.0, width, height]]))


def valid_boxes(found: Detections, image_shape) -> tuple[Detections, list]:
    """(Detections without the boxes that are empty (also once rounded to pixels), not finite or outside the image,
    [reason of each dropped box])."""
    keep, dropped = [], []
    for k, box in enumerate(found.boxes):
        try:
            check_boxes([box], image_shape, where=f"box {k}")
        except ValueError as err:
            dropped.append(str(err).replace(f"box {k}[0]", f"box {k}"))
            continue
        left, upper, right, lower = (round(v) for v in box)  # the crop's pixels (pcjax.data.augment.crop)
        if right <= left or lower <= upper:
            dropped.append(f"box {k}: box {box.tolist()} is less than a pixel wide or high")
            continue
        keep.append(k)
    if not dropped:
        return found, []
    return dataclasses.replace(
        found,
        boxes=found.boxes[keep],
        scores=None if found.scores is None else found.scores[keep],
        labels=None if found.labels is None else [found.labels[k] for k in keep],
    ), dropped


# ------------------------------------------------------------------------------------------------- the report


@dataclasses.dataclass
class RunReport:
    """What a run did: frames and objects written, skipped messages per "topic: kind", the cut, if any."""

    image_messages: int = 0
    frames: int = 0
    objects: int = 0
    skipped: Counter = dataclasses.field(default_factory=Counter)
    first_skipped: dict = dataclasses.field(default_factory=dict)
    unmatched_detections: int = 0
    cut: str | None = None

    def skip(self, error: MessageError) -> None:
        key = f"{error.position.topic}: {error.kind}"
        self.skipped[key] += 1
        self.first_skipped.setdefault(key, str(error))

    @property
    def exit_code(self) -> int:
        if self.cut is not None:
            return EXIT_CUT
        if self.image_messages == 0:
            return EXIT_FAILED
        return EXIT_SKIPPED if self.skipped else EXIT_OK

    def skipped_metadata(self) -> dict:
        """str -> str: the total, and per "topic: kind" the count and the first message's error."""
        out = {"total": str(sum(self.skipped.values()))}
        for key, count in sorted(self.skipped.items()):
            out[key] = str(count)
            out[f"{key} (first)"] = self.first_skipped[key]
        return out


# ------------------------------------------------------------------------------------------------- frames


def read_frames(
    recording: Recording,
    image_topics,
    boxes_topic=None,
    *,
    max_skew_ms: float = 50.0,
    report: RunReport,
    on_skip=None,
    box_delay_ms: float = BOX_DELAY_MS,
) -> Iterator[Frame]:
    """Frames of the image topics in log-time order, decoded, with their boxes (the whole image without a boxes
    topic). Skipped messages and a cut go into `report` (and to on_skip(MessageError)); a cut ends the frames."""
    parse = MessageParser(image_topics)
    matcher = BoxMatcher(round(max_skew_ms * 1e6), round(box_delay_ms * 1e6))
    topics = [*image_topics, *([boxes_topic] if boxes_topic else [])]
    last = None

    def skip(error):
        report.skip(error)
        if on_skip is not None:
            on_skip(error)

    def decoded(pairs):
        for frame, found in pairs:
            try:
                image = frame.pixels()
            except (ValueError, cv2.error) as err:
                skip(MessageError(frame.position, "undecodable image", str(err)))
                continue
            found, dropped = valid_boxes(whole_frame(frame, image) if boxes_topic is None else found, image.shape)
            for reason in dropped:
                skip(MessageError(found.position, "bad box", f"{reason} of {frame.position}"))
            yield Frame(frame, image, found)

    try:
        for schema, channel, message in recording.messages(topics):
            if channel.topic in image_topics:
                report.image_messages += 1
            try:
                parsed = parse(schema, channel, message)
            except MessageError as err:
                skip(err)
                continue
            finally:
                last = Position(
                    channel.topic, schema.name if schema else "", parse.counts[channel.topic] - 1, message.log_time
                )
            if isinstance(parsed, FrameMessage):
                matcher.add_frame(parsed)
            else:
                matcher.add_detections(parsed)
            yield from decoded(matcher.ready(message.log_time, flush=boxes_topic is None))
    except RecordingCut as err:
        report.cut = f"{err}; the last message read was {last}" if last else str(err)
    yield from decoded(matcher.ready(0, flush=True))
    report.unmatched_detections = matcher.unmatched


def matrix_to_quaternion(rotations) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions (x, y, z, w) with w >= 0 (Shepperd's method:
    from the largest of 4x², 4y², 4z², 4w², so it is accurate for every rotation)."""
    m = np.asarray(rotations, np.float64)
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    candidates = np.stack(
        [
            np.stack([1 + m00 - m11 - m22, m01 + m10, m02 + m20, m21 - m12], -1),  # 4x · q
            np.stack([m01 + m10, 1 - m00 + m11 - m22, m12 + m21, m02 - m20], -1),  # 4y · q
            np.stack([m02 + m20, m12 + m21, 1 - m00 - m11 + m22, m10 - m01], -1),  # 4z · q
            np.stack([m21 - m12, m02 - m20, m10 - m01, 1 + m00 + m11 + m22], -1),  # 4w · q
        ],
        -2,
    )
    largest = np.argmax(np.stack([m00 - m11 - m22, m11 - m00 - m22, m22 - m00 - m11, m00 + m11 + m22], -1), -1)
    q = np.take_along_axis(candidates, largest[..., None, None], -2)[..., 0, :]
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:] < 0, -q, q)


def predict_frames(params, state, frames: Iterable[Frame], *, image_size: int = 224, batch_size: int = 32):
    """(Frame, angles (K, 3) degrees, confidences (K, 3)) for each frame, in order; the crops of consecutive frames
    share fixed-size batches (one compiled shape), at most batch_size frames are held."""
    pending, crops = [], []
    for frame in frames:
        pending.append(frame)
        crops.extend(preprocess_crop(frame.image, box, size=image_size) for box in frame.detections.boxes)
        if len(crops) >= batch_size or len(pending) >= batch_size:
            yield from _predict_pending(params, state, pending, crops, batch_size)
            pending, crops = [], []
    yield from _predict_pending(params, state, pending, crops, batch_size)


def _predict_pending(params, state, frames, crops, batch_size):
    if crops:
        angles, confidences = predict_crops(params, state, np.stack(crops), batch_size=batch_size)
    else:
        angles, confidences = np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32)
    start = 0
    for frame in frames:
        stop = start + len(frame.detections.boxes)
        yield frame, angles[start:stop], confidences[start:stop]
        start = stop


# ------------------------------------------------------------------------------------------------- writing


def viewpoints_message(frame: Frame, angles, confidences) -> dict:
    """A pcjax.ObjectViewpoints message (OBJECT_VIEWPOINTS_SCHEMA) for a frame and its predictions (degrees)."""
    found = frame.detections
    quaternions = [matrix_to_quaternion(rotation_matrix(a)) for a in angles]
    objects = []
    for k, (left, upper, right, lower) in enumerate(found.boxes.tolist()):
        item = {
            "box": {"x": left, "y": upper, "width": right - left, "height": lower - upper},
            **{name: float(v) for name, v in zip(_ANGLES, angles[k], strict=True)},
            "orientation": dict(zip("xyzw", map(float, quaternions[k]), strict=True)),
            "confidence": {name: float(v) for name, v in zip(_ANGLES, confidences[k], strict=True)},
        }
        if found.scores is not None:
            item["score"] = float(found.scores[k])
        if found.labels and found.labels[k]:
            item["label"] = found.labels[k]
        objects.append(item)
    message = frame.message
    return {
        "timestamp": time_json(message.stamp),
        "log_time": time_json(message.position.log_time),
        "publish_time": time_json(message.publish_time),
        "frame_id": message.frame_id,
        "topic": message.position.topic,
        "objects": objects,
    }


def annotated_image(frame: Frame, angles):
    """foxglove.CompressedImage (JPEG) of the frame with each object's predicted axes drawn at its box."""
    drawn = draw_viewpoints(frame.image, frame.detections.boxes, angles)
    ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(drawn, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise RuntimeError(f"JPEG encoding failed for {frame.message.position}")
    image = CompressedImage(frame_id=frame.message.frame_id, data=jpeg.tobytes(), format="jpeg")
    image.timestamp.FromNanoseconds(frame.message.stamp)
    return image


def annotated_topic(source_topic: str) -> str:
    """/camera/image -> /pcjax/annotated/camera/image."""
    return ANNOTATED_PREFIX + ("" if source_topic.startswith("/") else "/") + source_topic


class ViewpointsWriter:
    """Writes ObjectViewpoints and annotated images into an MCAP stream with the official writer's defaults."""

    def __init__(self, stream):
        self.writer = Writer(stream)
        self.writer.start(library=f"pcjax {MCAP_LIBRARY}")
        schema = self.writer.register_schema(
            VIEWPOINTS_SCHEMA_NAME, SchemaEncoding.JSONSchema, json.dumps(OBJECT_VIEWPOINTS_SCHEMA).encode()
        )
        self.viewpoints_channel = self.writer.register_channel(VIEWPOINTS_TOPIC, MessageEncoding.JSON, schema)
        self.image_schema = register_protobuf_schema(self.writer, CompressedImage)
        self.image_channels = {}
        self.sequence = Counter()
        self.finished = False

    def write(self, frame: Frame, angles, confidences) -> None:
        """The frame's ObjectViewpoints and annotated image, at its log and publish times."""
        source = frame.message.position.topic
        if source not in self.image_channels:
            topic = annotated_topic(source)
            self.image_channels[source] = self.writer.register_channel(
                topic, MessageEncoding.Protobuf, self.image_schema
            )
        times = {"log_time": frame.message.position.log_time, "publish_time": frame.message.publish_time}
        for channel, data in (
            (self.viewpoints_channel, json.dumps(viewpoints_message(frame, angles, confidences)).encode()),
            (self.image_channels[source], annotated_image(frame, angles).SerializeToString()),
        ):
            self.writer.add_message(channel, data=data, sequence=self.sequence[channel], **times)
            self.sequence[channel] += 1

    def add_metadata(self, name: str, data: dict) -> None:
        self.writer.add_metadata(name, {str(k): str(v) for k, v in data.items()})

    def finish(self) -> None:
        """Write the index and the summary (once)."""
        if not self.finished:
            self.writer.finish()
            self.finished = True


@contextlib.contextmanager
def open_output(path):
    """Yields a ViewpointsWriter into a temporary file beside `path`; on leaving, also by an exception, the MCAP is
    finished (index, summary), synced and renamed to `path` (pcjax.files.atomic_stream)."""
    with atomic_stream(path, commit_on_error=True) as stream:
        writer = ViewpointsWriter(stream)
        try:
            yield writer
        finally:
            writer.finish()


# ------------------------------------------------------------------------------------------------- the run


def check_topics(recording: Recording, path, image_topics, boxes_topic) -> None:
    """ValueError naming a requested topic the recording's summary does not have (no check without a summary)."""
    found = recording.topics()
    if found is None:
        return
    missing = [t for t in [*image_topics, *([boxes_topic] if boxes_topic else [])] if t not in found]
    if missing:
        listed = ", ".join(f"{t} ({n})" for t, n in sorted(found.items())) or "none"
        raise ValueError(f"{path}: no topic {', '.join(missing)} in the recording; its topics: {listed}")


def annotate_recording(
    params,
    state,
    source,
    out_path,
    *,
    image_topics,
    boxes_topic=None,
    max_skew_ms=50.0,
    image_size=224,
    batch_size=32,
    metadata=None,
    on_skip=None,
    progress=None,
) -> RunReport:
    """Viewpoints of the objects of every frame of `image_topics` in MCAP `source`, written to MCAP `out_path`.

    metadata: {name: {str: str}} records written first (weights, command line). progress: callable(done, total)
    per frame written (total estimated from the bytes read without an index). Returns the RunReport, also stored
    as the "pcjax.run" and "pcjax.skipped" metadata records. Raises ValueError before writing anything when the
    input is no MCAP or lacks a topic.
    """
    if batch_size < 1 or max_skew_ms < 0:
        raise ValueError(f"batch size must be >= 1 and max skew >= 0 ms, got {batch_size} and {max_skew_ms}")
    report = RunReport()
    with open(source, "rb") as file:
        try:
            recording = Recording(file)
        except (McapError, struct.error) as err:
            raise ValueError(f"{source}: not an MCAP file ({err!r})") from err
        check_topics(recording, source, image_topics, boxes_topic)
        counts = recording.topics()
        total = sum(counts[t] for t in image_topics) if counts is not None else None
        with open_output(out_path) as writer:
            for name, data in (metadata or {}).items():
                writer.add_metadata(name, data)
            try:
                frames = read_frames(
                    recording, image_topics, boxes_topic, max_skew_ms=max_skew_ms, report=report, on_skip=on_skip
                )
                for frame, angles, confidences in predict_frames(
                    params, state, frames, image_size=image_size, batch_size=batch_size
                ):
                    writer.write(frame, angles, confidences)
                    report.frames += 1
                    report.objects += len(angles)
                    if progress is not None:
                        progress(report.frames, frames_expected(report.frames, total, recording.fraction_read()))
                if progress is not None:
                    progress(report.frames, report.frames)
            finally:
                writer.add_metadata("pcjax.run", run_metadata(report, source, image_topics, boxes_topic, max_skew_ms))
                writer.add_metadata("pcjax.skipped", report.skipped_metadata())
    return report


def frames_expected(done: int, total: int | None, fraction_read: float) -> int:
    """Progress total while frames are still coming: the image messages of the summary, else `done` scaled up by
    the fraction of the file read; always more than `done`."""
    estimate = total if total is not None else round(done / max(fraction_read, 1e-9))
    return max(estimate, done + 1)


def run_metadata(report: RunReport, source, image_topics, boxes_topic, max_skew_ms) -> dict:
    """The "pcjax.run" metadata record: input, topics, counts, the cut and the exit code."""
    return {
        "input": os.path.abspath(source),
        "image_topics": json.dumps(list(image_topics)),
        "boxes_topic": boxes_topic or "",
        "max_skew_ms": max_skew_ms,
        "image_messages": report.image_messages,
        "frames": report.frames,
        "objects": report.objects,
        "unmatched_detections": report.unmatched_detections,
        "cut": report.cut or "",
        "exit_code": report.exit_code,
    }


# ------------------------------------------------------------------------------------------------- command line


def parse_args(argv):
    parser = argparse.ArgumentParser(
        prog="python -m pcjax.mcap_io",
        description="Predict object viewpoints on the images of an MCAP recording; write them, and the images with "
        "the viewpoints drawn, to an MCAP that Foxglove opens (docs/mcap.md).",
    )
    parser.add_argument("--weights", required=True, help="weights file, checkpoint folder or run folder")
    parser.add_argument("--mcap", required=True, help="input recording")
    parser.add_argument(
        "--image-topic", action="append", required=True, help="image topic (repeat for several cameras)"
    )
    parser.add_argument(
        "--boxes-topic", help="foxglove.ImageAnnotations or JSON detections topic (default: whole frame)"
    )
    parser.add_argument("--max-skew-ms", type=float, default=50.0, help="largest box-to-frame stamp difference")
    parser.add_argument("--out", required=True, help="output MCAP")
    parser.add_argument("--batch-size", type=int, default=32, help="crops per inference batch")
    parser.add_argument("--image-size", type=int, help="crop size (default: the weights' image_size, else 224)")
    return parser.parse_args(argv)


def main(argv=None) -> int:
    """The command line; returns the exit status (EXIT_*)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parse_args(argv)
    try:
        params, state, info = evaluation.load_weights(args.weights)
        weights_meta = model.read_metadata(info["source"]) if os.path.isfile(info["source"]) else {}
    except (ValueError, OSError) as err:
        print(f"error: {err}", file=sys.stderr)
        return EXIT_FAILED
    image_size = args.image_size or info["image_size"] or 224
    metadata = {
        "pcjax.weights": {
            **weights_meta,
            "path": os.path.abspath(info["source"]),
            "arch": info["arch"],
            "image_size": image_size,
        },
        "pcjax.command": {"argv": shlex.join(["python", "-m", "pcjax.mcap_io", *argv]), "cwd": os.getcwd()},
    }
    shown = Counter()

    def on_skip(error: MessageError):
        key = (error.position.topic, error.kind)
        shown[key] += 1
        if shown[key] <= 3:
            print(
                f"skipped: {error}" + (" (further ones are counted, not shown)" if shown[key] == 3 else ""),
                file=sys.stderr,
            )

    progress = Progress(0, label="mcap", unit="frames", skip_first=True)
    try:
        report = annotate_recording(
            params,
            state,
            args.mcap,
            args.out,
            image_topics=args.image_topic,
            boxes_topic=args.boxes_topic,
            max_skew_ms=args.max_skew_ms,
            image_size=image_size,
            batch_size=args.batch_size,
            metadata=metadata,
            on_skip=on_skip,
            progress=progress,
        )
    except (ValueError, OSError) as err:
        print(f"error: {err}", file=sys.stderr)
        return EXIT_FAILED
    print(summary_text(report, args.out), file=sys.stderr)
    return report.exit_code


def summary_text(report: RunReport, out_path) -> str:
    """Lines for the end of a run: what was written, skipped messages per topic and kind, the cut."""
    lines = [f"wrote {report.frames} frames, {report.objects} objects to {out_path}"]
    if report.unmatched_detections:
        lines.append(f"{report.unmatched_detections} boxes messages matched no frame")
    if report.skipped:
        lines.append(f"skipped {sum(report.skipped.values())} messages or boxes:")
        lines += [f"  {count:6d}  {key}" for key, count in sorted(report.skipped.items())]
    if report.image_messages == 0 and report.cut is None:
        lines.append("error: no messages on the image topics")
    if report.cut is not None:
        lines.append(f"input cut: {report.cut}")
    lines.append(f"exit status {report.exit_code}")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
