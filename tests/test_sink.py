"""OutputLog: a record-by-record copy of a log, refusals, the temporary file and its cleanup, write errors."""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.records import Channel, Schema
from mcap.writer import CompressionType, IndexType
from test_source import T0, UNINDEXED, make_log

import privileges
from pedlog.errors import OutputError
from pedlog.io.sink import OutputLog, chunk_copy_supported
from pedlog.io.source import LogSource, RawChunk
from pedlog.paths import lock_path_for, temp_paths_for


def _sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def copy_log(src_path: Path, out_path: Path, **kw) -> OutputLog:
    """Copy every message, attachment and metadata record of a log through OutputLog."""
    with LogSource(src_path) as src, OutputLog(out_path, input_path=src_path, **kw) as out:
        for schema, channel, message in src.messages():
            out.copy_message(channel, message, schema)
        for att in src.attachments():
            out.add_attachment(att)
        for meta in src.metadata():
            out.add_metadata(meta.name, meta.metadata)
    return out


def copy_log_verbatim(src_path: Path, out_path: Path, *, own: bool = False) -> OutputLog:
    """Copy a log as `pedlog run` does an indexed one: its chunks verbatim; with `own`, one pedlog message per input one."""
    with LogSource(src_path) as src, OutputLog(out_path, input_path=src_path, compression="lz4") as out:
        out.declare_input(*src.declared_records())
        own_id = out.add_channel("/pedlog/test", "json", "pedlog.Test", "jsonschema", "{}") if own else None
        for item in src.messages_and_chunks():
            if isinstance(item, RawChunk):
                out.copy_chunk(item)
            elif own_id is not None:
                out.write(own_id, item[2].log_time, item[2].publish_time, b'{"own": true}')
        for att in src.attachments():
            out.add_attachment(att)
        for meta in src.metadata():
            out.add_metadata(meta.name, meta.metadata)
    return out


def _chunk_records(path: Path) -> list[bytes]:
    """Return the bytes of every chunk record the summary indexes, in file order."""
    data = path.read_bytes()
    with open(path, "rb") as f:
        cis = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    return [data[c.chunk_start_offset : c.chunk_start_offset + c.chunk_length] for c in cis]


def _records(path: Path) -> dict:
    with open(path, "rb") as f:
        r = make_reader(f)
        msgs = [
            (c.topic, c.message_encoding, dict(c.metadata), s.name if s else "", s.encoding if s else "",
             bytes(s.data) if s else b"", m.log_time, m.publish_time, m.sequence, bytes(m.data))
            for s, c, m in r.iter_messages(log_time_order=True)
        ]
        atts = [(a.name, a.media_type, a.data, a.log_time, a.create_time) for a in r.iter_attachments()]
        meta = [(m.name, m.metadata) for m in r.iter_metadata()]
        summary = r.get_summary()
    return {"messages": msgs, "attachments": atts, "metadata": meta, "summary": summary}


@pytest.mark.parametrize("indexed", [True, False])
def test_copy_is_message_for_message_identical(tmp_path: Path, indexed: bool) -> None:
    src = tmp_path / "in.mcap"
    written = make_log(src, n=5, **({} if indexed else UNINDEXED))  # the writer's own record of what it wrote
    before = _sha(src)
    out = copy_log(src, tmp_path / "out.mcap")
    assert _sha(src) == before  # the input is never written to
    assert out.messages_written == 5 * 7
    # The references are what the test wrote and mcap's own reader of the input (which scans an unindexed log),
    # never LogSource, which reads the input for the copy: a message it lost would be missing from both sides.
    a, b = _records(src), _records(tmp_path / "out.mcap")
    assert b["messages"] == a["messages"] and len(a["messages"]) == 5 * 7  # schemas, channels, times, bytes
    assert [(m[0], m[6], m[7], m[8], m[9]) for m in b["messages"]] == sorted(written.messages, key=lambda r: r[1])
    assert {r[0] for r in b["messages"]} == {"/cam/image_raw", "/cam/camera_info", "/imu", "/chatter"}
    assert b["attachments"] == a["attachments"] == written.attachments and len(written.attachments) == 2
    assert b["metadata"] == a["metadata"] == written.metadata == [("drive", {"vehicle": "test-car", "route": "loop"})]
    summary = b["summary"]  # chunked, indexed, with statistics
    assert summary.statistics.message_count == 35 and summary.chunk_indexes and summary.attachment_indexes
    assert len(summary.schemas) == 4  # each schema once
    assert {ci.compression for ci in summary.chunk_indexes} == {"lz4"}  # default "auto" without image_payload: lz4


def test_auto_compression_follows_the_image_payload(tmp_path: Path) -> None:
    src = tmp_path / "in.mcap"
    make_log(src, n=2)
    for payload, compression, expected in [
        ("compressed", "auto", ""), ("raw", "auto", "lz4"), ("compressed", "zstd", "zstd"), ("raw", "none", ""),
    ]:
        out = tmp_path / f"{payload}-{compression}.mcap"
        copy_log(src, out, image_payload=payload, compression=compression)
        assert {ci.compression for ci in _records(out)["summary"].chunk_indexes} == {expected}


def test_bad_compression_name(tmp_path: Path) -> None:
    with pytest.raises(OutputError, match="compression must be one of auto, none, lz4, zstd, not 'gzip'"):
        OutputLog(tmp_path / "o.mcap", compression="gzip")


def test_pedlog_channels_share_one_schema(tmp_path: Path) -> None:
    out_path = tmp_path / "o.mcap"
    with OutputLog(out_path) as out:
        a = out.add_channel("/a/pedlog/pedestrians", "json", "pedlog.PedestrianArray", "jsonschema", b"{}", {"k": "v"})
        b = out.add_channel("/b/pedlog/pedestrians", "json", "pedlog.PedestrianArray", "jsonschema", "{}")
        out.write(a, T0, T0, b'{"n": 1}', sequence=3)
        out.write(b, T0 + 1, T0 + 1, b'{"n": 2}')
    rec = _records(out_path)
    assert len(rec["summary"].schemas) == 1
    assert [(m[0], m[2], m[6], m[8], m[9]) for m in rec["messages"]] == [
        ("/a/pedlog/pedestrians", {"k": "v"}, T0, 3, b'{"n": 1}'),
        ("/b/pedlog/pedestrians", {}, T0 + 1, 0, b'{"n": 2}'),
    ]


def test_existing_output_needs_force(tmp_path: Path) -> None:
    src, out = tmp_path / "in.mcap", tmp_path / "out.mcap"
    make_log(src, n=1)
    out.write_bytes(b"keep me")
    with pytest.raises(OutputError, match=r"out\.mcap: output log exists; pass --force to overwrite it"):
        OutputLog(out, input_path=src)
    assert out.read_bytes() == b"keep me"
    copy_log(src, out, force=True)
    assert _records(out)["messages"]


def test_output_is_the_input(tmp_path: Path) -> None:
    src = tmp_path / "in.mcap"
    make_log(src, n=1)
    before = _sha(src)
    link = tmp_path / "link.mcap"
    link.symlink_to(src)
    hard = tmp_path / "hard.mcap"
    os.link(src, hard)
    for out in (src, link, hard, tmp_path / "." / "in.mcap"):
        with pytest.raises(OutputError, match="is the input log itself"):
            OutputLog(out, force=True, input_path=src)
    assert _sha(src) == before


def test_output_folder_missing_or_a_directory(tmp_path: Path) -> None:
    with pytest.raises(OutputError, match="does not exist; create it"):
        OutputLog(tmp_path / "no" / "out.mcap")
    with pytest.raises(OutputError, match="is a directory"):
        OutputLog(tmp_path, force=True)


@pytest.mark.parametrize("exc", [RuntimeError, KeyboardInterrupt])
def test_exception_removes_the_temporary_file(tmp_path: Path, exc: type[BaseException]) -> None:
    out_path = tmp_path / "out.mcap"

    def write_then_raise() -> None:
        with OutputLog(out_path) as out:
            cid = out.add_channel("/x", "json", "x", "jsonschema", b"{}")
            out.write(cid, T0, T0, b"{}")
            assert temp_paths_for(out_path) == [out.temp_path] and lock_path_for(out_path).exists()
            raise exc

    with pytest.raises(exc):
        write_then_raise()
    assert not out_path.exists()
    assert sorted(os.listdir(tmp_path)) == []


def test_temporary_file_name_and_rename(tmp_path: Path) -> None:
    out_path = tmp_path / "out.mcap"
    with OutputLog(out_path) as out:
        # A name of this run's own: .NAME.<pid>-<random>.pedlog-tmp
        assert re.fullmatch(rf"\.out\.mcap\.{os.getpid()}-[0-9a-f]{{8}}\.pedlog-tmp", out.temp_path.name)
        assert out.temp_path.parent == tmp_path and temp_paths_for(out_path) == [out.temp_path]
        assert not out_path.exists()  # nothing under the real name until the log is complete
    assert out_path.exists() and not out.temp_path.exists()
    assert sorted(os.listdir(tmp_path)) == ["out.mcap"]  # the lock file went with the lock


def test_stale_temporary_file_is_named_and_removed(tmp_path: Path) -> None:
    out_path = tmp_path / "out.mcap"
    stale = tmp_path / ".out.mcap.4242-0badcafe.pedlog-tmp"  # a killed run's: nobody holds its lock
    stale.write_bytes(b"\x89MCAP0\r\nhalf a log from a run that was killed")
    log = OutputLog(out_path)
    with log:
        assert log.stale_temp == stale and not stale.exists()
    assert out_path.read_bytes().startswith(b"\x89MCAP0\r\n") and sorted(os.listdir(tmp_path)) == ["out.mcap"]
    assert OutputLog(tmp_path / "other.mcap").stale_temp is None


def test_write_error_is_an_output_error_and_leaves_nothing(tmp_path: Path) -> None:
    # A real "file too large" from the kernel (RLIMIT_FSIZE), in a child process so pytest's own files are unaffected.
    script = textwrap.dedent(f"""
        import os, resource, signal, sys
        from pedlog.errors import OutputError
        from pedlog.io.sink import OutputLog
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (64 * 1024, resource.RLIM_INFINITY))
        try:
            with OutputLog({str(tmp_path / "out.mcap")!r}, compression="none", chunk_size=1024) as out:
                cid = out.add_channel("/x", "json", "x", "jsonschema", b"{{}}")
                for i in range(1000):
                    out.write(cid, i, i, os.urandom(1000))
        except OutputError as err:
            print("OutputError:", err)
            sys.exit(3)
    """)
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60, check=False)
    assert res.returncode == 3, res.stderr
    assert "out.mcap: cannot write the output log: File too large" in res.stdout
    assert os.listdir(tmp_path) == []


def _write_one_message(log: OutputLog) -> None:
    with log as out:
        out.write(out.add_channel("/x", "json", "x", "jsonschema", b"{}"), T0, T0, b"{}")


def test_read_only_folder(monkeypatch: pytest.MonkeyPatch) -> None:
    # CI runs as root, whom folder modes do not stop: the write happens in a child as uid 65534 (privileges.py).
    with privileges.shared_dir() as d:
        folder = d / "ro"
        folder.mkdir()
        folder.chmod(0o777)
        out = folder / "o.mcap"
        privileges.unprivileged(lambda: _write_one_message(OutputLog(out)))  # it can write there: only the mode refuses next
        assert out.is_file()
        out.unlink()
        folder.chmod(0o555)
        if privileges.how() == "fake":
            privileges.refuse(monkeypatch, lambda q: q == folder or q.parent == folder)
        # Refused up front, before anything is created, by the checks every output path goes through.
        with pytest.raises(OutputError, match=rf"^{re.escape(str(out))}: folder {re.escape(str(folder))} is not writable; "):
            privileges.unprivileged(lambda: OutputLog(out))
        assert os.listdir(folder) == []


def test_folder_made_read_only_after_the_checks(monkeypatch: pytest.MonkeyPatch) -> None:
    # The folder turns read-only between the checks and the first write (another program, a remount read-only):
    # creating the temporary file fails, and that is an OutputError naming the output too.
    with privileges.shared_dir() as d:
        folder = d / "ro"
        folder.mkdir()
        if privileges.how() == "nobody":
            os.chown(folder, privileges.NOBODY, privileges.NOBODY)  # so that the child itself takes its write bit away
        out = folder / "o.mcap"

        def checked_then_refused() -> None:
            log = OutputLog(out)
            folder.chmod(0o555)
            if privileges.how() == "fake":
                privileges.refuse(monkeypatch, lambda q: q.parent == folder)
            _write_one_message(log)

        with pytest.raises(OutputError, match=rf"^{re.escape(str(out))}: cannot write the output log: Permission denied; "):
            privileges.unprivileged(checked_then_refused)
        assert os.listdir(folder) == []


def _rerun_exe() -> str:
    """Return the `rerun` CLI that rerun-sdk installs; rerun-sdk is a core dependency, so its absence fails the test."""
    beside = Path(sys.executable).with_name("rerun")  # the environment's own, before any other on PATH
    exe = str(beside) if beside.exists() else shutil.which("rerun")
    assert exe, "the `rerun` CLI of rerun-sdk (a core dependency) is not installed; run `pip install -e .`"
    res = subprocess.run([exe, "mcap", "check", "--help"], capture_output=True, text=True, timeout=60, check=False)
    assert res.returncode == 0, f"{exe} has no `mcap check` (rerun-sdk too old?): {res.stdout}{res.stderr}"
    return exe


@pytest.mark.parametrize("verbatim", [False, True])
def test_rerun_mcap_check_finds_no_issue(tmp_path: Path, verbatim: bool) -> None:
    exe = _rerun_exe()
    src, out = tmp_path / "in.mcap", tmp_path / "out.mcap"
    make_log(src, n=12, chunk_size=1024)
    if verbatim:  # the input's chunks, plus pedlog's own in chunks that overlap them in time
        copy_log_verbatim(src, out, own=True)
    else:
        copy_log(src, out, chunk_size=1024)  # several chunks per topic, so chunk ordering is checked
    res = subprocess.run([exe, "mcap", "check", "--full", str(out)], capture_output=True, text=True, timeout=120, check=False)
    text = res.stdout + res.stderr
    assert res.returncode == 0, text
    # `rerun mcap check` exits 0 either way; a bad topic's row reads PROBLEM, a good one's "ok".
    status = {line.split()[3]: line.split()[0] for line in text.splitlines() if line.split()[:1] in (["ok"], ["PROBLEM"])}
    topics = ["/cam/image_raw", "/cam/camera_info", "/imu", "/chatter"] + (["/pedlog/test"] if verbatim else [])
    assert status == dict.fromkeys(topics, "ok"), text


@pytest.mark.parametrize(("maker", "encoding"), [("rosbag2", "rgb8"), ("rosbag2", "jpeg"), ("foxglove", "jpeg")])
def test_copy_of_recorder_logs(tmp_path: Path, maker: str, encoding: str, frames: list, camera) -> None:
    from logmakers import write_foxglove_sdk, write_rosbag2_mcap

    if maker == "rosbag2":
        src = write_rosbag2_mcap(tmp_path / "bag", frames, camera, encoding=encoding)
    else:
        src = write_foxglove_sdk(tmp_path / "fox.mcap", frames, camera, encoding=encoding)
    with LogSource(src) as s:
        (cam,) = s.cameras()
        assert cam.calibration_topic == "/camera/camera_info" and cam.frame_id == "camera_optical_frame"
        expected = [(c.topic, m.log_time, m.publish_time, m.sequence, bytes(m.data)) for _s, c, m in s.messages()]
    out = tmp_path / "out.mcap"
    copy_log(src, out, image_payload="compressed" if cam.kind == "compressed_image" else "raw")
    got = [(m[0], m[6], m[7], m[8], m[9]) for m in _records(out)["messages"]]
    assert got == expected and len(got) == 2 * len(frames)


# -- verbatim chunks ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("compression", [CompressionType.NONE, CompressionType.LZ4, CompressionType.ZSTD])
def test_verbatim_copy_keeps_chunks_ids_and_every_message(tmp_path: Path, compression: CompressionType) -> None:
    assert chunk_copy_supported()
    src, dst = tmp_path / "in.mcap", tmp_path / "out.mcap"
    make_log(src, n=8, chunk_size=1500, compression=compression)
    before = _sha(src)
    out = copy_log_verbatim(src, dst, own=True)
    assert _sha(src) == before
    a, b = _records(src), _records(dst)
    theirs = [m for m in b["messages"] if m[0] != "/pedlog/test"]
    assert theirs == a["messages"] and len(theirs) == 8 * 7
    assert sum(m[0] == "/pedlog/test" for m in b["messages"]) == 8 * 7 and out.messages_written == 2 * 8 * 7
    assert b["attachments"] == a["attachments"] and b["metadata"] == a["metadata"]
    # The input's chunk records lie in the output byte for byte; pedlog's own messages are in chunks of their own.
    ins, outs = _chunk_records(src), _chunk_records(dst)
    assert len(ins) >= 4 and set(ins) <= set(outs) and len(outs) > len(ins)
    sa, sb = a["summary"], b["summary"]
    assert {i: (c.topic, c.schema_id) for i, c in sa.channels.items()} == {
        i: (c.topic, c.schema_id) for i, c in sb.channels.items() if c.topic != "/pedlog/test"
    }
    (own_id,) = [i for i, c in sb.channels.items() if c.topic == "/pedlog/test"]
    assert own_id == max(sa.channels) + 1 and sb.channels[own_id].schema_id == max(sa.schemas) + 1
    st = sb.statistics
    assert st.message_count == 2 * 8 * 7 and st.chunk_count == len(outs)
    assert {i: n for i, n in st.channel_message_counts.items() if i != own_id} == dict(sa.statistics.channel_message_counts)
    assert (st.message_start_time, st.message_end_time) == (sa.statistics.message_start_time, sa.statistics.message_end_time)
    # Every copied chunk is indexed per channel, so readers can seek by topic and time.
    assert all(ci.message_index_offsets for ci in sb.chunk_indexes)
    with open(dst, "rb") as f:
        got = [(c.topic, m.log_time) for _s, c, m in make_reader(f).iter_messages(topics=["/imu"], starting_at=T0 + 300_000_000)]
    assert got == [(m[0], m[6]) for m in a["messages"] if m[0] == "/imu" and m[6] >= T0 + 300_000_000]


def test_verbatim_copy_indexes_a_log_without_message_indexes(tmp_path: Path) -> None:
    src, dst = tmp_path / "in.mcap", tmp_path / "out.mcap"
    make_log(src, n=5, chunk_size=1500, index_types=IndexType.CHUNK | IndexType.ATTACHMENT | IndexType.METADATA)
    with open(src, "rb") as f:
        assert not any(ci.message_index_offsets for ci in make_reader(f).get_summary().chunk_indexes)
    copy_log_verbatim(src, dst)
    b = _records(dst)
    assert b["messages"] == _records(src)["messages"]
    assert all(ci.message_index_offsets for ci in b["summary"].chunk_indexes)


def test_own_ids_go_above_the_inputs_however_sparse(tmp_path: Path) -> None:
    dst = tmp_path / "out.mcap"
    schemas = [Schema(id=5, name="a", encoding="jsonschema", data=b"{}")]
    channels = [Channel(id=3, topic="/a", message_encoding="json", schema_id=5, metadata={}),
                Channel(id=9, topic="/b", message_encoding="json", schema_id=0, metadata={})]
    with OutputLog(dst, compression="lz4") as out:
        out.declare_input(schemas, channels)
        cid = out.add_channel("/own", "json", "own", "jsonschema", "{\"type\": \"object\"}")
        same = out.add_channel("/own2", "json", "a", "jsonschema", b"{}")  # the input's schema is reused
        out.write(cid, T0, T0, b"{}")
    s = _records(dst)["summary"]
    assert {i: c.topic for i, c in s.channels.items()} == {3: "/a", 9: "/b", 10: "/own", 11: "/own2"}
    assert s.channels[10].schema_id == 6 and s.channels[11].schema_id == 5 and same == 11


def test_a_damaged_chunk_is_never_copied(tmp_path: Path) -> None:
    src, dst = tmp_path / "in.mcap", tmp_path / "out.mcap"
    make_log(src, n=6, chunk_size=1500, compression=CompressionType.NONE)
    ins = _chunk_records(src)
    with open(src, "rb") as f:
        offs = sorted(ci.chunk_start_offset for ci in make_reader(f).get_summary().chunk_indexes)
    assert len(offs) >= 3
    # The last chunk (the chunks do not overlap in time, so it is read last): whether the read stops there or skips
    # it, every other chunk is copied, and this one is not.
    buf = bytearray(src.read_bytes())
    buf[offs[-1] + 9 + 60] ^= 0xFF  # a byte inside the last chunk's records: its CRC fails
    src.write_bytes(bytes(buf))
    with LogSource(src) as s, OutputLog(dst, compression="lz4") as out:
        out.declare_input(*s.declared_records())
        copied = [item for item in s.messages_and_chunks() if isinstance(item, RawChunk)]
        for c in copied:
            out.copy_chunk(c)
        damage = s.damage
    assert damage.startswith(f"{src}: damaged chunk at byte {offs[-1]} (a chunk fails its CRC check")
    outs = _chunk_records(dst)
    assert outs == ins[:-1] and len(copied) == len(ins) - 1
    assert _records(dst)["summary"].statistics.message_count == sum(c.message_count for c in copied) > 0


def test_messages_and_chunks_needs_an_index(tmp_path: Path) -> None:
    src = tmp_path / "in.mcap"
    make_log(src, n=2, **UNINDEXED)
    with LogSource(src) as s, pytest.raises(ValueError, match="needs an indexed log"):
        s.messages_and_chunks()
