"""OutputLog: a record-by-record copy of a log, refusals, the temporary file and its cleanup, write errors."""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from mcap.reader import make_reader
from test_source import T0, UNINDEXED, make_log

from pedlog.errors import OutputError
from pedlog.sink import OutputLog, temp_path_for
from pedlog.source import LogSource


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
    make_log(src, n=5, **({} if indexed else UNINDEXED))
    before = _sha(src)
    out = copy_log(src, tmp_path / "out.mcap")
    assert _sha(src) == before  # the input is never written to
    assert out.messages_written == 5 * 7
    a, b = _records(src) if indexed else None, _records(tmp_path / "out.mcap")
    with LogSource(src) as s:
        expected = [
            (c.topic, c.message_encoding, dict(c.metadata), sc.name, sc.encoding, bytes(sc.data), m.log_time,
             m.publish_time, m.sequence, bytes(m.data))
            for sc, c, m in s.messages()
        ]
        atts = [(x.name, x.media_type, x.data, x.log_time, x.create_time) for x in s.attachments()]
        meta = [(x.name, x.metadata) for x in s.metadata()]
    expected.sort(key=lambda r: r[6])  # a scanned log comes in file order; the copies are read back in log time
    if a is not None:
        assert a["messages"] == expected
    assert b["messages"] == expected
    assert {r[0] for r in b["messages"]} == {"/cam/image_raw", "/cam/camera_info", "/imu", "/chatter"}
    assert b["attachments"] == atts and len(atts) == 2
    assert b["metadata"] == meta == [("drive", {"vehicle": "test-car", "route": "loop"})]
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
    with pytest.raises(OutputError, match=r"out\.mcap: output exists; pass --force to overwrite it"):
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
    with pytest.raises(exc), OutputLog(out_path) as out:
        cid = out.add_channel("/x", "json", "x", "jsonschema", b"{}")
        out.write(cid, T0, T0, b"{}")
        assert temp_path_for(out_path).exists()
        raise exc
    assert not out_path.exists()
    assert sorted(os.listdir(tmp_path)) == []


def test_temporary_file_name_and_rename(tmp_path: Path) -> None:
    out_path = tmp_path / "out.mcap"
    with OutputLog(out_path) as out:
        assert out.temp_path == tmp_path / ".out.mcap.pedlog-tmp" and out.temp_path.exists()
        assert not out_path.exists()  # nothing under the real name until the log is complete
    assert out_path.exists() and not out.temp_path.exists()


def test_stale_temporary_file_is_named_and_removed(tmp_path: Path) -> None:
    out_path = tmp_path / "out.mcap"
    stale = temp_path_for(out_path)
    stale.write_bytes(b"\x89MCAP0\r\nhalf a log from a run that was killed")
    log = OutputLog(out_path)
    assert log.stale_temp == stale
    with log:
        pass
    assert out_path.read_bytes().startswith(b"\x89MCAP0\r\n") and not stale.exists()
    assert OutputLog(tmp_path / "other.mcap").stale_temp is None


def test_write_error_is_an_output_error_and_leaves_nothing(tmp_path: Path) -> None:
    # A real "file too large" from the kernel (RLIMIT_FSIZE), in a child process so pytest's own files are unaffected.
    script = textwrap.dedent(f"""
        import os, resource, signal, sys
        from pedlog.errors import OutputError
        from pedlog.sink import OutputLog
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
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert res.returncode == 3, res.stderr
    assert "out.mcap: cannot write the output log: File too large" in res.stdout
    assert os.listdir(tmp_path) == []


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write into read-only folders")
def test_read_only_folder(tmp_path: Path) -> None:
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o500)
    try:
        with pytest.raises(OutputError, match="cannot write the output log: Permission denied"), OutputLog(folder / "o.mcap"):
            pass
    finally:
        folder.chmod(0o700)


def _rerun_cmd() -> list[str] | None:
    """Return a command that runs `rerun mcap`, or None when this rerun has no such subcommand."""
    candidates = [[sys.executable, "-m", "rerun"]]
    exe = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    if Path(exe).exists():
        candidates.insert(0, [exe])
    for cmd in candidates:
        try:
            res = subprocess.run([*cmd, "mcap", "check", "--help"], capture_output=True, text=True, timeout=60)
        except (OSError, subprocess.TimeoutExpired):
            continue
        if res.returncode == 0 and "Check an .mcap file" in res.stdout:
            return cmd
    return None


def test_rerun_mcap_check_finds_no_issue(tmp_path: Path) -> None:
    cmd = _rerun_cmd()
    if cmd is None:
        pytest.skip("the installed rerun-sdk has no `rerun mcap check` subcommand")
    src, out = tmp_path / "in.mcap", tmp_path / "out.mcap"
    make_log(src, n=12)
    copy_log(src, out, chunk_size=1024)  # several chunks per topic, so chunk ordering is checked
    res = subprocess.run([*cmd, "mcap", "check", "--full", str(out)], capture_output=True, text=True, timeout=120)
    text = res.stdout + res.stderr
    assert res.returncode == 0, text
    # `rerun mcap check` exits 0 either way; a bad topic's row reads PROBLEM, a good one's "ok".
    status = {line.split()[3]: line.split()[0] for line in text.splitlines() if line.split()[:1] in (["ok"], ["PROBLEM"])}
    assert status == dict.fromkeys(["/cam/image_raw", "/cam/camera_info", "/imu", "/chatter"], "ok"), text


@pytest.mark.parametrize(("maker", "encoding"), [("rosbag2", "rgb8"), ("rosbag2", "jpeg"), ("foxglove", "jpeg")])
def test_copy_of_recorder_logs(tmp_path: Path, maker: str, encoding: str, frames: list, camera) -> None:  # noqa: ANN001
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
