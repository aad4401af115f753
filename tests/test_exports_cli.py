"""`pedlog export` on the command line: --topic, --all-tracks, --force, the rows line and what was left out."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest
from annotated import tracked, write_output

from pedlog.cli import main
from pedlog.cli.export import FORMATS as CLI_FORMATS
from pedlog.review.exports import FORMATS
from pedlog.review.reader import tracks_table

FRONT, REAR = "/cam/front/image", "/cam/rear/image"
# The front camera: track 1 confirmed throughout; track 2 tentative in frame 0, then confirmed; an untracked detection
# in frame 2. The rear camera: track 7 tentative in both frames.
FRONT_FRAMES = [
    tracked([1, 2], [True, False], [12.0, 15.0]),
    tracked([1, 2], [True, True], [11.0, 14.0], shift=1),
    tracked([1, -1], [True, False], [9.0, None], shift=2),
]
REAR_FRAMES = [tracked([7], [False], [20.0], shift=k) for k in range(2)]


def pedlog(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    """Run the command line; return its exit status and stderr (stdout must stay empty: the export went to a file)."""
    rc = main(argv)
    out, err = capsys.readouterr()
    assert out == "" and "Traceback" not in err
    return rc, err


@pytest.fixture
def two_cameras(tmp_path: Path) -> Path:
    path = tmp_path / "two.annotated.mcap"
    write_output(path, {FRONT: FRONT_FRAMES, REAR: REAR_FRAMES})
    return path


def mot_ids(path: Path) -> list[tuple[int, int]]:
    """Return (frame, track id) of each MOT line."""
    return [(int(f[0]), int(f[1])) for f in (line.split(",") for line in path.read_text().splitlines())]


def test_the_cli_offers_every_export_format() -> None:
    assert CLI_FORMATS == FORMATS


@pytest.mark.parametrize("fmt", ["mot", "kitti"])
def test_several_cameras_need_topic_and_the_error_lists_them(
    two_cameras: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], fmt: str
) -> None:
    out = tmp_path / "t.txt"
    rc, err = pedlog(["export", str(two_cameras), "--format", fmt, "-o", str(out)], capsys)
    assert rc == 2
    assert err == (
        f"pedlog: error: {two_cameras} has pedlog output from several cameras ({FRONT}, {REAR}); choose one with "
        "--topic TOPIC\n"
    )
    assert not out.exists()
    rc, err = pedlog(["export", str(two_cameras), "--format", fmt, "-o", str(out), "--topic", FRONT], capsys)
    assert rc == 0
    # Confirmed front tracks only: 1 in frames 0-2, 2 in frame 1; the tentative 2 and the untracked one are counted.
    assert err == (
        f"wrote 4 rows to {out}; left out 1 detection on tentative tracks (--all-tracks keeps them) and 1 on no track\n"
    )
    if fmt == "mot":
        assert mot_ids(out) == [(1, 1), (2, 1), (2, 2), (3, 1)]
    else:
        assert [tuple(map(int, line.split()[:2])) for line in out.read_text().splitlines()] == [(0, 1), (1, 1), (1, 2), (2, 1)]


def test_all_tracks_keeps_the_tentative_ones(two_cameras: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "front.txt"
    rc, err = pedlog(["export", str(two_cameras), "--format", "mot", "-o", str(out), "--topic", FRONT, "--all-tracks"], capsys)
    assert rc == 0 and err == f"wrote 5 rows to {out}; left out 1 detection on no track\n"
    assert mot_ids(out) == [(1, 1), (1, 2), (2, 1), (2, 2), (3, 1)]


def test_a_camera_of_tentative_tracks_only_is_an_empty_export_with_a_warning(
    two_cameras: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "rear.txt"
    rc, err = pedlog(["export", str(two_cameras), "--format", "kitti", "-o", str(out), "--topic", REAR], capsys)
    assert rc == 0  # written (empty, as TrackEval expects for a sequence without tracks) and warned about
    assert err == (
        f"pedlog: warning: wrote 0 rows to {out}: none of the 2 detections in 2 processed frames is on a confirmed "
        "track; left out 2 detections on tentative tracks (--all-tracks keeps them)\n"
    )
    assert out.read_text() == ""
    rc, err = pedlog(["export", str(two_cameras), "--format", "kitti", "-o", str(out), "--topic", REAR, "--all-tracks",
                      "--force"], capsys)
    assert rc == 0 and err == f"wrote 2 rows to {out}\n"
    assert [line.split()[:3] for line in out.read_text().splitlines()] == [["0", "7", "Pedestrian"], ["1", "7", "Pedestrian"]]


def test_csv_holds_every_detection_and_topic_selects_a_camera(
    two_cameras: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    every, rear = tmp_path / "all.csv", tmp_path / "rear.csv"
    rc, err = pedlog(["export", str(two_cameras), "--format", "csv", "-o", str(every)], capsys)
    assert rc == 0 and err == f"wrote 8 rows to {every}\n"  # a table leaves nothing out: no "left out"
    rc, err = pedlog(["export", str(two_cameras), "--format", "csv", "-o", str(rear), "--topic", REAR], capsys)
    assert rc == 0 and err == f"wrote 2 rows to {rear}\n"
    with rear.open(newline="") as f:
        rows = list(csv.DictReader(f))
    assert [(r["image_topic"], r["track_id"], r["confirmed"]) for r in rows] == [(REAR, "7", "False")] * 2
    assert len(tracks_table(two_cameras)) == 8


def test_force_overwrites_and_without_it_the_file_is_kept(
    two_cameras: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "t.csv"
    out.write_text("keep me")
    argv = ["export", str(two_cameras), "--format", "csv", "-o", str(out)]
    rc, err = pedlog(argv, capsys)
    assert rc == 1 and "--force" in err and len(err.splitlines()) == 1
    assert out.read_text() == "keep me"
    rc, err = pedlog([*argv, "--force"], capsys)
    assert rc == 0 and err == f"wrote 8 rows to {out}\n" and out.read_text().startswith("image_topic,")


def test_an_unknown_topic_lists_the_cameras(two_cameras: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, err = pedlog(["export", str(two_cameras), "--format", "mot", "-o", str(tmp_path / "t"), "--topic", "/cam/side"], capsys)
    assert rc == 1
    assert err == f"pedlog: error: {two_cameras} has no pedlog output for image topic '/cam/side' (it has: {FRONT}, {REAR})\n"
