"""Reading MCAP recordings in log-time order, in bounded memory, and the errors that name where a message is.

With an index (a summary with chunk indexes) the chunks are read one at a time through it, in order of their first
log time, and a chunk that fails its CRC or decompression is skipped (ChunkSkipped); without one (a recording cut
before its summary) the records are streamed in file order and re-ordered across neighbouring chunks, and a cut or
corrupt record ends the reading (RecordingCut). docs/mcap.md, "Input" and "Bad input".
"""

import dataclasses
import heapq
import io
import itertools
import math
import os
import struct
from collections import Counter
from collections.abc import Iterable, Iterator

from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, Message, MessageIndex, Schema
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

    @property
    def key(self) -> str:
        """The skip summary's category: "<topic>: <kind>"."""
        return f"{self.position.topic}: {self.kind}"


class RecordingCut(ValueError):
    """The input ends inside a record, or is corrupt, at some byte: nothing after it can be read."""


@dataclasses.dataclass(frozen=True)
class ChunkSkipped:
    """A chunk of an indexed recording that could not be read (CRC, decompression, record layout) and was skipped.

    number: 1-based, in file order, of `count` chunks; offset, length: bytes; start, end: its log times (ns, from the
    chunk index); messages: how many messages of the requested topics it held (from its message indexes; None when
    those cannot be read either); error: what failed."""

    number: int
    count: int
    offset: int
    length: int
    start: int
    end: int
    messages: int | None
    error: str

    key = "corrupt chunk"  # the skip summary's category

    def __str__(self) -> str:
        held = "an unknown number of" if self.messages is None else str(self.messages)
        return (
            f"chunk {self.number} of {self.count} (bytes {self.offset} to {self.offset + self.length}, log times "
            f"{format_time(self.start)} to {format_time(self.end)}, {held} messages of the requested topics) is "
            f"corrupt: {self.error}"
        )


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

    With an index (summary with chunk indexes) the chunks holding the topics are read one at a time, in order of
    their first log time, and merged (a chunk that cannot be read is skipped and reported); without one (a recording
    cut before its summary) the records are streamed in file order and re-ordered across neighbouring chunks, and a
    cut or corrupt record raises RecordingCut after every message read before it.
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

    def messages(self, topics, on_chunk_skipped=None) -> Iterator[tuple]:
        """(schema or None, channel, message) of the topics in log-time order. on_chunk_skipped(ChunkSkipped) is
        called for each chunk of an indexed file that cannot be read."""
        topics = set(topics)
        if self.summary is not None:
            return _merge(self._indexed_batches(topics, on_chunk_skipped or (lambda skipped: None)))
        return merge_in_log_time(self._streamed_batches(topics))

    def _indexed_batches(self, topics, on_chunk_skipped):
        """(messages of one chunk, floor) in order of the chunks' first log time; floor: the next chunk's first log
        time, below which no later chunk holds a message."""
        summary = self.summary
        wanted = {cid for cid, channel in summary.channels.items() if channel.topic in topics}
        in_file_order = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
        numbers = {c.chunk_start_offset: k + 1 for k, c in enumerate(in_file_order)}
        chunks = [
            c
            for c in sorted(in_file_order, key=lambda c: (c.message_start_time, c.chunk_start_offset))
            if not c.message_index_offsets or wanted & c.message_index_offsets.keys()
        ]
        for k, index in enumerate(chunks):
            floor = chunks[k + 1].message_start_time if k + 1 < len(chunks) else math.inf
            try:
                batch = [
                    (summary.schemas.get(channel.schema_id), channel, record)
                    for record in self._chunk_records(index)
                    if isinstance(record, Message) and (channel := summary.channels[record.channel_id]).topic in topics
                ]
            except Exception as err:  # any failure inside a chunk: corrupt data (zstd, CRC, record layout)
                on_chunk_skipped(
                    ChunkSkipped(
                        numbers[index.chunk_start_offset],
                        len(in_file_order),
                        index.chunk_start_offset,
                        index.chunk_length,
                        index.message_start_time,
                        index.message_end_time,
                        self._indexed_count(index, wanted),
                        f"{type(err).__name__}: {err}".splitlines()[0],
                    )
                )
                batch = []
            yield batch, floor

    def _chunk_records(self, index) -> list:
        """The records of the chunk at a chunk index, read within the bytes the index gives it; raises on a chunk
        whose CRC, compression, layout or channels do not agree with the index."""
        self.file.seek(index.chunk_start_offset)
        data = self.file.read(index.chunk_length)
        if len(data) != index.chunk_length:
            raise ValueError(f"the chunk ends past the end of the file ({self.size} bytes)")
        if data[0] != Opcode.CHUNK or int.from_bytes(data[1:9], "little") != index.chunk_length - 9:
            raise ValueError("no chunk record where the index puts one")
        chunk = Chunk.read(ReadDataStream(io.BytesIO(data[9:])))
        if (chunk.compression, chunk.uncompressed_size) != (index.compression, index.uncompressed_size):
            raise ValueError("the chunk's header disagrees with its index")
        records = breakup_chunk(chunk, validate_crc=True)
        unknown = {r.channel_id for r in records if isinstance(r, Message)} - self.summary.channels.keys()
        if unknown:
            raise ValueError(f"messages of unknown channel ids {sorted(unknown)}")
        return records

    def _indexed_count(self, index, wanted) -> int | None:
        """Messages of the wanted channels in a chunk, from its message index records; None if any is unreadable."""
        try:
            total = 0
            for channel_id, offset in index.message_index_offsets.items():
                if channel_id in wanted:
                    self.file.seek(offset)
                    head = self.file.read(9)
                    if len(head) != 9 or head[0] != Opcode.MESSAGE_INDEX:
                        return None
                    total += len(MessageIndex.read(ReadDataStream(self.file)).records)
            return total
        except Exception:  # a corrupt index record: the count is unknown
            return None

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
    """(schema, channel, message) of consecutive batches (chunks, in file order) in log-time order, holding a message
    only while a later batch may still hold an earlier one (each batch's earliest message sets how far the merge
    can go: a guess, for files without an index). A RecordingCut from `batches` is raised after every message read
    before it."""
    return _merge((batch, min(item[2].log_time for item in batch)) for batch in batches if batch)


def _merge(batches: Iterable[tuple]) -> Iterator[tuple]:
    """Items of (batch, floor) pairs in log-time order; floor: no later batch holds an item logged before it."""
    heap, order = [], itertools.count()
    try:
        for batch, floor in batches:
            for item in batch:
                heapq.heappush(heap, (item[2].log_time, next(order), item))
            while heap and heap[0][0] < floor:
                yield heapq.heappop(heap)[2]
    except RecordingCut:
        while heap:
            yield heapq.heappop(heap)[2]
        raise
    while heap:
        yield heapq.heappop(heap)[2]
