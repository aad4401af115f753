"""Video camera channels end to end: logs written by the Foxglove SDK, mcap + protobuf, mcap + JSON and ROS 2, with
H.264 from PyAV's own encoder, through `pedlog info` and `pedlog run` (output log and rerun recording)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import pattern
from mcap.reader import make_reader

from pedlog.cli import main
from pedlog.review import annotate
from pedlog.review.viz import _entity
from pedlog.testing.videologs import (
    CALIBRATION_TOPIC,
    VIDEO_TOPIC,
    write_video_foxglove_sdk,
    write_video_json,
    write_video_protobuf,
    write_video_ros2,
)
from pedlog.types import CameraModel, Transform
from rrd_helpers import chunks, run_cli

H, W = 96, 128
N = 12
CAMERA = CameraModel(W, H, 110.0, 110.0, 63.5, 47.5, "plumb_bob", (0.0, 0.0, 0.0, 0.0, 0.0), "cam_optical")
MOUNT = Transform("base_footprint", "cam_optical", (0.0, 0.0, 1.5), (-0.5, 0.5, -0.5, 0.5), static=True)
PEDESTRIANS = annotate.output_topic(VIDEO_TOPIC, "pedestrians")
ANNOTATIONS = annotate.output_topic(VIDEO_TOPIC, "annotations")


def _frames(n: int = N) -> list[np.ndarray]:
    return [pattern(i, H, W) for i in range(n)]


def _write(flavour: str, path: Path, **kw: object) -> Path:
    kw = {"gop": 5, **kw}
    if flavour == "protobuf":
        write_video_protobuf(path, _frames(), CAMERA, frame_id="cam_optical", tf_static=MOUNT, **kw)
    elif flavour == "json":
        write_video_json(path, _frames(), CAMERA, frame_id="cam_optical", tf_static=MOUNT, **kw)
    elif flavour == "foxglove_sdk":
        write_video_foxglove_sdk(path, _frames(), CAMERA, frame_id="cam_optical", **kw)
    elif flavour == "ros2":
        write_video_ros2(path, _frames(), frame_id="cam_optical", **kw)
    else:
        raise AssertionError(flavour)
    return path


def _messages(path: Path) -> list[tuple[str, str, int, int, bytes]]:
    with path.open("rb") as f:
        return [(c.topic, s.name if s else "", m.log_time, m.publish_time, bytes(m.data))
                for s, c, m in make_reader(f).iter_messages(log_time_order=True)]


def _run(src: Path, out: Path, *extra: str) -> int:
    flags = []
    if src.name.startswith(("ros2", "foxglove_sdk")):  # no /tf_static: the mounting comes from the flags
        flags += ["--camera-height", "1.5"]
    if src.name.startswith("ros2"):  # no calibration channel: the intrinsics come from the flags too
        flags += ["--fx", "110", "--fy", "110", "--cx", "63.5", "--cy", "47.5"]
    return main(["run", str(src), "-o", str(out), "--force", *flags, *extra])


@pytest.mark.parametrize("flavour", ["protobuf", "json", "foxglove_sdk", "ros2"])
def test_every_packet_gets_its_annotations_and_every_record_is_copied(
    tmp_path: Path, flavour: str, capsys: pytest.CaptureFixture
) -> None:
    src = _write(flavour, tmp_path / f"{flavour}.mcap")
    out = tmp_path / "out.mcap"
    assert _run(src, out, "--summary-json", str(tmp_path / "s.json")) == 0, capsys.readouterr().err
    a, b = _messages(src), _messages(out)
    assert [m for m in b if m[0] not in {PEDESTRIANS, ANNOTATIONS} and "/pedlog/" not in m[0]] == a
    packets = [(m[2], m[3]) for m in a if m[0] == VIDEO_TOPIC]
    assert len(packets) == N
    assert [(m[2], m[3]) for m in b if m[0] == PEDESTRIANS] == packets
    assert [(m[2], m[3]) for m in b if m[0] == ANNOTATIONS] == packets
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["frames"] == {VIDEO_TOPIC: N} and summary["skipped"] == {}
    cams = json.loads(_metadata(out)["cameras"])[VIDEO_TOPIC]
    # Calibrated by the channel beside the video (paired by frame_id), mounted by /tf_static where there is one.
    assert cams["camera"]["source"] == ("--fx/--fy/--cx/--cy" if flavour == "ros2" else CALIBRATION_TOPIC)
    if flavour in ("protobuf", "json"):
        assert "/tf_static" in cams["mounting"]["source"] and cams["mounting"]["height_m"] == pytest.approx(1.5)
    else:
        assert cams["mounting"]["source"] == "flags"


def _metadata(path: Path) -> dict[str, str]:
    with path.open("rb") as f:
        return {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}["pedlog"]


@pytest.mark.parametrize("flavour", ["protobuf", "json", "ros2"])
def test_info_lists_the_video_channel_with_codec_size_and_calibration(
    tmp_path: Path, flavour: str, capsys: pytest.CaptureFixture
) -> None:
    src = _write(flavour, tmp_path / f"{flavour}.mcap", skip_first=2)  # the first keyframe is the 4th packet
    assert main(["info", str(src), "--json"]) == 0
    (cam,) = json.loads(capsys.readouterr().out)["cameras"]
    assert (cam["topic"], cam["kind"], cam["encoding"], cam["width"], cam["height"]) == (
        VIDEO_TOPIC, "compressed_video", "h264", W, H)
    assert cam["calibration_topic"] == (None if flavour == "ros2" else CALIBRATION_TOPIC)
    assert cam["problem"] is None
    assert main(["info", str(src)]) == 0
    assert f"{VIDEO_TOPIC}  compressed_video  h264      {W}x{H}" in capsys.readouterr().out


def test_b_frames_are_matched_to_their_packets(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    src = _write("protobuf", tmp_path / "bframes.mcap", b_frames=2)
    video = [m for m in _messages(src) if m[0] == VIDEO_TOPIC]
    out = tmp_path / "out.mcap"
    # The packets are logged in decode order; their pictures' capture stamps (presentation order) order the frames.
    assert _run(src, out, "--time-source", "header", "--quiet") == 0, capsys.readouterr().err
    ped = [(m[2], json.loads(m[4])) for m in _messages(out) if m[0] == PEDESTRIANS]
    assert sorted(lt for lt, _ in ped) == [m[2] for m in video]
    stamps = {}
    with src.open("rb") as f:
        from mcap_protobuf.decoder import DecoderFactory

        for _s, _c, m, obj in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(VIDEO_TOPIC):
            stamps[m.log_time] = obj.timestamp.ToNanoseconds()
    assert any(lt != st for lt, st in stamps.items())  # reordered: some pictures were captured before their packet
    for log_time, msg in ped:
        assert msg["timestamp"]["sec"] * 1_000_000_000 + msg["timestamp"]["nsec"] == stamps[log_time]


def test_a_cut_off_packet_is_skipped_and_counted(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    src = _write("json", tmp_path / "cut.mcap", cut=2)  # keyframes at packets 0, 5 and 10
    out = tmp_path / "out.mcap"
    assert _run(src, out, "--summary-json", str(tmp_path / "s.json")) == 0
    err = capsys.readouterr().err
    skipped = json.loads((tmp_path / "s.json").read_text())["skipped"][VIDEO_TOPIC]
    damaged = [r for r in skipped if r.startswith(f"{VIDEO_TOPIC}: damaged h264 packet (")]
    assert len(damaged) == 1 and skipped[damaged[0]] == 1
    assert skipped[f"{VIDEO_TOPIC}: h264 packet after a damaged packet, before the next keyframe (decoding resumes there)"] == 2
    assert f"skipped 2 frame(s) of {VIDEO_TOPIC}: {VIDEO_TOPIC}: h264 packet after a damaged packet" in err
    video = [m for m in _messages(src) if m[0] == VIDEO_TOPIC]
    ped = [m[2] for m in _messages(out) if m[0] == PEDESTRIANS]
    assert ped == [m[2] for k, m in enumerate(video) if k not in (2, 3, 4)]


def test_a_stream_without_a_keyframe_warns_once_and_gives_no_frames(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    src = _write("protobuf", tmp_path / "nokey.mcap", skip_first=1, gop=50)
    out = tmp_path / "out.mcap"
    assert _run(src, out) == 0
    err = capsys.readouterr().err
    warnings = [line for line in err.splitlines() if line.startswith("pedlog: warning:")]
    assert warnings == [f"pedlog: warning: {VIDEO_TOPIC}: no h264 keyframe in its {N - 1} packets; no frames from it "
                        "(decoding starts at a keyframe)"]
    assert f"skipped {N - 1} frame(s) of {VIDEO_TOPIC}: {VIDEO_TOPIC}: h264 packet before the stream's first keyframe" in err
    assert not [m for m in _messages(out) if m[0] == PEDESTRIANS]


def test_an_unknown_format_is_a_skip_reason_of_the_channel(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    src = _write("protobuf", tmp_path / "unknown.mcap", format_name="mpeg2")
    assert _run(src, tmp_path / "out.mcap") == 0
    err = capsys.readouterr().err
    assert (f"skipped {N} frame(s) of {VIDEO_TOPIC}: {VIDEO_TOPIC}: unknown video format 'mpeg2' "
            "(pedlog decodes h264, h265, vp9, av1)") in err


def test_rerun_gets_every_packet_as_a_video_sample_and_thinned_boxes(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    src = _write("protobuf", tmp_path / "in.mcap")
    rrd = tmp_path / "run.rrd"
    assert _run(src, tmp_path / "out.mcap", "--rerun-save", str(rrd), "--rerun-thin", "3", "--quiet") == 0
    assert run_cli("rrd", "verify", str(rrd)).returncode == 0
    cam = "/" + _entity(VIDEO_TOPIC)
    listed = chunks(rrd)
    samples = sum(rows for rows, e, cols in listed if e == f"{cam}/image" and "VideoStream:sample" in cols)
    assert samples == N  # every packet: a decoder needs them all
    assert any(e == f"{cam}/image" and "VideoStream:codec" in cols for _, e, cols in listed)
    assert not any("EncodedImage" in cols for _, _, cols in listed)  # passed through as video, not as images
    boxes = sum(rows for rows, e, cols in listed if e == f"{cam}/pedestrians" and "Boxes2D:half_sizes" in cols)
    assert boxes == (N + 2) // 3  # --rerun-thin 3 thins the annotations: frames 0, 3, 6, 9


def test_a_new_picture_size_plays_on_an_entity_of_its_own(tmp_path: Path) -> None:
    from pedlog.io.video import VideoDecoder, VideoPacket
    from pedlog.review.viz import RerunSink
    from pedlog.testing.videologs import encode_video
    from pedlog.types import Detections

    raw = list(encode_video(_frames(4) + [pattern(i, 64, 80) for i in range(3)] + _frames(2), "h264"))
    dec = VideoDecoder(VIDEO_TOPIC)
    frames = []
    for k, p in enumerate(raw):
        frames += dec.push(VideoPacket(VIDEO_TOPIC, "h264", p.data, 10**18 + k * 10**8, 10**18 + k * 10**8, None))
    frames += dec.flush()
    assert len(frames) == 9
    rrd = tmp_path / "sizes.rrd"
    with RerunSink(save=rrd, flush_every=4) as sink:
        for k, f in enumerate(frames):
            f.index = k
            sink.log_frame(f, Detections(np.zeros((0, 4)), np.zeros(0), np.zeros((0, 3, 2))), f.log_time)
    assert run_cli("rrd", "verify", str(rrd)).returncode == 0
    cam = "/" + _entity(VIDEO_TOPIC)
    listed = chunks(rrd)

    def samples(entity: str) -> int:
        return sum(rows for rows, e, cols in listed if e == entity and "VideoStream:sample" in cols)

    assert (samples(f"{cam}/image"), samples(f"{cam}/image/80x64")) == (6, 3)  # back to the first size: its entity
    clears = [e for _, e, cols in listed if "Clear:is_recursive" in cols]
    assert sorted(clears) == [f"{cam}/image", f"{cam}/image/80x64"]  # each entity left is cleared as the other starts


@pytest.mark.parametrize(("flags", "kept"), [(["--every", "3"], [0, 3, 6, 9]), (["--max-frames", "4"], [0, 1, 2, 3])])
def test_every_and_max_frames_choose_pictures_while_every_packet_is_decoded(
    tmp_path: Path, flags: list[str], kept: list[int], capsys: pytest.CaptureFixture
) -> None:
    src = _write("protobuf", tmp_path / "in.mcap", gop=12)  # one keyframe: every picture needs the packets before it
    out = tmp_path / "out.mcap"
    assert _run(src, out, *flags, "--summary-json", str(tmp_path / "s.json")) == 0, capsys.readouterr().err
    video = [m for m in _messages(src) if m[0] == VIDEO_TOPIC]
    assert [m[2] for m in _messages(out) if m[0] == PEDESTRIANS] == [video[k][2] for k in kept]
    assert json.loads((tmp_path / "s.json").read_text())["skipped"] == {}  # the others were not chosen: no skips


@pytest.mark.parametrize("fmt", ["h265", "vp9"])
def test_h265_and_vp9_channels_run_like_h264(tmp_path: Path, fmt: str, capsys: pytest.CaptureFixture) -> None:
    src = _write("protobuf", tmp_path / f"{fmt}.mcap", fmt=fmt)
    out = tmp_path / "out.mcap"
    assert _run(src, out, "--summary-json", str(tmp_path / "s.json")) == 0, capsys.readouterr().err
    video = [m[2] for m in _messages(src) if m[0] == VIDEO_TOPIC]
    assert [m[2] for m in _messages(out) if m[0] == PEDESTRIANS] == video and len(video) == N
    assert json.loads((tmp_path / "s.json").read_text())["skipped"] == {}
    assert main(["info", str(src), "--json"]) == 0
    (cam,) = json.loads(capsys.readouterr().out)["cameras"]
    assert (cam["encoding"], cam["width"], cam["height"]) == (fmt, W, H)
