"""End to end through the command line: every input flavour in, an annotated copy out, checked with mcap's own decoders."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory

from pedlog.cli import main
from pedlog.io.source import LogSource
from pedlog.review import annotate
from pedlog.sample import SAMPLE_LOG
from pedlog.testing.logwriters import (
    LOG_DELAY_NS,
    PUBLISH_DELAY_NS,
    write_foxglove_json,
    write_foxglove_protobuf,
    write_ros1,
    write_ros2,
)
from pedlog.types import CameraModel, Transform

H, W = 120, 160
CAMERA = CameraModel(W, H, 150.0, 150.0, 79.5, 59.5, "plumb_bob", (0.0, 0.0, 0.0, 0.0, 0.0), "cam_optical")
# base_footprint -> optical frame of a level camera 1.5 m up (z forward, x right, y down).
MOUNT = Transform("base_footprint", "cam_optical", (0.0, 0.0, 1.5), (-0.5, 0.5, -0.5, 0.5), static=True)


def _frames(n: int = 4) -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    base = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
    return [np.roll(base, 3 * i, axis=1) for i in range(n)]


def _write(flavour: str, path: Path) -> Path:
    frames = _frames()
    if flavour == "ros2_rgb8":
        write_ros2(path, frames, CAMERA, encoding="rgb8", tf_static=MOUNT, extra_channels=True,
                   attachments=[("calib.txt", "text/plain", b"factory calibration")], metadata={"drive": {"car": "7"}})
    elif flavour == "ros2_jpeg":
        write_ros2(path, frames, CAMERA, encoding="jpeg", tf_static=MOUNT)
    elif flavour == "ros1_bgr8":
        write_ros1(path, frames, CAMERA, encoding="bgr8", tf_static=MOUNT, extra_channels=True)
    elif flavour == "ros1_bayer":
        write_ros1(path, frames, CAMERA, encoding="bayer_rggb8", tf_static=MOUNT)
    elif flavour == "foxglove_protobuf_jpeg":
        write_foxglove_protobuf(path, frames, CAMERA, encoding="jpeg", tf_static=MOUNT, extra_channels=True)
    elif flavour == "foxglove_json_png":
        write_foxglove_json(path, frames, CAMERA, encoding="png", tf_static=MOUNT)
    elif flavour == "foxglove_json_mono8":
        write_foxglove_json(path, frames, CAMERA, encoding="mono8", tf_static=MOUNT)
    elif flavour == "rosbag2":
        from logmakers import write_rosbag2_mcap

        return write_rosbag2_mcap(path.with_suffix(""), frames, CAMERA, encoding="rgb8", frame_id="cam_optical", tf_static=MOUNT)
    elif flavour == "foxglove_sdk":
        from logmakers import write_foxglove_sdk

        return write_foxglove_sdk(path, frames, CAMERA, encoding="jpeg", frame_id="cam_optical", tf_static=MOUNT)
    else:
        raise AssertionError(flavour)
    return path


FLAVOURS = [
    "ros2_rgb8", "ros2_jpeg", "ros1_bgr8", "ros1_bayer", "foxglove_protobuf_jpeg", "foxglove_json_png",
    "foxglove_json_mono8", "rosbag2", "foxglove_sdk",
]


def _records(path: Path) -> dict:
    with path.open("rb") as f:
        r = make_reader(f)
        msgs = [
            (c.topic, s.name if s else "", m.log_time, m.publish_time, bytes(m.data))
            for s, c, m in r.iter_messages(log_time_order=True)
        ]
        atts = [(a.name, a.media_type, bytes(a.data)) for a in r.iter_attachments()]
        meta = {m.name: dict(m.metadata) for m in r.iter_metadata()}
    return {"messages": msgs, "attachments": atts, "metadata": meta}


def _profile(path: Path) -> str:
    with path.open("rb") as f:
        return make_reader(f).get_header().profile


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_run_copies_every_record_and_adds_pedlog_channels(tmp_path: Path, flavour: str, capsys: pytest.CaptureFixture) -> None:
    src = _write(flavour, tmp_path / f"{flavour}.mcap")
    before = _sha(src)
    out = tmp_path / "out.mcap"
    assert main(["run", str(src), "-o", str(out), "--quiet"]) == 0, capsys.readouterr().err
    assert _sha(src) == before  # input untouched
    a, b = _records(src), _records(out)
    # Every input message is in the output with identical bytes, channel and times, in the same order.
    pedlog_topics = {t for t, *_ in b["messages"]} - {t for t, *_ in a["messages"]}
    copied = [m for m in b["messages"] if m[0] not in pedlog_topics]
    assert copied == a["messages"]
    for att in a["attachments"]:
        assert att in b["attachments"]
    for name, meta in a["metadata"].items():
        assert b["metadata"][name] == meta
    assert "pedlog" in b["metadata"] and b["metadata"]["pedlog"]["model_sha256"]
    assert _profile(out) == _profile(src)  # the Header record's profile is copied too
    # One pedestrian message per frame at the image's log and publish times, valid against its JSON Schema.
    image_topic = next(t for t, s, *_ in a["messages"] if s.endswith(("Image", "RawImage")))
    image_times = [(lt, pt) for t, _s, lt, pt, _d in a["messages"] if t == image_topic]
    ped = [m for m in b["messages"] if m[0] == annotate.output_topic(image_topic, "pedestrians")]
    assert [(m[2], m[3]) for m in ped] == image_times
    schema = json.loads(annotate.load_schema(annotate.PEDESTRIAN_ARRAY))
    for m in ped:
        msg = json.loads(m[4])
        jsonschema.validate(msg, schema)
        assert msg["image_topic"] == image_topic
    ann = [m for m in b["messages"] if m[0] == annotate.output_topic(image_topic, "annotations")]
    assert len(ann) == len(image_times)
    _validate_json_channels(b["messages"])
    # An indexed input's chunks are copied byte for byte (compression "auto").
    with LogSource(src) as s:
        assert s.indexed
    assert set(_chunk_bytes(src)) < set(_chunk_bytes(out))


def _chunk_bytes(path: Path) -> list[bytes]:
    data = path.read_bytes()
    with path.open("rb") as f:
        cis = make_reader(f).get_summary().chunk_indexes
    return [data[c.chunk_start_offset : c.chunk_start_offset + c.chunk_length] for c in cis]


def test_an_explicit_compression_rewrites_the_copied_chunks(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    src = _write("ros2_jpeg", tmp_path / "in.mcap")
    out = tmp_path / "out.mcap"
    assert main(["run", str(src), "-o", str(out), "--quiet", "--compression", "zstd"]) == 0, capsys.readouterr().err
    with out.open("rb") as f:
        assert {ci.compression for ci in make_reader(f).get_summary().chunk_indexes} == {"zstd"}
    assert not set(_chunk_bytes(src)) & set(_chunk_bytes(out))
    a, b = _records(src), _records(out)
    assert [m for m in b["messages"] if m[0] in {t for t, *_ in a["messages"]}] == a["messages"]


def _validate_json_channels(messages: list) -> None:
    """Every message on pedlog's JSON channels validates against its schema from schemas/."""
    names = (annotate.PEDESTRIAN_ARRAY, annotate.TRACK_RANGES, annotate.EVENT)
    schemas = {name: json.loads(annotate.load_schema(name)) for name in names}
    seen = 0
    for _topic, schema_name, _lt, _pt, data in messages:
        if schema_name in schemas:
            jsonschema.validate(json.loads(data), schemas[schema_name])
            seen += 1
    assert seen > 0


def test_annotations_decode_with_mcap_protobuf(tmp_path: Path) -> None:
    src = _write("ros2_jpeg", tmp_path / "in.mcap")
    out = tmp_path / "out.mcap"
    assert main(["run", str(src), "-o", str(out), "--quiet", "--detector-threshold", "0.01"]) == 0
    with out.open("rb") as f:
        r = make_reader(f, decoder_factories=[ProtobufDecoderFactory()])
        topic = annotate.output_topic("/camera/image_raw/compressed", "annotations")
        decoded = [m for _s, _c, _m, m in r.iter_decoded_messages(topics=[topic])]
    assert len(decoded) == 4
    assert all(type(d).__name__ == "ImageAnnotations" for d in decoded)


@pytest.mark.parametrize("flavour", ["ros2_jpeg", "ros1_bgr8", "foxglove_json_png", "rosbag2", "foxglove_sdk"])
def test_info_reads_every_flavour(tmp_path: Path, flavour: str, capsys: pytest.CaptureFixture) -> None:
    src = _write(flavour, tmp_path / f"{flavour}.mcap")
    assert main(["info", str(src), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    (cam,) = info["cameras"]
    assert cam["width"] == W and cam["height"] == H and cam["calibration_topic"]
    assert main(["info", str(src)]) == 0
    table = capsys.readouterr().out
    assert cam["topic"] in table


def test_time_source_header_labels_output(tmp_path: Path) -> None:
    src = _write("ros2_jpeg", tmp_path / "in.mcap")
    out = tmp_path / "out.mcap"
    assert main(["run", str(src), "-o", str(out), "--quiet", "--time-source", "header"]) == 0
    recs = _records(out)["messages"]
    ped = [json.loads(m[4]) for m in recs if m[0].endswith("/pedlog/pedestrians")]
    img = [m for m in recs if m[0] == "/camera/image_raw/compressed"]
    assert len(img) == len(_frames()) and len(ped) == len(img)
    # The test writer stamps each header LOG_DELAY_NS before the log time and publishes PUBLISH_DELAY_NS after the
    # stamp, so the label tells the three apart: with --time-source header it is exactly the header stamp.
    assert PUBLISH_DELAY_NS != LOG_DELAY_NS
    for p, (_topic, _schema, log_time, publish_time, _data) in zip(ped, img, strict=True):
        stamp = p["timestamp"]["sec"] * 1_000_000_000 + p["timestamp"]["nsec"]
        assert stamp == log_time - LOG_DELAY_NS == publish_time - PUBLISH_DELAY_NS


@pytest.mark.parametrize("compression", ["auto", "zstd"])  # chunks copied verbatim / messages copied one by one
def test_max_frames_still_copies_everything(tmp_path: Path, compression: str) -> None:
    src = _write("ros2_rgb8", tmp_path / "in.mcap")
    out = tmp_path / "out.mcap"
    summary = tmp_path / "summary.json"
    argv = ["run", str(src), "-o", str(out), "--quiet", "--max-frames", "2", "--summary-json", str(summary)]
    assert main([*argv, "--compression", compression]) == 0
    s = json.loads(summary.read_text())
    assert s["frames"] == {"/camera/image_raw": 2}
    # Read back with mcap's own reader: every input message (topic, schema, log and publish time, bytes) is in the
    # output, in order, also those after the last processed frame; pedlog's channels hold one message per frame.
    a, b = _records(src), _records(out)
    in_topics = {t for t, *_ in a["messages"]}
    assert len(a["messages"]) > 2 * len(_frames())  # images, calibration, tf_static and the log channel
    assert [m for m in b["messages"] if m[0] in in_topics] == a["messages"]
    ped = [m for m in b["messages"] if m[0] == annotate.output_topic("/camera/image_raw", "pedestrians")]
    assert len(ped) == 2
    assert s["messages_copied"] == len(a["messages"])


def _err(capsys: pytest.CaptureFixture) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return err


def test_existing_output_refused_without_force(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    src = _write("ros2_jpeg", tmp_path / "in.mcap")
    out = tmp_path / "out.mcap"
    out.write_bytes(b"keep me")
    assert main(["run", str(src), "-o", str(out), "--quiet"]) == 1
    assert "--force" in _err(capsys)
    assert out.read_bytes() == b"keep me"
    assert main(["run", str(src), "-o", str(out), "--quiet", "--force"]) == 0


def test_rerun_recording_path_is_checked_like_the_output(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    src = _write("ros2_jpeg", tmp_path / "in.mcap")
    out, rrd = tmp_path / "out.mcap", tmp_path / "out.rrd"
    rrd.write_bytes(b"keep me")
    base = ["run", str(src), "-o", str(out), "--quiet", "--max-frames", "3"]
    assert main([*base, "--rerun-save", str(rrd)]) == 1
    assert "rerun recording exists; pass --force" in _err(capsys)
    assert rrd.read_bytes() == b"keep me" and not out.exists()
    digest = src.read_bytes()
    assert main([*base, "--force", "--rerun-save", str(src)]) == 1
    assert "is the input log itself" in _err(capsys) and src.read_bytes() == digest
    assert main([*base, "--force", "--rerun-save", str(out)]) == 1
    assert "is also the output log" in _err(capsys)
    # Forced, both are written; in the pipeline's own process as well as in the default child process.
    assert main([*base, "--force", "--rerun-save", str(rrd), "--rerun-in-process"]) == 0
    assert rrd.read_bytes()[:4] != b"keep" and out.exists()
    assert sorted(x.name for x in tmp_path.iterdir()) == ["in.mcap", "out.mcap", "out.rrd"]


def test_missing_calibration_names_the_flags(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    src = tmp_path / "nocal.mcap"
    write_ros2(src, _frames(), CAMERA, encoding="jpeg", camera_info_topic=None, tf_static=MOUNT)
    out = tmp_path / "out.mcap"
    assert main(["run", str(src), "-o", str(out)]) == 1
    err = _err(capsys)
    assert err.count("\n") == 1 and "no calibration" in err and "--fx" in err
    assert not out.exists()
    # Supplying the intrinsics on the command line makes it work.
    assert main(["run", str(src), "-o", str(out), "--quiet", "--fx", "150", "--fy", "150", "--cx", "80", "--cy", "60"]) == 0


def test_missing_mounting_names_the_flags(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    src = tmp_path / "nomount.mcap"
    write_ros2(src, _frames(), CAMERA, encoding="jpeg")
    out = tmp_path / "out.mcap"
    assert main(["run", str(src), "-o", str(out)]) == 1
    assert "--camera-height" in _err(capsys)
    assert main(["run", str(src), "-o", str(out), "--quiet", "--camera-height", "1.5", "--camera-pitch", "2"]) == 0


def test_unknown_topic_lists_the_cameras(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    src = _write("ros2_jpeg", tmp_path / "in.mcap")
    assert main(["run", str(src), "-o", str(tmp_path / "o.mcap"), "--topics", "/nope"]) == 1
    err = _err(capsys)
    assert "/nope" in err and "/camera/image_raw/compressed" in err


def test_not_an_mcap(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    bad = tmp_path / "notes.mcap"
    bad.write_text("hello")
    assert main(["info", str(bad)]) == 1
    assert str(bad) in _err(capsys)


def test_usage_errors_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert main(["run", "x.mcap"]) == 2  # no -o
    assert "-o" in _err(capsys)
    assert main(["run", "x.mcap", "-o", "y.mcap", "--detector-threshold", "2"]) == 2
    assert "probability" in _err(capsys)
    assert main(["frobnicate"]) == 2


HEAVY = ("cv2", "numpy", "onnxruntime", "mcap", "rerun")


@pytest.mark.parametrize(
    "argv", [["--version"], ["--help"], *([c, "--help"] for c in ("info", "run", "events", "export", "batch", "bench"))]
)
def test_version_and_help_import_no_heavy_module(argv: list[str]) -> None:
    """The subcommands import their machinery when they run, so the parser alone loads none of it."""
    code = (
        "import json, sys\n"
        "from pedlog.cli import main\n"
        "try:\n"
        "    main(json.loads(sys.argv[1]))\n"
        "except SystemExit:\n"
        "    pass\n"
        f"print(json.dumps(sorted(m for m in sys.modules if m.split('.')[0] in {HEAVY!r})), file=sys.stderr)\n"
    )
    r = subprocess.run([sys.executable, "-c", code, json.dumps(argv)], capture_output=True, text=True, timeout=120, check=True)
    assert "usage: pedlog" in r.stdout or r.stdout.startswith("pedlog ")
    assert json.loads(r.stderr.splitlines()[-1]) == []


def test_python_m_pedlog_is_the_command() -> None:
    r = subprocess.run([sys.executable, "-m", "pedlog", "--version"], capture_output=True, text=True, timeout=120, check=False)
    assert r.returncode == 0 and r.stdout.startswith("pedlog "), r.stderr
    r = subprocess.run([sys.executable, "-m", "pedlog"], capture_output=True, text=True, timeout=120, check=False)
    assert r.returncode == 2 and r.stderr.startswith("usage: pedlog")


def test_the_bench_parser_offers_the_benchmarks_sizes() -> None:
    from pedlog.cli import bench
    from pedlog.tools.bench import SIZES

    assert tuple(sorted(SIZES)) == bench.SIZES


@pytest.fixture(scope="module")
def sample_run(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """Run the README's main job on the bundled sample (first 20 frames) once for the tests below."""
    tmp = tmp_path_factory.mktemp("sample")
    out, rrd, summary = tmp / "sample.mcap", tmp / "sample.rrd", tmp / "summary.json"
    argv = ["run", str(SAMPLE_LOG), "-o", str(out), "--rerun-save", str(rrd), "--max-frames", "20",
            "--summary-json", str(summary), "--quiet"]
    assert main(argv) == 0
    return {"out": out, "rrd": rrd, "summary": json.loads(summary.read_text())}


def test_sample_log_finds_and_tracks_pedestrians(sample_run: dict) -> None:
    s = sample_run["summary"]
    assert s["frames"]["/camera/image_raw/compressed"] == 20
    assert s["detections"]["/camera/image_raw/compressed"] >= 20  # several people walk through every frame
    recs = _records(sample_run["out"])["messages"]
    peds = [json.loads(m[4]) for m in recs if m[0].endswith("/pedlog/pedestrians")]
    tracked = [p for msg in peds for p in msg["pedestrians"] if p["confirmed"]]
    assert len({p["track_id"] for p in tracked}) >= 2
    assert all(p["range_m"] is None or 1.0 < p["range_m"] < 80.0 for p in tracked)
    assert all(p["track_range_m"] is not None for p in tracked)
    _validate_json_channels(recs)


def _rerun(*args: str) -> subprocess.CompletedProcess:
    exe = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    return subprocess.run([exe, *args], capture_output=True, text=True, timeout=300, check=False)


def test_sample_rrd_verifies(sample_run: dict) -> None:
    res = _rerun("rrd", "verify", str(sample_run["rrd"]))
    assert res.returncode == 0, res.stdout + res.stderr


def test_sample_output_passes_rerun_mcap_check(sample_run: dict) -> None:
    res = _rerun("mcap", "check", "--full", str(sample_run["out"]))
    text = res.stdout + res.stderr
    assert res.returncode == 0, text
    assert "PROBLEM" not in text, text
    assert text.count("ok") >= 5, text  # one row per topic: image, camera_info, tf_static and pedlog's channels


def test_review_notebook_runs_on_the_sample_output(sample_run: dict, monkeypatch: pytest.MonkeyPatch) -> None:
    import nbformat
    from nbclient import NotebookClient

    notebook = Path(__file__).resolve().parents[1] / "notebooks" / "review.ipynb"
    monkeypatch.setenv("PEDLOG_REVIEW_MCAP", str(sample_run["out"]))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(p for p in (str(notebook.parents[1]), os.environ.get("PYTHONPATH")) if p))
    monkeypatch.setenv("PATH", os.pathsep.join((str(Path(sys.executable).parent), os.environ.get("PATH", ""))))
    nb = nbformat.read(notebook, as_version=4)
    NotebookClient(nb, timeout=180, kernel_name="python3").execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.get("output_type") == "error"]
    assert not errors


@pytest.mark.parametrize("fmt", ["csv", "mot", "kitti", "parquet"])
def test_sample_exports(sample_run: dict, tmp_path: Path, fmt: str) -> None:
    out = tmp_path / f"tracks.{fmt}"
    assert main(["export", str(sample_run["out"]), "--format", fmt, "-o", str(out)]) == 0
    assert out.stat().st_size > 0


def test_decoding_ahead_on_a_thread_gives_the_same_output_as_decoding_inline(tmp_path: Path) -> None:
    from pedlog.pipeline import RunConfig, run

    outs = {}
    for depth in (0, 4):
        out = tmp_path / f"prefetch{depth}.mcap"
        s = run(RunConfig(input=SAMPLE_LOG, output=out, max_frames=8, prefetch=depth))
        assert sum(s.frames.values()) == 8
        outs[depth] = _records(out)
    assert outs[0]["messages"] == outs[4]["messages"]  # every copied and every pedlog message, byte for byte



def test_the_shipped_verifier_is_on_by_default_and_can_be_turned_off(tmp_path: Path) -> None:
    names = {}
    for flag in ([], ["--no-verifier"]):
        out = tmp_path / f"out{len(flag)}.mcap"
        assert main(["run", str(SAMPLE_LOG), "-o", str(out), "--quiet", "--max-frames", "2", *flag]) == 0
        meta = _records(out)["metadata"]["pedlog"]
        names[bool(flag)] = (meta["model_name"], meta["verifier_sha256"], float(meta["detector_threshold"]))
    assert "+pedlog-verifier" in names[False][0] and names[False][1]
    assert "+" not in names[True][0] and names[True][1] == ""
    assert names[True][2] == pytest.approx(0.99)  # the first stage's own operating point


def test_a_missing_verifier_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    rc = main(["run", str(SAMPLE_LOG), "-o", str(tmp_path / "o.mcap"), "--verifier", str(tmp_path / "nope.onnx")])
    err = capsys.readouterr().err
    assert rc == 1 and "nope.onnx does not exist" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o.mcap").exists()
