"""Raw MCAP messages -> pedlog types (Frame, CameraModel, Transform); the only image-codec and message-decoder user."""

from __future__ import annotations

import base64
import contextlib
import io
import json
import logging
import os
import re
import struct
import threading
from collections.abc import Callable, Iterator
from typing import Any

import cv2
import numpy as np
from mcap.records import Channel, Schema
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory
from mcap_ros1.decoder import DecoderFactory as Ros1DecoderFactory
from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory

from pedlog.errors import DecodeError
from pedlog.types import CameraModel, Frame, Transform

# Resource limits, checked before any pixel buffer is allocated: a 16k x 6k frame is the largest real camera we expect.
MAX_SIDE = 16384
MAX_PIXELS = 100_000_000

KINDS = ("image", "compressed_image", "camera_info", "tf")

# genpy (mcap_ros1's vendored ROS 1 decoder) logs an error on logger "rosout" when a string field is not UTF-8; with
# no handler configured anywhere, logging's last-resort handler prints it on stderr, an extra line beside pedlog's
# own. A NullHandler keeps it off stderr; an application that configures logging still receives it through the root.
logging.getLogger("rosout").addHandler(logging.NullHandler())

_ROS_KINDS = {
    "sensor_msgs/Image": "image",
    "sensor_msgs/CompressedImage": "compressed_image",
    "sensor_msgs/CameraInfo": "camera_info",
    "tf2_msgs/TFMessage": "tf",
    "tf/tfMessage": "tf",
}
_FOXGLOVE_KINDS = {
    "foxglove.RawImage": "image",
    "foxglove.CompressedImage": "compressed_image",
    "foxglove.CameraCalibration": "camera_info",
    "foxglove.FrameTransform": "tf",
    "foxglove.FrameTransforms": "tf",
}


def _ros_name(schema_name: str) -> str:
    # ROS 2 writes "pkg/msg/Type", ROS 1 "pkg/Type"; compare both in the ROS 1 spelling.
    return schema_name.replace("/msg/", "/")


def classify(schema_name: str, message_encoding: str) -> str | None:
    """Return "image", "compressed_image", "camera_info", "tf" or None for a channel's schema and encoding."""
    if message_encoding in ("cdr", "ros1"):
        return _ROS_KINDS.get(_ros_name(schema_name))
    if message_encoding in ("protobuf", "json"):
        return _FOXGLOVE_KINDS.get(schema_name)
    return None


# ---------------------------------------------------------------------------------------------------------------------
# Message decoding


class MessageDecoder:
    """Decode raw message bytes of one log, caching one decoder per channel (and one per distinct schema)."""

    def __init__(self) -> None:
        self._by_channel: dict[tuple[Any, ...], Callable[[bytes], Any]] = {}
        # Keyed by schema content, not id: ids are only unique within one file, and a decoder may see several.
        self._by_schema: dict[tuple[str, str, str, bytes], Callable[[bytes], Any]] = {}

    def decode(self, schema: Schema | None, channel: Channel, data: bytes) -> Any:
        """Return the decoded message (ROS / protobuf object, or a dict for JSON); raise DecodeError naming the topic."""
        # Enough of the channel and schema that a decoder reused on another file cannot pick a stale entry.
        key = (channel.id, channel.topic, channel.message_encoding, channel.schema_id)
        if schema is not None:
            key += (schema.name, schema.encoding, len(schema.data))
        fn = self._by_channel.get(key)
        if fn is None:
            fn = self._decoder_for(schema, channel)
            self._by_channel[key] = fn
        try:
            return fn(data)
        except Exception as err:  # the decoder libraries raise anything from struct.error to IndexError
            msg = f"{channel.topic}: cannot decode message ({type(err).__name__}: {_one_line(err)})"
            raise DecodeError(msg) from err

    __call__ = decode

    def _decoder_for(self, schema: Schema | None, channel: Channel) -> Callable[[bytes], Any]:
        enc = channel.message_encoding
        if enc == "json":
            return _json_loads
        if schema is None:
            msg = f"{channel.topic}: message encoding {enc!r} needs a schema, but the channel has none"
            raise DecodeError(msg)
        skey = (enc, schema.encoding, schema.name, bytes(schema.data))
        fn = self._by_schema.get(skey)
        if fn is not None:
            return fn
        factories = {"cdr": Ros2DecoderFactory, "ros1": Ros1DecoderFactory, "protobuf": ProtobufDecoderFactory}
        factory_cls = factories.get(enc)
        if factory_cls is None:
            msg = f"{channel.topic}: unsupported message encoding {enc!r} (supported: cdr, ros1, protobuf, json)"
            raise DecodeError(msg)
        chatter = io.StringIO()
        try:
            # mcap_ros2's vendored rosidl parser prints "Error processing ..." / "Error with: ..." to sys.stderr
            # before it raises; pedlog reports one line of its own, so the parsers' output is captured, not shown.
            with contextlib.redirect_stderr(chatter), contextlib.redirect_stdout(chatter):
                # A fresh factory per schema: the factories cache by schema id, which another file may reuse.
                fn = factory_cls().decoder_for(enc, schema)
        except Exception as err:
            msg = f"{channel.topic}: cannot parse schema {schema.name!r} ({type(err).__name__}: {_one_line(err)})"
            raise DecodeError(msg) from err
        if fn is None:
            msg = (
                f"{channel.topic}: schema {schema.name!r} has encoding {schema.encoding!r}, "
                f"which does not match message encoding {enc!r}"
            )
            raise DecodeError(msg)
        self._by_schema[skey] = fn
        return fn


def _json_loads(data: bytes) -> Any:
    return json.loads(data)


def _one_line(err: BaseException) -> str:
    return " ".join(str(err).split())[:200] or "no detail"


# ---------------------------------------------------------------------------------------------------------------------
# Field access shared by ROS 1 (genpy), ROS 2 (mcap_ros2), protobuf and JSON (dict) messages


def _get(obj: Any, *names: str, default: Any = None) -> Any:
    """Return the first of `names` present on obj (attribute or dict key)."""
    for name in names:
        if isinstance(obj, dict):
            if name in obj:
                return obj[name]
        elif hasattr(obj, name):
            return getattr(obj, name)
    return default


def _has(obj: Any, name: str) -> bool:
    """Say whether a (sub)message field is set; protobuf reports unset messages through HasField."""
    if isinstance(obj, dict):
        return obj.get(name) is not None
    has_field = getattr(obj, "HasField", None)
    if has_field is not None:
        try:
            return bool(has_field(name))
        except ValueError:  # not a message field
            return hasattr(obj, name)
    return getattr(obj, name, None) is not None


def _stamp_ns(stamp: Any) -> int | None:
    """Return a ROS 1 / ROS 2 / protobuf / JSON time as ns, or None when unset (all zero)."""
    if stamp is None:
        return None
    sec = _get(stamp, "sec", "secs", "seconds", default=0)
    nsec = _get(stamp, "nanosec", "nsecs", "nsec", "nanos", default=0)
    try:
        ns = int(sec) * 1_000_000_000 + int(nsec)
    except (TypeError, ValueError):
        return None
    # Drivers that never set the stamp leave it zero; treat that as "no header time" rather than 1970.
    return ns or None


def _header(obj: Any) -> tuple[int | None, str]:
    """Return (stamp ns or None, frame_id) from a ROS header or foxglove timestamp/frame_id."""
    header = _get(obj, "header")
    if header is not None:
        return _stamp_ns(_get(header, "stamp")), str(_get(header, "frame_id", default="") or "")
    stamp = _get(obj, "timestamp") if _has(obj, "timestamp") else None
    return _stamp_ns(stamp), str(_get(obj, "frame_id", default="") or "")


def _bytes_field(obj: Any, topic: str, name: str = "data") -> bytes | memoryview:
    """Return a bytes field; JSON carries it base64-encoded (Foxglove's schemas: contentEncoding base64)."""
    value = _get(obj, name)
    if value is None:
        msg = f"{topic}: field '{name}' is missing"
        raise DecodeError(msg)
    if isinstance(value, str):
        try:
            return base64.b64decode(value, validate=True)
        except ValueError as err:
            msg = f"{topic}: field '{name}' is not valid base64 ({_one_line(err)})"
            raise DecodeError(msg) from err
    if isinstance(value, (bytes, bytearray, memoryview)):
        return value
    if isinstance(value, (list, tuple)):  # genpy can hand back uint8[] as a list when the msg says int8[]
        return bytes(value)
    msg = f"{topic}: field '{name}' has type {type(value).__name__}, expected bytes"
    raise DecodeError(msg)


def _int_field(obj: Any, topic: str, name: str) -> int:
    value = _get(obj, name)
    if value is None:
        msg = f"{topic}: field '{name}' is missing"
        raise DecodeError(msg)
    try:
        return int(value)
    except (TypeError, ValueError) as err:
        msg = f"{topic}: field '{name}' is not an integer ({value!r})"
        raise DecodeError(msg) from err


def _check_size(topic: str, width: int, height: int, what: str) -> None:
    """Refuse absurd dimensions before any buffer of that size exists."""
    if width <= 0 or height <= 0:
        msg = f"{topic}: {what} has empty size {width}x{height}"
        raise DecodeError(msg)
    if width > MAX_SIDE or height > MAX_SIDE or width * height > MAX_PIXELS:
        msg = (
            f"{topic}: {what} claims {width}x{height} pixels, over pedlog's limit "
            f"({MAX_SIDE} per side, {MAX_PIXELS // 1_000_000} million in all); refusing to allocate it"
        )
        raise DecodeError(msg)


# ---------------------------------------------------------------------------------------------------------------------
# Raw images

# Other names for the same layouts (OpenCV type names, foxglove's synonyms).
_ALIASES = {
    "8UC1": "mono8",
    "8UC3": "bgr8",
    "8UC4": "bgra8",
    "16UC1": "mono16",
    "uyvy": "yuv422",
    "yuyv": "yuv422_yuy2",
}
_BAYER = {
    # ROS names the 2x2 pattern from the top-left pixel; OpenCV names it from the second row, second column.
    "bayer_rggb8": cv2.COLOR_BayerBG2RGB,
    "bayer_bggr8": cv2.COLOR_BayerRG2RGB,
    "bayer_gbrg8": cv2.COLOR_BayerGR2RGB,
    "bayer_grbg8": cv2.COLOR_BayerGB2RGB,
}
_BPP = {  # bytes per pixel of each encoding _raw_to_rgb converts
    "rgb8": 3,
    "bgr8": 3,
    "rgba8": 4,
    "bgra8": 4,
    "mono8": 1,
    "mono16": 2,
    "32FC1": 4,
    "yuv422": 2,
    "yuv422_yuy2": 2,
    **dict.fromkeys(_BAYER, 1),
}
RAW_ENCODINGS = tuple(_BPP) + tuple(_ALIASES)


def _raw_to_rgb(rows: np.ndarray, width: int, height: int, enc: str, bigendian: bool) -> np.ndarray:
    """Convert (H, W*bpp) uint8 rows (maybe a strided view) to a new (H, W, 3) uint8 RGB array."""
    if enc == "rgb8":
        return rows.reshape(height, width, 3)  # a view; decode_raw copies it
    if enc == "bgr8":
        return cv2.cvtColor(rows.reshape(height, width, 3), cv2.COLOR_BGR2RGB)
    if enc == "rgba8":
        return cv2.cvtColor(rows.reshape(height, width, 4), cv2.COLOR_RGBA2RGB)
    if enc == "bgra8":
        return cv2.cvtColor(rows.reshape(height, width, 4), cv2.COLOR_BGRA2RGB)
    if enc == "mono8":
        return cv2.cvtColor(np.ascontiguousarray(rows), cv2.COLOR_GRAY2RGB)
    if enc == "mono16":
        mono = np.ascontiguousarray(rows).view(">u2" if bigendian else "<u2")
        # Fixed shift, not per-frame min/max: brightness must not flicker from frame to frame.
        return cv2.cvtColor((mono >> 8).astype(np.uint8), cv2.COLOR_GRAY2RGB)
    if enc == "32FC1":
        mono = np.ascontiguousarray(rows).view(">f4" if bigendian else "<f4")
        gray = np.clip(np.nan_to_num(mono, nan=0.0) * 255.0 + 0.5, 0, 255).astype(np.uint8)
        return cv2.cvtColor(gray, cv2.COLOR_GRAY2RGB)
    if enc in _BAYER:
        return cv2.cvtColor(np.ascontiguousarray(rows), _BAYER[enc])
    if enc == "yuv422":
        return cv2.cvtColor(np.ascontiguousarray(rows).reshape(height, width, 2), cv2.COLOR_YUV2RGB_UYVY)
    if enc == "yuv422_yuy2":
        return cv2.cvtColor(np.ascontiguousarray(rows).reshape(height, width, 2), cv2.COLOR_YUV2RGB_YUY2)
    raise AssertionError(enc)  # _BPP and this function list the same encodings


def decode_raw(
    data: bytes | memoryview,
    width: int,
    height: int,
    step: int,
    encoding: str,
    *,
    bigendian: bool = False,
    topic: str = "",
) -> np.ndarray:
    """Turn raw pixel bytes of a sensor_msgs/Image or foxglove.RawImage into an (H, W, 3) uint8 RGB array."""
    enc = _ALIASES.get(encoding, encoding)
    bpp = _BPP.get(enc)
    if bpp is None:
        supported = ", ".join(RAW_ENCODINGS)
        msg = f"{topic}: field 'encoding' is {encoding!r}, which pedlog cannot decode (supported: {supported})"
        raise DecodeError(msg)
    _check_size(topic, width, height, "image")
    if enc.startswith("yuv422") and width % 2:
        msg = f"{topic}: field 'width' is {width}, but {encoding} packs pixel pairs and needs an even width"
        raise DecodeError(msg)
    if enc in _BAYER and (width % 2 or height % 2):
        msg = f"{topic}: image is {width}x{height}, but {encoding} needs an even width and height"
        raise DecodeError(msg)
    row = width * bpp
    if step < row:
        msg = f"{topic}: field 'step' is {step}, less than width*bytes_per_pixel = {width}*{bpp} = {row} for {encoding}"
        raise DecodeError(msg)
    if len(data) != step * height:
        msg = f"{topic}: field 'data' has {len(data)} bytes, expected height*step = {height}*{step} = {step * height}"
        raise DecodeError(msg)
    buf = np.frombuffer(data, dtype=np.uint8).reshape(height, step)
    rows = buf[:, :row] if step != row else buf
    rgb = _raw_to_rgb(rows, width, height, enc, bigendian)
    if (
        not rgb.flags.writeable or not rgb.flags.c_contiguous
    ):  # a view on the message bytes: give the frame its own copy
        rgb = np.array(rgb, copy=True, order="C")
    return rgb


# ---------------------------------------------------------------------------------------------------------------------
# Compressed images

_JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}  # start-of-frame markers (DHT, JPG, DAC excluded)


def jpeg_size(data: bytes | memoryview) -> tuple[int, int] | None:
    """Return (width, height) from a JPEG's SOF segment, or None when the header is damaged or lacks one."""
    mv = memoryview(data)
    n = len(mv)
    if n < 4 or mv[0] != 0xFF or mv[1] != 0xD8:
        return None
    i = 2
    while i + 4 <= n:
        if mv[i] != 0xFF:
            return None
        marker = mv[i + 1]
        if marker == 0xFF:  # fill byte before a marker
            i += 1
            continue
        if marker in (0x01, 0xD8) or 0xD0 <= marker <= 0xD7:  # markers without a length
            i += 2
            continue
        if marker in (0xD9, 0xDA):  # end of image / start of scan before any SOF
            return None
        (length,) = struct.unpack_from(">H", mv, i + 2)
        if length < 2:
            return None
        if marker in _JPEG_SOF:
            if i + 9 > n or length < 7:
                return None
            height, width = struct.unpack_from(">HH", mv, i + 5)
            return width, height
        i += 2 + length
    return None


def png_size(data: bytes | memoryview) -> tuple[int, int] | None:
    """Return (width, height) from a PNG's IHDR chunk, or None when the signature or IHDR is missing."""
    mv = memoryview(data)
    if len(mv) < 24 or bytes(mv[:8]) != b"\x89PNG\r\n\x1a\n" or bytes(mv[12:16]) != b"IHDR":
        return None
    width, height = struct.unpack_from(">II", mv, 16)
    return width, height


def compressed_kind(fmt: str) -> tuple[str, bool] | None:
    """Return ("jpeg" | "png", stored_as_rgb) from a CompressedImage format string, or None when unsupported.

    Accepts rosbag2 / image_transport strings ("rgb8; jpeg compressed bgr8", "mono8; png compressed mono8") and
    plain ones ("jpeg", "jpg", "png"). stored_as_rgb is True when the producer compressed RGB-ordered pixels
    ("... compressed rgb8"), so the decoder must not swap channels.
    """
    f = fmt.strip().lower()
    if "compresseddepth" in f:  # a 12-byte depth header precedes the PNG; not a camera image
        return None
    m = re.search(r"\b(jpeg|jpg|png)\b", f)
    if m is None:
        return None
    kind = "png" if m.group(1) == "png" else "jpeg"
    stored = re.search(r"compressed\s+(\w+)", f)
    stored_as_rgb = bool(stored and stored.group(1).startswith("rgb"))
    return kind, stored_as_rgb


# Held while fd 2 points at /dev/null. fd 2 belongs to the whole process: two threads silencing it at once could
# restore each other's /dev/null for good, and a line written to stderr meanwhile would vanish. Decoding may run on
# pedlog.pipeline.prefetch's worker thread, so whoever writes to stderr during a run (the pipeline's progress lines) takes it.
STDERR_LOCK = threading.Lock()


@contextlib.contextmanager
def _fd2_silenced() -> Iterator[None]:
    """Point file descriptor 2 at /dev/null meanwhile: libjpeg and libpng print warnings there from C code.

    pedlog reports a damaged image as one DecodeError line in the run's summary; libjpeg's "Corrupt JPEG data: ..."
    lines beside it would break the one-line rule. Three syscalls per image; the caller holds STDERR_LOCK.
    """
    try:
        saved = os.dup(2)
    except OSError:  # no stderr at all: nothing to silence
        yield
        return
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        try:
            os.dup2(devnull, 2)
        finally:
            os.close(devnull)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def _imdecode_quietly(data: bytes | memoryview) -> np.ndarray | None:
    """Return cv2.imdecode's image, with OpenCV's log and libjpeg / libpng's warnings on fd 2 off meanwhile.

    A damaged image makes these libraries print on stderr beside pedlog's one-line report; the DecodeError says it.
    """
    log = cv2.utils.logging
    with STDERR_LOCK:  # OpenCV's log level is process-wide too
        level = log.getLogLevel()
        log.setLogLevel(log.LOG_LEVEL_SILENT)
        try:
            with _fd2_silenced():
                return cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
        finally:
            log.setLogLevel(level)


def decode_compressed(data: bytes | memoryview, fmt: str, *, topic: str = "") -> tuple[np.ndarray, str]:
    """Decode JPEG / PNG bytes into an (H, W, 3) uint8 RGB array; return it and "jpeg" or "png"."""
    parsed = compressed_kind(fmt)
    if parsed is None:
        msg = f"{topic}: field 'format' is {fmt!r}, which pedlog cannot decode (supported: jpeg, png)"
        raise DecodeError(msg)
    kind, stored_as_rgb = parsed
    size = jpeg_size(data) if kind == "jpeg" else png_size(data)
    if size is None:
        msg = f"{topic}: field 'data' is not a valid {kind.upper()} (damaged or missing header, {len(data)} bytes)"
        raise DecodeError(msg)
    width, height = size
    _check_size(topic, width, height, f"{kind.upper()} header")
    if kind == "jpeg":
        # libjpeg fills a truncated image with grey and only warns, so require an end-of-image marker after the last
        # start-of-scan. Neither marker can occur inside entropy-coded data (0xFF is always stuffed), an EXIF
        # thumbnail's markers come before the main scan, and zero padding after EOI (UVC MJPEG buffers) is fine.
        raw = data if isinstance(data, bytes) else bytes(data)
        sos = raw.rfind(b"\xff\xda")
        if sos < 0 or raw.rfind(b"\xff\xd9") < sos:
            msg = f"{topic}: field 'data' is a truncated JPEG (no scan or no end-of-image marker after it, {len(data)} bytes)"
            raise DecodeError(msg)
    img = _imdecode_quietly(data)
    if img is None or img.shape[0] != height or img.shape[1] != width:
        msg = f"{topic}: field 'data' is a corrupt {kind.upper()} ({len(data)} bytes, header says {width}x{height})"
        raise DecodeError(msg)
    if img.dtype == np.uint16:  # 16-bit PNG: same fixed scaling as mono16
        img = (img >> 8).astype(np.uint8)
    elif img.dtype != np.uint8:
        msg = f"{topic}: {kind.upper()} has {img.dtype} pixels, expected 8 or 16 bit"
        raise DecodeError(msg)
    if img.ndim == 2 or img.shape[2] == 1:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2RGB), kind
    if img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_RGBA2RGB if stored_as_rgb else cv2.COLOR_BGRA2RGB), kind
    return (np.ascontiguousarray(img) if stored_as_rgb else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)), kind


# ---------------------------------------------------------------------------------------------------------------------
# Public per-kind conversions


def frame_from(kind: str, obj: Any, topic: str, log_time: int, publish_time: int, index: int) -> Frame:
    """Turn a decoded image message ("image" or "compressed_image") into a Frame with RGB uint8 (H, W, 3) pixels."""
    stamp, frame_id = _header(obj)
    if kind == "image":
        width = _int_field(obj, topic, "width")
        height = _int_field(obj, topic, "height")
        _check_size(topic, width, height, "image")  # before touching (and for JSON, base64-decoding) the data
        encoding = str(_get(obj, "encoding", default="") or "")
        step = _int_field(obj, topic, "step")
        bigendian = bool(_get(obj, "is_bigendian", default=0))
        data = _bytes_field(obj, topic)
        image = decode_raw(data, width, height, step, encoding, bigendian=bigendian, topic=topic)
        return Frame(topic, image, log_time, publish_time, stamp, frame_id, encoding=encoding, index=index)
    if kind == "compressed_image":
        fmt = str(_get(obj, "format", default="") or "")
        data = _bytes_field(obj, topic)
        image, enc = decode_compressed(data, fmt, topic=topic)
        return Frame(topic, image, log_time, publish_time, stamp, frame_id, enc, compressed=bytes(data), index=index)
    msg = f"{topic}: frame_from got kind {kind!r}; expected 'image' or 'compressed_image'"
    raise DecodeError(msg)


def _floats(obj: Any, topic: str, names: tuple[str, ...], n: int | None) -> tuple[float, ...]:
    value = _get(obj, *names)
    if value is None:
        msg = f"{topic}: field '{names[0]}' is missing"
        raise DecodeError(msg)
    try:
        out = tuple(float(v) for v in value)
    except (TypeError, ValueError) as err:
        msg = f"{topic}: field '{names[0]}' is not a list of numbers"
        raise DecodeError(msg) from err
    if n is not None and len(out) != n:
        msg = f"{topic}: field '{names[0]}' has {len(out)} values, expected {n}"
        raise DecodeError(msg)
    return out


def camera_from(kind_obj: Any, schema_name: str, topic: str) -> CameraModel:
    """Turn a sensor_msgs CameraInfo (ROS 1 / ROS 2) or foxglove.CameraCalibration into a CameraModel."""
    obj = kind_obj
    # ROS 2 spells the matrices k/d/p, ROS 1 and foxglove K/D/P; accept either on any of them.
    k = _floats(obj, topic, ("K", "k"), 9)
    d = _floats(obj, topic, ("D", "d"), None) if _get(obj, "D", "d") is not None else ()
    _, frame_id = _header(obj)
    return CameraModel(
        width=_int_field(obj, topic, "width"),
        height=_int_field(obj, topic, "height"),
        fx=k[0],
        fy=k[4],
        cx=k[2],
        cy=k[5],
        distortion_model=str(_get(obj, "distortion_model", default="") or ""),
        distortion=d,
        frame_id=frame_id,
        source=topic,
    )


def _vec(obj: Any, names: str, default: tuple[float, ...], where: str) -> tuple[float, ...]:
    if obj is None:
        return default
    try:
        return tuple(float(_get(obj, c, default=dv)) for c, dv in zip(names, default, strict=True))
    except (TypeError, ValueError) as err:
        msg = f"{where}: transform component is not a number"
        raise DecodeError(msg) from err


def _one_transform(t: Any, static: bool, where: str) -> Transform:
    if _get(t, "transform") is not None or _get(t, "header") is not None:  # geometry_msgs/TransformStamped
        header = _get(t, "header")
        parent = str(_get(header, "frame_id", default="") or "")
        stamp = _stamp_ns(_get(header, "stamp")) or 0
        tf = _get(t, "transform")
        trans, rot = _get(tf, "translation"), _get(tf, "rotation")
    else:  # foxglove.FrameTransform
        parent = str(_get(t, "parent_frame_id", default="") or "")
        stamp = (_stamp_ns(_get(t, "timestamp")) if _has(t, "timestamp") else None) or 0
        trans = _get(t, "translation") if _has(t, "translation") else None
        rot = _get(t, "rotation") if _has(t, "rotation") else None
    child = str(_get(t, "child_frame_id", default="") or "")
    if not parent or not child:
        msg = f"{where}: transform {parent or '?'} -> {child or '?'} lacks a parent or child frame id"
        raise DecodeError(msg)
    translation = _vec(trans, "xyz", (0.0, 0.0, 0.0), where)
    rotation = _vec(rot, "xyzw", (0.0, 0.0, 0.0, 1.0), where)
    return Transform(parent, child, translation, rotation, stamp_ns=stamp, static=static)  # type: ignore[arg-type]


def transforms_from(obj: Any, schema_name: str, static: bool) -> list[Transform]:
    """Turn a tf2_msgs TFMessage (ROS 1 / ROS 2) or foxglove FrameTransform(s) into Transforms."""
    if schema_name == "foxglove.FrameTransform":
        return [_one_transform(obj, static, schema_name)]
    items = _get(obj, "transforms")
    if items is None:
        msg = f"{schema_name}: message has no 'transforms' field"
        raise DecodeError(msg)
    return [_one_transform(t, static, schema_name) for t in items]
