"""Issue 15, cases 4-8: no damaged byte may destroy or silently change a log.

Every log here is written with mcap_ros2's writer (several chunks: a small chunk_size), then damaged in one place: a
chunk's CRC, a byte of the summary's channel record, a run of zero bytes inside an honest zstd chunk, a JPEG whose
SOF was forged. `pedlog run` runs in-process; its output is read back with mcap's own reader, never with LogSource.
Each end-to-end case checks: exit 3 (or 0 where only a frame is bad), every message that the damage did not reach is
in the output with its bytes and times, the damage line names the byte offset, and the input is unchanged.
"""

from __future__ import annotations

import hashlib
import io
import json
import struct
import zlib
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Message, Schema
from mcap.writer import CompressionType, IndexType
from mcap.writer import Writer as McapWriter
from mcap_ros2.writer import Writer as Ros2Writer

from logmakers import rewrite_mcap
from pedlog import cli
from pedlog.errors import DecodeError
from pedlog.io import mcap_records, pixels
from pedlog.io.source import LogSource
from pedlog.paths import aux_paths_for
from pedlog.testing.logwriters import ROS2_CAMERA_INFO, ROS2_COMPRESSED_IMAGE, ROS2_TF_MESSAGE, encode_compressed

W, H = 64, 48
FX, FY, CX, CY = 52.5, 51.0, 31.5, 23.5
T0 = 1_700_000_000_000_000_000
DT = 100_000_000
IMAGE, INFO = "/camera/image_raw/compressed", "/camera/camera_info"
COMPRESSIONS = {"none": CompressionType.NONE, "lz4": CompressionType.LZ4, "zstd": CompressionType.ZSTD}

Row = tuple[str, bytes, int, int]  # topic, data, log time, publish time


def pattern(i: int) -> np.ndarray:
    """Return frame i of a smooth RGB test pattern."""
    y, x = np.mgrid[:H, :W]
    return np.stack([x * 4 % 256, y * 5 % 256, (x + y + 40 * i) % 256], -1).astype(np.uint8)


def sha(path: Path) -> str:
    """Return a file's sha256."""
    return hashlib.sha256(path.read_bytes()).hexdigest()


def write_log(
    path: Path,
    n: int = 16,
    *,
    chunk_size: int = 3000,
    compression: str = "zstd",
    crcs: bool = True,
    after_frame: dict[int, Callable[[McapWriter], None]] | None = None,
    images: dict[int, bytes] | None = None,
) -> Path:
    """Write a ROS 2 camera log: /tf_static, then n JPEG frames, each with its camera_info, in small chunks.

    `after_frame[i](writer)` runs on mcap's Writer after frame i and its camera_info; `images[i]` replaces frame i's
    JPEG bytes.
    """
    with open(path, "wb") as f:
        w = Ros2Writer(f, chunk_size=chunk_size, compression=COMPRESSIONS[compression], enable_crcs=crcs)
        tf_schema = w.register_msgdef("tf2_msgs/msg/TFMessage", ROS2_TF_MESSAGE)
        img_schema = w.register_msgdef("sensor_msgs/msg/CompressedImage", ROS2_COMPRESSED_IMAGE)
        info_schema = w.register_msgdef("sensor_msgs/msg/CameraInfo", ROS2_CAMERA_INFO)
        tf = {"transforms": [{
            "header": {"stamp": {"sec": T0 // 10**9, "nanosec": 0}, "frame_id": "base_footprint"},
            "child_frame_id": "cam_optical",
            "transform": {"translation": {"x": 1.0, "y": 0.0, "z": 1.5},
                          "rotation": {"x": -0.5, "y": 0.5, "z": -0.5, "w": 0.5}},
        }]}
        w.write_message("/tf_static", tf_schema, tf, log_time=T0, publish_time=T0)
        for i in range(n):
            t = T0 + (i + 1) * DT
            header = {"stamp": {"sec": t // 10**9, "nanosec": t % 10**9}, "frame_id": "cam_optical"}
            data = (images or {}).get(i) or encode_compressed(pattern(i), "jpeg")
            img = {"header": header, "format": "rgb8; jpeg compressed bgr8", "data": data}
            w.write_message(IMAGE, img_schema, img, log_time=t, publish_time=t + 1, sequence=i)
            info = {
                "header": header, "height": H, "width": W, "distortion_model": "plumb_bob", "d": [0.0] * 5,
                "k": [FX, 0.0, CX, 0.0, FY, CY, 0.0, 0.0, 1.0], "r": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
                "p": [FX, 0, CX, 0, 0, FY, CY, 0, 0, 0, 1, 0], "binning_x": 0, "binning_y": 0,
                "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False},
            }
            w.write_message(INFO, info_schema, info, log_time=t, publish_time=t + 1, sequence=i)
            if after_frame and i in after_frame:
                after_frame[i](w._writer)  # mcap's Writer under mcap_ros2's
        w.finish()
    return path


def unindexed_copy(src: Path, dst: Path, chunk_size: int = 3000) -> Path:
    """Copy a log message by message with mcap's Writer: chunked, but no index, no summary, no statistics."""
    return rewrite_mcap(
        src, dst, profile="ros2", chunk_size=chunk_size, compression=CompressionType.LZ4, index_types=IndexType.NONE,
        repeat_channels=False, repeat_schemas=False, use_statistics=False, use_summary_offsets=False,
    )


# -- reading logs back with the test's own tools (mcap's reader, a record walker) ------------------------------------


def messages(path: Path) -> list[Row]:
    """Return every non-pedlog message of an MCAP as mcap's own reader gives it, sorted."""
    with open(path, "rb") as f:
        return sorted(
            (ch.topic, bytes(m.data), m.log_time, m.publish_time)
            for _s, ch, m in make_reader(f).iter_messages(log_time_order=True)
            if "/pedlog" not in ch.topic
        )


def walk(buf: bytes, start: int = 0, end: int | None = None) -> list[tuple[int, int, int]]:
    """Return (opcode, offset, length) of each record in buf[start:end], by its framing (an opcode 0 is 9 bytes)."""
    out, p, end = [], start, len(buf) if end is None else end
    while p + 9 <= end:
        opcode, length = struct.unpack_from("<BQ", buf, p)
        out.append((opcode, p, length))
        p += 9 + length
    return out


def chunk_data(raw: bytes, at: int) -> bytes:
    """Return the uncompressed data of the chunk record at `at` (decompressed here, with zstandard / lz4)."""
    import lz4.frame

    p = at + 9 + 8 + 8
    usize, _crc, clen = struct.unpack_from("<QII", raw, p)
    p += 16
    name = raw[p : p + clen].decode()
    p += clen
    (dlen,) = struct.unpack_from("<Q", raw, p)
    data = raw[p + 8 : p + 8 + dlen]
    if name == "zstd":
        return zstandard.ZstdDecompressor().decompress(data, max_output_size=usize)
    return lz4.frame.decompress(data) if name == "lz4" else data


def chunks(path: Path) -> list[tuple[int, list[Row], list[Row]]]:
    """Return each chunk of a log in file order: (offset, its messages before any filler, its messages after it).

    Filler is a record that is no schema, channel or message (zero bytes read as opcode 0, unknown opcodes); it is
    walked over by its framing, as mcap's reader walks it. Topics come from the channel records met so far.
    """
    raw = path.read_bytes()
    topics: dict[int, str] = {}
    out = []
    for opcode, at, _length in walk(raw, 8, len(raw) - 8):
        if opcode != 0x06:
            continue
        data = chunk_data(raw, at)
        parts: tuple[list[Row], list[Row]] = ([], [])
        filler = False
        for op, p, length in walk(data):
            body = data[p + 9 : p + 9 + length]
            if op == 0x04:
                cid, _sid, tlen = struct.unpack_from("<HHI", body)
                topics[cid] = body[8 : 8 + tlen].decode()
            elif op == 0x05:
                cid, _seq, lt, pt = struct.unpack_from("<HIQQ", body)
                parts[filler].append((topics[cid], bytes(body[22:]), lt, pt))
            elif op != 0x03:
                filler = True
        out.append((at, *parts))
    return out


# -- running pedlog ---------------------------------------------------------------------------------------------------


def run(log: Path, out: Path, capsys: pytest.CaptureFixture[str], *extra: str) -> tuple[int, str, dict | None]:
    """Run `pedlog run` in-process with --summary-json; return (exit status, stderr, summary or None)."""
    summary = out.with_suffix(".summary.json")
    rc = cli.main(["run", str(log), "-o", str(out), "--summary-json", str(summary), *extra])
    err = capsys.readouterr().err
    return rc, err, (json.loads(summary.read_text()) if summary.exists() else None)


def warning(err: str) -> str:
    """Return the one 'pedlog: warning:' line of a run's stderr (the damage report)."""
    lines = [ln for ln in err.splitlines() if ln.startswith("pedlog: warning:")]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


def frame_count(rows: list[Row]) -> int:
    """Return how many camera messages are among rows."""
    return sum(1 for r in rows if r[0] == IMAGE)


# -- case 5: a chunk that fails its CRC loses only itself --------------------------------------------------------------


def _flip(path: Path, offset: int, mask: int = 0xFF) -> None:
    buf = bytearray(path.read_bytes())
    buf[offset] ^= mask
    path.write_bytes(bytes(buf))


@pytest.mark.parametrize("copy", ["verbatim", "rewritten"])
@pytest.mark.parametrize(
    ("compression", "where"),
    [("none", "crc"), ("zstd", "crc"), ("lz4", "data"), ("none", "data")],
    ids=["none-crc-field", "zstd-crc-field", "lz4-data-byte", "none-data-byte"],
)
def test_a_chunk_failing_its_crc_loses_only_itself(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], compression: str, where: str, copy: str
) -> None:
    """One damaged chunk of an indexed log: exit 3, it is named by offset, every message of every other chunk copied."""
    log = write_log(tmp_path / "in.mcap", n=20, compression=compression)
    before = messages(log)
    layout = chunks(log)
    assert len(layout) >= 6
    k = len(layout) // 2  # chunks after it hold messages the index can reach
    at, lost, _ = layout[k]
    assert lost and all(m for _a, m, _b in layout[k + 1 :])
    # The chunk's uncompressed_crc field, or a byte well inside its data (its CRC then fails, or lz4 refuses it).
    _flip(log, at + 9 + 8 + 8 + 8 if where == "crc" else at + 9 + 120)
    digest = sha(log)
    out = tmp_path / "out.mcap"
    rc, err, summary = run(log, out, capsys, *(["--compression", "lz4"] if copy == "rewritten" else []))
    assert rc == 3, err
    line = warning(err)
    assert f"damaged chunk at byte {at} (" in line and f"its {len(lost)} messages are lost" in line, line
    assert "every other chunk was read" in line
    kept = [m for m in before if m not in lost]
    assert messages(out) == kept  # bytes and times of every message of every other chunk
    assert summary is not None and summary["frames"] == {IMAGE: frame_count(kept)}
    assert summary["damage"] and f"byte {at}" in summary["damage"]
    assert sha(log) == digest and not aux_paths_for(out)


def test_every_damaged_chunk_is_skipped_and_the_line_stays_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Five damaged chunks: all skipped, the rest copied; the first three named, the others counted."""
    log = write_log(tmp_path / "in.mcap", n=24, compression="none")
    before = messages(log)
    layout = chunks(log)
    bad = layout[1:-1:2][:5]
    assert len(bad) == 5
    for at, _m, _a in bad:
        _flip(log, at + 9 + 24)  # each one's CRC field
    out = tmp_path / "out.mcap"
    rc, err, _ = run(log, out, capsys)
    assert rc == 3, err
    line = warning(err)
    assert all(f"damaged chunk at byte {at} " in line for at, _m, _a in bad[:3])
    assert f"damaged chunk at byte {bad[3][0]} " not in line and "2 more damaged chunks were skipped" in line
    lost = [m for _at, ms, _a in bad for m in ms]
    assert messages(out) == [m for m in before if m not in lost]


def test_a_damaged_chunk_of_an_unindexed_log_loses_only_itself(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The scan skips a chunk whose length fields agree (its extent is sure) and reads on: exit 3, the rest copied."""
    log = unindexed_copy(write_log(tmp_path / "src.mcap", n=20), tmp_path / "in.mcap")
    with open(log, "rb") as f:
        assert make_reader(f).get_summary() is None  # read by a scan, not through an index
    before = messages(log)
    layout = chunks(log)
    k = len(layout) // 2
    at, lost, _ = layout[k]
    assert lost
    _flip(log, at + 9 + 24)
    digest = sha(log)
    out = tmp_path / "out.mcap"
    rc, err, _ = run(log, out, capsys)
    assert rc == 3, err
    line = warning(err)
    assert f"damaged chunk at byte {at} (a chunk fails its CRC check" in line, line
    assert messages(out) == [m for m in before if m not in lost]
    assert sha(log) == digest


# -- case 4: the data section wins over a damaged summary ------------------------------------------------------------


def _summary_start(raw: bytes) -> int:
    footer = len(raw) - 8 - 29
    assert raw[footer] == 0x02
    return struct.unpack_from("<Q", raw, footer + 9)[0]


@pytest.mark.parametrize("crcs", [True, False], ids=["summary-crc", "no-crc"])
@pytest.mark.parametrize("copy", ["verbatim", "rewritten"])
def test_a_renamed_channel_in_the_summary_loses_to_the_data_section(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], crcs: bool, copy: str
) -> None:
    """One flipped byte renames the camera topic in the summary: exit 3, the output keeps the chunks' topic and names
    the summary's channel record by offset; every message is copied."""
    log = write_log(tmp_path / "in.mcap", n=12, crcs=crcs)
    before = messages(log)
    raw = log.read_bytes()
    start = _summary_start(raw)
    topic_at = raw.index(IMAGE.encode(), start)
    record_at = topic_at - 4 - 2 - 2 - 9  # topic length, schema id, channel id, then the record's opcode and length
    assert raw[record_at] == 0x04
    _flip(log, topic_at + 2, 0x03)  # "/camera/..." becomes "/cbmera/..." in the summary only
    digest = sha(log)
    out = tmp_path / "out.mcap"
    rc, err, summary = run(log, out, capsys, *(["--compression", "lz4"] if copy == "rewritten" else []))
    assert rc == 3, err
    line = warning(err)
    (cid,) = struct.unpack_from("<H", raw, record_at + 9)
    assert f"its summary section (from byte {start})" in line, line
    assert f"its channel record for id {cid} at byte {record_at} differs from the data section's" in line, line
    assert "'/cbmera/image_raw/compressed' where the data section has '/camera/image_raw/compressed'" in line
    assert messages(out) == before
    with open(out, "rb") as f:
        topics = {c.topic for c in make_reader(f).get_summary().channels.values()}
    assert {IMAGE, INFO, "/tf_static", f"{IMAGE}/pedlog/pedestrians"} <= topics
    assert not any("cbmera" in t for t in topics)
    assert summary is not None and summary["frames"] == {IMAGE: 12}
    assert sha(log) == digest


def test_a_flipped_byte_anywhere_in_the_summary_is_damage(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A byte of the summary's statistics (no schema or channel): the CRC tells it; exit 3, every message copied."""
    log = write_log(tmp_path / "in.mcap", n=8)
    before = messages(log)
    raw = log.read_bytes()
    start = _summary_start(raw)
    stats = next(p for op, p, _n in walk(raw, start, len(raw) - 8) if op == 0x0B)
    _flip(log, stats + 9)  # its message count
    out = tmp_path / "out.mcap"
    rc, err, _ = run(log, out, capsys)
    assert rc == 3, err
    assert f"its summary section (from byte {start}) fails its CRC check" in warning(err)
    assert messages(out) == before


# -- case 7: zero bytes in an honest zstd chunk are damage, not records ----------------------------------------------


class _CountingHead:
    """Stands in for mcap_records' record-header Struct and counts the headers it unpacks."""

    def __init__(self, real: struct.Struct) -> None:
        self.real = real
        self.size = real.size
        self.count = 0

    def unpack(self, buf: bytes) -> tuple[int, int]:
        self.count += 1
        return self.real.unpack(buf)

    def unpack_from(self, buf: bytes, offset: int = 0) -> tuple[int, int]:
        self.count += 1
        return self.real.unpack_from(buf, offset)


RUNS = (1 << 20) // 9  # 116,508 empty records of 9 bytes: about 1 MiB (a whole number, so that mcap's reader,
# which walks over such records, comes out in step with the message after them)
FILLERS = {
    "zero-bytes": b"\0" * 9,  # opcode 0, length 0: what a reader that takes zeros for records sees
    "unknown-records": b"\x80" + b"\0" * 8,  # an unknown opcode, length 0
}


@pytest.mark.parametrize("copy", ["verbatim", "rewritten"])
@pytest.mark.parametrize("filler", sorted(FILLERS))
def test_filler_in_an_honest_zstd_chunk_is_damage_and_costs_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch, filler: str, copy: str
) -> None:
    """A zstd chunk whose data (CRC and size honest) holds 1 MiB of filler after real records: the records before it
    are kept, the filler is damage named by offset, and reading costs a handful of record headers, not 116,000."""
    fill = FILLERS[filler] * RUNS

    def inject(w: McapWriter) -> None:
        w._Writer__chunk_builder.record_writer.write(fill)  # into the open chunk, which the next message closes

    log = write_log(tmp_path / "in.mcap", n=16, after_frame={7: inject})
    assert log.stat().st_size < 64 << 10  # 1 MiB of filler costs a few bytes of zstd
    before = messages(log)
    layout = chunks(log)
    (at, kept, lost), = [c for c in layout if c[2]]  # the one chunk with messages after its filler
    assert kept
    digest = sha(log)
    head = _CountingHead(mcap_records._RECORD_HEAD)
    monkeypatch.setattr(mcap_records, "_RECORD_HEAD", head)
    out = tmp_path / "out.mcap"
    rc, err, _ = run(log, out, capsys, *(["--compression", "lz4"] if copy == "rewritten" else []))
    assert rc == 3, err
    line = warning(err)
    assert f"damaged chunk at byte {at} (" in line and f"its {len(kept)} messages before the damage were kept" in line
    assert f"the other {len(lost)} lost" in line
    assert ("opcode 0x00 is no MCAP record" if filler == "zero-bytes" else "records that are not schemas") in line
    assert messages(out) == [m for m in before if m not in lost]
    # The log holds ~70 records; pedlog reads it a few times over (cameras, calibration, the run): a few hundred
    # headers. Taking the filler as records would be 116,508 per reading.
    assert head.count < 3000, head.count
    assert sha(log) == digest


def test_records_before_a_zero_run_are_kept_and_those_after_it_lost(tmp_path: Path) -> None:
    """The first chunk: schemas, channels, /tf_static and frame 0, then 4 MiB of zeros, then frame 1's image."""

    def inject(w: McapWriter) -> None:
        w._Writer__chunk_builder.record_writer.write(b"\0" * (9 * RUNS * 4))

    log = write_log(tmp_path / "in.mcap", n=6, chunk_size=1 << 16, after_frame={0: inject})
    (at, kept, lost), *_ = chunks(log)
    assert len(kept) == 3 and [m[0] for m in lost] == [IMAGE]
    with LogSource(log) as src:
        got = sorted((c.topic, bytes(m.data), m.log_time, m.publish_time) for _s, c, m in src.messages())
        damage = src.damage
    assert got == [m for m in messages(log) if m not in lost]
    assert damage is not None and f"damaged chunk at byte {at} (a chunk holds zero bytes where a record" in damage
    assert "its 3 messages before the damage were kept, the other 1 lost" in damage


def test_a_chunk_of_zeros_alone_is_one_damage_not_millions_of_records(monkeypatch: pytest.MonkeyPatch) -> None:
    """32 MiB of zero bytes in an honest zstd chunk (37 s of parsing before): one record header read, kept nothing."""
    zeros = b"\0" * (32 << 20)
    builder = RecordBuilder()
    Chunk(compression="zstd", data=zstandard.compress(zeros), message_start_time=T0, message_end_time=T0,
          uncompressed_crc=zlib.crc32(zeros), uncompressed_size=len(zeros)).write(builder)
    record = builder.end()
    assert len(record) < 8 << 10
    head = _CountingHead(mcap_records._RECORD_HEAD)
    monkeypatch.setattr(mcap_records, "_RECORD_HEAD", head)
    f = io.BytesIO(record)
    f.seek(9)
    read = mcap_records.read_chunk(f, 0, len(record) - 9, len(record) - 9, 1 << 30)
    with pytest.raises(mcap_records.Damage, match=r"zero bytes where a record should start .* at byte 0 of its") as dmg:
        list(mcap_records.chunk_records(read, 0))
    assert dmg.value.kept == 0 and dmg.value.resumable
    assert head.count == 1


def test_a_large_honest_chunk_of_zeros_is_never_held_whole() -> None:
    """256 MiB of zero bytes after a few real records, in a zstd chunk whose size and CRC are honest (a 20 KiB
    record): the zeros are streamed through in pieces, only the records before them are held, and those are kept."""
    import tracemalloc

    head = RecordBuilder()
    Schema(id=1, name="x", encoding="jsonschema", data=b"{}").write(head)
    Channel(id=1, topic="/imu", message_encoding="json", schema_id=1, metadata={}).write(head)
    for i in range(3):
        Message(channel_id=1, sequence=i, log_time=T0 + i, publish_time=T0 + i, data=b"{}").write(head)
    records = head.end()
    zeros = b"\0" * (1 << 20)
    usize = len(records) + 256 * len(zeros)
    crc = zlib.crc32(records)
    cobj = zstandard.ZstdCompressor().compressobj(size=usize)
    data = cobj.compress(records)
    for _ in range(256):
        crc = zlib.crc32(zeros, crc)
        data += cobj.compress(zeros)
    data += cobj.flush()
    builder = RecordBuilder()
    Chunk(compression="zstd", data=data, message_start_time=T0, message_end_time=T0 + 2, uncompressed_crc=crc,
          uncompressed_size=usize).write(builder)
    record = builder.end()
    assert usize > mcap_records.PRESCAN_BYTES and len(record) < 64 << 10
    got: list[object] = []
    tracemalloc.start()
    try:
        f = io.BytesIO(record)
        f.seek(9)
        read = mcap_records.read_chunk(f, 0, len(record) - 9, len(record) - 9, 1 << 30)
        with pytest.raises(mcap_records.Damage, match=rf"zero bytes where a record .* at byte {len(records)} of its") as e:
            got.extend(mcap_records.chunk_records(read, 0))
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert e.value.kept == len(records) and [type(r).__name__ for r in got] == ["Schema", "Channel", *["Message"] * 3]
    assert peak < 32 << 20, f"peak {peak / 2**20:.0f} MiB traced: the chunk's data was held whole"


def test_a_chunk_of_more_messages_than_memory_allows_keeps_the_first_ones(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A chunk's messages are all held at once (log-time order): past the limit, the chunk is damage, the first kept.

    (The limit is a million; five here, so that the log stays small.)
    """
    from pedlog.io import source

    monkeypatch.setattr(source, "MAX_MESSAGES_IN_CHUNK", 5)
    log = write_log(tmp_path / "in.mcap", n=12, chunk_size=1 << 20)  # one chunk: 25 messages
    (at, kept, _), = chunks(log)
    with LogSource(log) as src:
        got = [(c.topic, m.log_time) for _s, c, m in src.messages()]
        damage = src.damage
    assert got == [(t, lt) for t, _d, lt, _p in sorted(kept, key=lambda m: m[2])[:5]]
    assert damage is not None and f"damaged chunk at byte {at} (a chunk holds more than 5 messages, more than" in damage
    assert f"its 5 messages before the damage were kept, the other {len(kept) - 5} lost" in damage


# -- case 8: a JPEG whose header claims far more pixels than its bytes hold ------------------------------------------


def _sof_offset(jpeg: bytes) -> int:
    """Return the offset of the height field of a JPEG's first SOF segment (walking its marker segments)."""
    i = 2
    while True:
        marker, (length,) = jpeg[i + 1], struct.unpack_from(">H", jpeg, i + 2)
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            return i + 5
        i += 2 + length


def forged_jpeg(width: int = 16000, height: int = 6000) -> bytes:
    """Return a real 64x48 JPEG whose SOF was edited to claim width x height."""
    data = bytearray(encode_compressed(pattern(3), "jpeg"))
    struct.pack_into(">HH", data, _sof_offset(bytes(data)), height, width)
    return bytes(data)


def test_a_jpeg_with_a_forged_sof_is_skipped_as_suspicious(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """16000x6000 claimed over 64x48 of data: over the frame bound; 3840x2160 (within it): suspicious. Each frame is
    skipped with its reason, never decoded; the run goes on."""
    huge, forged = forged_jpeg(), forged_jpeg(3840, 2160)
    assert len(forged) < 5 << 10
    log = write_log(tmp_path / "in.mcap", n=7, images={2: forged, 4: huge})
    decoded: list[bytes] = []
    real = pixels._decode_jpeg  # the JPEG decoder (PNGs go through _imdecode_quietly)
    monkeypatch.setattr(pixels, "_decode_jpeg", lambda data, *a: decoded.append(bytes(data)) or real(data, *a))
    out = tmp_path / "out.mcap"
    rc, err, summary = run(log, out, capsys)
    assert rc == 0, err
    assert summary is not None and summary["frames"] == {IMAGE: 5}
    (big, n_big), (reason, n) = sorted(summary["skipped"][IMAGE].items())
    assert n == 1 and reason.startswith(f"{IMAGE}: field 'data' is a suspicious JPEG: its header claims 3840x2160")
    assert f"more than its {len(forged)} bytes can code (at most 512 pixels per byte" in reason
    assert n_big == 1 and big == (f"{IMAGE}: JPEG header claims 16000x6000 pixels, over pedlog's limit for a camera "
                                  "frame (16384 per side, 8.3 megapixels in all); refusing to allocate it")
    assert "skipped 1 frame(s)" in err and "suspicious JPEG" in err
    assert forged not in decoded and huge not in decoded and len(decoded) >= 5  # neither reached the decoder
    assert messages(out) == messages(log)  # the frame itself is still copied


LEGIT = {  # images that compress as well as any real one can (flat colour), at sizes where the ratio peaks
    "png-grey-flat-8000x6000": ("png", 8000, 6000, 1, {}),
    "png-bilevel-flat-8000x6000": ("png", 8000, 6000, 1, {"IMWRITE_PNG_BILEVEL": 1}),
    "png-colour-flat-4096x3072": ("png", 4096, 3072, 3, {"IMWRITE_PNG_COMPRESSION": 9}),
    "png-16bit-rgba-flat-1024x768": ("png", 1024, 768, 4, {}),
    "jpeg-grey-flat-8000x6000": ("jpeg", 8000, 6000, 1, {"IMWRITE_JPEG_QUALITY": 5}),
    "jpeg-progressive-flat-8000x6000": ("jpeg", 8000, 6000, 1, {"IMWRITE_JPEG_PROGRESSIVE": 1}),
    "jpeg-colour-flat-4096x3072": ("jpeg", 4096, 3072, 3, {"IMWRITE_JPEG_OPTIMIZE": 1}),
}


@pytest.mark.parametrize("name", sorted(LEGIT))
def test_no_real_image_is_taken_for_suspicious(name: str) -> None:
    """Flat images from cv2.imencode, the best compression real images reach, pass the plausibility bound."""
    kind, w, h, channels, params = LEGIT[name]
    dtype = np.uint16 if "16bit" in name else np.uint8
    img = np.full((h, w, channels) if channels > 1 else (h, w), 77, dtype)
    flags = [x for k, v in params.items() for x in (getattr(cv2, k), v)]
    ok, buf = cv2.imencode(".png" if kind == "png" else ".jpg", img, flags)
    assert ok
    data = buf.tobytes()
    head = pixels.jpeg_header(data) if kind == "jpeg" else pixels.png_header(data)
    assert head is not None and (head.width, head.height) == (w, h)
    pixels.check_plausible("/cam", kind, head, len(data))  # raises DecodeError if it were refused
    if w * h <= 1024 * 768:  # and it decodes to what was encoded
        rgb, _ = pixels.decode_compressed(data, kind, topic="/cam")
        assert rgb.shape == (h, w, 3)


@pytest.mark.parametrize(
    ("kind", "claim", "match"),
    [
        ("jpeg", (3840, 2160), r"suspicious JPEG: its header claims 3840x2160 pixels, more than its \d+ bytes"),
        ("jpeg", (3000, 2000), r"suspicious JPEG: its header claims 3000x2000"),
        ("png", (3840, 2160), r"suspicious PNG: its header claims 3840x2160 pixels"),
        ("jpeg", (16000, 6000), r"JPEG header claims 16000x6000 pixels, over pedlog's limit for a camera frame"),
        ("png", (16000, 6000), r"PNG header claims 16000x6000 pixels, over pedlog's limit for a camera frame"),
    ],
)
def test_a_claim_beyond_what_the_bytes_can_code_is_refused_before_decoding(
    kind: str, claim: tuple[int, int], match: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """decode_compressed refuses the forged header with a one-line DecodeError and never calls the decoder."""
    if kind == "jpeg":
        data = forged_jpeg(*claim)
    else:
        buf = bytearray(encode_compressed(pattern(1), "png"))
        struct.pack_into(">II", buf, 16, *claim)
        struct.pack_into(">I", buf, 29, zlib.crc32(bytes(buf[12:29])))  # a valid IHDR CRC: only the size lies
        data = bytes(buf)
    for decoder in ("_imdecode_quietly", "_decode_jpeg"):
        monkeypatch.setattr(pixels, decoder, lambda *_a: pytest.fail("the forged image reached the decoder"))
    with pytest.raises(DecodeError, match=match):
        pixels.decode_compressed(data, kind, topic="/cam")


def test_a_decode_too_big_to_hold_is_refused() -> None:
    """A 16-bit RGBA PNG of 16000x6000 (plausible when flat) would take over a GB to decode: refused, not decoded."""
    head = pixels.ImageHeader(16000, 6000, 4, 16, colour_type=6)
    with pytest.raises(DecodeError, match=r"16000x6000 pixels, which would take 1056 MB to decode, over pedlog's limit"):
        pixels.check_plausible("/cam", "png", head, 10 << 20)
    pixels.check_plausible("/cam", "jpeg", pixels.ImageHeader(16000, 6000, 3, 8, 0xC0, coverage=1.5), 2 << 20)


# -- case 6: damage before the first camera or calibration message is said to be damage -------------------------------


def test_damage_before_every_channel_record_is_exposed_as_damage(tmp_path: Path) -> None:
    """An unindexed log whose first chunk (all schema and channel records) fails its CRC: no camera is found, and
    LogSource says why: the damaged chunk by offset, and the messages that lost their channel with it."""
    log = unindexed_copy(write_log(tmp_path / "src.mcap", n=12), tmp_path / "in.mcap")
    at = chunks(log)[0][0]
    _flip(log, at + 9 + 24)
    with LogSource(log) as src:
        assert src.cameras() == []
        damage = src.damage
    assert damage is not None and f"damaged chunk at byte {at} (a chunk fails its CRC check" in damage
    assert "whose channel record was lost with a damaged chunk are lost too" in damage


def test_a_damaged_first_chunk_of_an_indexed_log_still_runs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The first chunk holds the first calibration; with it damaged, the index reaches the next: exit 3, not exit 1.

    (It holds /tf_static too, which no other chunk repeats: the mounting comes from the command line here.)
    """
    log = write_log(tmp_path / "in.mcap", n=12, chunk_size=8000)
    before = messages(log)
    at, lost, _ = chunks(log)[0]
    assert {m[0] for m in lost} == {"/tf_static", IMAGE, INFO} and len(chunks(log)) > 2
    _flip(log, at + 9 + 24)
    out = tmp_path / "out.mcap"
    rc, err, summary = run(log, out, capsys, "--camera-height", "1.5")
    assert rc == 3, err
    assert f"damaged chunk at byte {at} (" in warning(err)
    assert messages(out) == [m for m in before if m not in lost]
    assert summary is not None and summary["frames"] == {IMAGE: 12 - frame_count(lost)}


@pytest.mark.parametrize("lost", ["channels", "tf_static"])
def test_what_damage_took_is_reported_as_damage(tmp_path: Path, capsys: pytest.CaptureFixture[str], lost: str) -> None:
    """A run that finds no camera (its channel records were in the damaged chunk) or no mounting (/tf_static was)
    says the log is damaged and where (exit 1, one line, nothing written), not only 'no camera channels' or 'no
    mounting height'."""
    src = write_log(tmp_path / "src.mcap", n=12)
    log = unindexed_copy(src, tmp_path / "in.mcap") if lost == "channels" else src
    at = chunks(log)[0][0]
    _flip(log, at + 9 + 24)
    out = tmp_path / "out.mcap"
    rc, err, _ = run(log, out, capsys)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 1 and len(lines) == 1 and lines[0].startswith("pedlog: error:"), err
    assert "damaged" in lines[0] and f"byte {at}" in lines[0], lines[0]
    assert not out.exists() and not aux_paths_for(out)
