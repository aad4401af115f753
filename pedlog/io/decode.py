"""Raw MCAP messages -> pedlog types (Frame, CameraModel, Transform): channel kinds, message decoders, fields.

The message-decoder libraries (mcap_ros1, mcap_ros2, mcap_protobuf) are used here only; pixels go to pedlog.io.pixels.
"""

from __future__ import annotations

import base64
import contextlib
import enum
import io
import json
import logging
from collections.abc import Callable
from typing import Any

from mcap.records import Channel, Schema

from pedlog.errors import DecodeError
from pedlog.io.pixels import check_size, decode_compressed, decode_raw
from pedlog.io.video import VideoPacket
from pedlog.types import CameraModel, Frame, Transform


class ChannelKind(enum.StrEnum):
    """What a channel carries, as far as pedlog is concerned; compares equal to its value ("image", ...)."""

    IMAGE = "image"
    COMPRESSED_IMAGE = "compressed_image"
    COMPRESSED_VIDEO = "compressed_video"  # foxglove.CompressedVideo: decoded by pedlog.io.video
    CAMERA_INFO = "camera_info"
    TF = "tf"


KINDS = tuple(k.value for k in ChannelKind)
CAMERA_KINDS = (ChannelKind.IMAGE, ChannelKind.COMPRESSED_IMAGE, ChannelKind.COMPRESSED_VIDEO)

# genpy (mcap_ros1's vendored ROS 1 decoder) logs an error on logger "rosout" when a string field is not UTF-8; with
# no handler configured anywhere, logging's last-resort handler prints it on stderr, an extra line beside pedlog's
# own. A NullHandler keeps it off stderr; an application that configures logging still receives it through the root.
logging.getLogger("rosout").addHandler(logging.NullHandler())

_ROS_KINDS = {
    "sensor_msgs/Image": ChannelKind.IMAGE,
    "sensor_msgs/CompressedImage": ChannelKind.COMPRESSED_IMAGE,
    "sensor_msgs/CameraInfo": ChannelKind.CAMERA_INFO,
    "tf2_msgs/TFMessage": ChannelKind.TF,
    "tf/tfMessage": ChannelKind.TF,
    "foxglove_msgs/CompressedVideo": ChannelKind.COMPRESSED_VIDEO,  # ROS 2 foxglove_msgs/msg/CompressedVideo
}
_FOXGLOVE_KINDS = {
    "foxglove.RawImage": ChannelKind.IMAGE,
    "foxglove.CompressedImage": ChannelKind.COMPRESSED_IMAGE,
    "foxglove.CompressedVideo": ChannelKind.COMPRESSED_VIDEO,
    "foxglove.CameraCalibration": ChannelKind.CAMERA_INFO,
    "foxglove.FrameTransform": ChannelKind.TF,
    "foxglove.FrameTransforms": ChannelKind.TF,
}


def _ros_name(schema_name: str) -> str:
    # ROS 2 writes "pkg/msg/Type", ROS 1 "pkg/Type"; compare both in the ROS 1 spelling.
    return schema_name.replace("/msg/", "/")


def classify(schema_name: str, message_encoding: str) -> ChannelKind | None:
    """Return a channel's kind from its schema name and message encoding, None when pedlog does not read it."""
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
        factory_cls = _decoder_factory(enc)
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


def _decoder_factory(enc: str) -> type | None:
    """Return the mcap decoder factory of a message encoding (None: not one pedlog reads).

    Imported for the encodings a log has: mcap_ros1's vendored genpy imports PyYAML, about 40 ms that a ROS 2 or
    Foxglove log never needs.
    """
    if enc == "cdr":
        from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory

        return Ros2DecoderFactory
    if enc == "ros1":
        from mcap_ros1.decoder import DecoderFactory as Ros1DecoderFactory

        return Ros1DecoderFactory
    if enc == "protobuf":
        from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory

        return ProtobufDecoderFactory
    return None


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


# ---------------------------------------------------------------------------------------------------------------------
# Public per-kind conversions


def frame_from(kind: str, obj: Any, topic: str, log_time: int, publish_time: int, index: int) -> Frame:
    """Turn a decoded image message (kind IMAGE or COMPRESSED_IMAGE) into a Frame with RGB uint8 (H, W, 3) pixels."""
    stamp, frame_id = _header(obj)
    if kind == ChannelKind.IMAGE:
        width = _int_field(obj, topic, "width")
        height = _int_field(obj, topic, "height")
        check_size(topic, width, height, "image")  # before touching (and for JSON, base64-decoding) the data
        encoding = str(_get(obj, "encoding", default="") or "")
        step = _int_field(obj, topic, "step")
        bigendian = bool(_get(obj, "is_bigendian", default=0))
        data = _bytes_field(obj, topic)
        image = decode_raw(data, width, height, step, encoding, bigendian=bigendian, topic=topic)
        return Frame(topic, image, log_time, publish_time, stamp, frame_id, encoding=encoding, index=index)
    if kind == ChannelKind.COMPRESSED_IMAGE:
        fmt = str(_get(obj, "format", default="") or "")
        data = _bytes_field(obj, topic)
        image, enc = decode_compressed(data, fmt, topic=topic)
        return Frame(topic, image, log_time, publish_time, stamp, frame_id, enc, compressed=bytes(data), index=index)
    msg = f"{topic}: frame_from got kind {str(kind)!r}; expected 'image' or 'compressed_image'"
    raise DecodeError(msg)


def video_packet_from(
    obj: Any, topic: str, log_time: int, publish_time: int, index: int = 0, *, show: bool = True
) -> VideoPacket:
    """Turn a decoded CompressedVideo message (foxglove protobuf / JSON, ROS 2 foxglove_msgs) into a VideoPacket.

    `index` is its position in the channel; `show` False decodes it only for the pictures after it (pedlog.io.video).
    """
    stamp, frame_id = _header(obj)
    fmt = str(_get(obj, "format", default="") or "")
    data = bytes(_bytes_field(obj, topic))
    return VideoPacket(topic, fmt, data, log_time, publish_time, stamp, frame_id, index=index, show=show)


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
