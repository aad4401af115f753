"""The MCAP record machinery under LogSource, on top of mcap's own opcodes and record classes.

mcap parses the records (`mcap.records`, `mcap.opcode.Opcode`); this module adds only what mcap lacks for a log that
may be damaged: every length checked against the file and a limit before anything is allocated, chunk decompression
that stops one byte past the size the chunk claims, the complete records of a chunk that the file cuts off, and the
byte offset of the record where a damaged stream stops (`Damage`), so that LogSource can say where it stopped, whether
it can go on after a damaged chunk (`Damage.resumable`) and which of the chunk's records are still good (`Damage.kept`).
Parsing costs what the real records cost: an opcode 0x00 (invalid in MCAP: zero bytes where a record should start) is
damage, not a record, and a chunk may hold only a few records of kinds that do not belong in chunks; a compressed
chunk of more than 64 MiB is streamed through once in 4 MiB pieces (CRC, record framing) so that only the data its
good records need is ever held whole (an honest zstd chunk of 1 GiB of zeros is a few KiB in the file). The summary
section is checked against its CRC (`summary_crc_ok`) and its schema and channel records can be read one by one with
their offsets (`summary_records`), so that a damaged summary is told, and named, rather than believed.
Private to pedlog.io: LogSource is the interface.
"""

from __future__ import annotations

import io
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from typing import IO

import lz4.frame
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Chunk, Footer, Message, MessageIndex, Metadata, Schema

from pedlog.io.limits import MAX_CHUNK_BYTES, MAX_RECORD_BYTES  # a record / a chunk's data over these is refused

MAGIC = b"\x89MCAP0\r\n"
CHUNK_SLACK = 1024  # a chunk record may exceed its uncompressed-size limit by its header fields (and a little)
CHUNK_EXTRA = MAX_CHUNK_BYTES - MAX_RECORD_BYTES  # what a chunk's data may hold beyond one largest record


def chunk_limit(record_limit: int) -> int:
    """Return the most uncompressed bytes a chunk may claim, for a reader that takes records of up to record_limit."""
    return record_limit + CHUNK_EXTRA


FOOTER_LEN = 9 + 20  # opcode + length + summary_start, summary_offset_start, summary_crc
COMPRESSIONS = ("", "lz4", "zstd")
# Records of other kinds than schema, channel and message that one chunk may hold (the spec allows only those three;
# mcap's reader skips the rest): a chunk of millions of empty unknown records costs a Python loop per record.
MAX_OTHER_RECORDS_IN_CHUNK = 1024
# The messages of one chunk that may be held in memory at once (about 300 bytes each as Python objects): a zstd chunk
# of a million empty messages is a few KiB in the file. Real chunks hold far fewer (4 MiB of 31-byte records: 135,000).
MAX_MESSAGES_IN_CHUNK = 1_000_000
# A compressed chunk larger than this is first streamed through in pieces (CRC and record framing) before its data
# is held whole: an honest zstd chunk of 1 GiB of zero bytes is a few KiB in the file.
PRESCAN_BYTES = 64 << 20
_PIECE = 4 << 20
# What a damaged byte stream makes mcap, struct, lz4 and zstandard raise; all of it becomes Damage or InputError.
READ_ERRORS = (
    McapError, ValueError, struct.error, EOFError, KeyError, IndexError, RuntimeError, MemoryError, OverflowError,
    zstandard.ZstdError, UnicodeDecodeError,
)

Record = Schema | Channel | Message | Attachment | Metadata

_RECORD_HEAD = struct.Struct("<BQ")  # opcode, record length: what precedes every record
# A chunk's fields before its compression name (mcap's Chunk.read order). Read here rather than by Chunk.read because
# a cut-off chunk's header must be read field by field to tell where the file ends; Chunk.read needs the whole record.
_CHUNK_FIXED = struct.Struct("<QQQII")  # message start time, end time, uncompressed size, its CRC, compression length
_MESSAGE_FIXED = 2 + 4 + 8 + 8  # channel id, sequence, log time, publish time
_DATA_OPCODES = (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE, Opcode.ATTACHMENT, Opcode.METADATA)
_PARSERS = {Opcode.SCHEMA: Schema.read, Opcode.CHANNEL: Channel.read, Opcode.ATTACHMENT: Attachment.read,
            Opcode.METADATA: Metadata.read}


class Damage(Exception):
    """The byte stream stops making sense at `offset` (a record's or chunk's start), for the reason `what`.

    `resumable`: the damage lies inside a chunk record whose extent is sure (its length fields agree with each other
    and with the file), so a scan can skip that chunk and go on with the record after it. `kept`: the damage is a
    record inside a chunk whose data decompressed and passed its CRC, and the `kept` bytes of `data` (the chunk's
    uncompressed data) before it hold whole, good records.
    """

    def __init__(self, offset: int, what: str, *, resumable: bool = False, kept: int | None = None) -> None:
        super().__init__(what)
        self.offset = offset
        self.what = what
        self.resumable = resumable
        self.kept = kept
        self.data: bytes | None = None  # the chunk's uncompressed data, when `kept` is set


def record_name(opcode: int) -> str:
    """Return a record kind's name for messages ("message index"), or "unknown (opcode 0x..)"."""
    try:
        return Opcode(opcode).name.lower().replace("_", " ")
    except ValueError:
        return f"unknown (opcode {opcode:#x})"


class GuardedFile:
    """A read-only file view that refuses reads longer than the limit or than what is left of the file.

    mcap's readers call `read(length)` with lengths taken from the file; a buffered read allocates that many bytes
    before it finds out the file is shorter, so a corrupted length must be refused here first.
    """

    def __init__(self, f: IO[bytes], size: int, limit: int) -> None:
        self._f = f
        self._size = size
        self._limit = limit

    def read(self, n: int | None = -1) -> bytes:
        """Read n bytes, refusing an implausible n."""
        pos = self._f.tell()
        if n is None or n < 0:
            n = self._size - pos
        if n > self._limit or n > self._size - pos:
            msg = f"a record at byte {pos} claims {n} bytes, but only {self._size - pos} are left in the file"
            raise McapError(msg)
        return self._f.read(n)

    def seek(self, offset: int, whence: int = io.SEEK_SET) -> int:
        """Seek like the underlying file, refusing a target outside it (a corrupted offset in the summary)."""
        base = {io.SEEK_SET: 0, io.SEEK_CUR: self._f.tell(), io.SEEK_END: self._size}.get(whence, 0)
        target = base + offset
        if target < 0 or target > self._size:
            msg = f"an offset in the log points at byte {target}, outside the file ({self._size} bytes)"
            raise McapError(msg)
        return self._f.seek(target)

    def tell(self) -> int:
        """Return the position."""
        return self._f.tell()

    def seekable(self) -> bool:
        """Say it can seek."""
        return True


# -- single records at known offsets -----------------------------------------------------------------------------------


def _stream(body: bytes) -> ReadDataStream:
    return ReadDataStream(io.BytesIO(body))


def read_profile(f: IO[bytes], size: int) -> str:
    """Return the Header record's profile ("ros1", "ros2", ...), or "" when the header is unreadable."""
    f.seek(len(MAGIC))
    head = f.read(_RECORD_HEAD.size)
    if len(head) < _RECORD_HEAD.size:
        return ""
    opcode, length = _RECORD_HEAD.unpack(head)
    if opcode != Opcode.HEADER or length < 4 or length > min(1 << 20, size):
        return ""
    # Only the profile, the Header's first field, as Header.read reads it: a damaged library string after it must not
    # lose the profile, and a profile the record cuts off is refused (mcap's stream would return the part it holds).
    stream = _stream(f.read(length))
    try:
        n = stream.read4()
        profile = stream.read(n)
        return profile.decode("utf-8") if len(profile) == n else ""
    except READ_ERRORS:
        return ""


def read_footer(f: IO[bytes], size: int) -> Footer | None:
    """Return the Footer record that ends a file of `size` bytes (at least a footer and two magics), or None."""
    f.seek(size - len(MAGIC) - FOOTER_LEN)
    tail = f.read(FOOTER_LEN + len(MAGIC))
    opcode, length = _RECORD_HEAD.unpack_from(tail)
    if tail[FOOTER_LEN:] != MAGIC or opcode != Opcode.FOOTER or length != FOOTER_LEN - _RECORD_HEAD.size:
        return None
    return Footer.read(_stream(tail[_RECORD_HEAD.size : FOOTER_LEN]))


def summary_crc_ok(f: IO[bytes], size: int, footer: Footer) -> bool | None:
    """Say whether the summary section matches the footer's CRC; None when the writer stored none (0).

    The CRC covers the summary section and the footer up to its summary_crc field (the MCAP spec). Read in 1 MiB
    pieces: a summary is small, but its start comes from the file.
    """
    if footer.summary_crc == 0:
        return None
    crc_end = size - len(MAGIC) - FOOTER_LEN + _RECORD_HEAD.size + 16  # opcode, length, summary_start, offset_start
    if not len(MAGIC) <= footer.summary_start <= crc_end - _RECORD_HEAD.size - 16:
        return False
    f.seek(footer.summary_start)
    crc, left = 0, crc_end - footer.summary_start
    while left > 0:
        piece = f.read(min(left, 1 << 20))
        if not piece:
            return False
        crc = zlib.crc32(piece, crc)
        left -= len(piece)
    return crc == footer.summary_crc


SummaryRecords = dict[tuple[str, int], tuple[int, Schema | Channel]]


def summary_records(f: IO[bytes], start: int, end: int, limit: int) -> tuple[SummaryRecords, int | None]:
    """Return the summary section's schema and channel records by ("schema" | "channel", id), each with its offset.

    Read record by record from `start` to `end` (the footer); the second value is the offset of the first record
    that does not parse or runs past `end` (None when all do), where a damaged summary stops making sense.
    """
    out: SummaryRecords = {}
    pos = start
    f.seek(pos)
    while pos < end:
        head = f.read(_RECORD_HEAD.size)
        if len(head) < _RECORD_HEAD.size:
            return out, pos
        opcode, length = _RECORD_HEAD.unpack(head)
        if opcode == 0 or length > min(limit, end - pos - _RECORD_HEAD.size):
            return out, pos
        if opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
            try:
                rec = parse_record(opcode, f.read(length), pos)
            except Damage:
                return out, pos
            kind = "schema" if opcode == Opcode.SCHEMA else "channel"
            out.setdefault((kind, rec.id), (pos, rec))
        else:
            f.seek(length, io.SEEK_CUR)
        pos += _RECORD_HEAD.size + length
    return out, None


def chunk_head_at(f: IO[bytes], offset: int) -> tuple[int, int, int] | None:
    """Return (opcode, record length, uncompressed size) of the chunk at offset, None when the file cuts it off."""
    f.seek(offset)
    head = f.read(_RECORD_HEAD.size + _CHUNK_FIXED.size)
    if len(head) < _RECORD_HEAD.size + _CHUNK_FIXED.size:
        return None
    opcode, length = _RECORD_HEAD.unpack_from(head)
    _start, _end, usize, _crc, _clen = _CHUNK_FIXED.unpack_from(head, _RECORD_HEAD.size)
    return opcode, length, usize


def message_index_at(f: IO[bytes], offset: int, size: int, limit: int) -> MessageIndex | None:
    """Return the MessageIndex record at offset, or None when it is not one.

    Read as MessageIndex.read reads it, but only the whole entries that the record holds: the entries of an index whose
    length field is damaged are kept, where mcap's reader would fail on the first one past the record's end.
    """
    if offset < len(MAGIC) or offset > size - _RECORD_HEAD.size:  # a corrupted offset may not even fit a seek
        return None
    f.seek(offset)
    head = f.read(_RECORD_HEAD.size)
    if len(head) < _RECORD_HEAD.size:
        return None
    opcode, length = _RECORD_HEAD.unpack(head)
    if opcode != Opcode.MESSAGE_INDEX or length < 6 or length > min(limit, size - offset - _RECORD_HEAD.size):
        return None
    body = f.read(length)
    stream = _stream(body)
    channel_id = stream.read2()
    n = min(stream.read4(), len(body) - 6) // 16
    return MessageIndex(channel_id, [(stream.read8(), stream.read8()) for _ in range(n)])


def parse_record(opcode: int, body: bytes, pos: int) -> Record:
    """Parse one whole data record body with mcap's record classes; a body that does not parse is damage."""
    try:
        if opcode == Opcode.MESSAGE:
            if len(body) < _MESSAGE_FIXED:
                raise Damage(pos, "a message record is shorter than its fixed fields (corrupted)")
            return Message.read(_stream(body), len(body))
        return _PARSERS[opcode](_stream(body))
    except READ_ERRORS as err:
        raise Damage(pos, f"a {record_name(opcode)} record does not parse ({err})") from err


# -- chunks ------------------------------------------------------------------------------------------------------------


@dataclass
class ChunkRead:
    """A chunk record as read from the file: mcap's Chunk, and what checking and copying it need besides."""

    chunk: Chunk
    body: bytes  # the record after its opcode and length, as it lies in the file (less, when cut off)
    length: int  # the record length that its header claims
    cut: bool  # the file ends before the record does
    framed: bool = False  # its fields add up to its length exactly: the record's extent is sure (see Damage.resumable)


def read_chunk(f: IO[bytes], pos: int, length: int, left: int, limit: int) -> ChunkRead:
    """Read the body of the chunk record at pos (the file stands after its length field); check its header fields.

    `left` is what the file holds after the record's length field. A chunk cut off by the file's end is read as far
    as it goes; `chunk_records` then yields its complete records.
    """
    limit = chunk_limit(limit)  # `limit` is the reader's record limit
    if length > limit + CHUNK_SLACK:
        raise Damage(pos, f"a chunk claims {length} bytes, more than pedlog accepts")
    cut = length > left
    body = f.read(min(length, left))
    if len(body) < _CHUNK_FIXED.size:
        raise Damage(pos, "the file ends inside a chunk header (the recording was cut off)")
    start, end, usize, crc, clen = _CHUNK_FIXED.unpack_from(body)
    p = _CHUNK_FIXED.size
    name_end = p + clen
    dlen = struct.unpack_from("<Q", body, name_end)[0] if len(body) >= name_end + 8 else None
    # Every writer writes exactly these fields; when they add up to the record's length, a damaged byte inside the
    # chunk cannot have moved the record after it, so a scan may skip this chunk and go on.
    framed = not cut and dlen is not None and name_end + 8 + dlen == length
    if usize > limit:
        raise Damage(pos, f"a chunk claims {usize} uncompressed bytes, more than pedlog accepts", resumable=framed)
    compression = body[p:name_end].decode("utf-8", "replace")
    if compression not in COMPRESSIONS:
        raise Damage(pos, f"a chunk uses unsupported compression {compression!r}", resumable=framed)
    if dlen is None:
        raise Damage(pos, "the file ends inside a chunk header (the recording was cut off)")
    p = name_end + 8
    if not cut and dlen > len(body) - p:
        msg = f"a chunk's data claims {dlen} bytes, but the chunk holds only {len(body) - p} (corrupted)"
        raise Damage(pos, msg)
    chunk = Chunk(
        compression=compression, data=body[p : p + dlen], message_start_time=start, message_end_time=end,
        uncompressed_crc=crc, uncompressed_size=usize,
    )
    return ChunkRead(chunk, body, length, cut, framed)


def decompress(compression: str, data: bytes, usize: int) -> bytes:
    """Return a chunk's data decompressed, at most usize + 1 bytes whatever its frame header says.

    One byte more than claimed is enough to tell a lying chunk; a decompression bomb never gets further.
    zstandard's one-shot decompress(data, max_output_size) is not used (nor mcap's get_chunk_data_stream, which calls
    it): it ignores the limit and allocates the content size that the frame header states. lz4.frame.decompress has
    no limit; its decompressor object does.
    """
    if compression == "zstd":
        with zstandard.ZstdDecompressor().stream_reader(data) as reader:
            return reader.read(usize + 1)
    if compression == "lz4":
        return lz4.frame.LZ4FrameDecompressor().decompress(data, max_length=usize + 1)
    return data


def _pieces(compression: str, data: bytes, usize: int) -> Iterator[bytes]:
    """Yield a compressed chunk's data decompressed in pieces of at most 4 MiB, at most usize + 1 bytes in all."""
    left = usize + 1
    if compression == "zstd":
        with zstandard.ZstdDecompressor().stream_reader(data) as reader:
            while left > 0:
                piece = reader.read(min(_PIECE, left))
                if not piece:
                    return
                left -= len(piece)
                yield piece
        return
    d = lz4.frame.LZ4FrameDecompressor()
    piece = d.decompress(data, max_length=min(_PIECE, left))
    while piece:
        left -= len(piece)
        yield piece
        if d.eof or left <= 0:
            return
        piece = d.decompress(b"", max_length=min(_PIECE, left))


@dataclass
class _Prescan:
    """What streaming through a chunk's data told: its size and CRC, and where its records stop making sense."""

    size: int = 0
    crc: int = 0
    bad_at: int | None = None  # the offset of the first record that _records_in would refuse
    what: str = ""


def _prescan(compression: str, data: bytes, usize: int, max_messages: int | None) -> _Prescan:
    """Stream through a chunk's data once: its CRC, its size, and the first bad record's offset (headers only).

    The checks are _records_in's framing checks (zero opcode, a record past the end, a short message, too many
    records of other kinds or messages); what they cannot see (a schema or channel that does not parse) the parse of
    the data before `bad_at` still finds.
    """
    out = _Prescan()
    carry = b""  # the last bytes before the piece at hand: a record header may straddle pieces
    at = 0  # the offset of the next record header
    others = messages = 0
    for piece in _pieces(compression, data, usize):
        base = out.size
        out.size += len(piece)
        out.crc = zlib.crc32(piece, out.crc)
        while out.bad_at is None and at + _RECORD_HEAD.size <= out.size:
            if at < base:  # the header began before this piece (at > base - 9: it would have been read then)
                head = (carry + piece)[at - (base - len(carry)) :][: _RECORD_HEAD.size]
            else:
                head = piece[at - base : at - base + _RECORD_HEAD.size]
            opcode, length = _RECORD_HEAD.unpack(head)
            what = ""
            if opcode == 0:
                what = "a chunk holds zero bytes where a record should start (opcode 0x00 is no MCAP record)"
            elif length > usize - at - _RECORD_HEAD.size:
                what = f"a record inside the chunk claims {length} bytes, more than the chunk holds (corrupted)"
            elif opcode == Opcode.MESSAGE:
                messages += 1
                if length < _MESSAGE_FIXED:
                    what = "a message record is shorter than its fixed fields (corrupted)"
                elif max_messages is not None and messages > max_messages:
                    what = f"a chunk holds more than {max_messages} messages, more than pedlog holds in memory at once"
            elif opcode not in (Opcode.SCHEMA, Opcode.CHANNEL):
                others += 1
                if others > MAX_OTHER_RECORDS_IN_CHUNK:
                    what = (
                        f"a chunk holds more than {MAX_OTHER_RECORDS_IN_CHUNK} records that are not schemas, channels "
                        f"or messages (opcode {opcode:#04x} here; corrupted)"
                    )
            if what:
                out.bad_at, out.what = at, what
            else:
                at += _RECORD_HEAD.size + length
        n = _RECORD_HEAD.size
        carry = piece[-n:] if len(piece) >= n else (carry + piece)[-n:]
    if out.bad_at is None and at < out.size == usize:
        out.bad_at, out.what = at, "a chunk ends inside a record header (corrupted)"
    return out


def chunk_records(
    read: ChunkRead, pos: int, index: dict[int, list[tuple[int, int]]] | None = None, *, max_messages: int | None = None
) -> Iterator[Schema | Channel | Message]:
    """Yield the schema, channel and message records of the chunk at pos, checked; a cut-off chunk's whole ones.

    A chunk the file cuts off yields the records that are complete, then raises Damage: no CRC can vouch for them.
    A whole chunk that does not decompress or fails its CRC raises Damage before yielding anything; one whose data
    passes but holds a bad record yields the records before it, then raises Damage with `kept` and `data` set.
    `index`, when given, gets each message's (log time, offset in the uncompressed data) under its channel id.
    `max_messages`, for a reader that holds a chunk's messages in memory: more than that many is damage.
    """
    chunk = read.chunk
    usize = chunk.uncompressed_size
    if read.cut:
        try:
            buf = decompress(chunk.compression, chunk.data, usize)[:usize]
        except READ_ERRORS:
            buf = b""
        yield from _records_in(buf, pos, partial=True)
        raise Damage(pos, f"the file ends inside a chunk of {read.length} bytes (the recording was cut off)")
    framed = read.framed
    scan = None
    try:
        if chunk.compression and usize > PRESCAN_BYTES:
            scan = _prescan(chunk.compression, chunk.data, usize, max_messages)
            size, crc = scan.size, scan.crc
            # Only what the records before the first bad one need is held whole (all of it, for a good chunk).
            keep = usize if scan.bad_at is None else scan.bad_at
            buf = decompress(chunk.compression, chunk.data, keep)[:keep] if size == usize else b""
        else:
            buf = decompress(chunk.compression, chunk.data, usize)
            size, crc = len(buf), None
    except READ_ERRORS as err:
        raise Damage(pos, f"a {chunk.compression} chunk does not decompress ({err})", resumable=framed) from err
    if size > usize:
        msg = f"a {chunk.compression} chunk expands past the {usize} bytes it claims (corrupted, or a decompression bomb)"
        raise Damage(pos, msg, resumable=framed)
    if size != usize:
        raise Damage(pos, f"a chunk decompressed to {size} bytes instead of {usize}", resumable=framed)
    if chunk.uncompressed_crc and (zlib.crc32(buf) if crc is None else crc) != chunk.uncompressed_crc:
        raise Damage(pos, "a chunk fails its CRC check (corrupted)", resumable=framed)
    try:
        yield from _records_in(buf, pos, partial=False, index=index, max_messages=max_messages)
        if scan is not None and scan.bad_at is not None:
            p = scan.bad_at
            raise Damage(pos, f"{scan.what} at byte {p} of its {usize} bytes of data", kept=p)
    except Damage as dmg:
        dmg.resumable = framed
        dmg.data = buf
        raise


def _records_in(
    buf: bytes, pos: int, *, partial: bool, index: dict[int, list[tuple[int, int]]] | None = None,
    max_messages: int | None = None,
) -> Iterator[Schema | Channel | Message]:
    """Yield the schema, channel and message records in a chunk's data; a record that cannot be one is damage.

    The Damage says where in the data (`kept`: the bytes before the bad record). With `partial` (a cut-off chunk),
    the records up to the first incomplete one instead.
    """
    p, end = 0, len(buf)
    view = memoryview(buf)
    # Messages are read straight from the chunk's data (one copy of their payload); their length bounds the read.
    whole = io.BytesIO(buf)
    stream = ReadDataStream(whole)
    others = 0
    messages = 0

    def bad(what: str) -> Damage:
        return Damage(pos, f"{what} at byte {p} of its {end} bytes of data", kept=p)

    while p < end:
        if end - p < _RECORD_HEAD.size:
            if partial:
                return
            raise bad("a chunk ends inside a record header (corrupted)")
        opcode, length = _RECORD_HEAD.unpack_from(buf, p)
        if opcode == 0:
            # Zero bytes where a record should start: opcode 0x00 is invalid in MCAP. Read as records, a run of them
            # would be 116,000 empty records per MiB (a zstd chunk of zeros is a few bytes per MiB in the file).
            if partial:
                return
            raise bad("a chunk holds zero bytes where a record should start (opcode 0x00 is no MCAP record)")
        if length > end - p - _RECORD_HEAD.size:
            if partial:
                return
            raise bad(f"a record inside the chunk claims {length} bytes, more than the chunk holds (corrupted)")
        body_at = p + _RECORD_HEAD.size
        if opcode == Opcode.MESSAGE:
            if length < _MESSAGE_FIXED:
                raise bad("a message record is shorter than its fixed fields (corrupted)")
            messages += 1
            if max_messages is not None and messages > max_messages:
                raise bad(f"a chunk holds more than {max_messages} messages, more than pedlog holds in memory at once")
            whole.seek(body_at)
            rec = Message.read(stream, length)
            if index is not None:
                index.setdefault(rec.channel_id, []).append((rec.log_time, p))
            yield rec
        elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
            try:
                rec = parse_record(opcode, bytes(view[body_at : body_at + length]), pos)
            except Damage as err:
                raise bad(err.what) from err
            yield rec
        else:
            others += 1
            if others > MAX_OTHER_RECORDS_IN_CHUNK:
                if partial:
                    return
                raise bad(
                    f"a chunk holds more than {MAX_OTHER_RECORDS_IN_CHUNK} records that are not schemas, channels or "
                    f"messages (opcode {opcode:#04x} here; corrupted)"
                )
        p = body_at + length


# -- the linear scan ---------------------------------------------------------------------------------------------------


class RecordScan:
    """The data records of a log in file order, each with the byte offset of its record (in a chunk: the chunk's).

    Iterating reads from after the magic to the footer and raises Damage where the byte stream stops making sense;
    `in_data` then says whether that was still in the data section. A damaged chunk whose extent is sure
    (Damage.resumable) does not stop it: its good records (if any) come first, then the Damage itself is yielded in
    place of a record, and the scan goes on after the chunk. Chunk bodies are skipped unless `chunks`; the summary
    section's records (which repeat schemas and channels) are skipped.
    """

    def __init__(self, f: IO[bytes], size: int, limit: int, *, chunks: bool) -> None:
        self._f = f
        self._size = size
        self._limit = limit
        self._chunks = chunks
        self.in_data = True

    def __iter__(self) -> Iterator[tuple[int, Record | Damage]]:
        f, size, limit = self._f, self._size, self._limit
        pos = len(MAGIC)
        f.seek(pos)
        while True:
            head = f.read(_RECORD_HEAD.size)
            if not head:
                raise Damage(pos, "the file ends without a footer (the recording was cut off)")
            if len(head) < _RECORD_HEAD.size:
                raise Damage(pos, "the file ends inside a record header (the recording was cut off)")
            opcode, length = _RECORD_HEAD.unpack(head)
            left = size - pos - _RECORD_HEAD.size
            if opcode == 0:
                # Zero bytes (a preallocated file's tail, or damage): no record has opcode 0x00, and skipping them as
                # empty unknown records would cost a loop per 9 bytes.
                raise Damage(pos, "the file holds zero bytes where a record should start (opcode 0x00 is no MCAP record)")
            if opcode == Opcode.FOOTER:
                # Check the length before seeking: a huge one does not fit a file offset (ValueError).
                if length > left:
                    raise Damage(pos, "the file ends inside its footer (cut off)")
                f.seek(pos + _RECORD_HEAD.size + length)
                if f.read(len(MAGIC)) != MAGIC:
                    raise Damage(pos, "the file ends inside its footer (cut off)")
                return
            if opcode == Opcode.DATA_END:
                self.in_data = False  # the summary section repeats schemas and channels; nothing more to yield
            if not self.in_data and length <= left:
                f.seek(length, io.SEEK_CUR)
            elif opcode == Opcode.CHUNK and self._chunks:
                try:
                    for rec in chunk_records(read_chunk(f, pos, length, left, limit), pos):
                        yield pos, rec
                except Damage as dmg:
                    if not dmg.resumable:
                        raise
                    yield pos, dmg
                    f.seek(pos + _RECORD_HEAD.size + length)
            elif length > left:
                raise Damage(pos, f"a {record_name(opcode)} record claims {length} bytes but only {left} are left (cut off)")
            elif length > limit:
                raise Damage(pos, f"a {record_name(opcode)} record claims {length} bytes, more than pedlog accepts")
            elif opcode in _DATA_OPCODES:
                yield pos, parse_record(opcode, f.read(length), pos)
            else:  # header, indexes, statistics, data end, unknown: nothing to yield
                f.seek(length, io.SEEK_CUR)
            pos += _RECORD_HEAD.size + length


def salvage_body(data: bytes, index: dict[int, list[tuple[int, int]]]) -> bytes:
    """Return the body of an uncompressed chunk record holding `data`: a damaged chunk's good records, byte for byte.

    `index` holds the messages' (log time, offset) in `data`, as chunk_records gathered them; the chunk gets their
    time span and a CRC of its own, so that the output's copy of those records is a valid chunk.
    """
    times = [t for entries in index.values() for t, _ in entries]
    head = _CHUNK_FIXED.pack(min(times, default=0), max(times, default=0), len(data), zlib.crc32(data), 0)
    return head + struct.pack("<Q", len(data)) + data
