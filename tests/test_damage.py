"""Damaged and hostile inputs end to end through the CLI: exit status, one-line errors, skipped-frame counts, memory.

Every error case checks the same contract: one line on stderr starting with "pedlog: error:", no traceback, no output
file and no temporary file left, the input unchanged (sha256 before and after).
"""

from __future__ import annotations

import hashlib
import json
import re
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zstandard
from mcap.reader import make_reader
from mcap_ros2.writer import Writer as Ros2Writer

from logmakers import rewrite_mcap
from pedlog import cli
from pedlog.paths import aux_paths_for
from pedlog.perception.detector import default_model_path
from pedlog.testing import fuzz
from pedlog.testing.logwriters import ROS2_CAMERA_INFO, ROS2_COMPRESSED_IMAGE, ROS2_IMAGE, ROS2_TF_MESSAGE, encode_compressed
from pedlog.types import CameraModel

W, H = 64, 48
CAM = CameraModel(W, H, 52.5, 51.0, 31.5, 23.5, "plumb_bob", (0.0, 0.0, 0.0, 0.0, 0.0), "cam_optical")
T0 = 1_700_000_000_000_000_000
DT = 100_000_000
IMAGE, INFO = "/camera/image_raw", "/camera/camera_info"


def model_args() -> list[str]:
    """Return the --model arguments: none, since these tests run the shipped model (a missing one fails them)."""
    assert default_model_path().exists(), f"the shipped model {default_model_path()} is missing from the package"
    return []


def pattern(i: int) -> np.ndarray:
    """Return frame i of a smooth RGB test pattern."""
    y, x = np.mgrid[:H, :W]
    return np.stack([x * 4 % 256, y * 5 % 256, (x + y + 40 * i) % 256], -1).astype(np.uint8)


def sha(path: Path) -> str:
    """Return a file's sha256."""
    return hashlib.sha256(path.read_bytes()).hexdigest()


def jpeg(i: int) -> bytes:
    """Return frame i as JPEG bytes."""
    return encode_compressed(pattern(i), "jpeg")


def write_log(
    path: Path,
    images: list[dict],
    *,
    compressed: bool = True,
    log_times: list[int] | None = None,
    k: list[float] | None = None,
    chunk_size: int = 1 << 20,
    compression: str = "none",
) -> Path:
    """Write a ROS 2 camera log with mcap_ros2's writer: /tf_static, then each image (a message dict) and its camera_info.

    An image dict gives the fields to change from a good message of frame i (key "i"); header stamps default to the
    log time.
    """
    from mcap.writer import CompressionType

    comp = {"none": CompressionType.NONE, "zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4}[compression]
    with open(path, "wb") as f:
        w = Ros2Writer(f, chunk_size=chunk_size, compression=comp)
        tf_schema = w.register_msgdef("tf2_msgs/msg/TFMessage", ROS2_TF_MESSAGE)
        img_schema = w.register_msgdef(
            "sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image",
            ROS2_COMPRESSED_IMAGE if compressed else ROS2_IMAGE,
        )
        info_schema = w.register_msgdef("sensor_msgs/msg/CameraInfo", ROS2_CAMERA_INFO)
        tf = {
            "transforms": [{
                "header": {"stamp": {"sec": T0 // 10**9, "nanosec": 0}, "frame_id": "base_footprint"},
                "child_frame_id": "cam_optical",
                "transform": {"translation": {"x": 1.0, "y": 0.0, "z": 1.5},
                              "rotation": {"x": -0.5, "y": 0.5, "z": -0.5, "w": 0.5}},
            }]
        }
        w.write_message("/tf_static", tf_schema, tf, log_time=T0, publish_time=T0)
        for n, given in enumerate(images):
            spec = dict(given)
            i = spec.pop("i", n)
            t = log_times[n] if log_times else T0 + (n + 1) * DT
            stamp = spec.pop("stamp", t)
            header = {"stamp": {"sec": stamp // 10**9, "nanosec": stamp % 10**9}, "frame_id": "cam_optical"}
            if compressed:
                msg = {"header": header, "format": "rgb8; jpeg compressed bgr8", "data": jpeg(i)}
            else:
                msg = {"header": header, "height": H, "width": W, "encoding": "rgb8", "is_bigendian": 0,
                       "step": W * 3, "data": pattern(i).tobytes()}
            msg.update(spec)
            w.write_message(IMAGE, img_schema, msg, log_time=t, publish_time=t + 1, sequence=n)
            info = {
                "header": header, "height": H, "width": W, "distortion_model": "plumb_bob", "d": [0.0] * 5,
                "k": k or CAM.K.ravel().tolist(), "r": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
                "p": [CAM.fx, 0, CAM.cx, 0, 0, CAM.fy, CAM.cy, 0, 0, 0, 1, 0], "binning_x": 0, "binning_y": 0,
                "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False},
            }
            w.write_message(INFO, info_schema, info, log_time=t, publish_time=t + 1)
        w.finish()
    return path


def good_log(path: Path, n: int = 6, **kw: object) -> Path:
    """Write n good JPEG frames."""
    return write_log(path, [{} for _ in range(n)], **kw)  # type: ignore[arg-type]


def run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    """Run pedlog's CLI in-process; return (exit status, stderr)."""
    rc = cli.main(argv)
    return rc, capsys.readouterr().err


def run_log(log: Path, out: Path, capsys: pytest.CaptureFixture[str], *extra: str) -> tuple[int, str, dict | None]:
    """Run `pedlog run` with --summary-json; return (exit status, stderr, summary or None)."""
    summary = out.with_suffix(".summary.json")
    rc, err = run(["run", str(log), "-o", str(out), "--summary-json", str(summary), *model_args(), *extra], capsys)
    return rc, err, (json.loads(summary.read_text()) if summary.exists() else None)


def assert_clean_error(rc: int, err: str, out: Path, log: Path, digest: str, match: str) -> None:
    """Check the error contract: one 'pedlog: error:' line, no traceback, no output, no temp file, input unchanged."""
    assert rc != 0 and rc != 3, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("pedlog: error:"), err
    assert "Traceback" not in err
    assert re.search(match, lines[0]), lines[0]
    assert not out.exists() and not aux_paths_for(out)
    assert sha(log) == digest


def input_messages(path: Path) -> list[tuple[str, bytes, int, int]]:
    """Return (topic, data, log_time, publish_time) of every non-pedlog message of an MCAP, in log-time order."""
    with open(path, "rb") as f:
        return [
            (ch.topic, bytes(m.data), m.log_time, m.publish_time)
            for _, ch, m in make_reader(f).iter_messages(log_time_order=True)
            if "/pedlog/" not in ch.topic and not ch.topic.startswith("/pedlog")
        ]


def message_ends(raw: bytes) -> list[tuple[int, tuple[str, bytes, int, int]]]:
    """Return (file offset where the record ends, message) for each message in an uncompressed-chunk MCAP, file order."""
    topics: dict[int, str] = {}
    out = []
    for opcode, start, end in fuzz.records(raw):
        if opcode != 0x06:
            continue
        body = start + 9
        (clen,) = struct.unpack_from("<I", raw, body + 28)
        p = body + 32 + clen + 8
        while p + 9 <= end:
            op, length = struct.unpack_from("<BQ", raw, p)
            rec = raw[p + 9 : p + 9 + length]
            if op == 0x04:
                cid, _sid, tlen = struct.unpack_from("<HHI", rec)
                topics[cid] = rec[8 : 8 + tlen].decode()
            elif op == 0x05:
                cid, _seq, lt, pt = struct.unpack_from("<HIQQ", rec)
                out.append((p + 9 + length, (topics[cid], bytes(rec[22:]), lt, pt)))
            p += 9 + length
    return out


# ---------------------------------------------------------------------------------------------------------------------
# Truncated and unindexed logs


def test_truncated_log_recovers_every_complete_message(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Cut mid-chunk (no summary, no footer): exit 3, stderr says where and how much, output holds the prefix."""
    full = good_log(tmp_path / "full.mcap", n=12, chunk_size=8 * 1024)
    raw = full.read_bytes()
    chunks = [r for r in fuzz.records(raw) if r[0] == 0x06]
    assert len(chunks) >= 3
    _, c0, c1 = chunks[len(chunks) // 2]
    cut = (c0 + c1) // 2
    log = tmp_path / "cut.mcap"
    log.write_bytes(raw[:cut])
    digest = sha(log)
    expected = [m for end, m in message_ends(raw) if end <= cut]
    assert 0 < len(expected) < len(message_ends(raw))
    out = tmp_path / "out.mcap"
    rc, err, summary = run_log(log, out, capsys)
    assert rc == 3, err
    assert "Traceback" not in err
    warning = [ln for ln in err.splitlines() if ln.startswith("pedlog: warning:")]
    assert len(warning) == 1 and re.search(r"byte \d+", warning[0]) and f"{len(expected)} complete messages" in warning[0]
    assert summary is not None and summary["damage"]
    assert input_messages(out) == sorted(expected, key=lambda m: m[2])  # every complete message, bytes and times
    assert not aux_paths_for(out)
    assert sha(log) == digest


def test_unindexed_log_is_read_by_linear_scan(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A log written without chunks or index (mcap Writer, use_chunking=False) is processed fully: exit 0."""
    src = good_log(tmp_path / "src.mcap", n=5)
    log = tmp_path / "plain.mcap"
    rewrite_mcap(src, log, use_chunking=False, use_statistics=False, use_summary_offsets=False)
    out = tmp_path / "out.mcap"
    rc, err, summary = run_log(log, out, capsys)
    assert rc == 0, err
    assert summary["frames"] == {IMAGE: 5} and summary["damage"] is None
    assert input_messages(out) == input_messages(src)


# ---------------------------------------------------------------------------------------------------------------------
# Bad frames are skipped with a count and a reason; the run goes on


@pytest.mark.parametrize(
    ("compressed", "bad", "reason"),
    [
        (True, [{"i": 2, "data": jpeg(2)[: len(jpeg(2)) // 2]}, {"i": 3, "data": b"\xff\xd8 not a jpeg at all"}], r"JPEG"),
        (False, [{"i": 2, "data": pattern(2).tobytes()[:-5]}], r"field 'data' has \d+ bytes, expected"),
        (False, [{"i": 2, "encoding": "nv21"}], r"'nv21', which pedlog cannot decode"),
        (True, [{"i": 2, "format": "tiff"}], r"'tiff', which pedlog cannot decode"),
    ],
    ids=["corrupt-jpeg", "raw-wrong-length", "unknown-encoding", "unknown-format"],
)
def test_bad_frames_are_skipped_and_counted(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], compressed: bool, bad: list[dict], reason: str
) -> None:
    """Corrupt JPEG, wrong raw length, unknown encoding: that frame skipped, counted with its reason, others processed."""
    images: list[dict] = [{} for _ in range(6)]
    for b in bad:
        images[b["i"]] = b
    log = write_log(tmp_path / "in.mcap", images, compressed=compressed)
    digest = sha(log)
    out = tmp_path / "out.mcap"
    rc, err, summary = run_log(log, out, capsys)
    assert rc == 0, err
    assert "Traceback" not in err
    assert summary["frames"] == {IMAGE: 6 - len(bad)}
    reasons = summary["skipped"][IMAGE]
    assert sum(reasons.values()) == len(bad)
    assert all(re.search(reason, r) and IMAGE in r for r in reasons), reasons
    assert "skipped" in err  # the human summary names them too
    assert len(input_messages(out)) == len(input_messages(log))  # bad frames are still copied unchanged
    assert sha(log) == digest


def test_times_that_go_backwards_or_repeat_are_skipped(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Header stamps repeating and going backwards (--time-source header), log times repeating: skipped, counted."""
    stamps = [T0 + DT, T0 + 2 * DT, T0 + 2 * DT, T0 + DT + DT // 2, T0 + 3 * DT, T0 + 4 * DT]
    log = write_log(tmp_path / "in.mcap", [{"stamp": s} for s in stamps])
    out = tmp_path / "out.mcap"
    rc, err, summary = run_log(log, out, capsys, "--time-source", "header")
    assert rc == 0, err
    assert summary["frames"] == {IMAGE: 4}
    (reason, n), = summary["skipped"][IMAGE].items()
    assert n == 2 and "did not advance" in reason

    times = [T0 + DT, T0 + 2 * DT, T0 + 2 * DT, T0 + 3 * DT]
    log2 = write_log(tmp_path / "in2.mcap", [{} for _ in times], log_times=times)
    rc, err, summary = run_log(log2, tmp_path / "out2.mcap", capsys)
    assert rc == 0, err
    assert summary["frames"] == {IMAGE: 3} and sum(summary["skipped"][IMAGE].values()) == 1


def test_max_frames_still_counts_processed_frames_when_some_are_skipped(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """--max-frames N with repeated stamps: N frames are processed (the frames after the read-ahead's N are decoded too)."""
    stamps = [T0 + DT, T0 + DT, T0 + 2 * DT, T0 + 2 * DT, T0 + 3 * DT, T0 + 4 * DT, T0 + 5 * DT]
    log = write_log(tmp_path / "in.mcap", [{"stamp": s} for s in stamps])
    rc, err, summary = run_log(log, tmp_path / "out.mcap", capsys, "--time-source", "header", "--max-frames", "4")
    assert rc == 0, err
    assert summary["frames"] == {IMAGE: 4}
    assert sum(summary["skipped"][IMAGE].values()) == 2


# ---------------------------------------------------------------------------------------------------------------------
# Errors: calibration, bombs


@pytest.mark.parametrize("fx", [float("nan"), 0.0, -50.0], ids=["nan", "zero", "negative"])
def test_unusable_focal_length_refuses_the_channel(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], fx: float
) -> None:
    """NaN / zero / negative focal length: exit 1, one line naming the topic and the --fx / --camera-file way out."""
    k = CAM.K.ravel().tolist()
    k[0] = fx
    log = write_log(tmp_path / "in.mcap", [{} for _ in range(3)], k=k)
    digest = sha(log)
    out = tmp_path / "out.mcap"
    rc, err, _ = run_log(log, out, capsys)
    assert rc == 1
    assert_clean_error(rc, err, out, log, digest, rf"{INFO}.*--fx.*--camera-file")


def _peak_rss_run(argv: list[str]) -> tuple[int, str, float]:
    """Run the CLI in a subprocess; return (exit status, stderr, peak RSS in MiB of that process)."""
    code = (
        "import resource, sys\n"
        "from pedlog.cli import main\n"
        "rc = main(sys.argv[1:])\n"
        "peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n"
        "try:\n"  # VmHWM is reset by exec; ru_maxrss can carry the forking parent's peak on Linux
        "    peak = int(next(ln for ln in open('/proc/self/status') if ln.startswith('VmHWM')).split()[1])\n"
        "except (OSError, StopIteration):\n"
        "    pass\n"
        "print('PEAK_RSS_KB', peak, file=sys.stderr)\n"
        "sys.exit(rc)\n"
    )
    p = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True, timeout=120, check=False)
    m = re.search(r"PEAK_RSS_KB (\d+)", p.stderr)
    assert m, p.stderr
    return p.returncode, p.stderr.replace(m.group(0), "").strip(), int(m.group(1)) / 1024


@pytest.fixture(scope="module")
def baseline_rss(tmp_path_factory: pytest.TempPathFactory) -> float:
    """Peak RSS (MiB) of a run on a small good log: what loading pedlog, OpenCV and onnxruntime costs."""
    folder = tmp_path_factory.mktemp("rss")
    log = good_log(folder / "good.mcap", n=3)
    rc, err, rss = _peak_rss_run(["run", str(log), "-o", str(folder / "out.mcap"), *model_args(), "--quiet"])
    assert rc == 0, err
    return rss


def _set_chunk_usize(raw: bytes, index: int, usize: int) -> bytes:
    """Overwrite the uncompressed size a chunk claims, in the chunk and in its chunk index."""
    buf = bytearray(raw)
    chunks = [r for r in fuzz.records(raw) if r[0] == 0x06]
    start = chunks[index][1]
    old = struct.unpack_from("<Q", buf, start + 9 + 16)[0]
    struct.pack_into("<Q", buf, start + 9 + 16, usize)
    for opcode, s, _e in fuzz.records(raw):
        if opcode == 0x08 and struct.unpack_from("<Q", buf, s + 9 + 16)[0] == start:
            tail = buf.rfind(struct.pack("<Q", old), s, _e)  # uncompressed_size is the chunk index's last field
            struct.pack_into("<Q", buf, tail, usize)
    return bytes(buf)


def test_chunk_claiming_huge_size_is_refused_before_allocating(tmp_path: Path, baseline_rss: float) -> None:
    """A chunk claiming 1 TiB uncompressed: reading stops there (exit 3), memory stays at the baseline."""
    raw = good_log(tmp_path / "full.mcap", n=12, chunk_size=8 * 1024, compression="zstd").read_bytes()
    log = tmp_path / "bomb.mcap"
    log.write_bytes(_set_chunk_usize(raw, 2, 1 << 40))
    digest = sha(log)
    out = tmp_path / "out.mcap"
    rc, err, rss = _peak_rss_run(["run", str(log), "-o", str(out), *model_args(), "--quiet"])
    assert rc == 3, err
    assert "Traceback" not in err and "uncompressed bytes" in err
    assert rss < baseline_rss + 64, (rss, baseline_rss)
    assert sha(log) == digest and not aux_paths_for(out)


def test_zstd_bomb_under_a_small_claim_is_refused_before_allocating(tmp_path: Path, baseline_rss: float) -> None:
    """A chunk that claims 4 KiB but whose zstd frame expands to 512 MiB must not be expanded (cut-off log: scan path)."""
    raw = good_log(tmp_path / "full.mcap", n=4).read_bytes()
    data_end = next(r for r in fuzz.records(raw) if r[0] == 0x0F)[1]
    cobj = zstandard.ZstdCompressor(level=3).compressobj(size=512 << 20)  # streamed: the test itself stays small
    zeros = b"\0" * (1 << 20)
    bomb = b"".join(cobj.compress(zeros) for _ in range(512)) + cobj.flush()
    body = struct.pack("<QQQI", T0, T0 + 10 * DT, 4096, 0) + struct.pack("<I", 4) + b"zstd"
    body += struct.pack("<Q", len(bomb)) + bomb
    chunk = struct.pack("<BQ", 0x06, len(body)) + body
    log = tmp_path / "bomb.mcap"
    log.write_bytes(raw[:data_end] + chunk)  # cut off after the bomb: no data end, no summary, no footer
    out = tmp_path / "out.mcap"
    rc, err, rss = _peak_rss_run(["run", str(log), "-o", str(out), *model_args(), "--quiet"])
    assert rc == 3, err
    assert "Traceback" not in err
    assert rss < baseline_rss + 64, f"peak RSS {rss:.0f} MiB vs baseline {baseline_rss:.0f} MiB: the bomb was expanded"


@pytest.mark.parametrize(
    ("compressed", "fields"),
    [(False, {"width": 100_000, "height": 100_000, "step": 300_000}), (True, {"sof": (60000, 60000)})],
    ids=["raw-100000x100000", "jpeg-header-60000x60000"],
)
def test_absurd_dimensions_are_refused_before_allocating(
    tmp_path: Path, baseline_rss: float, compressed: bool, fields: dict
) -> None:
    """An image claiming 10 gigapixels (raw fields or a JPEG SOF): skipped with a reason, no allocation."""
    bad: dict = {"i": 1}
    if compressed:
        data = bytearray(jpeg(1))
        off = fuzz.sof_offsets(bytes(data))[0]
        struct.pack_into(">HH", data, off, *fields["sof"])
        bad["data"] = bytes(data)
    else:
        bad.update(fields)
    log = write_log(tmp_path / "in.mcap", [{}, bad, {}], compressed=compressed)
    out = tmp_path / "out.mcap"
    summary = tmp_path / "s.json"
    rc, err, rss = _peak_rss_run(["run", str(log), "-o", str(out), *model_args(), "--quiet", "--summary-json", str(summary)])
    assert rc == 0, err
    s = json.loads(summary.read_text())
    assert s["frames"] == {IMAGE: 2}
    (reason,) = s["skipped"][IMAGE]
    assert "refusing to allocate" in reason
    assert rss < baseline_rss + 64, (rss, baseline_rss)


# ---------------------------------------------------------------------------------------------------------------------
# Other error contracts and security checks


@pytest.mark.parametrize("kind", ["not-mcap", "empty", "directory", "missing"])
def test_unreadable_inputs_give_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str], kind: str) -> None:
    """Not an MCAP, empty, a folder, missing: exit 1, one line, nothing written."""
    log = tmp_path / "in.mcap"
    if kind == "not-mcap":
        log.write_bytes(b"#ROSBAG V2.0\n" + b"\0" * 100)
    elif kind == "empty":
        log.write_bytes(b"")
    elif kind == "directory":
        log.mkdir()
    out = tmp_path / "out.mcap"
    digest = sha(log) if log.is_file() else None  # taken before the run, so "unchanged" compares two moments
    rc, err, _ = run_log(log, out, capsys)
    assert rc == 1
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("pedlog: error:") and str(log) in lines[0], err
    assert "Traceback" not in err and not out.exists() and not aux_paths_for(out)
    if digest is not None:
        assert_clean_error(rc, err, out, log, digest, re.escape(str(log)))
    elif kind == "directory":
        assert log.is_dir() and not any(log.iterdir())
    else:
        assert not log.exists()


@pytest.mark.parametrize("kind", ["pickle", "text"])
def test_non_onnx_model_is_a_model_error(tmp_path: Path, capsys: pytest.CaptureFixture[str], kind: str) -> None:
    """--model pointing at a pickle or a text file: one ModelError line (never unpickled), nothing written."""
    import pickle  # only to write the hostile file; pedlog itself never imports pickle

    model = tmp_path / ("m.pkl" if kind == "pickle" else "m.onnx")
    if kind == "pickle":
        model.write_bytes(pickle.dumps({"weights": [1, 2, 3]}))
    else:
        model.write_text("this is not a model\n")
    log = good_log(tmp_path / "in.mcap", n=2)
    digest = sha(log)
    out = tmp_path / "out.mcap"
    rc, err = run(["run", str(log), "-o", str(out), "--model", str(model)], capsys)
    assert rc == 1
    assert_clean_error(rc, err, out, log, digest, re.escape(str(model)))


_FORBIDDEN = [
    (
        re.compile(r"^\s*(import|from)\s+(pickle|cPickle|marshal|shelve|dill|joblib)\b", re.MULTILINE),
        "unsafe deserialiser import",
    ),
    (re.compile(r"(?<![\w.])(eval|exec)\s*\("), "eval/exec call"),
    (re.compile(r"torch\.load\s*\((?![^)]*weights_only\s*=\s*True)"), "torch.load without weights_only=True"),
    (re.compile(r"yaml\.load\s*\((?![^)]*SafeLoader)"), "yaml.load without SafeLoader"),
]


def test_no_unsafe_deserialisation_in_pedlog() -> None:
    """pedlog/ never imports pickle / marshal / shelve and never calls eval / exec (a log or model is data, not code)."""
    root = Path(__file__).resolve().parents[1] / "pedlog"
    hits = []
    for path in sorted(root.rglob("*.py")):
        text = path.read_text()
        for pattern_, what in _FORBIDDEN:
            for m in pattern_.finditer(text):
                line = text.count("\n", 0, m.start()) + 1
                hits.append(f"{path.relative_to(root.parent)}:{line}: {what}: {text.splitlines()[line - 1].strip()}")
    assert not hits, "\n".join(hits)


def test_rerun_web_viewer_binds_to_localhost_by_default() -> None:
    """The web viewer listens on 127.0.0.1 unless --rerun-web-host says otherwise."""
    args = cli.build_parser().parse_args(["run", "in.mcap", "-o", "out.mcap"])
    assert args.rerun_web_host == "127.0.0.1"
    from pedlog.pipeline import RunConfig

    assert RunConfig(Path("a"), Path("b")).rerun_web_host == "127.0.0.1"
