"""A whole run: frames read and matched, predicted in batches across frames, written; and its report.

annotate_recording is the library entry point (docs/mcap.md, "From Python"); `python -m pcjax.mcap` wraps it. The
exit codes are recorded in the output's "pcjax.run" metadata, so they are part of the file format (docs/mcap.md,
"Exit status").
"""

import dataclasses
import json
import os
import signal
import struct
from collections import Counter
from collections.abc import Callable, Iterable, Iterator

import cv2
import numpy as np
from mcap.exceptions import McapError

from pcjax import limits
from pcjax.data import preprocess_crop
from pcjax.inference import predict_crops
from pcjax.mcap.matching import BOX_DELAY_MS, BoxMatcher, CalibrationTrack, valid_boxes, whole_frame
from pcjax.mcap.messages import Calibration, Frame, FrameMessage, MessageParser
from pcjax.mcap.recording import ChunkSkipped, MessageError, Position, Recording, RecordingCut
from pcjax.mcap.writing import open_output

EXIT_OK = 0  # every message of the requested topics was processed
EXIT_FAILED = 1  # no frame written (no output), or the run failed part-way (the output holds the frames before it)
EXIT_USAGE = 2  # bad command line
EXIT_SKIPPED = 3  # some messages, boxes or chunks were skipped; the output holds all the others
EXIT_CUT = 4  # the input is truncated or corrupt; the output holds the frames read before the cut
# interrupted by signal s (SIGINT, SIGTERM): 128 + s (130, 143), as a shell reports it


def signal_name(signum: int) -> str:
    """2 -> "SIGINT"."""
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


@dataclasses.dataclass
class RunReport:
    """What a run did: frames and objects written, skipped messages per "topic: kind" (and corrupt chunks), the cut,
    the signal that interrupted it and the error that stopped it, if any."""

    image_messages: int = 0
    frames: int = 0
    objects: int = 0
    skipped: Counter = dataclasses.field(default_factory=Counter)
    first_skipped: dict = dataclasses.field(default_factory=dict)
    unmatched_detections: int = 0
    cut: str | None = None
    chunks_skipped: int = 0
    messages_lost: int = 0  # messages of the requested topics in the skipped chunks (where their index tells)
    frames_without_calibration: int = 0
    interrupted: int | None = None  # signal number
    error: str | None = None

    def skip(self, error: MessageError | ChunkSkipped) -> None:
        self.skipped[error.key] += 1
        self.first_skipped.setdefault(error.key, str(error))
        if isinstance(error, ChunkSkipped):
            self.chunks_skipped += 1
            self.messages_lost += error.messages or 0

    @property
    def exit_code(self) -> int:
        if self.interrupted is not None:
            return 128 + self.interrupted
        if self.error is not None or self.frames == 0:
            return EXIT_FAILED
        if self.cut is not None:
            return EXIT_CUT
        return EXIT_SKIPPED if self.skipped else EXIT_OK

    def no_frames_reason(self) -> str:
        """Why a run wrote no frame, in words."""
        if self.interrupted is not None:
            return f"interrupted by {signal_name(self.interrupted)} before the first frame"
        if self.image_messages == 0:
            return "no messages on the image topics" + (f" before the cut ({self.cut})" if self.cut else "")
        return f"none of the {self.image_messages} image messages gave a frame (all skipped: see above)"

    def skipped_metadata(self) -> dict:
        """str -> str: the total, and per "topic: kind" the count and the first message's error."""
        out = {"total": str(sum(self.skipped.values()))}
        for key, count in sorted(self.skipped.items()):
            out[key] = str(count)
            out[f"{key} (first)"] = self.first_skipped[key]
        return out


class NoFrames(ValueError):
    """A run that wrote no frame (so no output file); report: its RunReport."""

    def __init__(self, report: RunReport):
        super().__init__(f"no frame written, so no output: {report.no_frames_reason()}")
        self.report = report


def read_frames(
    recording: Recording,
    image_topics,
    boxes_topic=None,
    *,
    calibration_topic=None,
    max_skew_ms: float = 50.0,
    report: RunReport,
    on_skip=None,
    box_delay_ms: float = BOX_DELAY_MS,
    stop: Callable[[], int | None] | None = None,
) -> Iterator[Frame]:
    """Frames of the image topics in log-time order, decoded, with their boxes (the whole image without a boxes
    topic) and their calibration (with a calibration topic). Skipped messages and chunks and a cut go into `report`
    (and to on_skip(MessageError or ChunkSkipped)); a cut ends the frames. stop(): checked before each message; a
    signal number ends the reading there (report.interrupted), and the frames read so far still come out."""
    parse = MessageParser(image_topics, calibration_topic)
    matcher = BoxMatcher(round(max_skew_ms * 1e6), round(box_delay_ms * 1e6))
    calibrations = CalibrationTrack(2 * round(box_delay_ms * 1e6))
    topics = [*image_topics, *(t for t in (boxes_topic, calibration_topic) if t)]
    wait = boxes_topic is not None or calibration_topic is not None  # for boxes or calibrations logged after a frame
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
            calibration = calibrations.at(frame) if calibration_topic else None
            if calibration is not None and (calibration.height, calibration.width) != image.shape[:2]:
                calibration = None  # a calibration of another image size (binning, another camera) does not apply
            if calibration_topic and calibration is None:
                report.frames_without_calibration += 1
            yield Frame(frame, image, found, calibration)

    try:
        for schema, channel, message in recording.messages(topics, on_chunk_skipped=skip):
            if stop is not None and (signum := stop()) is not None:
                report.interrupted = signum
                break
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
            elif isinstance(parsed, Calibration):
                calibrations.add(parsed, message.log_time)
            else:
                matcher.add_detections(parsed)
            yield from decoded(matcher.ready(message.log_time, flush=not wait))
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


def check_topics(recording: Recording, path, topics) -> None:
    """ValueError naming a requested topic the recording's summary does not have (no check without a summary)."""
    found = recording.topics()
    if found is None:
        return
    missing = [t for t in topics if t not in found]
    if missing:
        listed = ", ".join(f"{t} ({n})" for t, n in sorted(found.items())) or "none"
        raise ValueError(f"{path}: no topic {', '.join(missing)} in the recording; its topics: {listed}")


def check_output_path(out_path, inputs: dict) -> None:
    """ValueError if the output path is one of the inputs ({option: path}; after resolving symlinks, or the same
    file by another name) or an existing folder: checked before any work, so an input is never overwritten."""
    for option, path in inputs.items():
        if path is None:
            continue
        same = os.path.realpath(out_path) == os.path.realpath(path)
        if not same and os.path.exists(out_path) and os.path.exists(path):
            same = os.path.samefile(out_path, path)
        if same:
            raise ValueError(f"--out {out_path} is the input {option} {path}: choose another output path")
    if os.path.isdir(out_path):
        raise ValueError(f"--out {out_path} is a folder: give the output file's path")


def check_settings(*, image_topics, batch_size, max_skew_ms, image_size, calibration_topic, depth_m) -> None:
    """ValueError naming the first setting out of range (pcjax.limits' rules: they cross from the command line or
    a caller)."""
    if not image_topics:
        raise ValueError("no image topic given")
    limits.check_number(batch_size, "batch size", low=1, integer=True)
    limits.check_number(image_size, "image size", low=1, integer=True)
    limits.check_number(max_skew_ms, "max skew (ms)", low=0)
    if depth_m is not None:
        limits.check_number(depth_m, "depth (m)", above=0)
    if (calibration_topic is None) != (depth_m is None):
        raise ValueError("a calibration topic and a depth go together (the transforms need both)")


def annotate_recording(
    params,
    state,
    source,
    out_path,
    *,
    image_topics,
    boxes_topic=None,
    calibration_topic=None,
    depth_m=None,
    annotated_images=False,
    max_skew_ms=50.0,
    image_size=224,
    batch_size=32,
    metadata=None,
    on_skip=None,
    progress=None,
    stop=None,
    report=None,
) -> RunReport:
    """Viewpoints of the objects of every frame of `image_topics` in MCAP `source`, written to MCAP `out_path`.

    calibration_topic and depth_m (metres): also foxglove.FrameTransforms, one child frame per object.
    annotated_images: also the frames as JPEG with the axes drawn. metadata: {name: {str: str}} records written
    first (weights, command line). progress: callable(done, total) per frame written (total estimated from the
    bytes read without an index). stop: callable() -> signal number or None, checked before each message: a number
    ends the run after the frames read so far (read_frames). report: a RunReport to fill (so that a caller sees
    it when an exception is raised). Returns the RunReport, also stored as the "pcjax.run" and "pcjax.skipped"
    metadata records.

    Raises ValueError before writing anything when a setting is out of range, out_path is the input, the input is no
    MCAP or lacks a topic; NoFrames (a ValueError) when no frame was written, leaving no output. An exception in the
    middle of the run is raised after the output is written with the frames before it (its "pcjax.run" record
    names the error, exit code 1); a KeyboardInterrupt leaves no output. The temporary file never stays behind.
    """
    check_settings(
        image_topics=image_topics,
        batch_size=batch_size,
        max_skew_ms=max_skew_ms,
        image_size=image_size,
        calibration_topic=calibration_topic,
        depth_m=depth_m,
    )
    check_output_path(out_path, {"--mcap": source})
    report, failure = RunReport() if report is None else report, None
    with open(source, "rb") as file:
        try:
            recording = Recording(file)
        except (McapError, struct.error) as err:
            raise ValueError(f"{source}: not an MCAP file ({err!r})") from err
        check_topics(recording, source, [*image_topics, *(t for t in (boxes_topic, calibration_topic) if t)])
        counts = recording.topics()
        total = sum(counts[t] for t in image_topics) if counts is not None else None
        with open_output(out_path, image_topics, annotated_images=annotated_images, depth_m=depth_m) as writer:
            for name, data in (metadata or {}).items():
                writer.add_metadata(name, data)
            try:
                frames = read_frames(
                    recording,
                    image_topics,
                    boxes_topic,
                    calibration_topic=calibration_topic,
                    max_skew_ms=max_skew_ms,
                    report=report,
                    on_skip=on_skip,
                    stop=stop,
                )
                for frame, angles, confidences in predict_frames(
                    params, state, frames, image_size=image_size, batch_size=batch_size
                ):
                    writer.write(frame, angles, confidences)
                    report.frames += 1
                    report.objects += len(angles)
                    if progress is not None:
                        progress(report.frames, frames_expected(report.frames, total, recording.fraction_read()))
                if progress is not None and report.frames:
                    progress(report.frames, report.frames)
            except Exception as err:  # kept and raised below, after the frames before it are written
                failure = err
                report.error = f"{type(err).__name__}: {err}".splitlines()[0]
            settings = {
                "source": source,
                "image_topics": image_topics,
                "boxes_topic": boxes_topic,
                "calibration_topic": calibration_topic,
                "depth_m": depth_m,
                "annotated_images": annotated_images,
                "max_skew_ms": max_skew_ms,
            }
            writer.add_metadata("pcjax.run", run_metadata(report, **settings))
            writer.add_metadata("pcjax.skipped", report.skipped_metadata())
            if report.frames == 0:  # leaves no output: the temporary file is deleted
                raise failure if failure is not None else NoFrames(report)
    if failure is not None:
        raise failure
    return report


def frames_expected(done: int, total: int | None, fraction_read: float) -> int:
    """Progress total while frames are still coming: the image messages of the summary, else `done` scaled up by
    the fraction of the file read; always more than `done`."""
    estimate = total if total is not None else round(done / max(fraction_read, 1e-9))
    return max(estimate, done + 1)


def run_metadata(report: RunReport, *, source, image_topics, boxes_topic, calibration_topic, depth_m,
                 annotated_images, max_skew_ms) -> dict:  # fmt: skip
    """The "pcjax.run" metadata record: input, settings, counts, the cut, the interruption, the error and the exit
    code (the process's own)."""
    return {
        "input": os.path.abspath(source),
        "image_topics": json.dumps(list(image_topics)),
        "boxes_topic": boxes_topic or "",
        "calibration_topic": calibration_topic or "",
        "depth_m": "" if depth_m is None else depth_m,
        "annotated_images": json.dumps(bool(annotated_images)),
        "max_skew_ms": max_skew_ms,
        "image_messages": report.image_messages,
        "frames": report.frames,
        "objects": report.objects,
        "unmatched_detections": report.unmatched_detections,
        "chunks_skipped": report.chunks_skipped,
        "frames_without_calibration": report.frames_without_calibration,
        "cut": report.cut or "",
        "interrupted": json.dumps(report.interrupted is not None),
        "signal": "" if report.interrupted is None else signal_name(report.interrupted),
        "error": report.error or "",
        "exit_code": report.exit_code,
    }


def summary_text(report: RunReport, out_path) -> str:
    """Lines for the end of a run: what was written, skipped messages per topic and kind, the cut, the signal."""
    lines = [f"wrote {report.frames} frames, {report.objects} objects to {out_path}"]
    if report.unmatched_detections:
        lines.append(f"{report.unmatched_detections} boxes messages matched no frame")
    if report.frames_without_calibration:
        lines.append(f"{report.frames_without_calibration} frames had no calibration of their size: no transforms")
    if report.skipped:
        lines.append(f"skipped {sum(report.skipped.values())} messages, boxes or chunks:")
        lines += [f"  {count:6d}  {key}" for key, count in sorted(report.skipped.items())]
    if report.chunks_skipped:
        lines.append(f"the skipped chunks held {report.messages_lost} messages of the requested topics")
    if report.cut is not None:
        lines.append(f"input cut: {report.cut}")
    if report.interrupted is not None:
        lines.append(f"interrupted by {signal_name(report.interrupted)}: stopped after the frames read before it")
    lines.append(f"exit status {report.exit_code}")
    return "\n".join(lines)
