"""No input drives a `pedlog run` past 1 GiB of memory (issue 15, "peak memory under 1 GiB for any input").

Each test writes a hostile but well-formed log with the real writer (mcap_ros2), runs `pedlog run` on it in a child
process and reads the peak resident memory of that process and its own children (the rerun process) from
getrusage(RUSAGE_CHILDREN) in a wrapper around it (pedlog.testing.processes): a bound on memory, not a timing. The
bounds that hold it are in pedlog.io.limits; docs/reliability.md states the figures measured here.
"""

from __future__ import annotations

import json
import re
import struct
import sys
import zlib
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import pytest
import zstandard
from mcap.reader import make_reader
from mcap_ros2.writer import Writer as Ros2Writer

from pedlog.io import limits
from pedlog.paths import aux_paths_for
from pedlog.testing.logwriters import (
    ROS2_CAMERA_INFO,
    ROS2_COMPRESSED_IMAGE,
    ROS2_IMAGE,
    ROS2_TF_MESSAGE,
    encode_compressed,
)
from pedlog.testing.processes import run_measured as measure

pytestmark = pytest.mark.usefixtures("shipped_model")

GIB_KB = 1 << 20  # ru_maxrss is in KiB
T0 = 1_700_000_000_000_000_000
DT = 100_000_000
IMAGE, INFO = "/cam/image", "/cam/camera_info"
RUN_S = 400.0  # a deadline for a run on the busy 2-core machine, not a timing



def run_measured(*args: object) -> tuple[int, str, int]:
    """Run `pedlog ARGS` in a child; return its exit status, its stderr and the peak RSS (KiB) of it and its children."""
    m = measure([sys.executable, "-m", "pedlog", *map(str, args)], timeout=RUN_S)
    return m.returncode, m.stderr, m.peak_rss_kb


def pattern(w: int, h: int, i: int) -> np.ndarray:
    """Return an RGB test frame of w x h (smooth, so that JPEG and zstd keep it small)."""
    y, x = np.mgrid[:h, :w]
    return np.stack([x * 4 % 256, y * 5 % 256, (x + y + 40 * i) % 256], -1).astype(np.uint8)


def _header(t: int) -> dict:
    return {"stamp": {"sec": t // 10**9, "nanosec": t % 10**9}, "frame_id": "cam_optical"}


def write_log(path: Path, frames: Iterable[dict], *, size: tuple[int, int], compressed: bool = False,
              blobs: Iterable[tuple[int, bytes]] = (), chunk_size: int = 64 << 10) -> Path:
    """Write a ROS 2 camera log (zstd chunks): /tf_static, each frame (an Image or CompressedImage message, fields as
    given) with a CameraInfo of `size`, and `blobs` (log time, bytes) on /blob, in the order given."""
    w_cam, h_cam = size
    f_px = 0.8 * w_cam
    with path.open("wb") as f:
        w = Ros2Writer(f, chunk_size=chunk_size)
        tf_schema = w.register_msgdef("tf2_msgs/msg/TFMessage", ROS2_TF_MESSAGE)
        img_schema = (w.register_msgdef("sensor_msgs/msg/CompressedImage", ROS2_COMPRESSED_IMAGE) if compressed
                      else w.register_msgdef("sensor_msgs/msg/Image", ROS2_IMAGE))
        info_schema = w.register_msgdef("sensor_msgs/msg/CameraInfo", ROS2_CAMERA_INFO)
        blob_schema = w.register_msgdef("pedlog_test/msg/Blob", "uint8[] data")
        tf = {"transforms": [{
            "header": {"stamp": {"sec": T0 // 10**9, "nanosec": 0}, "frame_id": "base_footprint"},
            "child_frame_id": "cam_optical",
            "transform": {"translation": {"x": 1.0, "y": 0.0, "z": 1.5}, "rotation": {"x": -0.5, "y": 0.5, "z": -0.5, "w": 0.5}},
        }]}
        w.write_message("/tf_static", tf_schema, tf, log_time=T0, publish_time=T0)
        for n, fields in enumerate(frames):
            t = T0 + (n + 1) * DT
            info = {
                "header": _header(t), "height": h_cam, "width": w_cam, "distortion_model": "plumb_bob", "d": [0.0] * 5,
                "k": [f_px, 0.0, w_cam / 2 - 0.5, 0.0, f_px, h_cam / 2 - 0.5, 0.0, 0.0, 1.0],
                "r": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
                "p": [f_px, 0, w_cam / 2 - 0.5, 0, 0, f_px, h_cam / 2 - 0.5, 0, 0, 0, 1, 0], "binning_x": 0, "binning_y": 0,
                "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False},
            }
            w.write_message(INFO, info_schema, info, log_time=t, publish_time=t)
            # After its calibration: a chunk that the image closes holds both, so that a huge image's chunk loses
            # only itself and its calibration message, never a channel record.
            w.write_message(IMAGE, img_schema, {"header": _header(t), **fields}, log_time=t, publish_time=t, sequence=n)
        for t, data in blobs:
            w.write_message("/blob", blob_schema, {"data": data}, log_time=t, publish_time=t)
        w.finish()
    return path


def raw(w: int, h: int, encoding: str = "rgb8", i: int = 0) -> dict:
    """Return the fields of a raw Image message of w x h (rgb8 from the pattern; other encodings flat)."""
    bpp = {"rgb8": 3, "rgba8": 4, "mono8": 1}[encoding]
    data = pattern(w, h, i).tobytes() if encoding == "rgb8" and w * h <= 1 << 20 else bytes([90]) * (w * h * bpp)
    return {"height": h, "width": w, "encoding": encoding, "is_bigendian": 0, "step": w * bpp, "data": data}


def summary_of(path: Path) -> dict:
    """Return a run's --summary-json."""
    return json.loads(path.read_text())


def assert_under_1_gib(peak_kb: int, what: str) -> None:
    """Check the bound, with the figure in the message (docs/reliability.md quotes these; `pytest -s` prints them)."""
    print(f"peak RSS {peak_kb / 1024:.0f} MiB: {what}")
    assert peak_kb < GIB_KB, f"{what}: peak RSS {peak_kb / 1024:.0f} MiB, over 1 GiB"


# ---------------------------------------------------------------------------------------------------------------------


def test_an_honest_huge_raw_frame_and_one_over_the_pixel_limit(tmp_path: Path) -> None:
    """A 16000x6000 rgb8 frame (288 MB, one record): refused unread as over the record limit (damage, exit 3). A
    4000x3000 mono8 frame (12 MB, within the record limit, over the frame limit): skipped before decoding, counted.
    The small frames around them are processed; the run stays under 1 GiB."""
    frames = [raw(320, 240, i=0), raw(16000, 6000), raw(320, 240, i=1), raw(4000, 3000, "mono8"), raw(320, 240, i=2)]
    log = write_log(tmp_path / "in.mcap", frames, size=(320, 240))
    out, summary = tmp_path / "out.mcap", tmp_path / "s.json"
    rc, err, peak = run_measured("run", log, "-o", out, "--quiet", "--summary-json", summary)
    assert rc == 3, err
    assert re.search(r"a chunk claims 28800\d+ uncompressed bytes, more than pedlog accepts", err), err
    s = summary_of(summary)
    assert s["frames"] == {IMAGE: 3}
    (reason, n), = s["skipped"][IMAGE].items()
    assert n == 1 and "claims 4000x3000 pixels, over pedlog's limit for a camera frame" in reason
    assert "8.3 megapixels" in reason and "refusing to allocate it" in reason
    assert_under_1_gib(peak, "16000x6000 raw frame")
    assert not aux_paths_for(out)


def test_frames_at_the_pixel_limit_are_processed_under_1_gib_with_a_recording(tmp_path: Path) -> None:
    """3840x2160 rgba8 frames (33 MB records, the largest frame pedlog detects in, at 4 bytes a pixel), with the
    .rrd written by the rerun process: detected, recorded, under 1 GiB for pedlog and its rerun child alike."""
    frames = [raw(3840, 2160, "rgba8") for _ in range(3)]
    log = write_log(tmp_path / "in.mcap", frames, size=(3840, 2160))
    out, rrd, summary = tmp_path / "out.mcap", tmp_path / "out.rrd", tmp_path / "s.json"
    rc, err, peak = run_measured("run", log, "-o", out, "--rerun-save", rrd, "--quiet", "--summary-json", summary)
    assert rc == 0, err
    assert summary_of(summary)["frames"] == {IMAGE: 3} and rrd.stat().st_size > 0
    assert_under_1_gib(peak, "3840x2160 rgba8 frames with --rerun-save")


def test_huge_jpeg_claims_are_skipped_before_decoding(tmp_path: Path) -> None:
    """A JPEG whose header claims 16000x6000 over 64x48 pixels of data, and an honest 6000x4000 JPEG: both skipped
    before any pixel buffer exists, counted; the good frames are processed."""
    good = encode_compressed(pattern(320, 240, 0), "jpeg")
    forged = bytearray(encode_compressed(pattern(64, 48, 1), "jpeg"))
    sof = next(i for i in range(2, len(forged) - 1) if forged[i] == 0xFF and forged[i + 1] in (0xC0, 0xC1, 0xC2))
    forged[sof + 5 : sof + 9] = (6000).to_bytes(2, "big") + (16000).to_bytes(2, "big")
    honest = encode_compressed(np.full((4000, 6000, 3), 90, np.uint8), "jpeg")
    fmt = "rgb8; jpeg compressed bgr8"
    frames = [{"format": fmt, "data": d} for d in (good, bytes(forged), good, honest, good)]
    log = write_log(tmp_path / "in.mcap", frames, size=(320, 240), compressed=True)
    out, summary = tmp_path / "out.mcap", tmp_path / "s.json"
    rc, err, peak = run_measured("run", log, "-o", out, "--quiet", "--summary-json", summary)
    assert rc == 0, err
    s = summary_of(summary)
    assert s["frames"] == {IMAGE: 3}
    reasons = sorted(s["skipped"][IMAGE])
    assert len(reasons) == 2 and all("refusing to allocate it" in r for r in reasons)
    assert any("16000x6000" in r for r in reasons) and any("6000x4000" in r for r in reasons)
    assert_under_1_gib(peak, "JPEGs claiming 16000x6000 and 6000x4000")


def test_many_large_messages_in_overlapping_chunks_are_not_all_held(tmp_path: Path) -> None:
    """24 messages of 40 MiB (960 MiB in all, a few KiB of zstd) in chunks that all overlap in time: handed out in
    log-time order they would all be held at once (1.1 GiB); LogSource opens no further chunk while 48 MiB of them
    wait. Every message is still copied."""
    big = bytes(40 << 20)
    n = 24
    # Chunk k: a small message at k, its big one at 100 + k (after every small one): each chunk spans nearly all.
    blobs = [blob for k in range(n) for blob in ((T0 + k * DT, b"x"), (T0 + (100 + k) * DT, big))]
    frames = [raw(320, 240, i=i) for i in range(3)]
    log = write_log(tmp_path / "in.mcap", frames, size=(320, 240), blobs=blobs)
    assert log.stat().st_size < 16 << 20
    out, summary = tmp_path / "out.mcap", tmp_path / "s.json"
    rc, err, peak = run_measured("run", log, "-o", out, "--quiet", "--summary-json", summary)
    assert rc == 0, err
    assert summary_of(summary)["frames"] == {IMAGE: 3}
    with out.open("rb") as f:
        sizes = sorted(len(m.data) for _s, ch, m in make_reader(f).iter_messages() if ch.topic == "/blob")
    assert sizes == [1 + 4 + 4] * n + [len(big) + 4 + 4] * n  # CDR: encapsulation header, length, bytes
    assert_under_1_gib(peak, f"{n} messages of 40 MiB in overlapping chunks")


def test_the_largest_chunk_allowed_of_zeros_and_a_bomb_past_it(tmp_path: Path) -> None:
    """A zstd chunk whose data is MAX_CHUNK_BYTES of zero bytes (honest size and CRC: a few KiB in the file), and one
    claiming 4 KiB but expanding to 1 GiB: both damage (exit 3), neither expanded past what a chunk may hold."""
    log = write_log(tmp_path / "good.mcap", [raw(320, 240, i=i) for i in range(3)], size=(320, 240))
    data = log.read_bytes()
    with log.open("rb") as f:
        last = max(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    data_end = last.chunk_start_offset + last.chunk_length
    piece = bytes(1 << 20)
    for name, claim, expands in (("zeros", limits.MAX_CHUNK_BYTES, limits.MAX_CHUNK_BYTES), ("bomb", 4096, 1 << 30)):
        cobj = zstandard.ZstdCompressor(level=3).compressobj(size=expands)
        packed = b"".join(cobj.compress(piece) for _ in range(expands >> 20)) + cobj.flush()
        crc = 0
        for _ in range(expands >> 20 if name == "zeros" else 0):
            crc = zlib.crc32(piece, crc)
        head = struct.pack("<QQQII", T0, T0 + DT, claim, crc, 4) + b"zstd" + struct.pack("<Q", len(packed))
        body = head + packed
        bad = tmp_path / f"{name}.mcap"
        bad.write_bytes(data[:data_end] + struct.pack("<BQ", 0x06, len(body)) + body)  # the file ends after it
        rc, err, peak = run_measured("run", bad, "-o", tmp_path / f"{name}.out.mcap", "--quiet")
        assert rc == 3, err
        assert "Traceback" not in err
        assert_under_1_gib(peak, f"zstd chunk ({name})")


def test_a_smaller_min_height_holds_the_detector_to_the_same_bound() -> None:
    """--min-height h enlarges the detector's first level by (50 / h)^2 in area: a frame is skipped when that level
    would pass the frame bound, so a small --min-height cannot take a run past 1 GiB either."""
    from pedlog.pipeline.frames import _too_big_to_search
    from pedlog.types import Frame

    def frame(w: int, h: int) -> Frame:
        return Frame(IMAGE, np.zeros((h, w, 3), np.uint8), T0, T0, T0, "cam_optical")

    assert _too_big_to_search(frame(3840, 2160), 50.0) is None  # the default: the frame bound alone
    assert _too_big_to_search(frame(3840, 2160), 90.0) is None
    assert _too_big_to_search(frame(1280, 720), 25.0) is None  # 3.7 megapixels to the detector
    reason = _too_big_to_search(frame(1920, 1080), 16.0)
    assert reason == (f"{IMAGE}: a 1920x1080 frame searched from --min-height 16 px up is 20.2 megapixels to the "
                      "detector, over pedlog's limit of 8.3; raise --min-height")
