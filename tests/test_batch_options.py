"""`pedlog batch`: mounting flags as a fallback, per-log sidecars (LOG.pedlog.json), resuming only with the same options."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from golden import sample_jpegs
from pedlog.cli import main
from pedlog.io.source import LogSource
from pedlog.sample import __file__ as sample_init
from pedlog.testing.logwriters import write_ros2
from pedlog.types import CameraModel

SAMPLE = Path(sample_init).with_name("vtest-ros2.mcap")  # its /tf_static puts the camera 6 m up, pitched 25 degrees
TOPIC = "/camera/image_raw/compressed"
FAST = ["--max-frames", "2", "--min-height", "120", "--jobs", "2"]


@pytest.fixture
def drives(tmp_path: Path) -> Path:
    """The sample (with /tf_static) and a log of the same frames without any mounting."""
    d = tmp_path / "drives"
    d.mkdir()
    shutil.copy(SAMPLE, d / "sample.mcap")
    camera = CameraModel(768, 576, 640.0, 640.0, 384.0, 288.0, "plumb_bob", (0.0,) * 5, "")
    write_ros2(d / "bare.mcap", sample_jpegs(SAMPLE, 2), camera, encoding="jpeg", frame_id="dashcam")
    return d


def _batch(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, dict[str, dict]]:
    """Run `pedlog batch`; return its exit status, stderr and its summary JSON by log name."""
    summary = Path(argv[argv.index("-o") + 1]).parent / "summary.json"
    rc = main(["batch", *argv, *FAST, "--summary-json", str(summary)])
    err = capsys.readouterr().err
    results = {Path(r["input"]).name: r for r in json.loads(summary.read_text())} if summary.exists() else {}
    return rc, err, results


def _used(output: Path) -> dict:
    """Return the camera parameters and options digest an output's pedlog metadata record says it was made with."""
    with LogSource(output) as src:
        meta = next(m.metadata for m in src.metadata() if m.name == "pedlog")
    return {**json.loads(meta["cameras"])[TOPIC], "options_sha256": meta["options_sha256"],
            "detector_threshold": meta["detector_threshold"]}


def test_mounting_flags_are_a_fallback_for_logs_without_one_unless_overridden(
    drives: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    rc, err, results = _batch([str(drives), "-o", str(out), "--camera-height", "1.5"], capsys)
    assert rc == 0, err
    assert {n: r["status"] for n, r in results.items()} == {"bare.mcap": "done", "sample.mcap": "done"}
    sample, bare = _used(out / "sample.annotated.mcap"), _used(out / "bare.annotated.mcap")
    assert sample["mounting"]["height_m"] == pytest.approx(6.0) and sample["mounting"]["source"].startswith("/tf_static")
    assert bare["mounting"]["height_m"] == 1.5 and bare["mounting"]["source"] == "flags"

    rc, err, _ = _batch([str(drives), "-o", str(out), "--camera-height", "1.5", "--override-mounting"], capsys)
    assert rc == 0, err
    sample = _used(out / "sample.annotated.mcap")
    assert sample["mounting"]["height_m"] == 1.5 and sample["mounting"]["source"].startswith("flags + /tf_static")


def test_a_sidecar_sets_a_logs_own_options(drives: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (drives / "bare.pedlog.json").write_text(json.dumps({
        "camera-pitch": 3.0,
        "detector_threshold": 0.9,
        "camera_file": {"cameras": {"frame_id:dashcam": {"height_m": 1.25, "fx": 600, "fy": 601, "cx": 384, "cy": 288,
                                                         "width": 768, "height": 576}}},
    }))
    (drives / "rig.json").write_text(json.dumps({"height_m": 5.0, "pitch_deg": 20.0}))
    (drives / "sample.pedlog.json").write_text(json.dumps({"camera_file": "rig.json", "_why": "re-measured mount"}))
    out = tmp_path / "out"
    rc, err, results = _batch([str(drives), "-o", str(out), "--camera-height", "1.5"], capsys)
    assert rc == 0, err
    bare, sample = _used(out / "bare.annotated.mcap"), _used(out / "sample.annotated.mcap")
    # The inline camera file's mounting wins over the batch's fallback height; the sidecar's pitch is a fallback too.
    assert bare["mounting"]["height_m"] == 1.25 and bare["camera"]["fy"] == 601.0
    assert bare["mounting"]["pitch_rad"] == 0.0 and bare["detector_threshold"] == "0.9"
    # A sidecar's path is relative to the sidecar; the camera file's mounting wins over /tf_static.
    assert sample["mounting"]["height_m"] == 5.0 and sample["mounting"]["source"] == str(drives / "rig.json")
    # With its own --override-mounting the sidecar's flags win.
    (drives / "bare.pedlog.json").write_text(json.dumps({"camera_height": 1.75, "override_mounting": True}))
    rc, err, results = _batch([str(drives), "-o", str(out)], capsys)
    assert rc == 0 and results["bare.mcap"]["status"] == "done", err
    assert _used(out / "bare.annotated.mcap")["mounting"]["height_m"] == 1.75


def test_resume_only_with_the_same_options(drives: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    argv = [str(drives), "-o", str(out), "--camera-height", "1.5"]
    assert _batch(argv, capsys)[0] == 0
    digest = _used(out / "bare.annotated.mcap")["options_sha256"]
    rc, err, results = _batch(argv, capsys)
    assert rc == 0 and {r["status"] for r in results.values()} == {"skipped"}, err
    assert results["bare.mcap"]["reason"].startswith("output exists, made with the same options: ")
    # A sidecar that changes one log's options redoes that log alone, and says why.
    (drives / "bare.pedlog.json").write_text(json.dumps({"range_event": 3.5}))
    rc, err, results = _batch(argv, capsys)
    assert rc == 0, err
    assert (results["bare.mcap"]["status"], results["sample.mcap"]["status"]) == ("done", "skipped")
    assert results["bare.mcap"]["reason"] == "redone: its output was made with other options"
    assert _used(out / "bare.annotated.mcap")["options_sha256"] != digest
    # Another option on the command line redoes both; the same command again skips both.
    argv2 = [*argv, "--ttc-event", "1.5"]
    assert {r["status"] for r in _batch(argv2, capsys)[2].values()} == {"done"}
    assert {r["status"] for r in _batch(argv2, capsys)[2].values()} == {"skipped"}
    # A camera file counts by its contents, not its name.
    rig = tmp_path / "rig.json"
    rig.write_text(json.dumps({"height_m": 1.6}))
    argv3 = [*argv2, "--camera-file", str(rig)]
    assert {r["status"] for r in _batch(argv3, capsys)[2].values()} == {"done"}
    assert {r["status"] for r in _batch(argv3, capsys)[2].values()} == {"skipped"}
    rig.write_text(json.dumps({"height_m": 1.7}))
    assert {r["status"] for r in _batch(argv3, capsys)[2].values()} == {"done"}


@pytest.mark.parametrize(
    ("sidecar", "match"),
    [
        ('{"camera_hieght": 1.5}', r"bare\.pedlog\.json: unknown option 'camera_hieght' in the log's sidecar; known: "),
        ('{"camera_height": -1}', r"bare\.pedlog\.json: camera_height \(as --camera-height\): expected a positive number"),
        ('{"camera_height": "high"}', r"camera_height \(as --camera-height\): expected a positive number, got 'high'"),
        ('{"compression": "gzip"}', r"compression \(as --compression\): expected one of auto, none, lz4, zstd"),
        ('{"override_mounting": "yes"}', r"override_mounting \(as --override-mounting\): expected true or false"),
        ('{"force": true}', r"unknown option 'force'"),
        ('{"camera_file": {"cameras": {"/x": {"height_m": 0}}}}', r"camera file .*bare\.pedlog\.json \[/x\]: height_m"),
        ("[1]", r"bare\.pedlog\.json: the log's sidecar must be a JSON object of run options"),
        ("{oops", r"bare\.pedlog\.json: the log's sidecar is not valid JSON \(line 1: "),
    ],
)
def test_a_bad_sidecar_stops_the_batch_before_any_log_runs(
    drives: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], sidecar: str, match: str
) -> None:
    import re

    (drives / "bare.pedlog.json").write_text(sidecar)
    out = tmp_path / "out"
    rc = main(["batch", str(drives), "-o", str(out), *FAST])
    err = capsys.readouterr().err
    assert rc == 1 and err.count("\n") == 1 and err.startswith("pedlog: error: "), err
    assert re.search(match, err), err
    assert not any(out.glob("*.mcap"))
