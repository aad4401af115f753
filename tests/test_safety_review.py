"""Data safety of the review commands (issue 15, cases 3 and 11).

`pedlog export`: a log pedlog never processed is refused (exit 1, one line, nothing written); a damaged output exports
what was readable (exit 3, stderr says what was lost); the rows written are counted on stderr, zero rows warned about;
the export file follows pedlog.paths' rules (never the input, no unforced overwrite) and is never half-written.

`pedlog info` (and export's messages): strings from the log reach the terminal escaped (newlines, ANSI escapes, bidi
overrides, other format characters), while --json stays the exact data.

Inputs are written with the real writer libraries: pedlog.testing.logwriters (mcap_ros2), mcap's Writer with
pedlog.review.annotate's messages, and `pedlog run` itself with the shipped model on the bundled sample.
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
import re
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from pedlog import cli
from pedlog.cli.export import left_out
from pedlog.errors import InputError, UsageError
from pedlog.paths import aux_paths_for, lock_path_for, new_temp_path
from pedlog.review import annotate
from pedlog.review.exports import FORMATS, export, export_log
from pedlog.review.reader import TABLE_COLUMNS, tracks_table
from pedlog.review.terminal import printable
from pedlog.sample import SAMPLE_LOG
from pedlog.testing.logwriters import write_ros2
from pedlog.types import CameraModel, Detections, Frame

T0 = 1_700_000_000_000_000_000
DT = 100_000_000
CAM = CameraModel(64, 48, 52.5, 51.0, 31.5, 23.5, "plumb_bob", (0.0, 0.0, 0.0, 0.0, 0.0), "cam_optical")

# Strings a hostile or broken recorder could put in a log: a newline that forges a table row, an ANSI colour and a
# terminal-title escape (ESC ] ... BEL), a right-to-left override, a zero-width space and a byte-order mark.
EVIL_TOPIC = "/evil\n/forged  x  cdr  9  1.00\x1b[31m/image_raw"
EVIL_INFO_TOPIC = "/evil\n/forged  x  cdr  9  1.00\x1b[31m/camera_info"
EVIL_FRAME_ID = "\u202eamac\x1b]0;pwned\x07\u200b\ufeff"
# What the terminal is allowed to receive of them.
EVIL_TOPIC_SHOWN = "/evil\\n/forged  x  cdr  9  1.00\\x1b[31m/image_raw"
EVIL_FRAME_ID_SHOWN = "\\u202eamac\\x1b]0;pwned\\x07\\u200b\\ufeff"
RAW_HOSTILE = ("\x1b", "\x07", "\u202e", "\u200b", "\ufeff")


def pattern(i: int) -> np.ndarray:
    """Return frame i of a smooth RGB test pattern (48x64)."""
    y, x = np.mgrid[:48, :64]
    return np.stack([x * 4 % 256, y * 5 % 256, (x + y + 40 * i) % 256], -1).astype(np.uint8)


def sha(path: Path) -> str:
    """Return a file's sha256."""
    return hashlib.sha256(path.read_bytes()).hexdigest()


def pedlog(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    """Run pedlog's CLI in-process; return (exit status, stdout, stderr)."""
    rc = cli.main(argv)
    captured = capsys.readouterr()
    return rc, captured.out, captured.err


def no_temp_left(out: Path) -> bool:
    """Say whether no temporary file of `out` is left beside it."""
    return not aux_paths_for(out) and not any(p.name.endswith((".pedlog-tmp", ".pedlog-lock")) for p in out.parent.iterdir())


def raw_log(path: Path, n: int = 3, **kw: object) -> Path:
    """Write a ROS 2 camera log with logwriters (mcap_ros2): what a drive recorder writes, never seen by pedlog."""
    write_ros2(path, [pattern(i) for i in range(n)], CAM, **kw)  # type: ignore[arg-type]
    return path


def dets(track_ids: list[int], confirmed: list[bool]) -> Detections:
    """Return detections side by side with the given track ids and confirmed flags."""
    n = len(track_ids)
    xyxy = np.array([[10.0 + 20 * i, 5.0, 20.0 + 20 * i, 40.0] for i in range(n)]).reshape(n, 4)
    parts = np.array([[[15.0 + 20 * i, 6.0], [12.0 + 20 * i, 39.0], [18.0 + 20 * i, 39.0]] for i in range(n)]).reshape(n, 3, 2)
    return Detections(
        xyxy, np.full(n, 0.8), parts, track_id=np.array(track_ids, np.int64), confirmed=np.array(confirmed, bool)
    )


def annotated_log(
    path: Path, frames: dict[str, list[Detections]], *, chunk_size: int = 1 << 20, compression: str = "lz4"
) -> Path:
    """Write an annotated MCAP as pedlog's sink lays it out: per image topic, one PedestrianArray per frame (mcap Writer)."""
    comp = {"none": CompressionType.NONE, "lz4": CompressionType.LZ4}[compression]
    with path.open("wb") as f:
        writer = Writer(f, chunk_size=chunk_size, compression=comp)
        writer.start(profile="", library="pedlog-test")
        sid = writer.register_schema(
            name=annotate.PEDESTRIAN_ARRAY, encoding="jsonschema", data=annotate.load_schema(annotate.PEDESTRIAN_ARRAY)
        )
        for k, (topic, per_frame) in enumerate(frames.items()):
            cid = writer.register_channel(
                topic=annotate.output_topic(topic, "pedestrians"), message_encoding="json", schema_id=sid
            )
            for i, d in enumerate(per_frame):
                t = T0 + i * DT + k
                fr = Frame(topic, np.zeros((48, 64, 3), np.uint8), t, t, t, frame_id="cam", index=i)
                data = annotate.encode_json(annotate.pedestrian_array(fr, d, t))
                writer.add_message(cid, log_time=t, data=data, publish_time=t)
        writer.finish()
    return path


@pytest.fixture(scope="module")
def pedlog_output(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Run `pedlog run` with the shipped model on 4 frames of the bundled sample; return the annotated MCAP."""
    out = tmp_path_factory.mktemp("run") / "sample.annotated.mcap"
    rc = cli.main(["run", str(SAMPLE_LOG), "-o", str(out), "--max-frames", "4", "--quiet"])
    assert rc == 0 and out.is_file()
    return out


def pedlog_chunk(path: Path) -> tuple[int, int]:
    """Return (offset, length) of the chunk that holds pedlog's own channels (the one lz4 chunk; the copy is uncompressed)."""
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    (index,) = [c for c in summary.chunk_indexes if c.compression == "lz4"]
    return index.chunk_start_offset, index.chunk_length


def csv_rows(path: Path) -> list[dict[str, str]]:
    """Return the data rows of an exported CSV."""
    with path.open(newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def expected_mot_rows(log: Path) -> int:
    """Count what MOT holds, from the reader (not the exporter): detections on confirmed tracks."""
    return sum(1 for r in tracks_table(log) if r["track_id"] is not None and r["confirmed"])


def expected_left_out(log: Path, fmt: str) -> str:
    """Return the end of the rows line: what MOT leaves out, counted from the reader (tests/test_exports_cli.py words it)."""
    if fmt != "mot":
        return ""
    rows = tracks_table(log)
    tentative = sum(1 for r in rows if r["track_id"] is not None and not r["confirmed"])
    return left_out(tentative, sum(1 for r in rows if r["track_id"] is None))


# -- export: a log pedlog never processed ----------------------------------------------------------------------------


@pytest.mark.parametrize("fmt", FORMATS)
def test_export_of_a_log_pedlog_never_processed_writes_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], fmt: str
) -> None:
    log = raw_log(tmp_path / "drive.mcap")
    digest = sha(log)
    out = tmp_path / f"tracks.{fmt}"
    rc, stdout, err = pedlog(["export", str(log), "--format", fmt, "-o", str(out)], capsys)
    assert rc == 1 and stdout == ""
    assert err == (
        f"pedlog: error: {log}: no pedlog output in this log (no pedlog.PedestrianArray channel); export reads the MCAP "
        "that `pedlog run` writes: run pedlog on this log first\n"
    )
    assert not out.exists() and no_temp_left(out) and sha(log) == digest


def test_export_of_a_cut_raw_log_says_it_is_damaged_and_writes_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    log = raw_log(tmp_path / "drive.mcap", n=6, compression="none")
    log.write_bytes(log.read_bytes()[: log.stat().st_size // 2])
    out = tmp_path / "tracks.csv"
    rc, _, err = pedlog(["export", str(log), "--format", "csv", "-o", str(out)], capsys)
    assert rc == 1 and len(err.splitlines()) == 1
    assert re.fullmatch(
        rf"pedlog: error: {re.escape(str(log))}: damaged at byte \d+: .*; no pedlog\.PedestrianArray channel before "
        r"the damage, nothing to export \(export reads the MCAP that `pedlog run` writes\)\n",
        err,
    ), err
    assert not out.exists() and no_temp_left(out)


# -- export: pedlog's own output, whole and cut off ------------------------------------------------------------------


@pytest.mark.parametrize("fmt", ["csv", "mot"])
def test_export_of_an_output_says_how_many_rows_it_wrote(
    pedlog_output: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], fmt: str
) -> None:
    n = len(tracks_table(pedlog_output)) if fmt == "csv" else expected_mot_rows(pedlog_output)
    assert n > 1  # the sample's pedestrians are found: a count of 0 or 1 would not test the line
    out = tmp_path / f"tracks.{fmt}"
    rc, _, err = pedlog(["export", str(pedlog_output), "--format", fmt, "-o", str(out)], capsys)
    assert rc == 0 and err == f"wrote {n} rows to {out}{expected_left_out(pedlog_output, fmt)}\n"
    written = len(csv_rows(out)) if fmt == "csv" else len(out.read_text().splitlines())
    assert written == n and no_temp_left(out)


@pytest.mark.parametrize("fmt", ["csv", "mot"])
def test_export_of_an_output_cut_in_its_summary_exports_every_row_and_warns(
    pedlog_output: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], fmt: str
) -> None:
    n = len(tracks_table(pedlog_output)) if fmt == "csv" else expected_mot_rows(pedlog_output)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(pedlog_output.read_bytes()[:-100])  # the data section is whole: every message is still there
    out = tmp_path / f"tracks.{fmt}"
    rc, _, err = pedlog(["export", str(cut), "--format", fmt, "-o", str(out)], capsys)
    assert rc == 3
    warning, rows_line = err.splitlines()
    assert re.fullmatch(
        rf"pedlog: warning: {re.escape(str(cut))}: cut off at byte \d+ in its summary section \(.*\); all messages "
        r"before it were recovered; exported what was readable before it",
        warning,
    ), warning
    assert rows_line == f"wrote {n} rows to {out}{expected_left_out(pedlog_output, fmt)}"
    written = len(csv_rows(out)) if fmt == "csv" else len(out.read_text().splitlines())
    assert written == n


@pytest.mark.parametrize("fmt", FORMATS)
def test_export_of_an_output_cut_inside_pedlogs_own_chunk_writes_nothing(
    pedlog_output: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], fmt: str
) -> None:
    offset, length = pedlog_chunk(pedlog_output)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(pedlog_output.read_bytes()[: offset + length // 2])
    out = tmp_path / f"tracks.{fmt}"
    rc, _, err = pedlog(["export", str(cut), "--format", fmt, "-o", str(out)], capsys)
    assert rc == 1 and len(err.splitlines()) == 1
    assert re.fullmatch(
        rf"pedlog: error: {re.escape(str(cut))}: damaged at byte {offset}: the file ends inside a chunk of \d+ bytes "
        r"\(the recording was cut off\); \d+ complete messages recovered before it, the rest is lost; this pedlog "
        r"output is damaged before its own channels, nothing to export: run pedlog again\n",
        err,
    ), err
    assert not out.exists() and no_temp_left(out)


def test_export_of_a_corrupt_pedlog_chunk_writes_the_empty_table_and_warns_twice(
    pedlog_output: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    offset, length = pedlog_chunk(pedlog_output)
    raw = bytearray(pedlog_output.read_bytes())
    raw[offset + length - 100] ^= 0xFF  # inside the lz4 data: the index (and pedlog's channels) stay readable
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(raw))
    out = tmp_path / "tracks.csv"
    rc, _, err = pedlog(["export", str(bad), "--format", "csv", "-o", str(out)], capsys)
    assert rc == 3
    damage, empty = err.splitlines()
    # Whether the flipped byte breaks the lz4 stream or only its CRC depends on the bytes pedlog wrote there: either.
    head = f"pedlog: warning: {bad}: damaged chunk at byte {offset} ("
    assert damage.startswith((f"{head}a lz4 chunk does not decompress", f"{head}a chunk fails its CRC check"))
    assert damage.endswith("; exported what was readable before it")
    assert empty == f"pedlog: warning: wrote 0 rows to {out}: no processed frame was read (no pedlog.PedestrianArray message)"
    assert out.read_text().splitlines() == [",".join(TABLE_COLUMNS)]


def test_a_cut_multi_chunk_output_exports_the_frames_before_the_cut(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    log = annotated_log(tmp_path / "a.mcap", {"/cam/image": [dets([1, 2], [True, True]) for _ in range(40)]}, chunk_size=2000)
    log.write_bytes(log.read_bytes()[: log.stat().st_size // 2])
    out = tmp_path / "tracks.csv"
    rc, _, err = pedlog(["export", str(log), "--format", "csv", "-o", str(out)], capsys)
    assert rc == 3
    warning, rows_line = err.splitlines()
    kept = len(csv_rows(out))
    assert 0 < kept < 80 and kept % 2 == 0  # whole frames of two detections, some lost
    assert rows_line == f"wrote {kept} rows to {out}"
    assert warning.startswith(f"pedlog: warning: {log}: damaged at byte ")
    assert "the rest is lost; exported what was readable before it" in warning


def test_the_library_export_refuses_a_damaged_log_and_export_log_reports_it(tmp_path: Path) -> None:
    log = annotated_log(tmp_path / "a.mcap", {"/cam/image": [dets([1], [True]) for _ in range(40)]}, chunk_size=2000)
    log.write_bytes(log.read_bytes()[: log.stat().st_size // 2])
    out = tmp_path / "t.csv"
    with pytest.raises(InputError, match=re.escape("the rest is lost; the annotated MCAP is damaged: run pedlog again")):
        export(log, "csv", out)
    assert not out.exists() and no_temp_left(out)
    result = export_log(log, "csv", out)
    assert result.damage is not None and result.damage.startswith(f"{log}: damaged at byte ")
    assert 0 < result.rows == result.frames == len(csv_rows(out)) < 40 and result.note is None


# -- export: zero rows -----------------------------------------------------------------------------------------------


def test_an_export_without_rows_is_written_and_warned_about(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = annotated_log(tmp_path / "quiet.mcap", {"/cam/image": [Detections.empty() for _ in range(3)]})
    out = tmp_path / "t.csv"
    rc, _, err = pedlog(["export", str(log), "--format", "csv", "-o", str(out)], capsys)
    assert rc == 0 and err == f"pedlog: warning: wrote 0 rows to {out}: none of the 3 processed frames has a detection\n"
    assert out.exists() and csv_rows(out) == []


def test_a_mot_export_without_confirmed_tracks_says_why_it_is_empty(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    log = annotated_log(tmp_path / "new.mcap", {"/cam/image": [dets([1, -1], [False, False]), dets([1], [False])]})
    out = tmp_path / "t.txt"
    rc, _, err = pedlog(["export", str(log), "--format", "mot", "-o", str(out)], capsys)
    assert rc == 0
    assert err == (
        f"pedlog: warning: wrote 0 rows to {out}: none of the 3 detections in 2 processed frames is on a confirmed track; "
        "left out 2 detections on tentative tracks (--all-tracks keeps them) and 1 on no track\n"
    )
    assert out.read_text() == ""


# -- export: the output file's rules ---------------------------------------------------------------------------------


def test_export_never_writes_over_its_input(pedlog_output: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "a.mcap"
    log.write_bytes(pedlog_output.read_bytes())
    digest = sha(log)
    for target in (log, tmp_path / "link.mcap"):
        if target != log:
            target.hardlink_to(log)
        rc, _, err = pedlog(["export", str(log), "--format", "csv", "-o", str(target), "--force"], capsys)
        assert rc == 1
        assert err == (
            f"pedlog: error: {target}: is the input log itself; give a different path for the export "
            "(pedlog never modifies its input)\n"
        )
    assert sha(log) == digest and no_temp_left(log)


def test_export_never_removes_an_input_named_like_its_temporary_file(
    pedlog_output: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "t.csv"
    # A name like one of its temporary files (a stale one is removed) or its lock file (removed after the run).
    for log in (new_temp_path(out), lock_path_for(out)):
        log.write_bytes(pedlog_output.read_bytes())
        digest = sha(log)
        rc, _, err = pedlog(["export", str(log), "--format", "csv", "-o", str(out)], capsys)
        assert rc == 1
        assert err == f"pedlog: error: {log}: is a temporary or lock file name of the export t.csv; give another output path\n"
        assert sha(log) == digest and not out.exists()


def test_an_existing_export_needs_force(pedlog_output: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "t.csv"
    out.write_text("keep me\n")
    rc, _, err = pedlog(["export", str(pedlog_output), "--format", "csv", "-o", str(out)], capsys)
    assert rc == 1 and err == f"pedlog: error: {out} exists; remove it or pass force (--force) to overwrite\n"
    assert out.read_text() == "keep me\n"
    new_temp_path(out).write_text("left by a killed export")
    rc, _, err = pedlog(["export", str(pedlog_output), "--format", "csv", "-o", str(out), "--force"], capsys)
    assert rc == 0 and err.startswith("wrote ") and len(csv_rows(out)) == len(tracks_table(pedlog_output))
    assert no_temp_left(out)
    folder = tmp_path / "folder.csv"
    folder.mkdir()
    rc, _, err = pedlog(["export", str(pedlog_output), "--format", "csv", "-o", str(folder), "--force"], capsys)
    assert rc == 1 and err == f"pedlog: error: {folder}: is a directory; give a file name for the export\n"


@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize("failure", [OSError(28, "No space left on device"), KeyboardInterrupt()])
def test_a_failed_export_leaves_the_old_file_and_no_partial_one(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch, fmt: str, failure: BaseException
) -> None:
    log = annotated_log(tmp_path / "a.mcap", {"/cam/image": [dets([1, 2], [True, True]) for _ in range(5)]})
    out = tmp_path / f"t.{fmt}"
    out.write_text("the previous export\n")

    def failing_fsync(fd: int) -> None:  # the data is written, not yet on disk nor renamed: where a full disk fails
        raise failure

    with monkeypatch.context() as m:  # os.fsync is global: failing only while the export runs
        m.setattr(os, "fsync", failing_fsync)
        rc, _, err = pedlog(["export", str(log), "--format", fmt, "-o", str(out), "--force"], capsys)
    if isinstance(failure, OSError):
        assert rc == 1 and err == f"pedlog: error: {out}: cannot write (No space left on device)\n"
    else:
        assert rc == 130 and err == "pedlog: interrupted; no output written\n"
    assert out.read_text() == "the previous export\n" and no_temp_left(out)


# -- escaping: export's messages and info's table --------------------------------------------------------------------


def test_export_messages_escape_the_logs_topics(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = annotated_log(tmp_path / "two.mcap", {EVIL_TOPIC: [dets([1], [True])], "/cam/\u202eraer": [dets([1], [True])]})
    out = tmp_path / "t.txt"
    with pytest.raises(UsageError, match=re.escape(f"several cameras (/cam/\\u202eraer, {EVIL_TOPIC_SHOWN}); choose one")):
        export(log, "mot", out)
    rc, _, err = pedlog(["export", str(log), "--format", "mot", "-o", str(out)], capsys)
    assert rc == 2 and len(err.splitlines()) == 1 and not any(c in err for c in RAW_HOSTILE)
    with pytest.raises(InputError, match=re.escape(f"(it has: /cam/\\u202eraer, {EVIL_TOPIC_SHOWN})")):
        export(log, "kitti", out, topic="/cam/side")
    rc, _, err = pedlog(["export", str(log), "--format", "kitti", "-o", str(out), "--topic", "/cam/\u202eraer"], capsys)
    assert rc == 0 and err == f"wrote 1 row to {out}\n"
    # The CSV itself keeps the exact strings (quoted by the csv module), as --json does.
    assert export(log, "csv", tmp_path / "t.csv") == 2
    assert {r["image_topic"] for r in csv_rows(tmp_path / "t.csv")} == {EVIL_TOPIC, "/cam/\u202eraer"}


def test_export_escapes_the_output_path_it_names(pedlog_output: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "t\x1b[2J\n.csv"
    rc, _, err = pedlog(["export", str(pedlog_output), "--format", "csv", "-o", str(out)], capsys)
    assert rc == 0 and out.exists()
    assert err == f"wrote {len(tracks_table(pedlog_output))} rows to {tmp_path}/t\\x1b[2J\\n.csv\n"


@pytest.fixture
def evil_log(tmp_path: Path) -> Path:
    """A ROS 2 log (logwriters) whose image and calibration topics and frame_id hold terminal controls."""
    return raw_log(tmp_path / "evil.mcap", topic=EVIL_TOPIC, camera_info_topic=EVIL_INFO_TOPIC, frame_id=EVIL_FRAME_ID)


def test_info_table_shows_the_logs_strings_escaped(evil_log: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, _ = pedlog(["info", str(evil_log)], capsys)
    assert rc == 0
    assert not any(c in out for c in RAW_HOSTILE)
    lines = out.splitlines()
    # Two channels, one camera: the newline in the topic forges no row.
    assert len([ln for ln in lines if ln.startswith("/evil")]) == 3
    channel_rows = [ln for ln in lines if ln.startswith(EVIL_TOPIC_SHOWN)]
    assert len(channel_rows) == 2 and channel_rows[0].split()[-5:] == ["sensor_msgs/msg/Image", "cdr", "3", "10.00", "image"]
    assert channel_rows[1][len(EVIL_TOPIC_SHOWN) :].split()[:4] == ["image", "rgb8", "64x48", EVIL_FRAME_ID_SHOWN]
    assert channel_rows[1].endswith(f"  {printable(EVIL_INFO_TOPIC)}")
    assert "\\x1b]0;pwned\\x07" in out and "\\u200b\\ufeff" in out
    # Columns still line up: the header's "schema" sits over the schema of the forged-looking row.
    header = next(ln for ln in lines if ln.startswith("topic") and "messages" in ln)
    assert channel_rows[0].index("sensor_msgs/msg/Image") == header.index("schema")


def test_info_json_keeps_the_exact_strings_in_ascii(evil_log: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, _ = pedlog(["info", str(evil_log), "--json"], capsys)
    assert rc == 0 and out.isascii() and not any(c in out for c in RAW_HOSTILE)
    summary = json.loads(out)
    assert [c["topic"] for c in summary["channels"]] == [EVIL_TOPIC, EVIL_INFO_TOPIC]
    (cam,) = summary["cameras"]
    assert cam["frame_id"] == EVIL_FRAME_ID and cam["calibration_topic"] == EVIL_INFO_TOPIC


def test_info_escapes_the_damage_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = raw_log(tmp_path / "cut\u202e.mcap", n=6, topic=EVIL_TOPIC, camera_info_topic=EVIL_INFO_TOPIC, compression="none")
    log.write_bytes(log.read_bytes()[: log.stat().st_size - 2000])
    rc, out, _ = pedlog(["info", str(log)], capsys)
    assert rc == 3 and not any(c in out for c in RAW_HOSTILE)
    damaged = next(ln for ln in out.splitlines() if ln.startswith("DAMAGED: "))
    assert damaged.startswith(f"DAMAGED: {tmp_path}/cut\\u202e.mcap: ")


@pytest.mark.parametrize(
    ("text", "shown"),
    [
        ("plain /cam/image_raw", "plain /cam/image_raw"),
        ("a\nb\rc\td", "a\\nb\\rc\\td"),
        ("\x00\x1b[31m\x7f", "\\x00\\x1b[31m\\x7f"),
        ("\x85\x9b", "\\x85\\x9b"),  # C1: NEL and CSI
        ("\u202a\u202b\u202c\u202d\u202e", "\\u202a\\u202b\\u202c\\u202d\\u202e"),
        ("\u2066\u2067\u2068\u2069", "\\u2066\\u2067\\u2068\\u2069"),
        ("\u200b\u200e\u200f\ufeff\u061c", "\\u200b\\u200e\\u200f\\ufeff\\u061c"),
        ("\u2028\u2029", "\\u2028\\u2029"),
        ("tag\U000e0041", "tag\\U000e0041"),
        ("lone \udc80", "lone \\udc80"),
        ("café ☃ 日本 Ω", "café ☃ 日本 Ω"),  # printable non-ASCII stays
    ],
)
def test_printable_escapes_what_the_terminal_would_act_on(text: str, shown: str) -> None:
    assert printable(text) == shown
    assert printable(shown) == shown  # idempotent: a message escaped where built can be escaped again where printed


def test_run_reports_the_logs_strings_escaped(evil_log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """`pedlog run`'s summary lines (skipped frames name the topic) reach the terminal escaped, one line each."""
    out = tmp_path / "out.mcap"
    # Two frames 1e-12 s apart share one header stamp: the second is skipped, and its line names the hostile topic.
    write_ros2(evil_log, [pattern(0), pattern(1)], CAM, topic=EVIL_TOPIC, camera_info_topic=EVIL_INFO_TOPIC,
               frame_id=EVIL_FRAME_ID, fps=1e12)
    rc, _, err = pedlog(["run", str(evil_log), "-o", str(out), "--camera-height", "1.5", "--time-source", "header"], capsys)
    assert rc == 0, err
    assert not any(c in err for c in RAW_HOSTILE), err
    skipped = [ln for ln in err.splitlines() if ln.startswith("  skipped ")]
    assert skipped == [f"  skipped 1 frame(s) of {EVIL_TOPIC_SHOWN}: {printable(EVIL_TOPIC)}: header time did not "
                       "advance (went backwards or repeated)"], err


def test_errors_quoting_a_logs_topic_are_escaped(evil_log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """An error naming a hostile topic (no mounting found for it) is still one escaped line."""
    rc, _, err = pedlog(["run", str(evil_log), "-o", str(tmp_path / "out.mcap")], capsys)
    assert rc == 1 and len(err.splitlines()) == 1 and err.startswith("pedlog: error: "), err
    assert not any(c in err for c in RAW_HOSTILE) and EVIL_TOPIC_SHOWN in err, err
