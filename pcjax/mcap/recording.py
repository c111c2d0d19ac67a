"""Reading MCAP recordings in log-time order, in bounded memory, and the errors that name where a message is.

With an index (a summary with chunk indexes) the official SeekingReader merges the chunks; without one (a recording
cut before its summary) the records are streamed in file order and re-ordered across neighbouring chunks
(docs/mcap.md, "Input").
"""

import dataclasses
import heapq
import itertools
import os
import struct
from collections import Counter
from collections.abc import Iterable, Iterator

from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, Message, Schema
from mcap.stream_reader import StreamReader, breakup_chunk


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
