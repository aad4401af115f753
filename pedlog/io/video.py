"""Camera streams stored as video (foxglove.CompressedVideo: H.264, H.265, VP9, AV1): one decoder per channel.

A CompressedVideo message holds one encoded picture (annex B for H.264 / H.265, the low-overhead OBU format for AV1).
PyAV (FFmpeg) decodes it; this module adds what a log needs around the decoder:

- decoding starts at the stream's first keyframe (told from the bitstream itself, below); packets before it give a
  skip reason;
- the decoder may hold pictures back (B-frames, reordering): each packet goes in with its own number as pts, and the
  picture that comes out carries it, so every picture is matched to the packet (log time, header stamp) it came from;
- a packet the decoder rejects (cut off, corrupt: FFmpeg's err_detect=explode turns concealment into an error) is
  skipped and counted, and so are the packets after it until the next keyframe, where decoding resumes;
- flush() at the channel's end drains the pictures still held;
- memory is bounded: at most MAX_PENDING packets wait for their picture, the decoder keeps its own reference frames
  (a few, by the codec's rules), and pictures are handed out as they come, never queued here.

PyAV is imported on first use, so that reading other logs does not pay its start-up.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from pedlog.io.pixels import MAX_PIXELS
from pedlog.types import Frame

# The `format` strings of foxglove.CompressedVideo, and FFmpeg's decoders for each, most preferred first (FFmpeg's
# own "av1" decoder needs a hardware accelerator; libdav1d is the software one PyAV's wheels ship).
DECODERS = {"h264": ("h264",), "h265": ("hevc",), "vp9": ("vp9", "libvpx-vp9"), "av1": ("libdav1d", "libaom-av1", "av1")}
VIDEO_FORMATS = tuple(DECODERS)
_ALIASES = {"hevc": "h265", "avc": "h264", "h.264": "h264", "h.265": "h265"}
# Packets that may wait for their picture: more than any codec's reorder depth (H.264 / H.265 hold at most 16).
MAX_PENDING = 32


def video_format(fmt: str) -> str | None:
    """Return the video format a CompressedVideo `format` names ('h264', 'h265', 'vp9', 'av1'), None when unknown."""
    f = fmt.strip().lower()
    f = _ALIASES.get(f, f)
    return f if f in DECODERS else None


@dataclass(frozen=True, slots=True)
class VideoPacket:
    """One CompressedVideo message: its format, encoded bytes and times (ns; `stamp` is the message's timestamp).

    `index` is its position in the channel (the picture's Frame.index); a packet with `show` False is decoded only
    for the pictures predicted from it: its own picture, and why it gave none, are not handed out.
    """

    topic: str
    fmt: str
    data: bytes
    log_time: int
    publish_time: int
    stamp: int | None
    frame_id: str = ""
    index: int = 0
    show: bool = True


# ---------------------------------------------------------------------------------------------------------------------
# Keyframes, from the bitstream


def _nal_types(data: bytes, shift: int, mask: int) -> list[int]:
    """Return the NAL unit types of an annex B access unit (start codes 00 00 01, and 00 00 00 01)."""
    types = []
    i = data.find(b"\x00\x00\x01")
    while i >= 0 and i + 3 < len(data):
        types.append((data[i + 3] >> shift) & mask)
        i = data.find(b"\x00\x00\x01", i + 3)
    return types


def _leb128(data: bytes, i: int) -> tuple[int, int]:
    value = 0
    for k in range(8):
        if i >= len(data):
            return -1, i
        byte = data[i]
        i += 1
        value |= (byte & 0x7F) << (7 * k)
        if not byte & 0x80:
            break
    return value, i


def _av1_keyframe(data: bytes) -> bool:
    """Say whether an AV1 temporal unit (low-overhead format) holds a sequence header and a key frame."""
    i, seq_reduced, frame_key = 0, None, False
    while i < len(data):
        header = data[i]
        obu_type, has_ext, has_size = (header >> 3) & 0xF, bool(header & 4), bool(header & 2)
        i += 2 if has_ext else 1
        if has_size:
            size, i = _leb128(data, i)
            if size < 0:
                return False
        else:
            size = len(data) - i
        payload = data[i : i + size]
        i += size
        if obu_type == 1 and payload:  # sequence header: seq_profile (3), still_picture (1), reduced_still_picture_header (1)
            seq_reduced = bool(payload[0] & 0x08)
        elif obu_type in (3, 6) and payload:  # frame header / frame: show_existing_frame (1), frame_type (2)
            first = payload[0]
            frame_key = frame_key or (not first & 0x80 and (first >> 5) & 3 == 0)
    return seq_reduced is not None and (seq_reduced or frame_key)


def _vp9_keyframe(data: bytes) -> bool:
    """Say whether a VP9 frame is a key frame (its uncompressed header's frame_type is 0)."""
    if not data:
        return False
    bits = data[0]
    if bits >> 6 != 0b10:  # frame_marker
        return False
    profile = ((bits >> 5) & 1) | (((bits >> 4) & 1) << 1)
    pos = 3 if profile == 3 else 4  # profile 3 has a reserved bit first; pos: bits left before show_existing_frame
    show_existing = (bits >> (pos - 1)) & 1
    frame_type = (bits >> (pos - 2)) & 1
    return not show_existing and frame_type == 0


def is_keyframe(fmt: str, data: bytes) -> bool:
    """Say whether a packet of video format `fmt` starts a stream: H.264 IDR, H.265 IRAP, VP9 / AV1 key frame."""
    if fmt == "h264":
        return 5 in _nal_types(data, 0, 0x1F)
    if fmt == "h265":
        return any(16 <= t <= 21 for t in _nal_types(data, 1, 0x3F))
    if fmt == "vp9":
        return _vp9_keyframe(data)
    if fmt == "av1":
        return _av1_keyframe(data)
    return False


# ---------------------------------------------------------------------------------------------------------------------
# Decoding


@dataclass(frozen=True, slots=True)
class VideoSkip:
    """A packet that gave no picture, and why."""

    reason: str


def _skip(pkt: VideoPacket, reason: str) -> list[Frame | VideoSkip]:
    """Return the skip of a packet, or nothing for one decoded only for the pictures after it."""
    return [VideoSkip(reason)] if pkt.show else []


def _one_line(err: BaseException) -> str:
    return " ".join(str(err).split())[:160] or type(err).__name__


def open_decoder(fmt: str) -> Any:
    """Return a PyAV decoder for video format `fmt`; raise LookupError naming the format when none is available."""
    import av

    for name in DECODERS[fmt]:
        try:
            cc = av.CodecContext.create(name, "r")
        except (av.error.FFmpegError, ValueError, av.codec.codec.UnknownCodecError):
            continue
        # One thread: no frame-threading delay, and the network has the other cores. err_detect=explode makes a
        # damaged packet an error instead of a concealed picture; max_pixels bounds what a hostile header allocates.
        cc.thread_count = 1
        cc.options = {"err_detect": "explode", "max_pixels": str(MAX_PIXELS)}
        return cc
    msg = f"this build of PyAV (FFmpeg) has no {fmt} decoder"
    raise LookupError(msg)


class VideoDecoder:
    """Decode one video channel's packets into Frames, each matched to the packet it came from."""

    def __init__(self, topic: str) -> None:
        self.topic = topic
        self.fmt: str | None = None
        self.keyframe_seen = False
        self.packets = 0
        self._cc: Any = None
        self._broken: str | None = None  # why this channel's stream cannot be decoded at all
        self._waiting = True  # for a keyframe: at the start, and after a damaged packet
        self._pending: OrderedDict[int, VideoPacket] = OrderedDict()
        self._next_pts = 0

    @property
    def decodable(self) -> bool:
        """Say whether this build of FFmpeg has a decoder for the channel's format (its skips say so otherwise)."""
        return self._broken is None

    def push(self, pkt: VideoPacket) -> list[Frame | VideoSkip]:
        """Decode one packet; return the pictures that came out (of this or earlier packets) and the skips."""
        self.packets += 1
        fmt = video_format(pkt.fmt)
        if fmt is None:
            supported = ", ".join(VIDEO_FORMATS)
            return _skip(pkt, f"{self.topic}: unknown video format {pkt.fmt!r} (pedlog decodes {supported})")
        out: list[Frame | VideoSkip] = []
        if fmt != self.fmt:  # the first packet, or the stream switched codecs: a new decoder, from a keyframe
            out += self.flush()
            self.fmt, self._cc, self._broken, self._waiting = fmt, None, None, True
            try:
                self._cc = open_decoder(fmt)
            except LookupError as err:
                self._broken = f"{self.topic}: cannot decode {fmt} video: {err}"
        if self._broken is not None:
            return [*out, *_skip(pkt, self._broken)]
        key = is_keyframe(fmt, pkt.data)
        if self._waiting and not key:
            why = ("before the stream's first keyframe (decoding starts there)" if not self.keyframe_seen
                   else "after a damaged packet, before the next keyframe (decoding resumes there)")
            return [*out, *_skip(pkt, f"{self.topic}: {fmt} packet {why}")]
        if key:
            self.keyframe_seen = True
            self._waiting = False
        return out + self._decode(pkt)

    def _decode(self, pkt: VideoPacket) -> list[Frame | VideoSkip]:
        import av

        pts = self._next_pts
        self._next_pts += 1
        self._pending[pts] = pkt
        out: list[Frame | VideoSkip] = []
        av_pkt = av.Packet(pkt.data)
        av_pkt.pts = av_pkt.dts = pts
        try:
            pictures = self._cc.decode(av_pkt)
        except (av.error.FFmpegError, ValueError) as err:
            self._pending.pop(pts, None)
            self._waiting = True
            why = f"damaged {self.fmt} packet ({_one_line(err)}); decoding resumes at the next keyframe"
            return _skip(pkt, f"{self.topic}: {why}")
        out += self._pictures(pictures)
        while len(self._pending) > MAX_PENDING:  # packets the decoder never answered: not held for ever
            _, lost = self._pending.popitem(last=False)
            out += _skip(lost, f"{self.topic}: the {self.fmt} decoder gave no picture for the packet")
        return out

    def _pictures(self, pictures: list[Any]) -> list[Frame | VideoSkip]:
        out: list[Frame | VideoSkip] = []
        for pic in pictures:
            pkt = self._pending.pop(pic.pts, None) if pic.pts is not None else None
            if pkt is None:  # a picture no pending packet claims (the decoder invented its pts): nothing to label it
                continue
            if pic.is_corrupt:
                self._waiting = True
                out += _skip(pkt, f"{self.topic}: damaged {self.fmt} picture; decoding resumes at the next keyframe")
                continue
            if not pkt.show:  # decoded for the pictures after it only
                continue
            image = pic.to_ndarray(format="rgb24")
            out.append(Frame(self.topic, image, pkt.log_time, pkt.publish_time, pkt.stamp, pkt.frame_id,
                             encoding=self.fmt or "", compressed=pkt.data, index=pkt.index))
        return out

    def flush(self) -> list[Frame | VideoSkip]:
        """Drain the pictures the decoder still holds (at the channel's end, or before a new decoder)."""
        if self._cc is None:
            return []
        import av

        try:
            out = self._pictures(self._cc.decode(None))
        except (av.error.FFmpegError, ValueError) as err:
            out = [VideoSkip(f"{self.topic}: damaged {self.fmt} packet at the stream's end ({_one_line(err)})")]
        for lost in self._pending.values():
            out += _skip(lost, f"{self.topic}: the {self.fmt} decoder gave no picture for the packet")
        self._pending.clear()
        self._cc = None
        return out


INFO_PACKETS = 1000  # packets `pedlog info` looks through for a stream's first keyframe


def describe(packets: Iterable[VideoPacket], limit: int = INFO_PACKETS) -> tuple[str | None, tuple[int, int] | None, str | None]:
    """Return (format, (width, height) from the first keyframe, problem or None) of a channel's first packets."""
    fmt: str | None = None
    n = 0
    for n, pkt in enumerate(packets, 1):
        fmt = video_format(pkt.fmt)
        if fmt is None:
            return pkt.fmt, None, f"unknown video format {pkt.fmt!r} (pedlog decodes {', '.join(VIDEO_FORMATS)})"
        if is_keyframe(fmt, pkt.data):
            size = first_keyframe_size(fmt, pkt.data)
            return fmt, size, None if size else f"its first {fmt} keyframe (packet {n}) does not decode"
        if n >= limit:
            break
    if n == 0:
        return None, None, "no messages"
    return fmt, None, f"no {fmt} keyframe in its first {n} packets"


def first_keyframe_size(fmt: str, data: bytes) -> tuple[int, int] | None:
    """Return (width, height) of a keyframe packet by decoding it alone, None when it does not decode."""
    import av

    try:
        cc = open_decoder(fmt)
        pkt = av.Packet(data)
        pkt.pts = 0
        pictures = [*cc.decode(pkt), *cc.decode(None)]
    except (LookupError, av.error.FFmpegError, ValueError):
        return None
    return (pictures[0].width, pictures[0].height) if pictures else None


__all__ = [
    "VIDEO_FORMATS", "VideoDecoder", "VideoPacket", "VideoSkip", "describe", "first_keyframe_size", "is_keyframe",
    "video_format",
]
