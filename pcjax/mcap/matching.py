"""Boxes matched to frames by timestamp, and the boxes a frame can use.

A boxes message whose stamp equals a frame's belongs to it; otherwise to the frame with the nearest stamp within
max_skew_ms. Frames wait BOX_DELAY_MS of log time for boxes that arrive late (docs/mcap.md, "Matching boxes to
frames").
"""

import dataclasses
from collections import deque
from collections.abc import Iterable, Iterator

import numpy as np

from pcjax.inference import check_boxes
from pcjax.mcap.messages import Calibration, Detections, FrameMessage

BOX_DELAY_MS = 1000.0  # how long (log time) after a frame its boxes may still arrive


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


class CalibrationTrack:
    """Calibration messages kept for the frames they apply to. A frame's calibration is the one of its frame_id (or
    with an empty frame_id) whose stamp equals the frame's, else the latest such logged at or before the frame; None
    if there is none. Per frame_id, those logged within horizon_ns of the latest message read, and the one before
    them, are kept."""

    def __init__(self, horizon_ns: int):
        self.horizon_ns = horizon_ns
        self.kept: dict[str, deque] = {}  # frame_id -> calibrations in log-time order

    def add(self, calibration: Calibration, now: int) -> None:
        kept = self.kept.setdefault(calibration.frame_id, deque())
        kept.append(calibration)
        while len(kept) > 1 and kept[1].position.log_time < now - self.horizon_ns:
            kept.popleft()

    def at(self, frame: FrameMessage) -> Calibration | None:
        mine = [c for frame_id, kept in self.kept.items() if frame_id in ("", frame.frame_id) for c in kept]
        exact = [c for c in mine if c.stamp == frame.stamp]
        before = [c for c in mine if c.position.log_time <= frame.position.log_time]
        found = exact or before
        return max(found, key=lambda c: c.position.log_time) if found else None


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
