"""Output messages and the writer, into an MCAP with the official writer's defaults (chunked, zstd, indexed, summary).

For every frame: a pcjax.ObjectViewpoints JSON message (OBJECT_VIEWPOINTS_SCHEMA) on VIEWPOINTS_TOPIC; a
foxglove.ImageAnnotations on ANNOTATIONS_PREFIX + source topic, stamped with the source image's stamp so that Foxglove's
Image panel overlays it on the source topic; optionally the frame re-encoded as JPEG with the axes drawn
(foxglove.CompressedImage on ANNOTATED_PREFIX + source topic), and foxglove.FrameTransforms (one child frame per
object) on TRANSFORMS_TOPIC. docs/mcap.md, "Output"; the orientation is docs/conventions.md's "Poses in a camera's
optical frame".
"""

import contextlib
import json
from collections import Counter

import cv2
import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import LIBRARY_IDENTIFIER as MCAP_LIBRARY
from mcap.writer import Writer
from mcap_protobuf.schema import register_schema as register_protobuf_schema

from pcjax.drawing import AXIS_COLOURS, axis_endpoints, draw_viewpoints, rotation_matrix
from pcjax.files import atomic_stream
from pcjax.mcap.messages import _ANGLES, OBJECT_VIEWPOINTS_SCHEMA, VIEWPOINTS_SCHEMA_NAME, Frame
from pcjax.mcap.recording import time_json

VIEWPOINTS_TOPIC = "/pcjax/viewpoints"
ANNOTATIONS_PREFIX = "/pcjax/annotations"  # + the source image topic
ANNOTATED_PREFIX = "/pcjax/annotated"  # + the source image topic
TRANSFORMS_TOPIC = "/pcjax/transforms"
JPEG_QUALITY = 90
OPTICAL_FROM_VIEWER = np.diag([1.0, -1.0, -1.0])  # (x right, y up, z to the viewer) -> (x right, y down, z forward)
BOX_COLOUR = (1.0, 1.0, 0.0, 1.0)  # RGBA in [0, 1], as the annotated JPEG's box
TEXT_COLOUR, TEXT_BACKGROUND = (1.0, 1.0, 1.0, 1.0), (0.0, 0.0, 0.0, 0.6)
NO_FILL = (0.0, 0.0, 0.0, 0.0)  # set, not left out: the JSON form of the schema requires fill_color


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


def optical_rotation(angles_deg) -> np.ndarray:
    """(3,) azimuth, elevation, in-plane degrees -> (3, 3) float64 rotation of the object in the camera's optical frame
    (+x right, +y down, +z forward): diag(1, -1, -1)·R with R = Rz(i)·Rx(e - 90°)·Rz(-a)."""
    return OPTICAL_FROM_VIEWER @ rotation_matrix(angles_deg)


def viewpoints_message(frame: Frame, angles, confidences) -> dict:
    """A pcjax.ObjectViewpoints message (OBJECT_VIEWPOINTS_SCHEMA) for a frame and its predictions (degrees)."""
    found = frame.detections
    objects = []
    for k, (left, upper, right, lower) in enumerate(found.boxes.tolist()):
        quaternion = matrix_to_quaternion(optical_rotation(angles[k]))
        item = {
            "box": {"x": left, "y": upper, "width": right - left, "height": lower - upper},
            **{name: float(v) for name, v in zip(_ANGLES, angles[k], strict=True)},
            "orientation": dict(zip("xyzw", map(float, quaternion), strict=True)),
            "confidence": {name: float(v) for name, v in zip(_ANGLES, confidences[k], strict=True)},
        }
        if found.scores is not None:
            item["score"] = float(found.scores[k])
        if found.labels and found.labels[k]:
            item["label"] = found.labels[k]
        objects.append(item)
    message = frame.message
    return {
        "header": {"stamp": time_json(message.stamp), "frame_id": message.frame_id},
        "timestamp": time_json(message.stamp),
        "log_time": time_json(message.position.log_time),
        "publish_time": time_json(message.publish_time),
        "frame_id": message.frame_id,
        "topic": message.position.topic,
        "objects": objects,
    }


def object_label(frame: Frame, k: int, angles) -> str:
    """The text shown with object k: "[label] [score] a A° e E° i I°"."""
    found = frame.detections
    parts = [found.labels[k]] if found.labels and found.labels[k] else []
    if found.scores is not None:
        parts.append(f"{float(found.scores[k]):.2f}")
    parts.append("a {:.0f}° e {:.0f}° i {:.0f}°".format(*np.asarray(angles, np.float64)))
    return " ".join(parts)


def _colour(rgba) -> Color:
    return Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])


def image_annotations(frame: Frame, angles) -> ImageAnnotations:
    """foxglove.ImageAnnotations of a frame, stamped with the image's stamp: per object its box (LINE_LOOP, yellow),
    its axes projected from the box centre (one LINE_LIST, one segment per axis, x red, y green, z blue, the axes
    farther from the camera first) and a text label (object_label) above the box. Pixel coordinates (x right, y
    down, from the top-left corner of the image), as the boxes."""
    message = ImageAnnotations()
    message.timestamp.FromNanoseconds(frame.message.stamp)
    font_size = max(12.0, frame.image.shape[0] / 30)
    for k, box in enumerate(frame.detections.boxes):
        left, upper, right, lower = (float(v) for v in box)
        thickness = max(1.0, min(right - left, lower - upper) / 60)
        outline = message.points.add(type=PointsAnnotation.LINE_LOOP, thickness=thickness)
        for x, y in ((left, upper), (right, upper), (right, lower), (left, lower)):
            outline.points.add(x=x, y=y)
        outline.outline_color.CopyFrom(_colour(BOX_COLOUR))
        outline.fill_color.CopyFrom(_colour(NO_FILL))
        centre, ends, depths = axis_endpoints(box, angles[k])
        axes = message.points.add(type=PointsAnnotation.LINE_LIST, thickness=thickness + 1)
        for axis in np.argsort(depths):  # farthest first: nearer axes are drawn over them
            axes.points.add(x=float(centre[0]), y=float(centre[1]))
            axes.points.add(x=float(ends[axis][0]), y=float(ends[axis][1]))
            axes.outline_colors.append(_colour([c / 255 for c in AXIS_COLOURS[axis]] + [1.0]))
        axes.outline_color.CopyFrom(_colour(BOX_COLOUR))
        axes.fill_color.CopyFrom(_colour(NO_FILL))
        text = message.texts.add(text=object_label(frame, k, angles[k]), font_size=font_size)
        text.position.x, text.position.y = left, max(upper - 2, font_size)
        text.text_color.CopyFrom(_colour(TEXT_COLOUR))
        text.background_color.CopyFrom(_colour(TEXT_BACKGROUND))
        for annotation in (outline, axes, text):
            annotation.timestamp.FromNanoseconds(frame.message.stamp)
    return message


def box_ray(box, k_matrix) -> np.ndarray:
    """(3,) direction (x, y, 1) in the optical frame of the ray through a box's centre, for intrinsics K (pixel
    centres on integers: the centre of box (left, upper, right, lower) is at ((l + r)/2 - 0.5, (u + b)/2 - 0.5));
    lens distortion is not undone."""
    left, upper, right, lower = (float(v) for v in box)
    pixel = np.array([(left + right) / 2 - 0.5, (upper + lower) / 2 - 0.5, 1.0])
    return np.linalg.solve(np.asarray(k_matrix, np.float64), pixel)


def object_frame_id(frame_id: str, k: int) -> str:
    """Name of object k's child frame: "<frame_id>/pcjax_object_<k>"."""
    return f"{frame_id}/pcjax_object_{k}"


def frame_transforms(frame: Frame, angles, depth_m: float) -> FrameTransforms:
    """foxglove.FrameTransforms of a frame with a calibration: per object a child frame of frame_id at depth_m
    metres along the ray through its box centre (z = depth_m in the optical frame), rotated by optical_rotation."""
    message = FrameTransforms()
    for k, box in enumerate(frame.detections.boxes):
        transform = message.transforms.add(
            parent_frame_id=frame.message.frame_id, child_frame_id=object_frame_id(frame.message.frame_id, k)
        )
        transform.timestamp.FromNanoseconds(frame.message.stamp)
        x, y, z = depth_m * box_ray(box, frame.calibration.k)
        transform.translation.x, transform.translation.y, transform.translation.z = float(x), float(y), float(z)
        qx, qy, qz, qw = matrix_to_quaternion(optical_rotation(angles[k]))
        transform.rotation.x, transform.rotation.y, transform.rotation.z, transform.rotation.w = qx, qy, qz, qw
    return message


def annotated_image(frame: Frame, angles) -> CompressedImage:
    """foxglove.CompressedImage (JPEG) of the frame with each object's predicted axes drawn at its box."""
    drawn = draw_viewpoints(frame.image, frame.detections.boxes, angles)
    ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(drawn, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise RuntimeError(f"JPEG encoding failed for {frame.message.position}")
    image = CompressedImage(frame_id=frame.message.frame_id, data=jpeg.tobytes(), format="jpeg")
    image.timestamp.FromNanoseconds(frame.message.stamp)
    return image


def _prefixed(prefix: str, source_topic: str) -> str:
    return prefix + ("" if source_topic.startswith("/") else "/") + source_topic


def annotations_topic(source_topic: str) -> str:
    """/camera/image -> /pcjax/annotations/camera/image."""
    return _prefixed(ANNOTATIONS_PREFIX, source_topic)


def annotated_topic(source_topic: str) -> str:
    """/camera/image -> /pcjax/annotated/camera/image."""
    return _prefixed(ANNOTATED_PREFIX, source_topic)


class ViewpointsWriter:
    """Writes a run's output messages into an MCAP stream with the official writer's defaults. Every channel is
    registered up front: viewpoints, and per image topic the annotations (and the annotated JPEGs when
    annotated_images); the transforms when depth_m is given (written for frames that have a calibration)."""

    def __init__(self, stream, image_topics, *, annotated_images: bool = False, depth_m: float | None = None):
        self.writer = Writer(stream)
        self.writer.start(library=f"pcjax {MCAP_LIBRARY}")
        schema = self.writer.register_schema(
            VIEWPOINTS_SCHEMA_NAME, SchemaEncoding.JSONSchema, json.dumps(OBJECT_VIEWPOINTS_SCHEMA).encode()
        )
        self.viewpoints_channel = self.writer.register_channel(VIEWPOINTS_TOPIC, MessageEncoding.JSON, schema)
        protobuf = {}

        def channel(topic, message_class):
            if message_class not in protobuf:
                protobuf[message_class] = register_protobuf_schema(self.writer, message_class)
            return self.writer.register_channel(topic, MessageEncoding.Protobuf, protobuf[message_class])

        self.annotation_channels = {t: channel(annotations_topic(t), ImageAnnotations) for t in image_topics}
        self.image_channels = (
            {t: channel(annotated_topic(t), CompressedImage) for t in image_topics} if annotated_images else {}
        )
        self.depth_m = depth_m
        self.transforms_channel = channel(TRANSFORMS_TOPIC, FrameTransforms) if depth_m is not None else None
        self.sequence = Counter()
        self.finished = False

    def write(self, frame: Frame, angles, confidences) -> None:
        """The frame's output messages, each at the source message's log and publish times."""
        source = frame.message.position.topic
        messages = [
            (self.viewpoints_channel, json.dumps(viewpoints_message(frame, angles, confidences)).encode()),
            (self.annotation_channels[source], image_annotations(frame, angles).SerializeToString()),
        ]
        if self.image_channels:
            messages.append((self.image_channels[source], annotated_image(frame, angles).SerializeToString()))
        if self.transforms_channel is not None and frame.calibration is not None and frame.message.frame_id:
            transforms = frame_transforms(frame, angles, self.depth_m)
            messages.append((self.transforms_channel, transforms.SerializeToString()))
        times = {"log_time": frame.message.position.log_time, "publish_time": frame.message.publish_time}
        for channel, data in messages:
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
def open_output(path, image_topics, **options):
    """Yields a ViewpointsWriter (options: its keyword arguments) into a temporary file beside `path`; when the block
    ends the MCAP is finished (index, summary), synced and renamed to `path`. If the block raises, the temporary file
    is deleted and `path` is untouched (pcjax.files.atomic_stream)."""
    with atomic_stream(path) as stream:
        writer = ViewpointsWriter(stream, image_topics, **options)
        yield writer
        writer.finish()
