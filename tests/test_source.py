"""LogSource: channels, cameras and calibration pairing, messages in log-time order, damaged and unindexed logs.

Logs are written in each test with the real mcap Writer; ROS 2 messages are CDR-encoded with rosbags' typestore.
`make_log` is imported by test_sink.py and test_info.py too.
"""

from __future__ import annotations

import base64
import io
import json
import random
import re
import stat
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, IndexType, Writer
from rosbags.typesys import Stores, get_typestore

import privileges
from pedlog.errors import InputError
from pedlog.io.source import LogSource, sibling_calibration_topics

TS = get_typestore(Stores.ROS2_HUMBLE)
T0 = 1_700_000_000_000_000_000
JSON_SCHEMA = b'{"type": "object"}'  # a minimal JSON Schema: pedlog reads JSON messages without validating them


def _msg(name: str, **kw):  # returns a rosbags message class instance
    return TS.types[name](**kw)


def _header(t: int, frame_id: str):
    return _msg(
        "std_msgs/msg/Header",
        stamp=_msg("builtin_interfaces/msg/Time", sec=t // 1_000_000_000, nanosec=t % 1_000_000_000),
        frame_id=frame_id,
    )


def image_msg(t: int, frame_id: str = "cam_optical", w: int = 4, h: int = 3) -> bytes:
    """Return a CDR sensor_msgs/Image of w x h rgb8 pixels."""
    import numpy as np

    data = np.arange(w * h * 3, dtype=np.uint8)
    m = _msg(
        "sensor_msgs/msg/Image", header=_header(t, frame_id), height=h, width=w, encoding="rgb8",
        is_bigendian=0, step=w * 3, data=data,
    )
    return bytes(TS.serialize_cdr(m, "sensor_msgs/msg/Image"))


def compressed_msg(t: int, frame_id: str = "cam_optical", w: int = 8, h: int = 6) -> bytes:
    """Return a CDR sensor_msgs/CompressedImage holding a real w x h JPEG."""
    import cv2
    import numpy as np

    ok, jpg = cv2.imencode(".jpg", np.full((h, w, 3), 128, np.uint8))
    assert ok
    m = _msg("sensor_msgs/msg/CompressedImage", header=_header(t, frame_id), format="jpeg", data=jpg.ravel())
    return bytes(TS.serialize_cdr(m, "sensor_msgs/msg/CompressedImage"))


def camera_info_msg(t: int, frame_id: str = "cam_optical", w: int = 4, h: int = 3) -> bytes:
    """Return a CDR sensor_msgs/CameraInfo with plausible pinhole intrinsics."""
    import numpy as np

    m = _msg(
        "sensor_msgs/msg/CameraInfo", header=_header(t, frame_id), height=h, width=w, distortion_model="plumb_bob",
        d=np.zeros(5), k=np.array([100.0, 0, w / 2, 0, 100.0, h / 2, 0, 0, 1]), r=np.eye(3).ravel(),
        p=np.array([100.0, 0, w / 2, 0, 0, 100.0, h / 2, 0, 0, 0, 1, 0]), binning_x=0, binning_y=0,
        roi=_msg("sensor_msgs/msg/RegionOfInterest", x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
    )
    return bytes(TS.serialize_cdr(m, "sensor_msgs/msg/CameraInfo"))


def string_msg(text: str) -> bytes:
    """Return a CDR std_msgs/String."""
    return bytes(TS.serialize_cdr(_msg("std_msgs/msg/String", data=text), "std_msgs/msg/String"))


@dataclass
class Written:
    """What make_log wrote: messages in file order (topic, log_time, publish_time, sequence, data) and end offsets."""

    messages: list[tuple[str, int, int, int, bytes]] = field(default_factory=list)
    ends: list[int] = field(default_factory=list)  # file offset after each message was handed to the writer
    attachments: list[tuple[str, str, bytes, int, int]] = field(default_factory=list)
    metadata: list[tuple[str, dict[str, str]]] = field(default_factory=list)
    size: int = 0


class LogBuilder:
    """A thin layer over mcap's Writer that registers ROS 2 / JSON channels and records what it wrote."""

    def __init__(self, f, **writer_kw) -> None:
        self.f = f
        self.w = Writer(f, **writer_kw)
        self.w.start(profile="ros2", library="pedlog-tests")
        self.channels: dict[str, int] = {}
        self.out = Written()

    def ros2(self, topic: str, typename: str, metadata: dict[str, str] | None = None) -> None:
        """Register a ROS 2 channel with the type's full message definition."""
        text, _ = TS.generate_msgdef(typename, ros_version=2)
        sid = self.w.register_schema(typename, "ros2msg", text.encode())
        self.channels[topic] = self.w.register_channel(topic, "cdr", sid, metadata or {})

    def json(self, topic: str, schema_name: str, metadata: dict[str, str] | None = None) -> None:
        """Register a JSON channel."""
        sid = self.w.register_schema(schema_name, "jsonschema", JSON_SCHEMA)
        self.channels[topic] = self.w.register_channel(topic, "json", sid, metadata or {})

    def add(self, topic: str, t: int, data: bytes, seq: int = 0, publish: int | None = None) -> None:
        """Write one message and remember it."""
        pt = t - 1000 if publish is None else publish
        self.w.add_message(self.channels[topic], log_time=t, data=data, publish_time=pt, sequence=seq)
        self.out.messages.append((topic, t, pt, seq, data))
        self.out.ends.append(self.f.tell())

    def attach(self, name: str, media: str, data: bytes, t: int) -> None:
        """Write an attachment and remember it."""
        self.w.add_attachment(create_time=t + 5, log_time=t, name=name, media_type=media, data=data)
        self.out.attachments.append((name, media, data, t, t + 5))

    def meta(self, name: str, data: dict[str, str]) -> None:
        """Write a metadata record and remember it."""
        self.w.add_metadata(name, data)
        self.out.metadata.append((name, data))

    def finish(self) -> Written:
        """Finish the log."""
        self.w.finish()
        self.out.size = self.f.tell()
        return self.out


UNINDEXED = {
    "index_types": IndexType.NONE, "repeat_channels": False, "repeat_schemas": False,
    "use_statistics": False, "use_summary_offsets": False,
}


def make_log(
    path: Path, *, n: int = 6, chunk_size: int = 2048, compression: CompressionType = CompressionType.LZ4,
    extras: bool = True, **writer_kw,
) -> Written:
    """Write a small drive: /cam/image_raw (10 Hz), /cam/camera_info, /imu (JSON, 40 Hz), /chatter (String)."""
    with open(path, "wb") as f:
        b = LogBuilder(f, chunk_size=chunk_size, compression=compression, **writer_kw)
        b.ros2("/cam/image_raw", "sensor_msgs/msg/Image", {"qos": "reliable"})
        b.ros2("/cam/camera_info", "sensor_msgs/msg/CameraInfo")
        b.json("/imu", "pedlog_test.Imu")
        b.ros2("/chatter", "std_msgs/msg/String")
        if extras:
            b.attach("calib.yaml", "application/yaml", b"fx: 100\n", T0)
        for i in range(n):
            t = T0 + i * 100_000_000
            b.add("/cam/image_raw", t, image_msg(t), seq=i)
            b.add("/cam/camera_info", t + 1, camera_info_msg(t), seq=i)
            for k in range(4):
                tk = t + 2 + k * 25_000_000
                b.add("/imu", tk, json.dumps({"ax": k, "i": i}).encode(), seq=4 * i + k)
            b.add("/chatter", t + 3, string_msg(f"hello {i}"), seq=i)
        if extras:
            b.meta("drive", {"vehicle": "test-car", "route": "loop"})
            b.attach("notes.txt", "text/plain", b"\x00\x01binary", T0 + 7)
        return b.finish()


def rows(src: LogSource, topic: str | None = None) -> list[tuple[str, int, int, int, bytes]]:
    """Return (topic, log_time, publish_time, sequence, data) of every message the source yields."""
    it = src.messages() if topic is None else src.topic_messages(topic)
    return [(ch.topic, m.log_time, m.publish_time, m.sequence, bytes(m.data)) for _s, ch, m in it]


def by_time(written: list[tuple[str, int, int, int, bytes]]) -> list[tuple[str, int, int, int, bytes]]:
    """Return the written messages in log-time order (stable for equal times)."""
    return sorted(written, key=lambda r: r[1])


# -- opening ------------------------------------------------------------------------------------------------------


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(InputError, match=r"nope\.mcap: no such file"):
        LogSource(tmp_path / "nope.mcap")


def test_not_an_mcap(tmp_path: Path) -> None:
    p = tmp_path / "bag.db3"
    p.write_bytes(b"SQLite format 3\x00" + bytes(100))
    with pytest.raises(InputError, match=r"bag\.db3: not an MCAP file"):
        LogSource(p)


def test_empty_file_and_directory(tmp_path: Path) -> None:
    (tmp_path / "empty.mcap").write_bytes(b"")
    with pytest.raises(InputError, match=r"empty\.mcap: file is empty"):
        LogSource(tmp_path / "empty.mcap")
    with pytest.raises(InputError, match=r"is a folder without a rosbag2 metadata\.yaml; give the \.mcap file itself"):
        LogSource(tmp_path)


def test_permission_denied(monkeypatch: pytest.MonkeyPatch) -> None:
    # CI runs as root, whom file modes do not stop: the read happens in a child as uid 65534 (privileges.py).
    with privileges.shared_dir() as d:
        p = d / "locked.mcap"
        make_log(p, n=1)
        p.chmod(0o644)
        privileges.unprivileged(lambda: LogSource(p).close())  # the child reaches and reads it: only the mode refuses next
        p.chmod(0)
        if privileges.how() == "fake":
            privileges.refuse(monkeypatch, lambda q: q == p)
        with pytest.raises(InputError, match=rf"^{re.escape(str(p))}: permission denied; make the file readable \(pedlog only"):
            privileges.unprivileged(lambda: LogSource(p))
        assert stat.S_IMODE(p.stat().st_mode) == 0  # pedlog changed nothing on the input


# -- channels -----------------------------------------------------------------------------------------------------


def test_channels_from_summary(tmp_path: Path) -> None:
    p = tmp_path / "drive.mcap"
    make_log(p, n=6)
    with LogSource(p) as src:
        assert src.indexed and src.scan_reason is None
        chans = {c.topic: c for c in src.channels()}
    assert set(chans) == {"/cam/image_raw", "/cam/camera_info", "/imu", "/chatter"}
    cam = chans["/cam/image_raw"]
    assert (cam.kind, cam.message_count, cam.schema_name, cam.message_encoding) == ("image", 6, "sensor_msgs/msg/Image", "cdr")
    assert cam.first_log_time == T0 and cam.last_log_time == T0 + 5 * 100_000_000
    assert cam.rate_hz == pytest.approx(10.0)
    assert chans["/imu"].message_count == 24 and chans["/imu"].kind is None
    assert chans["/cam/camera_info"].kind == "camera_info"


def test_channels_by_scan_match_the_index(tmp_path: Path) -> None:
    indexed, plain = tmp_path / "a.mcap", tmp_path / "b.mcap"
    make_log(indexed, n=5)
    make_log(plain, n=5, **UNINDEXED)
    with LogSource(indexed) as a, LogSource(plain) as b:
        assert not b.indexed and "no summary" in b.scan_reason
        assert [(c.topic, c.message_count, c.first_log_time, c.last_log_time) for c in a.channels()] == [
            (c.topic, c.message_count, c.first_log_time, c.last_log_time) for c in b.channels()
        ]
        assert a.duration_ns == b.duration_ns > 0
        assert b.damage is None


# -- messages -----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("compression", [CompressionType.NONE, CompressionType.LZ4, CompressionType.ZSTD])
def test_messages_all_in_log_time_order(tmp_path: Path, compression: CompressionType) -> None:
    p = tmp_path / "drive.mcap"
    w = make_log(p, n=6, compression=compression)
    with LogSource(p) as src:
        got = rows(src)
        assert src.damage is None
    assert got == by_time(w.messages)


def test_messages_out_of_order_in_file_come_out_sorted(tmp_path: Path) -> None:
    p = tmp_path / "late.mcap"
    with open(p, "wb") as f:
        b = LogBuilder(f, chunk_size=200, compression=CompressionType.NONE)
        b.ros2("/chatter", "std_msgs/msg/String")
        for i, dt in enumerate([5, 1, 4, 2, 3, 0, 9, 7, 8, 6]):  # tiny chunks, so chunks overlap in time
            b.add("/chatter", T0 + dt, string_msg(f"m{i}" * 30), seq=i)
        w = b.finish()
    with LogSource(p) as src:
        assert len(src._summary.chunk_indexes) > 3  # the point of the test is several chunks
        assert rows(src) == by_time(w.messages)


def test_unindexed_log_is_read_by_linear_scan(tmp_path: Path) -> None:
    p = tmp_path / "plain.mcap"
    w = make_log(p, n=4, **UNINDEXED)
    with LogSource(p) as src:
        assert not src.indexed
        assert rows(src) == w.messages  # file order
        assert src.damage is None
        assert [a.name for a in src.attachments()] == ["calib.yaml", "notes.txt"]
        assert [(m.name, m.metadata) for m in src.metadata()] == w.metadata


def test_a_summary_without_channels_is_read_by_linear_scan(tmp_path: Path) -> None:
    # Repeating channels in the summary is optional in MCAP; such a log is whole, and every message must come out.
    p = tmp_path / "norepeat.mcap"
    w = make_log(p, n=4, repeat_channels=False)
    with LogSource(p) as src:
        assert not src.indexed and "does not list every channel" in src.scan_reason
        assert rows(src) == w.messages and src.damage is None
        assert {c.topic for c in src.channels()} == {"/cam/image_raw", "/cam/camera_info", "/imu", "/chatter"}


def test_unchunked_log_is_read_by_linear_scan(tmp_path: Path) -> None:
    p = tmp_path / "unchunked.mcap"
    w = make_log(p, n=4, use_chunking=False)
    with LogSource(p) as src:
        assert not src.indexed and "no chunk index" in src.scan_reason
        assert rows(src) == w.messages
        assert rows(src, "/chatter") == [r for r in w.messages if r[0] == "/chatter"]
        assert src.damage is None


def test_first_and_topic_messages(tmp_path: Path) -> None:
    p = tmp_path / "drive.mcap"
    w = make_log(p, n=3)
    with LogSource(p) as src:
        schema, channel, message = src.first_message("/cam/camera_info")
        assert schema.name == "sensor_msgs/msg/CameraInfo" and channel.topic == "/cam/camera_info"
        assert message.log_time == T0 + 1
        assert src.first_message("/nothing") is None
        assert rows(src, "/imu") == [r for r in by_time(w.messages) if r[0] == "/imu"]


def test_attachments_and_metadata(tmp_path: Path) -> None:
    p = tmp_path / "drive.mcap"
    w = make_log(p, n=2)
    with LogSource(p) as src:
        atts = [(a.name, a.media_type, a.data, a.log_time, a.create_time) for a in src.attachments()]
        meta = [(m.name, m.metadata) for m in src.metadata()]
    assert atts == w.attachments
    assert meta == w.metadata


# -- damaged logs ---------------------------------------------------------------------------------------------------


def _damage_counts(damage: str | None, recovered: int, total: int) -> bool:
    """Say whether a damage line states how many messages were recovered (or that only the summary was lost)."""
    if damage is None:
        return False
    if recovered == total and "summary section" in damage:
        return True
    return f"{recovered} complete messages recovered" in damage


def _cut(src: Path, dst: Path, at: int) -> Path:
    dst.write_bytes(src.read_bytes()[:at])
    return dst


def test_truncated_unchunked_log_yields_every_complete_message(tmp_path: Path) -> None:
    full = tmp_path / "full.mcap"
    w = make_log(full, n=5, use_chunking=False, extras=False)
    first_end = w.ends[0]
    cuts = sorted({*range(first_end - 40, w.size, 97), *(e - 1 for e in w.ends), *w.ends, w.size - 1, w.size - 8})
    for at in cuts:
        with LogSource(_cut(full, tmp_path / "cut.mcap", at)) as src:
            got = rows(src)
            complete = sum(1 for e in w.ends if e <= at)
            assert got == w.messages[:complete], f"cut at {at}"
            assert _damage_counts(src.damage, complete, len(w.messages)), at
            src.channels()  # and listing the channels of a cut log raises nothing either


def _chunk_extents(path: Path) -> list[tuple[int, int, int]]:
    """Return (start offset, end offset, message count) of each chunk of a complete log, in file order.

    The records are walked by their framing (opcode, u64 length), so logs without a summary are covered too; mcap's
    own Chunk reader counts each chunk's messages.
    """
    from mcap.data_stream import ReadDataStream
    from mcap.records import Chunk, Message
    from mcap.stream_reader import breakup_chunk

    data = path.read_bytes()
    out, pos = [], 8  # after the leading magic
    while pos < len(data) - 8:  # up to the closing magic
        opcode, (length,) = data[pos], struct.unpack_from("<Q", data, pos + 1)
        if opcode == 0x06:  # a Chunk record
            chunk = Chunk.read(ReadDataStream(io.BytesIO(data[pos + 9 : pos + 9 + length])))
            out.append((pos, pos + 9 + length, sum(isinstance(r, Message) for r in breakup_chunk(chunk))))
        pos += 9 + length
    assert pos == len(data) - 8, "the records do not end at the closing magic"
    return out


@pytest.mark.parametrize("compression", [CompressionType.NONE, CompressionType.LZ4, CompressionType.ZSTD])
def test_truncated_chunked_log_yields_every_complete_chunk(tmp_path: Path, compression: CompressionType) -> None:
    full = tmp_path / "full.mcap"
    w = make_log(full, n=8, chunk_size=1500, compression=compression)
    extents = _chunk_extents(full)
    assert len(extents) >= 3
    for at in range(20, w.size, max(1, w.size // 60)):
        with LogSource(_cut(full, tmp_path / "cut.mcap", at)) as src:
            assert not src.indexed
            got = rows(src)
            whole = sum(n for _start, end, n in extents if end <= at)  # messages of chunks wholly before the cut
            begun = sum(n for start, _end, n in extents if start < at)  # at most: messages of chunks begun
            assert got == w.messages[: len(got)], f"cut at {at}: not a prefix of the file's messages"
            assert whole <= len(got) <= begun, f"cut at {at}"
            assert _damage_counts(src.damage, len(got), len(w.messages)), at


def test_cut_inside_magic_is_not_an_mcap(tmp_path: Path) -> None:
    full = tmp_path / "full.mcap"
    make_log(full, n=1)
    with pytest.raises(InputError, match="not an MCAP file"):
        LogSource(_cut(full, tmp_path / "cut.mcap", 5))


def _patch(path: Path, offset: int, fmt: str, value: int) -> None:
    buf = bytearray(path.read_bytes())
    struct.pack_into(fmt, buf, offset, value)
    path.write_bytes(bytes(buf))


def _reseal_summary(path: Path) -> None:
    """Store the summary CRC that matches the summary as it now stands, as a writer that wrote the edit would.

    A test that edits one summary field (an index entry, an offset) tests that field, not a failed CRC check.
    """
    buf = bytearray(path.read_bytes())
    footer = len(buf) - 8 - 29  # opcode, length, summary_start, summary_offset_start, summary_crc; then the magic
    assert buf[footer] == 0x02, "no footer where a complete log has it"
    (summary_start,) = struct.unpack_from("<Q", buf, footer + 9)
    # The CRC covers the summary section and the footer's fields up to the CRC itself.
    struct.pack_into("<I", buf, footer + 9 + 16, zlib.crc32(buf[summary_start : footer + 9 + 16]))
    path.write_bytes(bytes(buf))


def test_corrupt_chunk_crc_stops_with_damage(tmp_path: Path) -> None:
    p = tmp_path / "crc.mcap"
    w = make_log(p, n=6, chunk_size=1500, compression=CompressionType.NONE)
    extents = _chunk_extents(p)
    assert len(extents) >= 3
    # The last chunk: a reader that stops at a damaged chunk and one that skips it give the same messages.
    start = extents[-1][0]
    before = sum(n for _s, _e, n in extents[:-1])  # the chunks do not overlap in time: these come first in log time too
    buf = bytearray(p.read_bytes())
    buf[start + 9 + 60] ^= 0xFF  # a byte inside the last chunk's records
    p.write_bytes(bytes(buf))
    with LogSource(p) as src:
        assert src.indexed
        got = rows(src)
        damage = src.damage
    assert got == by_time(w.messages)[:before] and 1 < before < len(w.messages)
    assert damage.startswith(f"{p}: damaged chunk at byte {start} (a chunk fails its CRC check (corrupted))")


def test_corrupt_chunk_in_unindexed_log(tmp_path: Path) -> None:
    p = tmp_path / "crc.mcap"
    w = make_log(p, n=6, chunk_size=1500, compression=CompressionType.LZ4, **UNINDEXED)
    extents = _chunk_extents(p)
    assert len(extents) >= 3
    start = extents[-1][0]
    before = sum(n for _s, _e, n in extents[:-1])
    data = bytearray(p.read_bytes())
    data[start + 9 + 60] ^= 0xFF  # a byte inside the last chunk's compressed records
    p.write_bytes(bytes(data))
    with LogSource(p) as src:
        assert not src.indexed
        got = rows(src)
        damage = src.damage
    assert got == w.messages[:before] and 1 < before < len(w.messages)  # file order: every message before it
    assert damage.startswith(f"{p}: damaged ") and f"at byte {start}" in damage and "a lz4 chunk does not decompress" in damage


def test_huge_record_length_is_refused_before_reading(tmp_path: Path) -> None:
    p = tmp_path / "huge.mcap"
    w = make_log(p, n=3, use_chunking=False, extras=False, **UNINDEXED)
    # the third message record starts where the second ended; claim a 1 TiB length there
    _patch(p, w.ends[1] + 1, "<Q", 1 << 40)
    with LogSource(p) as src:
        got = rows(src)
        assert "claims 1099511627776 bytes" in src.damage
    assert got == w.messages[:2]


def test_absurd_uncompressed_size_is_refused(tmp_path: Path) -> None:
    p = tmp_path / "usize.mcap"
    w = make_log(p, n=4, chunk_size=1500, compression=CompressionType.ZSTD)
    extents = _chunk_extents(p)
    start, before = extents[-1][0], sum(n for _s, _e, n in extents[:-1])  # the last chunk
    _patch(p, start + 9 + 16, "<Q", 1 << 42)  # the chunk record's uncompressed_size; its index no longer agrees
    with LogSource(p) as src:
        assert not src.indexed and src.scan_reason == f"the chunk at byte {start} does not match its index"
        got = rows(src)
        damage = src.damage
    assert got == w.messages[:before] and before > 0
    assert damage.startswith(f"{p}: damaged ") and f"at byte {start}" in damage
    assert f"a chunk claims {1 << 42} uncompressed bytes, more than pedlog accepts" in damage


def test_huge_chunk_data_length_behind_a_good_index(tmp_path: Path) -> None:
    p = tmp_path / "dlen.mcap"
    w = make_log(p, n=4, chunk_size=1500, compression=CompressionType.LZ4)
    extents = _chunk_extents(p)
    start, before = extents[-1][0], sum(n for _s, _e, n in extents[:-1])  # the last chunk
    # chunk body: start, end, uncompressed_size (8 each), crc (4), compression "lz4" (4 + 3), then the data length
    _patch(p, start + 9 + 8 + 8 + 8 + 4 + 4 + 3, "<Q", 1 << 40)
    with LogSource(p) as src:
        assert src.indexed  # the index itself is fine: mcap's reader meets the bad length, through pedlog's guard
        got = rows(src)
        damage = src.damage
    assert got == by_time(w.messages)[:before] and before > 0
    assert damage.startswith(f"{p}: damaged chunk at byte {start} (a chunk's data claims 1099511627776 bytes, but ")


def _bomb_log(path: Path, compression: CompressionType, claim: int, **writer_kw: object) -> int:
    """Write a log whose one chunk holds 32 MiB of zeros, then make the chunk (and its index) claim `claim` bytes.

    The real writer stores the true size in the zstd / lz4 frame header, so the frame still says 32 MiB: a
    decompressor that trusts the header expands it all. Return the chunk's offset.
    """
    with open(path, "wb") as f:
        b = LogBuilder(f, chunk_size=1 << 26, compression=compression, **writer_kw)
        b.json("/imu", "pedlog_test.Imu")
        b.add("/imu", T0, b"\0" * (32 << 20))
        b.finish()
    raw = bytearray(path.read_bytes())
    start = raw.index(bytes([0x06]), 8)  # the one chunk; schema and channel records live inside it
    usize = struct.unpack_from("<Q", raw, start + 9 + 16)[0]
    old = struct.pack("<Q", usize)
    (clen,) = struct.unpack_from("<I", raw, start + 9 + 28)
    data_start = start + 9 + 32 + clen + 8
    data_end = data_start + struct.unpack_from("<Q", raw, data_start - 8)[0]
    # The chunk's field and its index's, not the lz4 frame header's copy of the size inside the data.
    hits = [i for i in range(len(raw) - 7) if raw[i : i + 8] == old and not data_start <= i < data_end]
    assert len(hits) == (2 if writer_kw.get("index_types") != IndexType.NONE else 1), hits  # chunk (+ chunk index)
    for i in hits:
        struct.pack_into("<Q", raw, i, claim)
    path.write_bytes(bytes(raw))
    if writer_kw.get("index_types") != IndexType.NONE:
        _reseal_summary(path)  # the chunk index's claim is an edit of the summary, not bit rot in it
    return start


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.LZ4], ids=["zstd", "lz4"])
@pytest.mark.parametrize("indexed", [True, False], ids=["indexed", "scan"])
def test_decompression_bomb_is_refused_before_expanding(
    tmp_path: Path, compression: CompressionType, indexed: bool
) -> None:
    """A chunk claiming 4 KiB whose frame expands to 32 MiB: damage, and no buffer of the frame's size is allocated."""
    import tracemalloc

    p = tmp_path / "bomb.mcap"
    _bomb_log(p, compression, 4096, **({} if indexed else UNINDEXED))
    tracemalloc.start()
    try:
        with LogSource(p) as src:
            assert src.indexed is indexed
            got = rows(src)
            src.channels()
            damage = src.damage
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert got == []
    assert damage is not None and "expands past the 4096 bytes it claims" in damage
    assert peak < 4 << 20, f"peak {peak / 2**20:.1f} MiB traced: the chunk was expanded"


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.LZ4], ids=["zstd", "lz4"])
def test_cut_off_bomb_is_not_expanded(tmp_path: Path, compression: CompressionType) -> None:
    """A bomb chunk cut off mid-frame (the prefix-recovery path) is decompressed only up to its claimed size."""
    import tracemalloc

    p = tmp_path / "bomb.mcap"
    start = _bomb_log(p, compression, 4096, **UNINDEXED)
    raw = p.read_bytes()
    (length,) = struct.unpack_from("<Q", raw, start + 1)
    p.write_bytes(raw[: start + 9 + length - 8])  # keep nearly all of the frame
    tracemalloc.start()
    try:
        with LogSource(p) as src:
            got = rows(src)
            damage = src.damage
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert got == [] and damage is not None and "cut off" in damage
    assert peak < 4 << 20, f"peak {peak / 2**20:.1f} MiB traced: the chunk was expanded"


def test_indexed_order_matches_mcap_reader(tmp_path: Path) -> None:
    """pedlog reads indexed chunks itself; the order must stay exactly mcap's (overlapping chunks, equal times)."""
    p = tmp_path / "late.mcap"
    with open(p, "wb") as f:
        b = LogBuilder(f, chunk_size=300, compression=CompressionType.ZSTD)
        b.ros2("/chatter", "std_msgs/msg/String")
        b.json("/imu", "pedlog_test.Imu")
        for i, dt in enumerate([5, 1, 4, 2, 3, 0, 9, 7, 8, 6, 3, 3, 0, 9]):
            b.add("/chatter" if i % 3 else "/imu", T0 + dt, string_msg(f"m{i}" * 20), seq=i)
        b.finish()
    with open(p, "rb") as f:
        want = [(c.topic, m.log_time, m.sequence) for _s, c, m in make_reader(f).iter_messages(log_time_order=True)]
    with open(p, "rb") as f:
        want_imu = [m.sequence for _s, _c, m in make_reader(f).iter_messages(topics=["/imu"], log_time_order=True)]
    with LogSource(p) as src:
        assert len(src._summary.chunk_indexes) > 3  # the point of the test is several chunks
        assert [(c.topic, m.log_time, m.sequence) for _s, c, m in src.messages()] == want
        assert [m.sequence for _s, _c, m in src.topic_messages("/imu")] == want_imu
        assert src.damage is None


def test_huge_footer_length_is_damage(tmp_path: Path) -> None:
    """A footer whose length field is 2**63 - 1 (too big for a file offset): a cut-off summary, not ValueError."""
    p = tmp_path / "footer.mcap"
    w = make_log(p, n=2)
    footer = w.size - 8 - 29  # the footer record: opcode, length, 20 bytes of fields, then the closing magic
    _patch(p, footer + 1, "<Q", 2**63 - 1)
    with LogSource(p) as src:
        assert not src.indexed and "no footer" in src.scan_reason
        assert rows(src) == w.messages
        assert src.channels() and "inside its footer" in src.damage


@pytest.mark.parametrize("bad", [2**64 - 1, 2**63, 3], ids=["u64-max", "2^63", "inside-magic"])
def test_message_index_offset_outside_the_file(tmp_path: Path, bad: int) -> None:
    """A chunk index whose message index offset cannot be sought (or points at the magic): channels still listed."""
    p = tmp_path / "mi.mcap"
    w = make_log(p, n=3)
    with open(p, "rb") as f:
        ci = make_reader(f).get_summary().chunk_indexes[0]
    raw = p.read_bytes()
    good = ci.message_index_offsets[min(ci.message_index_offsets)]
    at = raw.index(struct.pack("<Q", good), ci.chunk_start_offset + ci.chunk_length + 8)  # in the summary, not a chunk
    _patch(p, at, "<Q", bad)
    _reseal_summary(p)
    with LogSource(p) as src:
        assert src.indexed
        spans = {c.topic: (c.message_count, c.first_log_time) for c in src.channels()}
        assert rows(src) == by_time(w.messages) and src.damage is None
    assert spans["/cam/image_raw"] == (3, T0)


def test_summary_offset_outside_the_file_changes_nothing(tmp_path: Path) -> None:
    """A footer whose summary offset section points past the end: nothing needs that section, so the log reads whole.

    mcap's reader reads the summary from summary_start up to the footer and never seeks to summary_offset_start, so
    the log stays indexed (log-time order), with no scan and no damage: no message is lost. (A summary whose CRC
    fails is another case: here the CRC matches.)
    """
    p = tmp_path / "so.mcap"
    w = make_log(p, n=2)
    _patch(p, w.size - 8 - 20 + 8, "<Q", 2**64 - 1)  # footer: summary_start, then summary_offset_start
    _reseal_summary(p)  # the CRC covers the field: a writer that wrote it wrong, not a bit flipped after
    with LogSource(p) as src:
        assert src.indexed and src.scan_reason is None
        assert rows(src) == by_time(w.messages)
        assert {c.topic: c.message_count for c in src.channels()} == {
            "/cam/image_raw": 2, "/cam/camera_info": 2, "/imu": 8, "/chatter": 2,
        }
        assert src.damage is None


def test_attachment_data_length_overflowing_is_damage(tmp_path: Path) -> None:
    """An attachment whose data length is 2**64 - 1 inside a plausible record (OverflowError in mcap): damage."""
    p = tmp_path / "att.mcap"
    make_log(p, n=2, use_chunking=False, **UNINDEXED)
    raw = p.read_bytes()
    start = raw.index(b"calib.yaml") - 4 - 16 - 9  # name length, log and create time, record header
    assert raw[start] == 0x09
    name_end = start + 9 + 16 + 4 + len("calib.yaml")
    (mlen,) = struct.unpack_from("<I", raw, name_end)
    _patch(p, name_end + 4 + mlen, "<Q", 2**64 - 1)  # the data length after the media type
    with LogSource(p) as src:
        assert list(src.attachments()) == []
        assert "attachment record does not parse" in src.damage


def test_garbage_after_magic(tmp_path: Path) -> None:
    p = tmp_path / "garbage.mcap"
    p.write_bytes(b"\x89MCAP0\r\n" + random.Random(0).randbytes(3000))  # seeded: the same garbage every run
    with LogSource(p) as src:
        assert rows(src) == []
        assert src.damage.startswith(f"{p}: damaged at byte 8: ")  # the first record after the magic
        assert "; 0 complete messages recovered before it, the rest is lost" in src.damage
        assert src.channels() == [] and list(src.attachments()) == []


# -- cameras and calibration ----------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("topic", "expected"),
    [
        ("/cam/image_raw", "/cam/camera_info"),
        ("/cam/image_raw/compressed", "/cam/camera_info"),
        ("/cam/image_rect/compressed", "/cam/camera_info"),
        ("/front/image", "/front/camera_info"),
    ],
)
def test_sibling_topics(topic: str, expected: str) -> None:
    assert sibling_calibration_topics(topic)[0] == expected
    assert "/front/calibration" in sibling_calibration_topics("/front/image")


def test_cameras_pair_calibration_by_sibling_topic(tmp_path: Path) -> None:
    p = tmp_path / "drive.mcap"
    make_log(p, n=2)
    with LogSource(p) as src:
        (cam,) = src.cameras()
    assert (cam.topic, cam.kind, cam.calibration_topic, cam.frame_id) == (
        "/cam/image_raw", "image", "/cam/camera_info", "cam_optical"
    )


def _multi_camera_log(path: Path) -> None:
    with open(path, "wb") as f:
        b = LogBuilder(f, chunk_size=4096, compression=CompressionType.NONE)
        b.ros2("/left/stream", "sensor_msgs/msg/CompressedImage")  # no sibling: paired by frame_id
        b.ros2("/rig/calib_right", "sensor_msgs/msg/CameraInfo")
        b.ros2("/rig/calib_left", "sensor_msgs/msg/CameraInfo")
        b.ros2("/rear/image_rect/compressed", "sensor_msgs/msg/CompressedImage")
        b.ros2("/rear/camera_info", "sensor_msgs/msg/CameraInfo")
        b.json("/front/image", "foxglove.CompressedImage")
        b.json("/front/calibration", "foxglove.CameraCalibration")
        b.ros2("/lonely/image_raw", "sensor_msgs/msg/Image")  # no calibration at all
        for i in range(2):
            t = T0 + i * 50_000_000
            b.add("/left/stream", t, compressed_msg(t, "left_cam"))
            b.add("/rig/calib_right", t, camera_info_msg(t, "right_cam"))
            b.add("/rig/calib_left", t, camera_info_msg(t, "left_cam"))
            b.add("/rear/image_rect/compressed", t, compressed_msg(t, "rear_cam"))
            b.add("/rear/camera_info", t, camera_info_msg(t, "rear_cam"))
            stamp = {"sec": t // 10**9, "nsec": t % 10**9}
            jpg = base64.b64decode(
                "/9j/4AAQSkZJRgABAQAAAQABAAD/2wBDAP//////////////////////////////////////////////////////////////////////////"
                "////////////wAALCAABAAEBAREA/8QAFAABAAAAAAAAAAAAAAAAAAAAA//EABQQAQAAAAAAAAAAAAAAAAAAAAD/2gAIAQEAAD8AN//Z"
            )
            b.add("/front/image", t, json.dumps(
                {"timestamp": stamp, "frame_id": "front_cam", "format": "jpeg", "data": base64.b64encode(jpg).decode()}
            ).encode())
            b.add("/front/calibration", t, json.dumps(
                {"timestamp": stamp, "frame_id": "front_cam", "width": 1, "height": 1, "distortion_model": "",
                 "D": [], "K": [1, 0, 0.5, 0, 1, 0.5, 0, 0, 1], "R": [1, 0, 0, 0, 1, 0, 0, 0, 1],
                 "P": [1, 0, 0.5, 0, 0, 1, 0.5, 0, 0, 0, 1, 0]}
            ).encode())
            b.add("/lonely/image_raw", t, image_msg(t, "lonely"))
        b.finish()


def test_cameras_pair_by_frame_id_and_foxglove_names(tmp_path: Path) -> None:
    p = tmp_path / "rig.mcap"
    _multi_camera_log(p)
    with LogSource(p) as src:
        cams = {c.topic: c for c in src.cameras()}
    assert set(cams) == {"/left/stream", "/rear/image_rect/compressed", "/front/image", "/lonely/image_raw"}
    assert cams["/left/stream"].calibration_topic == "/rig/calib_left"  # same frame_id, not the first calibration
    assert cams["/left/stream"].frame_id == "left_cam"
    assert cams["/rear/image_rect/compressed"].calibration_topic == "/rear/camera_info"
    assert cams["/front/image"].calibration_topic == "/front/calibration"
    assert cams["/front/image"].frame_id == "front_cam" and cams["/front/image"].kind == "compressed_image"
    assert cams["/lonely/image_raw"].calibration_topic is None


def test_topics_selection(tmp_path: Path) -> None:
    p = tmp_path / "rig.mcap"
    _multi_camera_log(p)
    with LogSource(p) as src:
        cams = src.cameras(["/front/image", "/left/stream"])
        assert [c.topic for c in cams] == ["/front/image", "/left/stream"]
        with pytest.raises(InputError, match=r"--topics /cam/nothing: no such channel.*camera topics are: /front/image, "):
            src.cameras(["/cam/nothing"])
        with pytest.raises(InputError, match=r"--topics /rear/camera_info: not a camera channel .*sensor_msgs/msg/CameraInfo"):
            src.cameras(["/rear/camera_info"])


def test_no_cameras(tmp_path: Path) -> None:
    p = tmp_path / "imu.mcap"
    with open(p, "wb") as f:
        b = LogBuilder(f)
        b.json("/imu", "pedlog_test.Imu")
        b.add("/imu", T0, b"{}")
        b.finish()
    with LogSource(p) as src:
        assert src.cameras() == []
        with pytest.raises(InputError, match="camera topics are: none"):
            src.cameras(["/imu"])
