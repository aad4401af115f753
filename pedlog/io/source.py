"""Open an MCAP log read-only: its channels, camera and calibration channels, and its raw messages in log-time order.

An indexed log's summary is read through mcap's SeekingReader, and its chunks in log-time order, one chunk or a few
in memory at a time. Logs without a usable summary (unindexed, cut off when the recorder was killed, or whose summary
fails its CRC) are read by a linear scan in file order that stops at the first damaged record and says in
`LogSource.damage` where it stopped and what was recovered. The records themselves are read by pedlog.io.mcap_records,
which checks record and chunk sizes against the file size and a limit before anything is allocated: a corrupted
length field must not turn into a multi-gigabyte read.

Damage is isolated where the log allows it: a chunk that does not decompress or fails its CRC is skipped, and every
other chunk is still read (through the index, or by the scan when the chunk's length fields agree); a chunk whose
data passes but holds a bad record keeps the records before it. Where the summary and the data section disagree, the
data section wins: the schema and channel records found in the chunks replace the summary's. Every such case is
reported in `damage`, with its byte offset.
"""

from __future__ import annotations

import heapq
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, ChunkIndex, Message, Metadata, Schema, Statistics
from mcap.summary import Summary

from pedlog.errors import InputError
from pedlog.io.decode import CAMERA_KINDS, ChannelKind, MessageDecoder, classify
from pedlog.io.limits import MAX_HELD_MESSAGE_BYTES
from pedlog.io.mcap_records import (
    CHUNK_SLACK,
    COMPRESSIONS,
    FOOTER_LEN,
    MAGIC,
    MAX_MESSAGES_IN_CHUNK,
    MAX_RECORD_BYTES,
    READ_ERRORS,
    Damage,
    GuardedFile,
    RecordScan,
    SummaryRecords,
    chunk_head_at,
    chunk_limit,
    chunk_records,
    message_index_at,
    read_chunk,
    read_footer,
    read_profile,
    salvage_body,
    summary_crc_ok,
    summary_records,
)
from pedlog.io.rosbag2 import bag_log
from pedlog.paths import check_input_path

_SIBLING_CALIBRATION = ("camera_info", "calibration")
_LISTED_CHUNKS = 3  # damaged chunks named one by one in `damage`; the rest are counted, so the line stays one line


@dataclass
class ChannelSummary:
    """One channel of the log: what it carries, how many messages and over which log times (ns)."""

    channel_id: int
    topic: str
    message_encoding: str
    schema_name: str
    schema_encoding: str
    message_count: int
    first_log_time: int
    last_log_time: int
    kind: ChannelKind | None = None

    @property
    def rate_hz(self) -> float:
        """Return the mean message rate over the channel's span, 0.0 when it cannot be told."""
        span = self.last_log_time - self.first_log_time
        if self.message_count < 2 or span <= 0:
            return 0.0
        return (self.message_count - 1) / (span / 1e9)


@dataclass
class CameraChannel:
    """An image channel pedlog can run on, with the calibration channel paired to it."""

    topic: str
    channel_id: int
    kind: ChannelKind  # IMAGE or COMPRESSED_IMAGE
    calibration_topic: str | None = None
    frame_id: str = ""


@dataclass
class RawChunk:
    """One chunk of an indexed log as it lies in the file, checked, for the output to copy verbatim.

    `body` is the Chunk record after its opcode and length (header fields, compression name, data); `message_index`
    holds, per channel, the (log time, offset in the uncompressed data) of each message, from parsing the chunk, so the
    output indexes it whether or not the input's message indexes were there or right.
    """

    body: bytes
    start_time: int
    end_time: int
    compression: str
    compressed_size: int
    uncompressed_size: int
    message_index: dict[int, list[tuple[int, int]]]
    # The schema and channel records inside the chunk: where they differ from the summary's, the output's summary
    # must repeat these (the chunk is copied with them), not the summary's.
    schemas: list[Schema] = field(default_factory=list)
    channels: list[Channel] = field(default_factory=list)

    @property
    def message_count(self) -> int:
        """Return how many messages the chunk holds."""
        return sum(len(v) for v in self.message_index.values())


class LogSource:
    """An MCAP log opened read-only. Use as a context manager; `damage` is set when reading hit a damaged part."""

    def __init__(self, path: str | os.PathLike[str], *, max_record_bytes: int = MAX_RECORD_BYTES) -> None:
        self.path = Path(path)
        self.scan_reason: str | None = None  # why the log is read by linear scan instead of through its index
        # What reading found damaged, by what it is (a chunk's offset, the summary, ...): iterating twice over the same
        # damage (cameras(), then the run) says it once. Ordered as found.
        self._damage: dict[tuple[Any, ...], str] = {}
        self._summary_records: SummaryRecords | None = None  # an unchecked summary's records with offsets, to name
        self._summary_unparsed: int | None = None  # ... and where its records stop parsing
        self._summary_start = 0
        self._limit = max_record_bytes
        self._file: IO[bytes] | None = None
        self._summary: Summary | None = None
        self._channels: list[ChannelSummary] | None = None
        self._frame_ids: dict[str, str] = {}  # topic -> frame_id of its first message
        self._open()

    # -- opening ----------------------------------------------------------------------------------------------------

    def _open(self) -> None:
        """Open the file, check the magic and decide between indexed reading and a linear scan."""
        p = self.path
        if p.is_dir():  # a rosbag2 folder: the one .mcap file its metadata.yaml lists (or a one-line refusal)
            self.path = p = bag_log(p)
        check_input_path(p)  # a FIFO, socket or device would block or never end: refused before opening
        try:
            self._file = open(p, "rb")  # noqa: SIM115 - closed in close()
        except FileNotFoundError as err:
            msg = f"{p}: no such file; check the path"
            raise InputError(msg) from err
        except PermissionError as err:
            msg = f"{p}: permission denied; make the file readable (pedlog only reads it)"
            raise InputError(msg) from err
        except OSError as err:
            msg = f"{p}: cannot open: {err.strerror or err}"
            raise InputError(msg) from err
        self._size = os.fstat(self._file.fileno()).st_size
        head = self._file.read(len(MAGIC))
        if self._size == 0:
            self.close()
            msg = f"{p}: file is empty (0 bytes); the recording wrote nothing, use another log"
            raise InputError(msg)
        if head != MAGIC:
            self.close()
            msg = (
                f"{p}: not an MCAP file (wrong magic bytes at its start); "
                "give a .mcap log (convert a ROS 1 bag with `mcap convert`)"
            )
            raise InputError(msg)
        self.profile = self._read_profile()
        try:
            self._summary, self.scan_reason = self._read_summary()
        except BaseException:
            self.close()
            raise

    def _read_profile(self) -> str:
        """Return the Header record's profile ("ros1", "ros2", ...), or "" when the header is unreadable.

        The output copies it, so that tools which key on the profile treat the annotated copy like the input.
        """
        assert self._file is not None
        return read_profile(self._file, self._size)

    def _read_summary(self) -> tuple[Summary | None, str | None]:
        """Return the validated summary, or None and why the log must be scanned instead.

        A summary that fails its CRC is not used at all, whatever else holds: its schema and channel records could
        rename a channel or point it at another schema, and the data section's own records are the truth. The scan
        then reads the data section alone, and compares the summary's records with it to say where it was damaged.
        """
        f = self._file
        assert f is not None
        if self._size < 2 * len(MAGIC) + FOOTER_LEN:
            return None, "the file is too short to hold a footer (cut off)"
        footer = read_footer(f, self._size)
        if footer is None:
            return None, "no footer at the end of the file (the recording was cut off)"
        summary_start = footer.summary_start
        if summary_start == 0:
            return None, "the log has no summary section"
        if summary_start >= self._size:
            return None, f"the footer points at a summary beyond the end of the file (byte {summary_start})"
        crc_ok = summary_crc_ok(f, self._size, footer)
        summary, reason = self._summary_or_reason()
        if crc_ok is False or (crc_ok is None and summary is not None):
            footer_at = self._size - len(MAGIC) - FOOTER_LEN
            self._summary_records, self._summary_unparsed = summary_records(f, summary_start, footer_at, self._limit)
            self._summary_start = summary_start
        if crc_ok is False:
            self._note(("summary",), self._summary_damage(None))
            if summary is not None:
                return None, f"its summary section (from byte {summary_start}) fails its CRC check (damaged)"
        elif crc_ok is None and summary is not None:
            # No CRC to tell a damaged summary: its records are held against those of the chunks that define them.
            found = self._summary_disagrees(summary)
            if found is not None:
                self._note(("summary",), self._summary_damage(found, why="disagrees with the data section"))
                return None, f"its summary section (from byte {summary_start}) disagrees with the data section"
        return summary, reason

    def _summary_disagrees(self, summary: Summary) -> str | None:
        """Say which summary record (and its offset) differs from the data section's; None when none is found.

        Read are the chunks that hold each channel's first message (in file order): the writer put the channel's
        record (and its schema's) there or before, so for most logs these are the first chunk or two. A chunk that
        does not read is passed over; what it would have told is checked as the chunks are read (_adopt_records).
        """
        f = self._file
        assert f is not None
        first: dict[int, ChunkIndex] = {}
        for ci in summary.chunk_indexes:
            for cid in ci.message_index_offsets:
                if cid not in first or ci.chunk_start_offset < first[cid].chunk_start_offset:
                    first[cid] = ci
        found: dict[tuple[str, int], Schema | Channel] = {}
        for ci in sorted({id(c): c for c in first.values()}.values(), key=lambda c: c.chunk_start_offset):
            off = ci.chunk_start_offset
            try:
                f.seek(off + 9)
                read = read_chunk(f, off, ci.chunk_length - 9, self._size - off - 9, self._limit)
                for rec in chunk_records(read, off):
                    if isinstance(rec, Schema | Channel):
                        found.setdefault(("schema" if isinstance(rec, Schema) else "channel", rec.id), rec)
            except Damage:
                continue
        for (kind, rid), (at, rec) in sorted((self._summary_records or {}).items(), key=lambda kv: kv[1][0]):
            data = found.get((kind, rid))
            if data is not None and data != rec:
                return f"{kind} record for id {rid} at byte {at} differs from the data section's: {_difference(data, rec)}"
        return None

    def _summary_or_reason(self) -> tuple[Summary | None, str | None]:
        """Return mcap's reading of the summary when it is usable for indexed reading, else None and why not."""
        f = self._file
        assert f is not None
        f.seek(0)  # SeekingReader checks the magic wherever the file stands
        try:
            summary = make_reader(GuardedFile(f, self._size, self._limit)).get_summary()
        except READ_ERRORS as err:
            return None, f"its summary section is unreadable ({err})"
        if summary is None or not summary.chunk_indexes:
            # Without chunk indexes mcap would sort every message in memory; the scan streams them instead.
            return None, "the log has no chunk index"
        # Repeating schemas and channels in the summary is optional; without them only a scan can name the channels.
        indexed_ids = {cid for ci in summary.chunk_indexes for cid in ci.message_index_offsets}
        if not summary.channels or not indexed_ids <= set(summary.channels):
            return None, "its summary does not list every channel (they are not repeated there)"
        problem = self._check_chunk_indexes(summary)
        if problem:
            return None, problem
        return summary, None

    def _summary_damage(self, found: str | None, why: str = "fails its CRC check") -> str:
        """Describe a damaged summary: where, and (once known) which of its records is wrong."""
        head = f"its summary section (from byte {self._summary_start}) {why}, so it was not used"
        if found is not None:
            return f"{head}: its {found}; the log was read from its data section, whose records won"
        if self._summary_unparsed is not None:
            return f"{head}: its records stop parsing at byte {self._summary_unparsed}; the log was read from its data section"
        return f"{head}; the log was read from its data section"

    def _note(self, key: tuple[Any, ...], text: str, *, replace: bool = True) -> None:
        """Record one damage (once per key; `replace` lets a later, more precise account of it win)."""
        if replace or key not in self._damage:
            self._damage[key] = text

    def damage_note(self) -> str | None:
        """Return `damage` without the file's name, to add to another error about this log; None when undamaged.

        An error that damage may have caused (no camera channel, no calibration, no /tf_static found) should say so:
        "...; the log is damaged, which may be why: <note>".
        """
        line = self.damage
        return None if line is None else line[len(f"{self.path}: ") :]

    @property
    def damage(self) -> str | None:
        """Return what reading found damaged, as one line that names the file and each byte offset; None if nothing."""
        if not self._damage:
            return None
        parts: list[str] = []
        chunks = 0
        last_chunk = -1
        for key, text in self._damage.items():
            if key[0] == "chunk":
                chunks += 1
                if chunks > _LISTED_CHUNKS:
                    continue
                last_chunk = len(parts)
            parts.append(text)
        if chunks > _LISTED_CHUNKS:
            parts.insert(last_chunk + 1, f"{chunks - _LISTED_CHUNKS} more damaged chunks were skipped the same way")
        if chunks and not any(key[0] == "stop" for key in self._damage):
            parts.insert(last_chunk + 1 + (chunks > _LISTED_CHUNKS), "every other chunk was read")
        return f"{self.path}: " + "; ".join(parts)

    def _check_chunk_indexes(self, summary: Summary) -> str | None:
        """Return what is wrong with the summary's chunk indexes and the chunks they point at, or None."""
        f = self._file
        assert f is not None
        for ci in summary.chunk_indexes:
            end = ci.chunk_start_offset + ci.chunk_length
            if ci.chunk_start_offset < len(MAGIC) or end > self._size:
                return f"a chunk index points outside the file (bytes {ci.chunk_start_offset}..{end})"
            if ci.uncompressed_size > chunk_limit(self._limit) or ci.chunk_length > chunk_limit(self._limit) + CHUNK_SLACK:
                return f"the chunk at byte {ci.chunk_start_offset} claims {ci.uncompressed_size} uncompressed bytes"
            if ci.compression not in COMPRESSIONS:
                msg = (
                    f"{self.path}: chunk compression {ci.compression!r} is not supported (lz4, zstd or none); "
                    f"recompress the log with `mcap recompress`"
                )
                raise InputError(msg)
            head = chunk_head_at(f, ci.chunk_start_offset)
            if head is None:
                return f"the chunk at byte {ci.chunk_start_offset} is cut off"
            opcode, length, usize = head
            if opcode != Opcode.CHUNK or length + 9 != ci.chunk_length or usize != ci.uncompressed_size:
                return f"the chunk at byte {ci.chunk_start_offset} does not match its index"
        for ch in summary.channels.values():
            if ch.schema_id and ch.schema_id not in summary.schemas:
                return f"channel {ch.topic} refers to a missing schema {ch.schema_id}"
        return None

    def close(self) -> None:
        """Close the file."""
        if self._file is not None:
            self._file.close()
            self._file = None

    def __enter__(self) -> LogSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def indexed(self) -> bool:
        """Say whether messages come through the log's index (in log-time order) rather than a scan (file order)."""
        return self._summary is not None

    # -- channels and cameras ---------------------------------------------------------------------------------------

    def channels(self) -> list[ChannelSummary]:
        """Return every channel with its message count and log-time span."""
        if self._channels is None:
            stats = self._summary.statistics if self._summary is not None else None
            if self._summary is not None and stats is not None:
                self._channels = self._channels_from_summary(self._summary, stats)
            else:
                self._channels = self._channels_by_scan()
        return list(self._channels)

    def _channels_from_summary(self, summary: Summary, stats: Statistics) -> list[ChannelSummary]:
        """Build channel summaries from statistics and, for exact first/last times, the message indexes."""
        out = []
        for cid, ch in sorted(summary.channels.items()):
            schema = summary.schemas.get(ch.schema_id)
            count = stats.channel_message_counts.get(cid, 0)
            first, last = self._channel_span(summary, cid) if count else (0, 0)
            out.append(self._summary_of(ch, schema, count, first, last))
        return out

    def _channel_span(self, summary: Summary, cid: int) -> tuple[int, int]:
        """Return a channel's first and last log time, reading only the message indexes that can hold them."""
        chunks = [ci for ci in summary.chunk_indexes if cid in ci.message_index_offsets]
        if not chunks:  # no message indexes: chunk bounds are the best the index knows
            chunks = summary.chunk_indexes
            return min(c.message_start_time for c in chunks), max(c.message_end_time for c in chunks)
        first, last = None, None
        for ci in sorted(chunks, key=lambda c: c.message_start_time):
            if first is not None and ci.message_start_time >= first:
                break
            times = self._index_times(ci.message_index_offsets[cid])
            if times is None:
                return ci.message_start_time, max(c.message_end_time for c in chunks)
            first = min(times) if first is None else min(first, *times)
        for ci in sorted(chunks, key=lambda c: -c.message_end_time):
            if last is not None and ci.message_end_time <= last:
                break
            times = self._index_times(ci.message_index_offsets[cid])
            if times is None:
                return first or 0, ci.message_end_time
            last = max(times) if last is None else max(last, *times)
        return first or 0, last or 0

    def _index_times(self, offset: int) -> list[int] | None:
        """Return the log times in the message index record at offset, or None when it is unreadable or empty."""
        assert self._file is not None
        index = message_index_at(self._file, offset, self._size, self._limit)
        if index is None or not index.records:
            return None
        return [t for t, _ in index.records]

    def _summary_of(self, ch: Channel, schema: Schema | None, count: int, first: int, last: int) -> ChannelSummary:
        """Build one ChannelSummary."""
        name = schema.name if schema else ""
        return ChannelSummary(
            channel_id=ch.id, topic=ch.topic, message_encoding=ch.message_encoding, schema_name=name,
            schema_encoding=schema.encoding if schema else "", message_count=count, first_log_time=first,
            last_log_time=last, kind=classify(name, ch.message_encoding),
        )

    def _channels_by_scan(self) -> list[ChannelSummary]:
        """Count messages per channel by reading the whole log."""
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        count: dict[int, int] = {}
        first: dict[int, int] = {}
        last: dict[int, int] = {}
        for rec in self._scan(chunks=True):
            if isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, Message):
                c = rec.channel_id
                count[c] = count.get(c, 0) + 1
                first[c] = min(first.get(c, rec.log_time), rec.log_time)
                last[c] = max(last.get(c, rec.log_time), rec.log_time)
        return [
            self._summary_of(ch, schemas.get(ch.schema_id), count.get(cid, 0), first.get(cid, 0), last.get(cid, 0))
            for cid, ch in sorted(channels.items())
        ]

    @property
    def duration_ns(self) -> int:
        """Return the log-time span of all messages (ns)."""
        stats = self._summary.statistics if self._summary is not None else None
        if stats is not None and stats.message_count:
            return stats.message_end_time - stats.message_start_time
        used = [c for c in self.channels() if c.message_count]
        if not used:
            return 0
        return max(c.last_log_time for c in used) - min(c.first_log_time for c in used)

    def cameras(self, topics: list[str] | None = None) -> list[CameraChannel]:
        """Return the camera channels (all of them, or those named by --topics) with their calibration paired."""
        chans = self.channels()
        cams = [c for c in chans if c.kind in CAMERA_KINDS]
        if topics:
            known = ", ".join(sorted({c.topic for c in cams})) or "none"
            by_topic = {c.topic: c for c in chans}
            for t in topics:
                ch = by_topic.get(t)
                if ch is None:
                    msg = f"{self.path}: --topics {t}: no such channel in the log; camera topics are: {known}"
                    raise InputError(msg)
                if ch.kind not in CAMERA_KINDS:
                    msg = (
                        f"{self.path}: --topics {t}: not a camera channel (schema {ch.schema_name or 'none'!r}); "
                        f"camera topics are: {known}"
                    )
                    raise InputError(msg)
            order = {t: i for i, t in enumerate(topics)}
            cams = sorted((c for c in cams if c.topic in order), key=lambda c: order[c.topic])
        calibs = [c for c in chans if c.kind == ChannelKind.CAMERA_INFO]
        out = []
        for c in cams:
            frame_id = self._frame_id(c.topic)
            out.append(CameraChannel(c.topic, c.channel_id, c.kind, self._pair(c.topic, frame_id, calibs), frame_id))
        return out

    def _pair(self, topic: str, frame_id: str, calibs: list[ChannelSummary]) -> str | None:
        """Return the calibration topic for a camera topic: a sibling topic first, else one with the same frame_id."""
        names = {c.topic for c in calibs}
        for cand in sibling_calibration_topics(topic):
            if cand in names:
                return cand
        if frame_id:
            for c in calibs:
                if self._frame_id(c.topic) == frame_id:
                    return c.topic
        return None

    def _frame_id(self, topic: str) -> str:
        """Return the frame_id of a topic's first message, "" when unknown."""
        if topic in self._frame_ids:
            return self._frame_ids[topic]
        frame_id = ""
        first = self.first_message(topic)
        if first is not None:
            frame_id = _frame_id_of_message(*first)
        self._frame_ids[topic] = frame_id
        return frame_id

    # -- messages ---------------------------------------------------------------------------------------------------

    def first_message(self, topic: str) -> tuple[Schema | None, Channel, Message] | None:
        """Return the first (schema, channel, message) of a topic in log time, or None when it has none."""
        for item in self.topic_messages(topic):
            return item
        return None

    def topic_messages(self, topic: str) -> Iterator[tuple[Schema | None, Channel, Message]]:
        """Yield the messages of one topic (log-time order when indexed)."""
        return self._messages([topic])

    def messages(self, topics: list[str] | None = None) -> Iterator[tuple[Schema | None, Channel, Message]]:
        """Yield every message (or those of `topics`) as (schema, channel, message), in log-time order when indexed."""
        return self._messages(topics)

    def messages_and_chunks(self) -> Iterator[RawChunk | tuple[Schema | None, Channel, Message]]:
        """Yield every message as `messages()` does, each chunk's RawChunk first, when the chunk is opened.

        For an indexed log only (`indexed`): the output copies the chunks verbatim and does not copy their messages
        one by one. A chunk is yielded only once all of it has parsed, so a damaged chunk is never copied: it is
        skipped, or, when only a record inside it is bad, its good records come as a new uncompressed chunk.
        """
        if self._summary is None:
            msg = f"{self.path}: messages_and_chunks() needs an indexed log; this one is read by a scan"
            raise ValueError(msg)
        return self._indexed_messages(self._summary, None, raw_chunks=True)

    def declared_records(self) -> tuple[list[Schema], list[Channel]]:
        """Return the summary's schemas and channels (ids as in the log), for an output that keeps those ids."""
        if self._summary is None:
            return [], []
        return list(self._summary.schemas.values()), list(self._summary.channels.values())

    def _messages(self, topics: list[str] | None) -> Iterator[tuple[Schema | None, Channel, Message]]:
        """Yield messages through the index, or by a scan; stop at damage and describe it."""
        if self._summary is None:
            yield from self._scan_messages(topics)
            return
        yield from self._indexed_messages(self._summary, topics)

    def _indexed_messages(
        self, summary: Summary, topics: list[str] | None, *, raw_chunks: bool = False
    ) -> Iterator[Any]:
        """Yield the messages of the indexed chunks in log-time order, one chunk in memory at a time.

        The chunks are read through pedlog.io.mcap_records, not mcap's SeekingReader: mcap decompresses with
        zstandard.decompress, which allocates whatever size the zstd frame header states, and lz4.frame.decompress,
        which has no limit at all, so a small chunk claiming a few KiB could expand to gigabytes before any check.
        The order is mcap's: chunks by (message start time, offset), messages by (log time, chunk offset, position).
        A damaged chunk is skipped (or only its good records kept) and reported; the index reaches every other one.
        """
        try:
            f = open(self.path, "rb")  # noqa: SIM115 - own handle so that two iterations do not share a position
        except OSError as err:
            msg = f"{self.path}: cannot open: {err.strerror or err}"
            raise InputError(msg) from err
        keep = set(topics) if topics is not None else None
        heap: list[tuple[int, int, int, int, Any]] = []
        for ci in summary.chunk_indexes:
            # A chunk without message indexes may hold any topic; one with them is skipped when none is wanted.
            if keep is not None and ci.message_index_offsets and not any(
                cid in summary.channels and summary.channels[cid].topic in keep for cid in ci.message_index_offsets
            ):
                continue
            heap.append((ci.message_start_time, ci.chunk_start_offset, -1, len(heap), ci))
        heapq.heapify(heap)
        seq = len(heap)  # a unique tie-breaker: duplicated chunk indexes must not compare the records themselves
        # The records in use: the summary's, replaced by those the chunks hold where they differ (the data section wins).
        schemas, channels = dict(summary.schemas), dict(summary.channels)
        # Chunks that overlap in time keep their messages waiting here; past MAX_HELD_MESSAGE_BYTES of them, the
        # next chunks wait unopened (`deferred`) until enough were handed out (pedlog.io.limits says why).
        held = 0
        deferred: list[tuple[int, int, int, int, Any]] = []
        with f:
            size = os.fstat(f.fileno()).st_size
            try:
                while heap or deferred:
                    if not heap:  # nothing held any more: the deferred chunks come back in their order
                        heap, deferred = deferred, []
                        heapq.heapify(heap)
                    entry = heapq.heappop(heap)
                    _t, off, index, _seq, item = entry
                    if index >= 0:
                        held -= len(item[2].data)
                        yield item
                        if deferred and held <= MAX_HELD_MESSAGE_BYTES:
                            for d in deferred:
                                heapq.heappush(heap, d)
                            deferred.clear()
                        continue
                    if held > MAX_HELD_MESSAGE_BYTES:
                        deferred.append(entry)
                        continue
                    got = self._indexed_chunk(f, item, size, schemas, channels, raw=raw_chunks)
                    if got is None:
                        continue
                    records, raw = got
                    if raw is not None:
                        yield raw
                    for i, rec in enumerate(records):
                        if not isinstance(rec, Message):
                            continue
                        ch = channels[rec.channel_id]  # _indexed_chunk checked that every message's channel is known
                        if keep is not None and ch.topic not in keep:
                            continue
                        schema = schemas.get(ch.schema_id) if ch.schema_id else None
                        heapq.heappush(heap, (rec.log_time, off, i, seq, (schema, ch, rec)))
                        held += len(rec.data)
                        seq += 1
            except OSError as err:
                msg = f"{self.path}: read error: {err.strerror or err}"
                raise InputError(msg) from err

    def _indexed_chunk(
        self, f: IO[bytes], ci: ChunkIndex, size: int, schemas: dict[int, Schema], channels: dict[int, Channel], *,
        raw: bool,
    ) -> tuple[list[Schema | Channel | Message], RawChunk | None] | None:
        """Read one indexed chunk whole: its records, and (with `raw`) its RawChunk; None when it is skipped as damaged.

        The chunk's schema and channel records replace the ones in `schemas` and `channels` where they differ. A
        chunk whose data passed its CRC but holds a bad record keeps the records before it (with `raw`, as a new
        uncompressed chunk of those records, byte for byte).
        """
        off = ci.chunk_start_offset
        index: dict[int, list[tuple[int, int]]] = {}
        records: list[Schema | Channel | Message] = []
        read = None
        try:
            f.seek(off + 9)
            read = read_chunk(f, off, ci.chunk_length - 9, size - off - 9, self._limit)
            # One by one: on damage, the records before it are kept. All of them are held at once (the heap), so
            # their number is bounded.
            for rec in chunk_records(read, off, index, max_messages=MAX_MESSAGES_IN_CHUNK):
                records.append(rec)  # noqa: PERF402 - see above
        except Damage as dmg:
            if dmg.kept is None or dmg.data is None:
                self._note(("chunk", off), self._chunk_text(dmg, self._indexed_count(f, ci, size)))
                return None
            kept = sum(len(v) for v in index.values())
            self._note(("chunk", off), self._chunk_text(dmg, self._indexed_count(f, ci, size), kept=kept))
            data = dmg.data[: dmg.kept]
        else:
            data = None
        problem = self._adopt_records(off, records, schemas, channels, raw=raw)
        if problem is not None:
            self._note(("chunk", off), self._chunk_text(Damage(off, problem), self._indexed_count(f, ci, size)))
            return None
        if not raw:
            return records, None
        defined = {"schemas": [r for r in records if isinstance(r, Schema)],
                   "channels": [r for r in records if isinstance(r, Channel)]}
        if data is not None:  # the good records of a damaged chunk, in a chunk of their own
            if not index:
                return records, None
            times = [t for entries in index.values() for t, _ in entries]
            body = salvage_body(data, index)
            return records, RawChunk(body, min(times), max(times), "", len(data), len(data), index, **defined)
        assert read is not None
        c = read.chunk
        chunk = RawChunk(read.body, c.message_start_time, c.message_end_time, c.compression, len(c.data),
                         c.uncompressed_size, index, **defined)
        return records, chunk

    def _adopt_records(
        self, off: int, records: list[Schema | Channel | Message], schemas: dict[int, Schema],
        channels: dict[int, Channel], *, raw: bool,
    ) -> str | None:
        """Let a chunk's schema and channel records replace the summary's; return why the chunk is unusable, or None.

        A record that differs from the one in use is damage (the summary's or an earlier chunk's), reported with both
        offsets. With `raw` the chunk is copied whole, so it may define only ids the summary declares (the output
        declared those, and gives its own channels the ids above them).
        """
        for rec in records:
            if isinstance(rec, Message):
                if rec.channel_id not in channels:
                    return f"a message refers to channel {rec.channel_id}, which neither the summary nor the chunk defines"
                continue
            kind, table = ("schema", schemas) if isinstance(rec, Schema) else ("channel", channels)
            known = table.get(rec.id)  # type: ignore[union-attr]
            if known == rec:
                continue
            if known is None:
                if raw:
                    return f"it defines {kind} {rec.id}, which the summary lacks"
            else:
                self._note(("record", kind, rec.id), self._disagreement(kind, known, rec, off), replace=False)
            table[rec.id] = rec  # type: ignore[index]
        return None

    def _disagreement(self, kind: str, known: Schema | Channel, found: Schema | Channel, off: int) -> str:
        """Describe a schema or channel record of a chunk that differs from the summary's."""
        if self._summary_records is None and self._file is not None:
            with open(self.path, "rb") as f:
                size = os.fstat(f.fileno()).st_size
                footer = read_footer(f, size)
                if footer is not None:
                    end = size - len(MAGIC) - FOOTER_LEN
                    self._summary_records, _ = summary_records(f, footer.summary_start, end, self._limit)
        at = (self._summary_records or {}).get((kind, found.id), (None, None))[0]
        where = f"the summary's (byte {at})" if at is not None else "the summary's"
        return (
            f"the {kind} record for id {found.id} in the chunk at byte {off} differs from {where}: "
            f"{_difference(found, known)}; the chunk's record was used"
        )

    def _indexed_count(self, f: IO[bytes], ci: ChunkIndex, size: int) -> int | None:
        """Return how many messages a chunk holds by its message indexes, None when they cannot tell."""
        if not ci.message_index_offsets:
            return None
        n = 0
        for offset in ci.message_index_offsets.values():
            index = message_index_at(f, offset, size, self._limit)
            if index is None:
                return None
            n += len(index.records)
        return n

    @staticmethod
    def _chunk_text(dmg: Damage, total: int | None, *, kept: int | None = None) -> str:
        """Describe a damaged chunk: where, why, and what of it was kept and lost."""
        head = f"damaged chunk at byte {dmg.offset} ({dmg.what})"
        if kept:
            lost = f", the other {total - kept} lost" if total is not None else ", the rest of it lost"
            return f"{head}: its {kept} messages before the damage were kept{lost}"
        return f"{head}: skipped, " + (f"its {total} messages are lost" if total is not None else "its messages are lost")

    def _scan_messages(self, topics: list[str] | None) -> Iterator[tuple[Schema | None, Channel, Message]]:
        """Yield messages in file order by a linear scan."""
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        for rec in self._scan(chunks=True, topics=topics, channels=channels):
            if isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, Message):
                ch = channels[rec.channel_id]
                yield (schemas.get(ch.schema_id) if ch.schema_id else None), ch, rec

    def chunk_compressions(self) -> dict[str, int] | None:
        """Return how many chunks the index lists per compression ("none": uncompressed), None for a log read by scan."""
        if self._summary is None:
            return None
        counts: dict[str, int] = {}
        for ci in self._summary.chunk_indexes:
            name = ci.compression or "none"
            counts[name] = counts.get(name, 0) + 1
        return counts

    def attachments(self) -> Iterator[Attachment]:
        """Yield the log's attachments in file order."""
        for rec in self._scan(chunks=False):
            if isinstance(rec, Attachment):
                yield rec

    def metadata(self) -> Iterator[Metadata]:
        """Yield the log's metadata records in file order."""
        for rec in self._scan(chunks=False):
            if isinstance(rec, Metadata):
                yield rec

    # -- the linear scan --------------------------------------------------------------------------------------------

    def _scan(
        self, *, chunks: bool, topics: list[str] | None = None, channels: dict[int, Channel] | None = None
    ) -> Iterator[Schema | Channel | Message | Attachment | Metadata]:
        """Yield the data records in file order; skip chunk bodies unless `chunks`; note damage where it is met.

        Messages of channels whose topic is not in `topics` are not yielded (schemas and channels always are). A
        damaged chunk whose extent is sure is skipped and the scan goes on; messages on channels that only such a
        chunk could have defined are counted as lost. Other damage stops the scan.
        """
        try:
            f = open(self.path, "rb")  # noqa: SIM115 - own handle so that scans do not share a position
        except OSError as err:
            msg = f"{self.path}: cannot open: {err.strerror or err}"
            raise InputError(msg) from err
        chans = channels if channels is not None else {}
        schemas: dict[int, Schema] = {}
        keep = set(topics) if topics is not None else None
        n = 0
        skipped = False  # a damaged chunk was skipped: its channel records may be what later messages lack
        orphans: dict[int, int] = {}
        chunk_at, in_chunk = -1, 0  # the chunk the last messages came from, and how many came from it
        with f:
            scan = RecordScan(f, os.fstat(f.fileno()).st_size, self._limit, chunks=chunks)
            try:
                for pos, rec in scan:
                    if isinstance(rec, Damage):
                        skipped = True
                        kept = in_chunk if pos == chunk_at and rec.kept is not None else None
                        self._note(("chunk", pos), self._chunk_text(rec, None, kept=kept))
                        continue
                    if isinstance(rec, Schema):
                        schemas[rec.id] = rec
                    elif isinstance(rec, Channel):
                        chans[rec.id] = rec
                    elif isinstance(rec, Message):
                        if rec.channel_id not in chans:
                            if not skipped:
                                raise Damage(pos, f"a message refers to channel {rec.channel_id}, which was never defined")
                            orphans[rec.channel_id] = orphans.get(rec.channel_id, 0) + 1
                            self._note(("orphans",), _orphans_text(orphans))
                            continue
                        n += 1
                        chunk_at, in_chunk = pos, (in_chunk + 1 if pos == chunk_at else 1)
                        if keep is not None and chans[rec.channel_id].topic not in keep:
                            continue
                    yield rec
            except Damage as dmg:
                if not scan.in_data:  # every message had been read; only the index at the end is lost
                    text = (
                        f"cut off at byte {dmg.offset} in its summary section ({dmg.what}); "
                        f"all messages before it were recovered"
                    )
                    self._note(("stop", dmg.offset), text, replace=chunks)
                elif chunks:
                    text = (
                        f"damaged at byte {dmg.offset}: {dmg.what}; "
                        f"{n} complete messages recovered before it, the rest is lost"
                    )
                    self._note(("stop", dmg.offset), text)
                else:  # a records-only scan cannot count messages; keep a message scan's count
                    text = f"damaged at byte {dmg.offset}: {dmg.what}; nothing after it was read"
                    self._note(("stop", dmg.offset), text, replace=False)
            except OSError as err:
                msg = f"{self.path}: read error: {err.strerror or err}"
                raise InputError(msg) from err
            if chunks:
                self._check_summary(schemas, chans)

    def _check_summary(self, schemas: dict[int, Schema], channels: dict[int, Channel]) -> None:
        """After a whole scan of the data section, name the record of a CRC-failed summary that disagrees with it."""
        if self._summary_records is None or "CRC" not in self._damage.get(("summary",), ""):
            return
        data: dict[str, dict[int, Schema] | dict[int, Channel]] = {"schema": schemas, "channel": channels}
        for (kind, rid), (at, rec) in sorted(self._summary_records.items(), key=lambda kv: kv[1][0]):
            found = data[kind].get(rid)
            if found == rec:
                continue
            if found is None:
                what = f"{kind} record at byte {at} has id {rid}, which the data section never defines"
            else:
                what = f"{kind} record for id {rid} at byte {at} differs from the data section's: {_difference(found, rec)}"
            self._note(("summary",), self._summary_damage(what))
            return


def _difference(data: Schema | Channel, summary: Schema | Channel) -> str:
    """Say how the summary's record differs from the data section's of the same id, field by field."""
    out = []
    for name in ("topic", "name", "encoding", "message_encoding", "schema_id", "metadata", "data"):
        a, b = getattr(data, name, None), getattr(summary, name, None)
        if a == b:
            continue
        if name == "data":
            out.append(f"its data differs ({len(b or b'')} bytes against {len(a or b'')})")
        else:
            out.append(f"{name} {b!r} where the data section has {a!r}")
    return ", ".join(out) or "they differ"


def _orphans_text(orphans: dict[int, int]) -> str:
    """Describe the messages dropped for want of a channel record that a skipped chunk held."""
    counts = ", ".join(f"{n} on channel {cid}" for cid, n in sorted(orphans.items()))
    return f"messages whose channel record was lost with a damaged chunk are lost too ({counts})"


def sibling_calibration_topics(topic: str) -> list[str]:
    """Return the calibration topics that sit beside an image topic, most likely first."""
    t = topic.rstrip("/")
    if t.endswith("/compressed"):
        t = t[: -len("/compressed")]
    parent, _, last = t.rpartition("/")
    out = []
    if last.startswith(("image", "video")):  # image_raw, image_rect, image_rect_color, image (foxglove), video, ...
        out += [f"{parent}/{name}" for name in _SIBLING_CALIBRATION]
    out += [f"{t}/{name}" for name in _SIBLING_CALIBRATION]
    return out


def _frame_id_of_message(schema: Schema | None, channel: Channel, message: Message) -> str:
    """Return the frame_id in a message, "" when it cannot be decoded."""
    try:
        obj = MessageDecoder().decode(schema, channel, message.data)
    except Exception:  # the frame_id is a pairing hint; a message that does not decode has none
        return ""
    return _frame_id_of(obj)


def _frame_id_of(obj: Any) -> str:
    """Return obj.header.frame_id, obj.frame_id or the same keys of a dict, "" when absent."""
    if isinstance(obj, dict):
        fid = obj.get("frame_id")
        if fid is None and isinstance(obj.get("header"), dict):
            fid = obj["header"].get("frame_id")
        return fid if isinstance(fid, str) else ""
    header = getattr(obj, "header", None)
    fid = getattr(header, "frame_id", None) if header is not None else None
    if not isinstance(fid, str) or not fid:
        fid = getattr(obj, "frame_id", None)
    return fid if isinstance(fid, str) else ""


__all__ = ["MAX_RECORD_BYTES", "CameraChannel", "ChannelSummary", "LogSource", "RawChunk", "sibling_calibration_topics"]
