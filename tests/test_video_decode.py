"""pedlog.io.video: keyframes told from the bitstream, and one channel's decoder (delay, damage, flush, size changes).

The streams are encoded by PyAV's own encoders (pedlog.testing.videologs); every picture that comes out is checked to
be the one its packet carried, by its pixels: the frames differ enough that the nearest original names it.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import pattern

from pedlog.io import video
from pedlog.io.video import MAX_PENDING, VideoDecoder, VideoPacket, VideoSkip, describe, is_keyframe
from pedlog.testing.videologs import Packet, encode_video
from pedlog.types import Frame

T0 = 1_700_000_000_000_000_000
DT = 100_000_000
H, W = 96, 128


def _frames(n: int, h: int = H, w: int = W) -> list[np.ndarray]:
    return [pattern(i, h, w) for i in range(n)]


def _packets(pkts: list[Packet], fmt: str = "h264") -> list[VideoPacket]:
    """Time packet k (decode order) as a recorder would: logged at k, stamped with its picture's capture time."""
    return [VideoPacket("/cam/video", fmt, p.data, T0 + k * DT, T0 + k * DT + 1, T0 + p.pts * DT, "cam")
            for k, p in enumerate(pkts)]


def _run(dec: VideoDecoder, pkts: list[VideoPacket]) -> tuple[list[Frame], list[str]]:
    out: list[Frame | VideoSkip] = []
    for p in pkts:
        out += dec.push(p)
    out += dec.flush()
    return [r for r in out if isinstance(r, Frame)], [r.reason for r in out if isinstance(r, VideoSkip)]


def _nearest(image: np.ndarray, originals: list[np.ndarray]) -> int:
    errors = [np.abs(image.astype(int) - o.astype(int)).mean() if o.shape == image.shape else np.inf for o in originals]
    return int(np.argmin(errors))


@pytest.mark.parametrize("fmt", ["h264", "h265", "vp9"])
def test_keyframes_are_told_from_the_bitstream(fmt: str) -> None:
    pkts = list(encode_video(_frames(12), fmt, gop=5))
    # The encoder's own keyframe flags are the truth.
    assert [is_keyframe(fmt, p.data) for p in pkts] == [p.keyframe for p in pkts]
    assert pkts[0].keyframe and not all(p.keyframe for p in pkts)


def test_av1_keyframes_need_a_sequence_header_and_a_key_frame() -> None:
    # OBUs with size fields: temporal delimiter (2), sequence header (1), frame (6). Frame header's first byte:
    # show_existing_frame = 0, frame_type = 0 (KEY) -> 0x10; frame_type = 1 (INTER) -> 0x30.
    td = bytes([0x12, 0x00])
    seq = bytes([0x0A, 0x02, 0x00, 0x00])  # seq_profile 0, not reduced
    key, inter = bytes([0x32, 0x02, 0x10, 0x00]), bytes([0x32, 0x02, 0x30, 0x00])
    assert is_keyframe("av1", td + seq + key)
    assert not is_keyframe("av1", td + key)  # no sequence header: not a place to start
    assert not is_keyframe("av1", td + seq + inter)
    assert is_keyframe("av1", td + bytes([0x0A, 0x01, 0x08]) + inter)  # reduced_still_picture_header: always key


@pytest.mark.parametrize("fmt", ["h264", "h265", "vp9"])
def test_every_picture_comes_out_matched_to_its_packet(fmt: str) -> None:
    originals = _frames(15)
    pkts = _packets(list(encode_video(originals, fmt, gop=6)), fmt)
    frames, skips = _run(VideoDecoder("/cam/video"), pkts)
    assert skips == []
    assert [f.log_time for f in frames] == [p.log_time for p in pkts]
    for f, p in zip(frames, pkts, strict=True):
        assert (f.header_stamp, f.publish_time, f.frame_id, f.encoding) == (p.stamp, p.publish_time, "cam", fmt)
        assert f.compressed == p.data  # the packet itself, for rerun
        assert f.image.shape == (H, W, 3)
        assert _nearest(f.image, originals) == (f.header_stamp - T0) // DT


def test_b_frames_come_out_in_presentation_order_each_with_its_own_packet() -> None:
    originals = _frames(20)
    raw = list(encode_video(originals, "h264", b_frames=2, gop=10))
    assert [p.pts for p in raw] != sorted(p.pts for p in raw)  # the encoder did reorder
    pkts = _packets(raw)
    dec = VideoDecoder("/cam/video")
    empty = 0
    frames: list[Frame] = []
    for p in pkts:
        got = [r for r in dec.push(p) if isinstance(r, Frame)]
        empty += not got
        frames += got
    at_end = [r for r in dec.flush() if isinstance(r, Frame)]
    assert empty > 0 and len(at_end) == empty  # the decoder held pictures back, and the flush gave them
    frames += at_end
    assert len(frames) == len(pkts)
    by_log = {p.log_time: p for p in pkts}
    # Presentation order: the capture stamps rise, while the packets' log times do not.
    assert [f.header_stamp for f in frames] == sorted(f.header_stamp for f in frames)
    assert [f.log_time for f in frames] != sorted(f.log_time for f in frames)
    for f in frames:
        assert by_log[f.log_time].stamp == f.header_stamp  # the picture's packet, not its neighbour's
        assert _nearest(f.image, originals) == (f.header_stamp - T0) // DT


def test_decoding_starts_at_the_first_keyframe() -> None:
    originals = _frames(16)
    pkts = _packets(list(encode_video(originals, "h264", gop=8)))
    frames, skips = _run(VideoDecoder("/cam/video"), pkts[3:])  # the recording started mid-GOP
    assert len(skips) == 5 and all("before the stream's first keyframe" in s for s in skips)
    assert [f.log_time for f in frames] == [p.log_time for p in pkts[8:]]
    assert all(_nearest(f.image, originals) == (f.header_stamp - T0) // DT for f in frames)


def test_a_cut_off_packet_is_skipped_and_decoding_resumes_at_the_next_keyframe() -> None:
    originals = _frames(24)
    raw = list(encode_video(originals, "h264", gop=8))
    assert [k for k, p in enumerate(raw) if p.keyframe] == [0, 8, 16]
    raw[3] = Packet(raw[3].data[: len(raw[3].data) // 2], False, raw[3].pts)
    pkts = _packets(raw)
    frames, skips = _run(VideoDecoder("/cam/video"), pkts)
    assert len(skips) == 5
    assert skips[0].startswith("/cam/video: damaged h264 packet (") and "resumes at the next keyframe" in skips[0]
    assert all("after a damaged packet, before the next keyframe" in s for s in skips[1:])
    assert [f.log_time for f in frames] == [p.log_time for p in pkts[:3] + pkts[8:]]
    assert all(_nearest(f.image, originals) == (f.header_stamp - T0) // DT for f in frames)


def test_a_size_change_mid_stream_gives_pictures_of_the_new_size() -> None:
    originals = _frames(6) + _frames(6, 64, 80)
    pkts = _packets(list(encode_video(originals, "h264", gop=30)))
    frames, skips = _run(VideoDecoder("/cam/video"), pkts)
    assert skips == []
    assert [f.image.shape[:2] for f in frames] == [(H, W)] * 6 + [(64, 80)] * 6
    assert all(_nearest(f.image, originals) == (f.header_stamp - T0) // DT for f in frames)


def test_an_unknown_format_is_a_skip_reason() -> None:
    pkts = _packets(list(encode_video(_frames(3), "h264")), "mjpeg-ish")
    frames, skips = _run(VideoDecoder("/cam/video"), pkts)
    assert frames == []
    assert skips == ["/cam/video: unknown video format 'mjpeg-ish' (pedlog decodes h264, h265, vp9, av1)"] * 3


def test_a_stream_that_never_reaches_a_keyframe_gives_nothing_and_holds_nothing() -> None:
    pkts = _packets(list(encode_video(_frames(40), "h264", gop=100)))[1:]  # its only keyframe lost
    dec = VideoDecoder("/cam/video")
    frames, skips = _run(dec, pkts)
    assert frames == [] and len(skips) == 39 and not dec.keyframe_seen


def test_packets_the_decoder_never_answers_are_not_held_for_ever() -> None:
    # A keyframe, then packets of garbage that parse as IDR slices: each is rejected or answered, none kept.
    pkts = _packets(list(encode_video(_frames(1), "h264")))
    dec = VideoDecoder("/cam/video")
    junk = b"\x00\x00\x01\x65" + bytes(range(256)) * 4
    for k in range(3 * MAX_PENDING):
        dec.push(VideoPacket("/cam/video", "h264", junk, T0 + (k + 1) * DT, T0, None))
        assert len(dec._pending) <= MAX_PENDING
    # A real keyframe after it still decodes, to its own packet.
    out = [r for r in dec.push(pkts[0]) if isinstance(r, Frame)]
    assert [f.log_time for f in out] == [pkts[0].log_time]


def test_describe_gives_the_codec_and_the_first_keyframes_size() -> None:
    pkts = _packets(list(encode_video(_frames(12, 64, 80), "h264", gop=5)))
    assert describe(iter(pkts[2:])) == ("h264", (80, 64), None)
    assert describe(iter(pkts[1:5])) == ("h264", None, "no h264 keyframe in its first 4 packets")
    assert describe(iter([])) == (None, None, "no messages")


def test_a_codec_without_a_decoder_says_so_on_every_packet(monkeypatch: pytest.MonkeyPatch) -> None:
    # A PyAV build without the decoder (FFmpeg built without it): the decoder's names are what is looked up.
    monkeypatch.setitem(video.DECODERS, "vp9", ("no-such-decoder",))
    pkts = _packets(list(encode_video(_frames(3), "vp9")), "vp9")
    dec = VideoDecoder("/cam/video")
    frames, skips = _run(dec, pkts)
    assert frames == [] and not dec.decodable
    assert skips == ["/cam/video: cannot decode vp9 video: this build of PyAV (FFmpeg) has no vp9 decoder"] * 3
