"""Output messages and the writer: pcjax.ObjectViewpoints (JSON), and the frame with the viewpoints drawn
(foxglove.CompressedImage), into an MCAP with the official writer's defaults (chunked, zstd, indexed, summary).

The output goes to a temporary file beside the target, renamed at the end (pcjax.files.atomic_stream).
"""

import contextlib
import json
from collections import Counter

import cv2
import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import LIBRARY_IDENTIFIER as MCAP_LIBRARY
from mcap.writer import Writer
from mcap_protobuf.schema import register_schema as register_protobuf_schema

from pcjax.drawing import draw_viewpoints, rotation_matrix
from pcjax.files import atomic_stream
from pcjax.mcap.messages import _ANGLES, OBJECT_VIEWPOINTS_SCHEMA, VIEWPOINTS_SCHEMA_NAME, Frame
from pcjax.mcap.recording import time_json

VIEWPOINTS_TOPIC = "/pcjax/viewpoints"
ANNOTATED_PREFIX = "/pcjax/annotated"  # + the source image topic
JPEG_QUALITY = 90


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
