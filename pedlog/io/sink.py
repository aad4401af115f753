"""The output MCAP: every input record copied unchanged, plus pedlog's own channels.

The log is written to a hidden temporary file beside the output and renamed onto the output name only when it was
finished without error, so a crash, Ctrl-C or full disk never leaves a half-written log under the name asked for.
"""

from __future__ import annotations

import contextlib
import functools
import io
import os
import struct
import zlib
from pathlib import Path
from typing import IO, NoReturn

from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, ChunkIndex, Message, MessageIndex, Schema
from mcap.writer import CompressionType, IndexType, Writer

from pedlog.errors import OutputError
from pedlog.io.limits import MAX_CHUNK_BYTES
from pedlog.io.source import RawChunk
from pedlog.paths import TEMP_SUFFIX, KeptOnCleanExit, TempFile, check_output_path, temp_paths_for

try:  # the compressors mcap's writer uses; it imports them the same way
    import lz4.frame
except ImportError:  # pragma: no cover - mcap then refuses lz4 itself
    lz4 = None
try:
    import zstandard
except ImportError:  # pragma: no cover
    zstandard = None

COMPRESSIONS = ("auto", "none", "lz4", "zstd")
_COMPRESSION_TYPES = {"none": CompressionType.NONE, "lz4": CompressionType.LZ4, "zstd": CompressionType.ZSTD}


def resolve_compression(compression: str, image_payload: str | None) -> str:
    """Return the chunk compression to use: "auto" means none for JPEG/PNG payloads (they do not shrink), else lz4."""
    if compression not in COMPRESSIONS:
        msg = f"compression must be one of {', '.join(COMPRESSIONS)}, not {compression!r}"
        raise OutputError(msg)
    if compression != "auto":
        return compression
    return "none" if image_payload == "compressed" else "lz4"


_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, record length, channel id, sequence, log time, publish time
_CHUNK_HEAD = struct.Struct("<BQQQQI")  # opcode, record length, start time, end time, uncompressed size, its CRC
_RECORD_HEAD = struct.Struct("<BQ")  # opcode, record length
_MAX_ID = 0xFFFF  # schema and channel ids are uint16
_MAX_CHUNK_DATA = MAX_CHUNK_BYTES - (1 << 20)  # room for the schema and channel records a chunk repeats

# The private state of mcap's Writer that _FastWriter uses (name-mangled; mcap is pinned below 1.7 for it). Where it
# is missing, _FastWriter falls back to mcap's own code, slower and without verbatim chunks, so that nothing fails:
# tests/test_mcap_private.py checks every name here on a real Writer, and that it is still of the kind used here.
MESSAGE_STATE = ("_Writer__statistics", "_Writer__chunk_builder", "_Writer__chunk_size")  # the fast add_message
CHUNK_STATE = (  # besides MESSAGE_STATE: the fast chunk writing, input ids, verbatim chunks
    "_Writer__stream", "_Writer__record_builder", "_Writer__compression", "_Writer__enable_crcs",
    "_Writer__enable_data_crcs", "_Writer__index_types", "_Writer__chunk_indices", "_Writer__flush", "_Writer__schemas",
    "_Writer__channels",
)
# The Writer's chunk builder's state that the fast add_message and chunk writing read and reset (private too).
BUILDER_STATE = ("record_writer", "num_messages", "message_start_time", "message_end_time", "message_indices", "add_schema",
                 "add_channel")
# Looked up on Writer itself: _FastWriter overrides it (under the mangled name, so that Writer.finish calls the override).
FINALIZE_CHUNK = "_Writer__finalize_chunk"


class _FastWriter(Writer):
    """mcap's Writer with a faster add_message for chunked output: the same bytes, indexes and statistics.

    mcap builds each Message record field by field (six small writes and a length patch: about 29 us a message);
    copying a log is mostly that. This packs the record header in one struct call and does the chunk builder's and the
    statistics' bookkeeping inline. It also writes an input's chunks verbatim (add_raw_chunk), which is what makes
    copying a log about as fast as reading it. It reaches into mcap's private state, so it checks that state exists
    once and otherwise falls back to mcap's own path (and no verbatim chunks); the copy tests compare every record
    with the input.
    """

    def __init__(self, *args: object, **kwargs: object) -> None:
        super().__init__(*args, **kwargs)
        self._fast = (
            hasattr(Writer, FINALIZE_CHUNK)
            and all(hasattr(self, a) for a in MESSAGE_STATE)
            and all(hasattr(self._Writer__chunk_builder, a) for a in BUILDER_STATE)
        )
        self._fast_chunks = (
            self._fast
            and all(hasattr(self, a) for a in CHUNK_STATE)
            and not self._Writer__enable_data_crcs  # pedlog never asks for the data-section CRC
        )

    def _Writer__finalize_chunk(self) -> None:  # overrides mcap's name-mangled private method
        """Write the open chunk straight from its buffer: the same records as mcap's, three fewer copies of the data.

        mcap copies a chunk's bytes out of its buffer, into a record builder, out of that and into the file; for a log
        of camera images that copying cost about as much as reading the log. Here the file gets the buffer's memory.
        """
        cb = self._Writer__chunk_builder
        buf = getattr(getattr(cb, "record_writer", None), "_buffer", None)
        if not self._fast_chunks or buf is None:
            Writer._Writer__finalize_chunk(self)  # type: ignore[attr-defined]
            return
        if cb.num_messages == 0:
            return
        self._Writer__statistics.chunk_count += 1
        usize = buf.tell()
        view = buf.getbuffer()
        try:
            raw = view[:usize]
            kind = self._Writer__compression
            if kind == CompressionType.LZ4:
                name, data = "lz4", lz4.frame.compress(raw)
            elif kind == CompressionType.ZSTD:
                name, data = "zstd", zstandard.compress(raw)
            else:
                name, data = "", raw
            crc = zlib.crc32(raw) if self._Writer__enable_crcs else 0
            self._Writer__flush()  # records queued outside the chunk go first
            stream = self._Writer__stream
            start = stream.tell()
            cname = name.encode()
            body_len = 8 + 8 + 8 + 4 + 4 + len(cname) + 8 + len(data)
            head = _CHUNK_HEAD.pack(Opcode.CHUNK, body_len, cb.message_start_time, cb.message_end_time, usize, crc)
            stream.write(head + struct.pack("<I", len(cname)) + cname + struct.pack("<Q", len(data)))
            stream.write(data)
            data_len = len(data)
            raw.release()
        finally:
            view.release()  # before the buffer is dropped: a BytesIO with exported memory cannot be resized
        index = ChunkIndex(
            message_start_time=cb.message_start_time,
            message_end_time=cb.message_end_time,
            chunk_start_offset=start,
            chunk_length=9 + body_len,
            message_index_offsets={},
            message_index_length=0,
            compression=name,
            compressed_size=data_len,
            uncompressed_size=usize,
        )
        rb = self._Writer__record_builder
        index_start = stream.tell()
        if self._Writer__index_types & IndexType.MESSAGE:
            for cid, mi in cb.message_indices.items():
                index.message_index_offsets[cid] = index_start + rb.count
                mi.write(rb)
        index.message_index_length = rb.count
        self._Writer__flush()
        self._Writer__chunk_indices.append(index)
        # ChunkBuilder.reset() would copy the whole buffer out once more (getvalue) only to drop it.
        cb.message_end_time = 0
        cb.message_indices.clear()
        cb.message_start_time = 0
        cb.record_writer._buffer = io.BytesIO()
        cb.num_messages = 0

    # -- input records under their own ids, and verbatim chunks ---------------------------------------------------
    # A copied chunk's messages name the input's channel ids, and its schema and channel records the input's schema
    # ids, so the output keeps those ids and gives its own channels and schemas ids above them.

    def _next_id(self, taken: dict[int, object], what: str) -> int:
        new = max(taken, default=0) + 1
        if new > _MAX_ID:
            msg = f"the input log uses {what} id {_MAX_ID}; pedlog cannot add its own {what}s beside it"
            raise OutputError(msg)
        return new

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        if not self._fast_chunks:
            return super().register_schema(name, encoding, data)
        schemas = self._Writer__schemas
        schema = Schema(id=self._next_id(schemas, "schema"), data=data, encoding=encoding, name=name)
        schemas[schema.id] = schema
        self._Writer__statistics.schema_count += 1
        self._Writer__chunk_builder.add_schema(schema)
        return schema.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int, metadata: dict[str, str] | None = None) -> int:
        if not self._fast_chunks:
            return super().register_channel(topic, message_encoding, schema_id, dict(metadata or {}))
        channels = self._Writer__channels
        channel = Channel(
            id=self._next_id(channels, "channel"), topic=topic, message_encoding=message_encoding, schema_id=schema_id,
            metadata=dict(metadata or {}),
        )
        channels[channel.id] = channel
        self._Writer__statistics.channel_count += 1
        self._Writer__chunk_builder.add_channel(channel)
        return channel.id

    def declare_schema(self, schema: Schema) -> None:
        """Write an input schema under its own id, outside any chunk (so it precedes every chunk that uses it)."""
        self._Writer__schemas[schema.id] = schema
        self._Writer__statistics.schema_count += 1
        schema.write(self._Writer__record_builder)
        self._Writer__flush()

    def declare_channel(self, channel: Channel) -> None:
        """Write an input channel under its own id, outside any chunk."""
        self._Writer__channels[channel.id] = channel
        self._Writer__statistics.channel_count += 1
        channel.write(self._Writer__record_builder)
        self._Writer__flush()

    def add_raw_chunk(self, chunk: RawChunk) -> None:
        """Write an input chunk verbatim, then its message indexes; index it and count its messages."""
        self._Writer__flush()
        stream = self._Writer__stream
        start = stream.tell()
        stream.write(_RECORD_HEAD.pack(Opcode.CHUNK, len(chunk.body)))
        stream.write(chunk.body)
        index = ChunkIndex(
            message_start_time=chunk.start_time,
            message_end_time=chunk.end_time,
            chunk_start_offset=start,
            chunk_length=9 + len(chunk.body),
            message_index_offsets={},
            message_index_length=0,
            compression=chunk.compression,
            compressed_size=chunk.compressed_size,
            uncompressed_size=chunk.uncompressed_size,
        )
        rb = self._Writer__record_builder
        index_start = stream.tell()
        stats = self._Writer__statistics
        for cid, entries in chunk.message_index.items():
            if self._Writer__index_types & IndexType.MESSAGE:
                index.message_index_offsets[cid] = index_start + rb.count
                MessageIndex(channel_id=cid, records=entries).write(rb)
            stats.channel_message_counts[cid] += len(entries)
            first, last = min(t for t, _ in entries), max(t for t, _ in entries)
            if stats.message_count == 0 or first < stats.message_start_time:
                stats.message_start_time = first
            stats.message_end_time = max(stats.message_end_time, last)
            stats.message_count += len(entries)
        index.message_index_length = rb.count
        self._Writer__flush()
        self._Writer__chunk_indices.append(index)
        stats.chunk_count += 1
        # The chunk carries its own schema and channel records; where they differ from the ones declared from the
        # input's summary (a damaged summary), the output's summary must repeat the chunk's, as the input's data
        # section has them. LogSource lets a copied chunk define only ids that were declared.
        for table, records in ((self._Writer__schemas, chunk.schemas), (self._Writer__channels, chunk.channels)):
            for rec in records:
                if rec.id in table and table[rec.id] != rec:
                    table[rec.id] = rec

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0) -> None:
        chunk = self._Writer__chunk_builder if self._fast else None
        buf = getattr(getattr(chunk, "record_writer", None), "_buffer", None)
        if buf is None:
            super().add_message(channel_id, log_time, data, publish_time, sequence)
            return
        if chunk.num_messages and buf.tell() + 31 + len(data) > _MAX_CHUNK_DATA:
            # mcap closes a chunk once it has passed the chunk size; one large message after a full chunk would make
            # a chunk that pedlog's own reader refuses (pedlog.io.limits.MAX_CHUNK_BYTES): close this one first.
            self._Writer__finalize_chunk()
            chunk = self._Writer__chunk_builder
            buf = getattr(getattr(chunk, "record_writer", None), "_buffer", None)
            if buf is None:
                super().add_message(channel_id, log_time, data, publish_time, sequence)
                return
        stats = self._Writer__statistics
        if stats.message_count == 0 or log_time < stats.message_start_time:
            stats.message_start_time = log_time
        if log_time > stats.message_end_time:
            stats.message_end_time = log_time
        stats.channel_message_counts[channel_id] += 1
        stats.message_count += 1
        if chunk.num_messages == 0 or log_time < chunk.message_start_time:
            chunk.message_start_time = log_time
        if log_time > chunk.message_end_time:
            chunk.message_end_time = log_time
        index = chunk.message_indices.get(channel_id)
        if index is None:
            index = chunk.message_indices[channel_id] = MessageIndex(channel_id=channel_id, records=[])
        index.records.append((log_time, buf.tell()))
        chunk.num_messages += 1
        buf.write(_MESSAGE_HEAD.pack(Opcode.MESSAGE, 22 + len(data), channel_id, sequence, log_time, publish_time))
        buf.write(data)
        if buf.tell() > self._Writer__chunk_size:
            self._Writer__finalize_chunk()


@functools.cache
def chunk_copy_supported() -> bool:
    """Say whether this mcap version's writer has the state that verbatim chunk copying relies on."""
    return _FastWriter(io.BytesIO())._fast_chunks


class OutputLog(KeptOnCleanExit):
    """An output MCAP being written; use as a context manager, the file appears under its name on a clean exit."""

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        force: bool = False,
        input_path: str | os.PathLike[str] | None = None,
        chunk_size: int = 4 * 1024 * 1024,
        compression: str = "auto",
        image_payload: str | None = None,
        profile: str = "",
    ) -> None:
        self.path = Path(path)
        self._temp = TempFile(self.path, "output log")  # created and locked by open(), for this run alone
        self.temp_path = self._temp.temp  # a name of this run's own (open() picks another if it is taken)
        self.compression = resolve_compression(compression, image_payload)
        self.chunk_size = int(chunk_size)
        self.profile = profile
        self.messages_written = 0
        # A temp file that a killed earlier run (SIGKILL, power loss) left behind, which taking the output name's lock
        # removed (open(), or the run's pedlog.paths.hold_outputs before it); open() refuses if another run holds it.
        self.stale_temp: Path | None = None
        self._file: IO[bytes] | None = None
        self._writer: Writer | None = None
        self._schema_ids: dict[int, int] = {}  # input schema id -> output schema id
        self._channel_ids: dict[int, int] = {}  # input channel id -> output channel id
        self._schema_by_content: dict[tuple[str, str, bytes], int] = {}
        self._check_paths(force, input_path)

    def _check_paths(self, force: bool, input_path: str | os.PathLike[str] | None) -> None:
        """Refuse an output that is the input, a folder, inside a missing folder, or exists without force."""
        if self.chunk_size <= 0:
            msg = f"chunk size must be positive, not {self.chunk_size}"
            raise OutputError(msg)
        check_output_path(self.path, force=force, input_path=input_path, what="output log")

    # -- lifecycle --------------------------------------------------------------------------------------------------

    def open(self) -> OutputLog:
        """Lock the output's name and start writing to a temporary file of this run's own (removing killed runs')."""
        try:
            fd = self._temp.take()  # OutputError when another run is writing this output
            self.stale_temp = self._temp.stale
            self.temp_path = self._temp.temp
            # closefd=False: the descriptor, and with it the lock, stays open until the rename in close()
            self._file = os.fdopen(fd, "wb", closefd=False)
            self._writer = _FastWriter(
                self._file,
                chunk_size=self.chunk_size,
                compression=_COMPRESSION_TYPES[self.compression],
                index_types=IndexType.ALL,
                repeat_channels=True,
                repeat_schemas=True,
                use_chunking=True,
                use_statistics=True,
                use_summary_offsets=True,
            )
            self._writer.start(profile=self.profile, library="pedlog")
        except OSError as err:
            self._fail(err)
        except BaseException:
            self.abort()  # a stop signal while opening: __exit__ will not run, and nothing may stay behind
            raise
        return self

    def close(self) -> None:
        """Finish the log, fsync it and rename it onto the output name."""
        if self._writer is None or self._file is None:
            return
        try:
            self._writer.finish()
            self._file.flush()
            self._file.close()  # the descriptor stays open (closefd=False); commit() fsyncs and renames
            self._file = None
            self._writer = None
            self._temp.commit()
        except OSError as err:
            self._fail(err)

    def abort(self) -> None:
        """Drop the partial output: close and delete the temporary file (only if this run holds it)."""
        self._writer = None
        if self._file is not None:
            with contextlib.suppress(OSError):  # the file is being thrown away; a failing close changes nothing
                self._file.close()
            self._file = None
        self._temp.discard()

    def _fail(self, err: OSError) -> NoReturn:
        """Drop the partial output and raise OutputError naming the path."""
        self.abort()
        reason = err.strerror or str(err)
        msg = f"{self.path}: cannot write the output log: {reason}; free disk space or choose another output path"
        raise OutputError(msg) from err

    def __enter__(self) -> OutputLog:
        return self.open()

    def _w(self) -> Writer:
        if self._writer is None:
            msg = f"{self.path}: the output log is not open (use `with OutputLog(...) as out:`)"
            raise OutputError(msg)
        return self._writer

    # -- copying input records --------------------------------------------------------------------------------------

    def declare_input(self, schemas: list[Schema], channels: list[Channel]) -> None:
        """Write every schema and channel of an indexed input under its own id, before any copied chunk.

        Call it before pedlog's own channels are added (they take the next free ids), where `chunk_copy_supported()`.
        """
        w = self._w()
        if not isinstance(w, _FastWriter) or not chunk_copy_supported():
            msg = f"{self.path}: this mcap version's writer cannot copy chunks verbatim; copy the messages instead"
            raise OutputError(msg)
        try:
            for schema in sorted(schemas, key=lambda s: s.id):
                if schema.id == 0:
                    continue  # id 0 means "no schema"; no record carries it
                w.declare_schema(schema)
                self._schema_ids[schema.id] = schema.id
                self._schema_by_content.setdefault((schema.name, schema.encoding, bytes(schema.data)), schema.id)
            for channel in sorted(channels, key=lambda c: c.id):
                w.declare_channel(channel)
                self._channel_ids[channel.id] = channel.id
        except OSError as err:
            self._fail(err)

    def copy_chunk(self, chunk: RawChunk) -> None:
        """Write an input chunk verbatim (its channels must have come through declare_input)."""
        w = self._w()
        assert isinstance(w, _FastWriter)
        try:
            w.add_raw_chunk(chunk)
        except OSError as err:
            self._fail(err)
        self.messages_written += chunk.message_count

    def copy_schema(self, schema: Schema | None) -> int:
        """Register an input schema once (name, encoding and data unchanged) and return its output id; None -> 0."""
        if schema is None:
            return 0
        sid = self._schema_ids.get(schema.id)
        if sid is None:
            sid = self._register_schema(schema.name, schema.encoding, bytes(schema.data))
            self._schema_ids[schema.id] = sid
        return sid

    def copy_channel(self, channel: Channel, schema: Schema | None) -> int:
        """Register an input channel once (topic, encoding and metadata unchanged) and return its output id."""
        cid = self._channel_ids.get(channel.id)
        if cid is None:
            if channel.schema_id and (schema is None or schema.id != channel.schema_id):
                msg = f"copy_channel({channel.topic}): give the channel's schema {channel.schema_id}"
                raise ValueError(msg)
            sid = self.copy_schema(schema)
            try:
                cid = self._w().register_channel(channel.topic, channel.message_encoding, sid, dict(channel.metadata))
            except OSError as err:
                self._fail(err)
            self._channel_ids[channel.id] = cid
        return cid

    def copy_message(self, channel: Channel, message: Message, schema: Schema | None = None) -> None:
        """Write an input message unchanged (data, log_time, publish_time, sequence) on its copied channel."""
        cid = self._channel_ids.get(channel.id)
        if cid is None:
            cid = self.copy_channel(channel, schema)
        self.write(cid, message.log_time, message.publish_time, message.data, message.sequence)

    def add_attachment(self, attachment: Attachment) -> None:
        """Copy an input attachment unchanged."""
        try:
            self._w().add_attachment(
                create_time=attachment.create_time, log_time=attachment.log_time, name=attachment.name,
                media_type=attachment.media_type, data=attachment.data,
            )
        except OSError as err:
            self._fail(err)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """Write a metadata record (string keys and values)."""
        try:
            self._w().add_metadata(name, {str(k): str(v) for k, v in data.items()})
        except OSError as err:
            self._fail(err)

    # -- pedlog's own channels --------------------------------------------------------------------------------------

    def add_channel(
        self,
        topic: str,
        message_encoding: str,
        schema_name: str,
        schema_encoding: str,
        schema_data: bytes | str,
        metadata: dict[str, str] | None = None,
    ) -> int:
        """Register one of pedlog's channels (its schema only once per content) and return its id."""
        data = schema_data.encode() if isinstance(schema_data, str) else bytes(schema_data)
        sid = self._register_schema(schema_name, schema_encoding, data)
        try:
            return self._w().register_channel(topic, message_encoding, sid, dict(metadata or {}))
        except OSError as err:
            self._fail(err)
            raise  # unreachable: _fail raises

    def write(self, channel_id: int, log_time: int, publish_time: int, data: bytes, sequence: int = 0) -> None:
        """Write one message on an output channel."""
        try:
            self._w().add_message(channel_id, log_time=log_time, data=data, publish_time=publish_time, sequence=sequence)
        except OSError as err:
            self._fail(err)
        self.messages_written += 1

    def _register_schema(self, name: str, encoding: str, data: bytes) -> int:
        """Register a schema unless one with the same name, encoding and data already is; return its id."""
        key = (name, encoding, data)
        sid = self._schema_by_content.get(key)
        if sid is None:
            try:
                sid = self._w().register_schema(name, encoding, data)
            except OSError as err:
                self._fail(err)
            self._schema_by_content[key] = sid
        return sid


__all__ = ["COMPRESSIONS", "TEMP_SUFFIX", "OutputLog", "chunk_copy_supported", "resolve_compression", "temp_paths_for"]
