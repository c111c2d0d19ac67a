"""A whole run: frames read and matched, predicted in batches across frames, written; and its report.

annotate_recording is the library entry point (docs/mcap.md, "From Python"); `python -m pcjax.mcap` wraps it.
"""

import dataclasses
import json
import os
import struct
from collections import Counter
from collections.abc import Iterable, Iterator

import cv2
import numpy as np
from mcap.exceptions import McapError

from pcjax.data import preprocess_crop
from pcjax.inference import predict_crops
from pcjax.mcap.matching import BOX_DELAY_MS, BoxMatcher, valid_boxes, whole_frame
from pcjax.mcap.messages import Frame, FrameMessage, MessageParser
from pcjax.mcap.recording import MessageError, Position, Recording, RecordingCut
from pcjax.mcap.writing import open_output

EXIT_OK = 0  # every message of the requested topics was processed
EXIT_FAILED = 1  # nothing processed: bad weights, not an MCAP, missing topic, no image messages
EXIT_USAGE = 2  # bad command line (argparse)
EXIT_SKIPPED = 3  # some messages (or boxes) were skipped; the output holds all the others
EXIT_CUT = 4  # the input is truncated or corrupt; the output holds the frames read before the cut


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
