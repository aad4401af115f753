"""The log as a typed stream of items: what to copy to the output, and the camera frames to process (or why not).

One generator owns the reading, the one image decoder, the read-ahead thread (pedlog.pipeline.prefetch), the choice of
frames (--start / --end, --every, --max-frames) and the time-order rule, so the run's loop only dispatches. A camera
message becomes a CameraFrame or a SkippedFrame when it is chosen: inside the time range, the every-th of its camera's
messages there, and before its camera has had --max-frames frames. Any other is not decoded at all (it is still copied).
A video channel's packets go through its own decoder (pedlog.io.video) on the same thread: a packet may give no picture
yet or several, each labelled with the packet it came from, and the decoders are drained after the log's last record.
Every packet in the time range is decoded (later pictures need it); --every and --max-frames choose the pictures.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING

from pedlog.errors import DecodeError
from pedlog.io import decode
from pedlog.io.limits import READ_AHEAD_BYTES
from pedlog.io.source import LogSource, RawChunk
from pedlog.io.video import VideoDecoder, VideoSkip
from pedlog.pipeline.clock import Clock
from pedlog.pipeline.prefetch import Prefetcher
from pedlog.types import Frame


class _End:
    """The record after the log's last: the video decoders are flushed there."""


_END = _End()

if TYPE_CHECKING:  # the records as pedlog.io.source hands them over; the stream passes them on untouched
    from mcap.records import Channel, Message, Schema

    Record = RawChunk | tuple[Schema | None, Channel, Message] | _End


@dataclass(frozen=True, slots=True)
class CopyChunk:
    """An input chunk, for the output to copy verbatim (its messages come as items of their own)."""

    chunk: RawChunk


@dataclass(frozen=True, slots=True)
class CopyMessage:
    """An input message, for the output to copy on its own (the input's chunks are not copied verbatim)."""

    schema: Schema | None
    channel: Channel
    message: Message


@dataclass(frozen=True, slots=True)
class CameraFrame:
    """A decoded camera frame whose time advanced, to process; `time_ns` is its time by the run's time source."""

    channel_id: int
    frame: Frame
    time_ns: int


@dataclass(frozen=True, slots=True)
class SkippedFrame:
    """A camera message that gave no frame, and why (a DecodeError's line, or its time did not advance)."""

    channel_id: int
    reason: str


@dataclass(frozen=True, slots=True)
class Notice:
    """A one-line warning about a camera, for the run to print (a video stream whose first keyframe never came)."""

    channel_id: int
    line: str


StreamItem = CopyChunk | CopyMessage | CameraFrame | SkippedFrame | Notice
Taken = list[CameraFrame | SkippedFrame | Notice]


@dataclass(frozen=True)
class Selection:
    """Which camera messages are processed: log times in [start_ns, end_ns) (None: open), every `every`-th of each
    camera's messages in that range (the first one included), at most `max_frames` frames per camera."""

    start_ns: int | None = None
    end_ns: int | None = None
    every: int = 1
    max_frames: int | None = None

    def in_range(self, log_time: int) -> bool:
        """Tell whether a message's log time lies in the time range."""
        return (self.start_ns is None or log_time >= self.start_ns) and (self.end_ns is None or log_time < self.end_ns)


@dataclass
class _Camera:
    """What the stream keeps per camera: its kind, its messages seen and chosen, the frames it handed out."""

    kind: str
    position: int = 0  # messages of the camera so far: the frame's index, its position in the channel
    in_range: int = 0  # messages of the camera inside the time range so far: what --every counts
    frames: int = 0  # what --max-frames counts: frames handed out for processing, not messages decoded
    last_time: int | None = None
    video: VideoDecoder | None = None  # a video channel's decoder (pedlog.io.video), made at its first packet

    def chosen(self, log_time: int, sel: Selection) -> bool:
        """Count one message of this camera; tell whether it is to be decoded and processed."""
        self.position += 1
        if not sel.in_range(log_time):
            return False
        self.in_range += 1
        if (self.in_range - 1) % sel.every:
            return False
        return sel.max_frames is None or self.frames < sel.max_frames


def stream(
    src: LogSource,
    kinds: dict[int, str],
    *,
    chunks: bool,
    selection: Selection,
    time_source: str,
    prefetch: int,
    clock: Clock,
) -> Iterator[StreamItem]:
    """Yield the log as items, in the log's order: each camera message's copy (if any) before its frame.

    `kinds` maps each camera's channel id to its kind ('image', 'compressed_image', ...). With `chunks`, each input
    chunk comes first as a CopyChunk and no message is copied on its own. With `prefetch`, reading and decoding run
    that many items ahead on a worker thread; close the generator (contextlib.closing) to stop it at once on an error.
    `selection` says which camera messages are decoded and processed; the others are only copied.
    """
    cameras = {cid: _Camera(kind) for cid, kind in kinds.items()}
    decoder = decode.MessageDecoder()
    records = _ended(src.messages_and_chunks() if chunks else src.messages())

    def take(record: Record) -> Taken:
        if isinstance(record, _End):
            return _flush_videos(cameras, time_source, selection)
        if isinstance(record, RawChunk):
            return []
        schema, channel, message = record
        cam = cameras.get(channel.id)
        if cam is None:
            return []
        index = cam.position
        chosen = cam.chosen(message.log_time, selection)
        if cam.kind == decode.ChannelKind.COMPRESSED_VIDEO:
            # Every packet in the range is decoded, chosen or not: the pictures after it are predicted from it.
            full = selection.max_frames is not None and cam.frames >= selection.max_frames
            if full or not selection.in_range(message.log_time):
                return []
            return _video(decoder, cam, time_source, selection, (schema, channel, message), index, show=chosen)
        if not chosen:
            return []
        return [_frame(decoder, cam, time_source, schema, channel, message, index)]

    # Reading ahead pays only where there is decoding to overlap; otherwise the thread hand-off is pure overhead.
    if prefetch <= 0 or not kinds or selection.max_frames == 0:
        yield from _items(_inline(records, take, clock), chunks)
        return
    with Prefetcher(records, take, depth=prefetch, max_bytes=READ_AHEAD_BYTES, weigh=_weight) as pre:
        try:
            yield from _items(pre, chunks)
        finally:
            # Worker time, overlapping the network's: charged to read and decode as the inline path charges it.
            clock.add("read", pre.read_seconds)
            clock.add("decode", pre.work_seconds)


def _weight(record: Record, taken: Taken) -> int:
    """Return about the bytes a read-ahead item holds: its record's, and its decoded frames'."""
    if isinstance(record, RawChunk):
        n = len(record.body)
    elif isinstance(record, tuple):
        n = len(record[2].data)
    else:
        n = 0
    for got in taken:
        if isinstance(got, CameraFrame):
            n += got.frame.image.nbytes + len(got.frame.compressed or b"")
    return n


def _frame(
    decoder: decode.MessageDecoder, cam: _Camera, time_source: str, schema: Schema | None, channel: Channel,
    message: Message, index: int,
) -> CameraFrame | SkippedFrame:
    """Decode one camera message (the index-th of its channel) and hold it to the time-order rule: its time must
    advance on its camera."""
    try:
        obj = decoder.decode(schema, channel, message.data)
        frame = decode.frame_from(cam.kind, obj, channel.topic, message.log_time, message.publish_time, index)
    except DecodeError as err:
        return SkippedFrame(channel.id, str(err))
    return _admit(cam, channel.id, frame, time_source)


def _admit(cam: _Camera, channel_id: int, frame: Frame, time_source: str) -> CameraFrame | SkippedFrame:
    """Hold a decoded frame to the time-order rule: its time must advance on its camera."""
    t = frame.time(time_source)
    if cam.last_time is not None and t <= cam.last_time:
        return SkippedFrame(channel_id, f"{frame.topic}: {time_source} time did not advance (went backwards or repeated)")
    cam.last_time = t
    cam.frames += 1
    return CameraFrame(channel_id, frame, t)


def _video(
    decoder: decode.MessageDecoder, cam: _Camera, time_source: str, selection: Selection,
    record: tuple[Schema | None, Channel, Message], index: int, *, show: bool,
) -> Taken:
    """Feed one video packet to its channel's decoder; return the pictures that came out (of it or earlier ones)."""
    schema, channel, message = record
    try:
        obj = decoder.decode(schema, channel, message.data)
        pkt = decode.video_packet_from(obj, channel.topic, message.log_time, message.publish_time, index, show=show)
    except DecodeError as err:
        return [SkippedFrame(channel.id, str(err))] if show else []
    if cam.video is None:
        cam.video = VideoDecoder(channel.topic)
    return _video_items(cam, channel.id, cam.video.push(pkt), time_source, selection)


def _video_items(
    cam: _Camera, channel_id: int, results: list[Frame | VideoSkip], time_source: str, selection: Selection
) -> Taken:
    out: Taken = []
    for r in results:
        if isinstance(r, VideoSkip):
            out.append(SkippedFrame(channel_id, r.reason))
        elif selection.max_frames is None or cam.frames < selection.max_frames:  # past --max-frames: dropped
            out.append(_admit(cam, channel_id, r, time_source))
    return out


def _flush_videos(cameras: dict[int, _Camera], time_source: str, selection: Selection) -> Taken:
    """At the log's end: drain each video decoder, and warn of a stream whose first keyframe never came."""
    out: Taken = []
    for cid, cam in cameras.items():
        dec = cam.video
        if dec is None:
            continue
        out += _video_items(cam, cid, dec.flush(), time_source, selection)
        if not dec.keyframe_seen and dec.fmt is not None and dec.decodable:
            out.append(Notice(cid, f"pedlog: warning: {dec.topic}: no {dec.fmt} keyframe in its {dec.packets} packets; "
                                   "no frames from it (decoding starts at a keyframe)"))
    return out


def _ended(records: Iterable[Record]) -> Iterator[Record]:
    """Yield the records, then the end marker."""
    yield from records
    yield _END


def _inline(
    records: Iterable[Record], take: Callable[[Record], Taken], clock: Clock
) -> Iterator[tuple[Record, Taken]]:
    """Pair each record with its frame on this thread, as the Prefetcher does on its own."""
    it = iter(records)
    while True:
        with clock("read"):
            record = next(it, None)
        if record is None:
            return
        with clock("decode"):
            taken = take(record)
        yield record, taken


def _items(pairs: Iterable[tuple[Record, Taken]], chunks: bool) -> Iterator[StreamItem]:
    """Turn (record, frames) pairs into items: the copy first (a chunk, or a message when chunks are not copied)."""
    for record, taken in pairs:
        if isinstance(record, RawChunk):
            yield CopyChunk(record)
        elif not chunks and not isinstance(record, _End):
            yield CopyMessage(*record)
        yield from taken
