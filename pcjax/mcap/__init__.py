"""Viewpoints of the objects in robot recordings: MCAP in (ROS 2 or Foxglove images, optional boxes), MCAP out.

    python -m pcjax.mcap --weights W --mcap in.mcap --image-topic /camera/image --out out.mcap

docs/mcap.md describes the inputs, the outputs and what Foxglove shows of them. The modules, in the order data
flows through them: recording (reading, in log-time order), messages (parsing images and boxes; the JSON schemas),
matching (boxes to frames), run (the whole run and its report), writing (output messages and the writer), and
__main__ (the command line).
"""

try:  # the `mcap` extra
    import foxglove_schemas_protobuf  # noqa: F401
    import mcap_protobuf  # noqa: F401
    import mcap_ros2  # noqa: F401
except ImportError as err:
    raise ImportError(f"pcjax.mcap needs the mcap extra: pip install 'pcjax[mcap]' ({err})") from err

from pcjax.mcap.matching import BOX_DELAY_MS, BoxMatcher, CalibrationTrack, match_detections, valid_boxes
from pcjax.mcap.messages import (
    DETECTIONS_SCHEMA,
    DETECTIONS_SCHEMA_NAME,
    OBJECT_VIEWPOINTS_SCHEMA,
    VIEWPOINTS_SCHEMA_NAME,
    Calibration,
    Detections,
    Frame,
    FrameMessage,
    MessageParser,
)
from pcjax.mcap.recording import ChunkSkipped, MessageError, Position, Recording, RecordingCut, merge_in_log_time
from pcjax.mcap.run import (
    EXIT_CUT,
    EXIT_FAILED,
    EXIT_OK,
    EXIT_SKIPPED,
    EXIT_USAGE,
    NoFrames,
    RunReport,
    annotate_recording,
    predict_frames,
    read_frames,
)
from pcjax.mcap.writing import (
    ANNOTATED_PREFIX,
    ANNOTATIONS_PREFIX,
    TRANSFORMS_TOPIC,
    VIEWPOINTS_TOPIC,
    ViewpointsWriter,
    annotated_topic,
    annotations_topic,
    matrix_to_quaternion,
    object_frame_id,
    open_output,
    optical_rotation,
)

__all__ = [
    "ANNOTATED_PREFIX",
    "ANNOTATIONS_PREFIX",
    "BOX_DELAY_MS",
    "DETECTIONS_SCHEMA",
    "DETECTIONS_SCHEMA_NAME",
    "EXIT_CUT",
    "EXIT_FAILED",
    "EXIT_OK",
    "EXIT_SKIPPED",
    "EXIT_USAGE",
    "OBJECT_VIEWPOINTS_SCHEMA",
    "TRANSFORMS_TOPIC",
    "VIEWPOINTS_SCHEMA_NAME",
    "VIEWPOINTS_TOPIC",
    "BoxMatcher",
    "Calibration",
    "CalibrationTrack",
    "ChunkSkipped",
    "Detections",
    "Frame",
    "FrameMessage",
    "MessageError",
    "MessageParser",
    "NoFrames",
    "Position",
    "Recording",
    "RecordingCut",
    "RunReport",
    "ViewpointsWriter",
    "annotate_recording",
    "annotated_topic",
    "annotations_topic",
    "match_detections",
    "matrix_to_quaternion",
    "merge_in_log_time",
    "object_frame_id",
    "open_output",
    "optical_rotation",
    "predict_frames",
    "read_frames",
    "valid_boxes",
]
