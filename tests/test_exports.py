"""exports and reader: an annotated MCAP written here with mcap's writer and annotate, exported to every format."""

from __future__ import annotations

import csv
import importlib.util
import json
import math
import os
import re
import sys
from pathlib import Path

import numpy as np
import pytest
from annotated import json_channels
from mcap.writer import Writer

from pedlog.errors import InputError, OutputError, UsageError
from pedlog.review import annotate
from pedlog.review.exports import FORMATS, export
from pedlog.review.reader import TABLE_COLUMNS, read_events, read_pedestrians, read_ranges, track_series, tracks_table
from pedlog.tracking.events import EventDetector
from pedlog.types import Detections, Frame

T0 = 1_700_000_000_000_000_000
FRONT, REAR = "/cam/front/image", "/cam/rear/image"
NOTEBOOK = Path(__file__).resolve().parent.parent / "notebooks" / "review.ipynb"


def frame(topic: str, index: int) -> Frame:
    t = T0 + index * 100_000_000
    return Frame(topic, np.zeros((4, 4, 3), np.uint8), t, t, None, frame_id="cam", index=index)


def dets(track_ids: list[int], rng: float, confirmed: list[bool] | None = None, shift: int = 0) -> Detections:
    """Return tracked detections side by side; `shift` moves and grows the boxes, so that each frame's differ."""
    n = len(track_ids)
    x0, y2 = 10.0 + 2 * shift, 80.0 + 5 * shift
    xyxy = np.array([[x0 + 40 * i, 20.0, x0 + 20 + 40 * i, y2] for i in range(n)]).reshape(n, 4)
    parts = np.array([[[x0 + 10 + 40 * i, 22.0], [x0 + 5 + 40 * i, y2 - 1], [x0 + 15 + 40 * i, y2 - 1]] for i in range(n)])
    return Detections(
        xyxy,
        np.full(n, 0.75),
        parts.reshape(n, 3, 2),
        track_id=np.array(track_ids, np.int64),
        confirmed=np.array(confirmed if confirmed is not None else [True] * n),
        range_m=np.full(n, rng + 0.3),
        range_sigma_m=np.full(n, 0.5),
        position_m=np.tile([0.5, rng], (n, 1)),
        track_range_m=np.full(n, rng),
        track_range_sigma_m=np.full(n, 0.3),
        range_rate_mps=np.full(n, -2.0),
        ttc_s=np.full(n, rng / 2.0),
    ).with_fields(ttc_s=np.where(np.array(track_ids) == 2, np.nan, rng / 2.0))


# Per processed frame of the front camera: track 1 (confirmed) and track 2 (unconfirmed, then confirmed), an empty
# frame, and an untracked detection (-1) that MOT and KITTI leave out.
FRONT_FRAMES = [
    dets([1, 2], 12.0, [True, False]),
    dets([1, 2], 11.0, shift=1),
    Detections.empty(),
    dets([1, -1], 9.0, [True, False], shift=3),
]
REAR_FRAMES = [dets([1], 20.0, shift=k) for k in range(2)]


def expected_boxes(frames: list[Detections], *, confirmed_only: bool = True) -> list[tuple]:
    """Return (frame index, track id, x1, y1, x2, y2, score) of the frames' tracked detections, by frame and id.

    Taken from the detections written, not from the reader, so that an export is checked against what went in.
    """
    out = [
        (k, int(d.track_id[i]), *(float(v) for v in d.xyxy[i]), float(d.score[i]))
        for k, d in enumerate(frames)
        for i in range(len(d))
        if d.track_id[i] >= 0 and (d.confirmed[i] or not confirmed_only)
    ]
    return sorted(out, key=lambda b: (b[0], b[1]))


def csv_cell(value: object) -> str:
    """Return how csv writes a table value: empty for None, str() otherwise (repr for floats: exact)."""
    return "" if value is None else str(value)


def write_annotated(path: Path, *, rear: bool = False) -> None:
    """Write an annotated MCAP the way pedlog's sink does: JSON channels with the JSON Schemas, one message per frame."""
    with path.open("wb") as f:
        writer = Writer(f)
        writer.start(profile="", library="pedlog-test")
        channel = json_channels(writer)
        events = EventDetector(range_threshold_m=10.0)
        frames = [(frame(FRONT, i), d) for i, d in enumerate(FRONT_FRAMES)]
        if rear:
            frames += [(frame(REAR, i), d) for i, d in enumerate(REAR_FRAMES)]
        for fr, d in sorted(frames, key=lambda x: x[0].log_time):
            t = fr.log_time
            msg = annotate.encode_json(annotate.pedestrian_array(fr, d, t))
            cid = channel(annotate.output_topic(fr.topic, "pedestrians"), annotate.PEDESTRIAN_ARRAY)
            writer.add_message(cid, log_time=t, data=msg, publish_time=fr.publish_time)
            cid = channel(annotate.output_topic(fr.topic, "ranges"), annotate.TRACK_RANGES)
            writer.add_message(cid, log_time=t, data=annotate.range_series(fr, d, t), publish_time=fr.publish_time)
            for event in events.update(fr, d, t):
                cid = channel(annotate.EVENTS_TOPIC, annotate.EVENT)
                writer.add_message(cid, log_time=t, data=annotate.encode_json(event), publish_time=t)
        writer.finish()


@pytest.fixture
def annotated(tmp_path: Path) -> Path:
    path = tmp_path / "annotated.mcap"
    write_annotated(path)
    return path


def test_reader_reads_every_frame_and_table(annotated: Path) -> None:
    msgs = list(read_pedestrians(annotated))
    assert [len(m["pedestrians"]) for _, _, m in msgs] == [2, 2, 0, 2]
    assert {topic for topic, _, _ in msgs} == {f"{FRONT}/pedlog/pedestrians"}
    rows = tracks_table(annotated)
    assert len(rows) == 6 and all(tuple(r) == TABLE_COLUMNS for r in rows)
    assert rows[0]["track_id"] == 1 and rows[0]["range_m"] == pytest.approx(12.3)
    assert rows[-1]["track_id"] is None and rows[-1]["frame_index"] == 3
    # Every row is one written detection: frame, time, track, box, parts and ranges as they went in.
    written = [(k, i, d) for k, d in enumerate(FRONT_FRAMES) for i in range(len(d))]
    assert len(written) == len(rows)
    for row, (k, i, d) in zip(rows, written, strict=True):
        tid = int(d.track_id[i])
        assert (row["image_topic"], row["frame_index"], row["log_time_ns"]) == (FRONT, k, T0 + k * 100_000_000)
        assert (row["track_id"], row["confirmed"]) == (tid if tid >= 0 else None, bool(d.confirmed[i]))
        assert [row[c] for c in ("x1", "y1", "x2", "y2")] == d.xyxy[i].tolist()
        parts = ("head_x", "head_y", "left_foot_x", "left_foot_y", "right_foot_x", "right_foot_y")
        assert [row[c] for c in parts] == d.parts[i].ravel().tolist()
        assert row["score"] == float(d.score[i]) and row["track_range_m"] == d.track_range_m[i]
        assert row["ttc_s"] == (None if tid == 2 else d.track_range_m[i] / 2.0)
    series = track_series(rows)
    assert sorted(series) == [(FRONT, 1), (FRONT, 2)]
    assert series[(FRONT, 1)]["track_range_m"].tolist() == [12.0, 11.0, 9.0]
    assert math.isnan(series[(FRONT, 2)]["ttc_s"][0])
    assert [len(m["tracks"]) for _, _, m in read_ranges(annotated)] == [2, 2, 0, 1]
    assert [(e["kind"], e["track_id"]) for e in read_events(annotated)] == [("range_below", 1)]


def test_csv_export(annotated: Path, tmp_path: Path) -> None:
    out = tmp_path / "tracks.csv"
    assert export(annotated, "csv", out) == 6
    with out.open(newline="") as f:
        reader = csv.DictReader(f)
        assert tuple(reader.fieldnames) == TABLE_COLUMNS
        rows = list(reader)
    # Each CSV row is the table's row, cell for cell (None an empty cell, floats exactly).
    table = tracks_table(annotated)
    assert rows == [{k: csv_cell(v) for k, v in r.items()} for r in table]
    assert rows[0]["image_topic"] == FRONT and float(rows[0]["track_range_m"]) == 12.0
    assert rows[-1]["track_id"] == "" and rows[1]["ttc_s"] == ""  # None -> empty cell


def test_parquet_export(annotated: Path, tmp_path: Path) -> None:
    import pyarrow.parquet as pq  # the test extra
    out = tmp_path / "tracks.parquet"
    assert export(annotated, "parquet", out) == 6
    table = pq.read_table(out)
    assert tuple(table.column_names) == TABLE_COLUMNS
    assert str(table.schema.field("track_id").type) == "int64"
    # Each Parquet row is the table's row, value for value and of the same type (nulls where None).
    assert table.to_pylist() == tracks_table(annotated)
    assert table.column("track_id").to_pylist() == [1, 2, 1, 2, 1, None]
    assert table.column("x1").to_pylist() == [10.0, 50.0, 12.0, 52.0, 16.0, 56.0]


def test_mot_export(annotated: Path, tmp_path: Path) -> None:
    out = tmp_path / "front.txt"
    assert export(annotated, "mot", out) == 4  # unconfirmed track 2 in frame 0 and the untracked one are left out
    lines = out.read_text().splitlines()
    fields = [line.split(",") for line in lines]
    assert all(len(f) == 10 for f in fields)
    assert [(int(f[0]), int(f[1])) for f in fields] == [(1, 1), (2, 1), (2, 2), (4, 1)]  # 1-based frames

    def mot(boxes: list[tuple]) -> list[list[float]]:  # frame, id, left, top, width, height, conf, x, y, z
        return [[k + 1, tid, x1, y1, x2 - x1, y2 - y1, score, -1, -1, -1] for k, tid, x1, y1, x2, y2, score in boxes]

    assert [[float(v) for v in f] for f in fields] == mot(expected_boxes(FRONT_FRAMES))
    assert [float(v) for v in fields[0]] == [1, 1, 10.0, 20.0, 20.0, 60.0, 0.75, -1, -1, -1]
    everything = tmp_path / "all.txt"
    assert export(annotated, "mot", everything, confirmed_only=False) == 5
    got = [[float(v) for v in line.split(",")] for line in everything.read_text().splitlines()]
    assert got == mot(expected_boxes(FRONT_FRAMES, confirmed_only=False))


def test_kitti_export(annotated: Path, tmp_path: Path) -> None:
    out = tmp_path / "0000.txt"
    assert export(annotated, "kitti", out) == 4
    cols = [line.split(" ") for line in out.read_text().splitlines()]
    assert all(len(c) == 18 for c in cols)
    first = cols[0]
    assert first[:3] == ["0", "1", "Pedestrian"]  # 0-based frames
    assert [float(v) for v in first[3:6]] == [-1, -1, -10]
    assert [float(v) for v in first[6:10]] == [10.0, 20.0, 30.0, 80.0]
    assert [float(v) for v in first[10:17]] == [-1, -1, -1, -1000, -1000, -1000, -10]
    assert float(first[17]) == 0.75
    assert [int(c[0]) for c in cols] == [0, 1, 1, 3]
    # Every line: frame, track id and box of a confirmed track as written, the 3D fields unknown, the score.
    unknown = [-1.0, -1.0, -10.0]
    unknown_3d = [-1.0, -1.0, -1.0, -1000.0, -1000.0, -1000.0, -10.0]
    assert all(c[2] == "Pedestrian" for c in cols)
    got = [[int(c[0]), int(c[1]), *(float(v) for v in c[3:])] for c in cols]
    assert got == [
        [k, tid, *unknown, x1, y1, x2, y2, *unknown_3d, score] for k, tid, x1, y1, x2, y2, score in expected_boxes(FRONT_FRAMES)
    ]


def test_every_format_reports_the_rows_it_wrote(annotated: Path, tmp_path: Path) -> None:
    import pyarrow.parquet as pq  # the test extra
    in_file = {
        "csv": lambda path: len(path.read_text().splitlines()) - 1,  # less the header
        "parquet": lambda path: pq.read_table(path).num_rows,
        "mot": lambda path: len(path.read_text().splitlines()),
        "kitti": lambda path: len(path.read_text().splitlines()),
    }
    assert set(in_file) == set(FORMATS)
    expected = {"csv": 6, "parquet": 6, "mot": 4, "kitti": 4}  # every detection; the confirmed tracks' only
    for fmt in FORMATS:
        out = tmp_path / f"out.{fmt}"
        assert export(annotated, fmt, out) == in_file[fmt](out) == expected[fmt], fmt


def test_several_cameras_need_a_topic(tmp_path: Path) -> None:
    path = tmp_path / "two.mcap"
    write_annotated(path, rear=True)
    with pytest.raises(UsageError, match=r"several cameras .*/cam/front/image, /cam/rear/image"):
        export(path, "mot", tmp_path / "x.txt")
    rear = tmp_path / "rear.txt"
    assert export(path, "mot", rear, topic=REAR) == 2
    got = [[float(v) for v in line.split(",")[:7]] for line in rear.read_text().splitlines()]
    assert got == [[k + 1, tid, x1, y1, x2 - x1, y2 - y1, score] for k, tid, x1, y1, x2, y2, score in expected_boxes(REAR_FRAMES)]
    assert export(path, "csv", tmp_path / "all.csv") == 8
    with (tmp_path / "all.csv").open(newline="") as f:
        assert list(csv.DictReader(f)) == [{k: csv_cell(v) for k, v in r.items()} for r in tracks_table(path)]
    with pytest.raises(InputError, match="no pedlog output for image topic '/cam/side'"):
        export(path, "kitti", tmp_path / "y.txt", topic="/cam/side")


def test_bad_inputs(annotated: Path, tmp_path: Path) -> None:
    with pytest.raises(UsageError, match="unknown export format 'xlsx'; choose one of csv, parquet, mot, kitti"):
        export(annotated, "xlsx", tmp_path / "t.xlsx")
    (tmp_path / "exists.csv").write_text("x")
    with pytest.raises(OutputError, match=re.escape("exists.csv exists; remove it or pass force")):
        export(annotated, "csv", tmp_path / "exists.csv")
    assert export(annotated, "csv", tmp_path / "exists.csv", force=True) == 6
    with pytest.raises(OutputError, match="does not exist; create it first"):
        export(annotated, "csv", tmp_path / "nowhere" / "t.csv")
    with pytest.raises(InputError, match=re.escape("missing.mcap: no such file")):
        export(tmp_path / "missing.mcap", "csv", tmp_path / "m.csv")
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"this is not an mcap file at all")
    with pytest.raises(InputError, match=re.escape("junk.mcap: not a readable MCAP file")):
        tracks_table(junk)


def test_newer_major_version_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "future.mcap"
    with path.open("wb") as f:
        writer = Writer(f)
        writer.start()
        sid = writer.register_schema(
            name=annotate.PEDESTRIAN_ARRAY, encoding="jsonschema", data=annotate.load_schema(annotate.PEDESTRIAN_ARRAY)
        )
        cid = writer.register_channel(topic="/x/pedlog/pedestrians", message_encoding="json", schema_id=sid)
        body = {"schema_version": "2.0", "image_topic": "/x", "frame_id": "", "timestamp": {"sec": 0, "nsec": 0}}
        writer.add_message(cid, log_time=1, data=json.dumps({**body, "pedestrians": []}).encode(), publish_time=1)
        writer.finish()
    with pytest.raises(InputError, match=re.escape("schema_version 2.0, this pedlog reads 1.x")):
        tracks_table(path)


def test_review_notebook_executes(annotated: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import nbformat  # nbformat, nbclient and ipykernel are in the test extra
    from nbclient import NotebookClient

    # The kernel is started by name, so a missing ipykernel would fail later as "no such kernel": say what it is.
    assert importlib.util.find_spec("ipykernel") is not None, "ipykernel (the test extra) is missing: pip install -e '.[test]'"

    monkeypatch.setenv("PEDLOG_REVIEW_MCAP", str(annotated))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    # The kernel must import this checkout's pedlog, installed or not.
    repo = str(NOTEBOOK.parent.parent)
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(p for p in (repo, os.environ.get("PYTHONPATH")) if p))
    # The venv's kernelspec runs plain `python`: make that this interpreter even when the venv is not activated.
    monkeypatch.setenv("PATH", os.pathsep.join((str(Path(sys.executable).parent), os.environ.get("PATH", ""))))
    nb = nbformat.read(NOTEBOOK, as_version=4)
    NotebookClient(
        nb, timeout=120, kernel_name="python3", resources={"metadata": {"path": str(annotated.parent)}}
    ).execute()
    outputs = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []))
    assert "2 tracks" in outputs
