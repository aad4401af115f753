"""Write real camera MCAP logs in every flavour pedlog reads: ROS 2, ROS 1, foxglove protobuf, foxglove JSON.

Used by the tests, the benchmark and to build the bundled sample log. Each writer takes RGB uint8 (H, W, 3) frames (a
list or any iterator, so long logs need no memory), a CameraModel and the pixel encoding to record, and writes the
image channel, the camera's calibration with every frame, an optional /tf_static (e.g. base_footprint -> camera frame),
an optional non-camera log channel, attachments and metadata, with the real writer library of that flavour.

Times: frame i is captured at start_ns + i/fps (its header stamp), published publish_delay_ns later and logged
log_delay_ns after capture, so tests can tell the three apart.

The message definitions recorded as schemas (ROS .msg texts, Foxglove JSON Schemas) live in pedlog.testing.messages,
with where each was copied from.
"""

from __future__ import annotations

import base64
import functools
import json
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter

from pedlog.testing.messages import (
    FOXGLOVE_CAMERA_CALIBRATION_SCHEMA,
    FOXGLOVE_COMPRESSED_IMAGE_SCHEMA,
    FOXGLOVE_FRAME_TRANSFORM_SCHEMA,
    FOXGLOVE_LOG_SCHEMA,
    FOXGLOVE_RAW_IMAGE_SCHEMA,
    ROS1_MSGDEFS,
    ROS2_CAMERA_INFO,
    ROS2_COMPRESSED_IMAGE,
    ROS2_IMAGE,
    ROS2_LOG,
    ROS2_TF_MESSAGE,
)
from pedlog.types import CameraModel, Transform

START_NS = 1_700_000_000_000_000_000  # 2023-11-14, a plausible drive date
PUBLISH_DELAY_NS = 2_000_000
LOG_DELAY_NS = 3_000_000

RAW_ENCODINGS = (
    "rgb8",
    "bgr8",
    "rgba8",
    "bgra8",
    "mono8",
    "mono16",
    "32FC1",
    "bayer_rggb8",
    "bayer_bggr8",
    "bayer_gbrg8",
    "bayer_grbg8",
    "yuv422",
    "uyvy",
    "yuv422_yuy2",
    "yuyv",
)
COMPRESSED_ENCODINGS = ("jpeg", "png")


# ---------------------------------------------------------------------------------------------------------------------
# Pixel encoding


def encode_raw(rgb: np.ndarray, encoding: str, *, bigendian: bool = False, row_padding: int = 0) -> tuple[bytes, int]:
    """Return (data, step) of an RGB uint8 (H, W, 3) image in a raw ROS / foxglove encoding, rows padded by row_padding."""
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    h, w = rgb.shape[:2]
    enc = {"uyvy": "yuv422", "yuyv": "yuv422_yuy2"}.get(encoding, encoding)
    if enc == "rgb8":
        px = rgb
    elif enc == "bgr8":
        px = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    elif enc == "rgba8":
        px = cv2.cvtColor(rgb, cv2.COLOR_RGB2RGBA)
    elif enc == "bgra8":
        px = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGRA)
    elif enc == "mono8":
        px = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    elif enc == "mono16":
        # v * 257 spreads 8-bit gray over the full 16-bit range, so a >> 8 on reading gives v back exactly.
        px = (cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.uint16) * 257).astype(">u2" if bigendian else "<u2")
    elif enc == "32FC1":
        px = (cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0).astype(">f4" if bigendian else "<f4")
    elif enc.startswith("bayer_"):
        pattern = enc[len("bayer_") : len("bayer_") + 4]
        px = np.empty((h, w), np.uint8)
        for k, letter in enumerate(pattern):
            dy, dx = divmod(k, 2)
            px[dy::2, dx::2] = rgb[dy::2, dx::2, "rgb".index(letter)]
    elif enc == "yuv422":
        px = cv2.cvtColor(rgb, cv2.COLOR_RGB2YUV_UYVY)
    elif enc == "yuv422_yuy2":
        px = cv2.cvtColor(rgb, cv2.COLOR_RGB2YUV_YUY2)
    else:
        msg = f"cannot write raw encoding {encoding!r} (supported: {', '.join(RAW_ENCODINGS)})"
        raise ValueError(msg)
    rows = np.ascontiguousarray(px).view(np.uint8).reshape(h, -1)
    if row_padding:
        rows = np.concatenate([rows, np.zeros((h, row_padding), np.uint8)], axis=1)
    return rows.tobytes(), int(rows.shape[1])


def encode_compressed(rgb: np.ndarray, encoding: str, *, mono: bool = False, jpeg_quality: int = 95) -> bytes:
    """Return JPEG or PNG bytes of an RGB uint8 image, stored as BGR (or gray) the way image_transport stores it."""
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    px = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY if mono else cv2.COLOR_RGB2BGR)
    if encoding == "jpeg":
        ok, buf = cv2.imencode(".jpg", px, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    elif encoding == "png":
        ok, buf = cv2.imencode(".png", px)
    else:
        msg = f"cannot write compressed encoding {encoding!r} (supported: jpeg, png)"
        raise ValueError(msg)
    if not ok:
        msg = f"OpenCV could not encode a {encoding} image of shape {rgb.shape}"
        raise ValueError(msg)
    return buf.tobytes()


def ros_compressed_format(encoding: str, mono: bool = False) -> str:
    """Return the CompressedImage.format string image_transport writes: "rgb8; jpeg compressed bgr8"."""
    return f"mono8; {encoding} compressed mono8" if mono else f"rgb8; {encoding} compressed bgr8"


@dataclass(frozen=True)
class WriteOptions:
    """Knobs every writer takes as keywords beyond the common ones (see the module docstring for the time line)."""

    start_ns: int = START_NS
    publish_delay_ns: int = PUBLISH_DELAY_NS
    log_delay_ns: int = LOG_DELAY_NS
    frame_id: str | None = None  # the image's frame; default camera.frame_id or "camera_optical_frame"
    bigendian: bool = False  # ROS mono16 / 32FC1 only; foxglove RawImage is little-endian by definition
    row_padding: int = 0  # bytes added to each row, so step > width * bytes_per_pixel
    jpeg_quality: int = 95
    compressed_format: str | None = None  # the format string to write instead of the flavour's usual one
    compression: str = "zstd"  # MCAP chunk compression: "zstd", "lz4" or "none"


@dataclass
class _Frame:
    """One frame to write: its pixels in the wire encoding, its size and its three times."""

    data: bytes
    step: int
    fmt: str
    width: int
    height: int
    stamp: int
    publish: int
    log: int
    index: int


def _frames(frames: Iterable[np.ndarray], encoding: str, fps: float, opt: WriteOptions, ros: bool) -> Iterator[_Frame]:
    """Encode frames lazily, one at a time, with their capture / publish / log times."""
    if fps <= 0:
        msg = f"fps must be positive, got {fps}"
        raise ValueError(msg)
    if encoding not in RAW_ENCODINGS + COMPRESSED_ENCODINGS:
        msg = f"cannot write encoding {encoding!r} (supported: {', '.join(RAW_ENCODINGS + COMPRESSED_ENCODINGS)})"
        raise ValueError(msg)
    compressed = encoding in COMPRESSED_ENCODINGS
    mono = bool(opt.compressed_format and "mono" in opt.compressed_format)
    fmt = opt.compressed_format or (ros_compressed_format(encoding, mono) if ros else encoding)
    for i, rgb in enumerate(frames):
        stamp = opt.start_ns + round(i * 1e9 / fps)
        if compressed:
            data, step = encode_compressed(rgb, encoding, mono=mono, jpeg_quality=opt.jpeg_quality), 0
        else:
            data, step = encode_raw(rgb, encoding, bigendian=opt.bigendian, row_padding=opt.row_padding)
        yield _Frame(
            data=data,
            step=step,
            fmt=fmt,
            width=int(rgb.shape[1]),  # raw images carry the size of their pixels, whatever the calibration says
            height=int(rgb.shape[0]),
            stamp=stamp,
            publish=stamp + opt.publish_delay_ns,
            log=stamp + opt.log_delay_ns,
            index=i,
        )


def _default_topic(topic: str | None, encoding: str) -> str:
    if topic is not None:
        return topic
    return "/camera/image_raw/compressed" if encoding in COMPRESSED_ENCODINGS else "/camera/image_raw"


def _compression(name: str) -> CompressionType:
    return {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[name]


def _sec_nsec(ns: int) -> tuple[int, int]:
    return divmod(int(ns), 1_000_000_000)


def _p_matrix(camera: CameraModel) -> list[float]:
    return [camera.fx, 0.0, camera.cx, 0.0, 0.0, camera.fy, camera.cy, 0.0, 0.0, 0.0, 1.0, 0.0]


_IDENTITY9 = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]


def _attach(
    writer: Any, start_ns: int, attachments: Sequence[tuple[str, str, bytes]], metadata: Mapping[str, Mapping[str, str]]
) -> None:
    for name, media_type, data in attachments:
        writer.add_attachment(create_time=start_ns, log_time=start_ns, name=name, media_type=media_type, data=data)
    for name, data in metadata.items():
        writer.add_metadata(name, dict(data))


def _frame_id(opt: WriteOptions, camera: CameraModel) -> str:
    return opt.frame_id if opt.frame_id is not None else (camera.frame_id or "camera_optical_frame")


# Every writer: write_X(path, frames, camera, *, topic, camera_info_topic, encoding, fps, tf_static, extra_channels,
# attachments, metadata, **WriteOptions fields) -> number of frames written.
#   topic: image topic (default /camera/image_raw, or /camera/image_raw/compressed for jpeg / png)
#   camera_info_topic: where the calibration goes, with every frame as drivers do; None writes no calibration
#   encoding: raw (RAW_ENCODINGS) or "jpeg" / "png"
#   tf_static: one static transform written at the start on /tf_static (e.g. base_footprint -> camera frame)
#   extra_channels: also write a non-camera log channel (/rosout for ROS, /log for foxglove), one line per frame
#   attachments: (name, media_type, data) triples; metadata: {name: {key: value}}


def write_ros2(
    path: str | Path,
    frames: Iterable[np.ndarray],
    camera: CameraModel,
    *,
    topic: str | None = None,
    camera_info_topic: str | None = "/camera/camera_info",
    encoding: str = "rgb8",
    fps: float = 10.0,
    tf_static: Transform | None = None,
    extra_channels: bool = False,
    attachments: Sequence[tuple[str, str, bytes]] = (),
    metadata: Mapping[str, Mapping[str, str]] | None = None,
    **options: Any,
) -> int:
    """Write a ROS 2 (CDR) camera log with mcap_ros2's writer; return the number of frames written."""
    from mcap_ros2.writer import Writer

    opt = WriteOptions(**options)
    topic = _default_topic(topic, encoding)
    fid = _frame_id(opt, camera)
    compressed = encoding in COMPRESSED_ENCODINGS
    n = 0
    with open(path, "wb") as f:
        w = Writer(f, compression=_compression(opt.compression))
        if compressed:
            image_schema = w.register_msgdef("sensor_msgs/msg/CompressedImage", ROS2_COMPRESSED_IMAGE)
        else:
            image_schema = w.register_msgdef("sensor_msgs/msg/Image", ROS2_IMAGE)
        info_schema = w.register_msgdef("sensor_msgs/msg/CameraInfo", ROS2_CAMERA_INFO) if camera_info_topic else None
        log_schema = w.register_msgdef("rcl_interfaces/msg/Log", ROS2_LOG) if extra_channels else None
        if tf_static is not None:
            tf_schema = w.register_msgdef("tf2_msgs/msg/TFMessage", ROS2_TF_MESSAGE)
            t0 = opt.start_ns
            w.write_message("/tf_static", tf_schema, _ros2_tf(tf_static, t0), log_time=t0, publish_time=t0)
        for fr in _frames(frames, encoding, fps, opt, ros=True):
            sec, nsec = _sec_nsec(fr.stamp)
            header = {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": fid}
            if compressed:
                msg: dict[str, Any] = {"header": header, "format": fr.fmt, "data": fr.data}
            else:
                msg = {
                    "header": header,
                    "height": fr.height,
                    "width": fr.width,
                    "encoding": encoding,
                    "is_bigendian": int(opt.bigendian),
                    "step": fr.step,
                    "data": fr.data,
                }
            w.write_message(topic, image_schema, msg, log_time=fr.log, publish_time=fr.publish, sequence=fr.index)
            if info_schema is not None and camera_info_topic:
                w.write_message(camera_info_topic, info_schema, _ros2_camera_info(header, camera), log_time=fr.log,
                                publish_time=fr.publish)
            if log_schema is not None:
                line = {
                    "stamp": {"sec": sec, "nanosec": nsec},
                    "level": 20,
                    "name": "camera_driver",
                    "msg": f"frame {fr.index} captured",
                    "file": "driver.cpp",
                    "function": "capture",
                    "line": 42,
                }
                w.write_message("/rosout", log_schema, line, log_time=fr.log, publish_time=fr.publish)
            n += 1
        _attach(w, opt.start_ns, attachments, metadata or {})
        w.finish()
    return n


def _ros2_camera_info(header: dict[str, Any], camera: CameraModel) -> dict[str, Any]:
    """Return a sensor_msgs/CameraInfo message of `camera` with `header`."""
    return {
        "header": header,
        "height": camera.height,
        "width": camera.width,
        "distortion_model": camera.distortion_model,
        "d": list(camera.distortion),
        "k": camera.K.ravel().tolist(),
        "r": _IDENTITY9,
        "p": _p_matrix(camera),
        "binning_x": 0,
        "binning_y": 0,
        "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False},
    }


def _ros2_tf(t: Transform | Sequence[Transform], stamp_ns: int) -> dict[str, Any]:
    """Return a tf2_msgs/TFMessage holding one transform or several."""
    out = []
    for one in [t] if isinstance(t, Transform) else t:
        sec, nsec = _sec_nsec(one.stamp_ns or stamp_ns)
        tx, ty, tz = one.translation
        qx, qy, qz, qw = one.rotation
        out.append({
            "header": {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": one.parent},
            "child_frame_id": one.child,
            "transform": {
                "translation": {"x": tx, "y": ty, "z": tz},
                "rotation": {"x": qx, "y": qy, "z": qz, "w": qw},
            },
        })
    return {"transforms": out}


@dataclass(frozen=True)
class RigCamera:
    """One camera of a multi-camera rig: its name (its topics' prefix and its frame id), calibration and mounting."""

    name: str
    camera: CameraModel
    mount: Transform  # ground frame -> this camera's optical frame, written on /tf_static with the others


def write_ros2_rig(
    path: str | Path,
    cameras: Sequence[RigCamera],
    frames: Iterable[Sequence[np.ndarray]],
    *,
    fps: float = 12.0,
    stagger_ns: int = 8_000_000,
    jpeg_quality: int = 90,
    compression: str = "zstd",
) -> int:
    """Write a ROS 2 log of a camera rig like nuScenes' six (mcap_ros2's writer); return the number of rig frames.

    Each item of `frames` holds one RGB frame per camera, in the order of `cameras`. Each camera gets
    /NAME/image_rect_compressed (JPEG CompressedImage) and /NAME/camera_info with every frame; one /tf_static message
    holds every camera's mounting. Within a rig frame the cameras fire `stagger_ns` apart, as a rotating trigger does.
    """
    from mcap_ros2.writer import Writer

    if fps <= 0:
        msg = f"fps must be positive, got {fps}"
        raise ValueError(msg)
    n = 0
    with open(path, "wb") as f:
        w = Writer(f, compression=_compression(compression))
        image_schema = w.register_msgdef("sensor_msgs/msg/CompressedImage", ROS2_COMPRESSED_IMAGE)
        info_schema = w.register_msgdef("sensor_msgs/msg/CameraInfo", ROS2_CAMERA_INFO)
        tf_schema = w.register_msgdef("tf2_msgs/msg/TFMessage", ROS2_TF_MESSAGE)
        w.write_message("/tf_static", tf_schema, _ros2_tf([c.mount for c in cameras], START_NS), log_time=START_NS,
                        publish_time=START_NS)
        for i, shot in enumerate(frames):
            if len(shot) != len(cameras):
                msg = f"rig frame {i} holds {len(shot)} images for {len(cameras)} cameras"
                raise ValueError(msg)
            for k, (cam, rgb) in enumerate(zip(cameras, shot, strict=True)):
                stamp = START_NS + round(i * 1e9 / fps) + k * stagger_ns
                sec, nsec = _sec_nsec(stamp)
                header = {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": cam.name}
                data = encode_compressed(rgb, "jpeg", jpeg_quality=jpeg_quality)
                t = stamp + LOG_DELAY_NS
                w.write_message(f"/{cam.name}/image_rect_compressed", image_schema,
                                {"header": header, "format": ros_compressed_format("jpeg"), "data": data},
                                log_time=t, publish_time=stamp + PUBLISH_DELAY_NS, sequence=i)
                w.write_message(f"/{cam.name}/camera_info", info_schema, _ros2_camera_info(header, cam.camera),
                                log_time=t, publish_time=stamp + PUBLISH_DELAY_NS)
            n += 1
        w.finish()
    return n


@functools.lru_cache(maxsize=1)
def _ros1_types() -> dict[str, Any]:
    """Generate genpy classes for the ROS 1 messages written, the way mcap_ros1's own decoder does."""
    try:  # a ROS 1 install's genpy when there is one, so the classes are real genpy.Message subclasses
        from genpy import dynamic  # type: ignore[import-not-found]
    except ImportError:
        from mcap_ros1._vendor.genpy import dynamic  # type: ignore[import-untyped]

    types: dict[str, Any] = {}
    for name, text in ROS1_MSGDEFS.items():
        generated = dynamic.generate_dynamic(name, text)
        types[name] = generated[name]
        for dep in (
            "std_msgs/Header",
            "sensor_msgs/RegionOfInterest",
            "geometry_msgs/TransformStamped",
            "geometry_msgs/Transform",
            "geometry_msgs/Vector3",
            "geometry_msgs/Quaternion",
        ):
            if dep in generated and dep not in types:
                types[dep] = generated[dep]
    return types


def _ros1_time(ns: int) -> Any:
    try:
        from genpy import Time  # type: ignore[import-not-found]
    except ImportError:
        from mcap_ros1._vendor.genpy import Time  # type: ignore[import-untyped]
    sec, nsec = _sec_nsec(ns)
    return Time(sec, nsec)


def write_ros1(
    path: str | Path,
    frames: Iterable[np.ndarray],
    camera: CameraModel,
    *,
    topic: str | None = None,
    camera_info_topic: str | None = "/camera/camera_info",
    encoding: str = "rgb8",
    fps: float = 10.0,
    tf_static: Transform | None = None,
    extra_channels: bool = False,
    attachments: Sequence[tuple[str, str, bytes]] = (),
    metadata: Mapping[str, Mapping[str, str]] | None = None,
    **options: Any,
) -> int:
    """Write a ROS 1 camera log with mcap_ros1's writer; return the number of frames written."""
    from mcap_ros1.writer import Writer

    opt = WriteOptions(**options)
    topic = _default_topic(topic, encoding)
    fid = _frame_id(opt, camera)
    compressed = encoding in COMPRESSED_ENCODINGS
    T = _ros1_types()
    Header = T["std_msgs/Header"]
    n = 0
    with open(path, "wb") as f:
        w = Writer(f, compression=_compression(opt.compression))
        if tf_static is not None:
            t = tf_static
            stamped = T["geometry_msgs/TransformStamped"](
                header=Header(seq=0, stamp=_ros1_time(t.stamp_ns or opt.start_ns), frame_id=t.parent),
                child_frame_id=t.child,
                transform=T["geometry_msgs/Transform"](
                    translation=T["geometry_msgs/Vector3"](*t.translation),
                    rotation=T["geometry_msgs/Quaternion"](*t.rotation),
                ),
            )
            w.write_message(
                "/tf_static",
                T["tf2_msgs/TFMessage"](transforms=[stamped]),
                log_time=opt.start_ns,
                publish_time=opt.start_ns,
            )
        for fr in _frames(frames, encoding, fps, opt, ros=True):
            header = Header(seq=fr.index, stamp=_ros1_time(fr.stamp), frame_id=fid)
            if compressed:
                msg = T["sensor_msgs/CompressedImage"](header=header, format=fr.fmt, data=fr.data)
            else:
                msg = T["sensor_msgs/Image"](
                    header=header,
                    height=fr.height,
                    width=fr.width,
                    encoding=encoding,
                    is_bigendian=int(opt.bigendian),
                    step=fr.step,
                    data=fr.data,
                )
            w.write_message(topic, msg, log_time=fr.log, publish_time=fr.publish, sequence=fr.index)
            if camera_info_topic:
                info = T["sensor_msgs/CameraInfo"](
                    header=header,
                    height=camera.height,
                    width=camera.width,
                    distortion_model=camera.distortion_model,
                    D=list(camera.distortion),
                    K=camera.K.ravel().tolist(),
                    R=_IDENTITY9,
                    P=_p_matrix(camera),
                    binning_x=0,
                    binning_y=0,
                    roi=T["sensor_msgs/RegionOfInterest"](),
                )
                w.write_message(camera_info_topic, info, log_time=fr.log, publish_time=fr.publish)
            if extra_channels:
                line = T["rosgraph_msgs/Log"](
                    header=header,
                    level=2,
                    name="/camera_driver",
                    msg=f"frame {fr.index} captured",
                    file="driver.cpp",
                    function="capture",
                    line=42,
                    topics=[topic],
                )
                w.write_message("/rosout", line, log_time=fr.log, publish_time=fr.publish)
            n += 1
        _attach(w, opt.start_ns, attachments, metadata or {})
        w.finish()
    return n


def write_foxglove_protobuf(
    path: str | Path,
    frames: Iterable[np.ndarray],
    camera: CameraModel,
    *,
    topic: str | None = None,
    camera_info_topic: str | None = "/camera/camera_info",
    encoding: str = "rgb8",
    fps: float = 10.0,
    tf_static: Transform | None = None,
    extra_channels: bool = False,
    attachments: Sequence[tuple[str, str, bytes]] = (),
    metadata: Mapping[str, Mapping[str, str]] | None = None,
    **options: Any,
) -> int:
    """Write a foxglove-schema protobuf camera log with mcap_protobuf's writer; return the number of frames written."""
    from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from foxglove_schemas_protobuf.Log_pb2 import Log
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
    from mcap_protobuf.writer import Writer

    opt = WriteOptions(**options)
    topic = _default_topic(topic, encoding)
    fid = _frame_id(opt, camera)
    compressed = encoding in COMPRESSED_ENCODINGS
    n = 0
    with open(path, "wb") as f:
        w = Writer(f, compression=_compression(opt.compression))
        if tf_static is not None:
            t = tf_static
            ft = FrameTransform(parent_frame_id=t.parent, child_frame_id=t.child)
            ft.timestamp.FromNanoseconds(t.stamp_ns or opt.start_ns)
            ft.translation.x, ft.translation.y, ft.translation.z = t.translation
            ft.rotation.x, ft.rotation.y, ft.rotation.z, ft.rotation.w = t.rotation
            w.write_message("/tf_static", ft, log_time=opt.start_ns, publish_time=opt.start_ns)
        for fr in _frames(frames, encoding, fps, opt, ros=False):
            if compressed:
                msg: Any = CompressedImage(frame_id=fid, format=fr.fmt, data=fr.data)
            else:
                msg = RawImage(
                    frame_id=fid, width=fr.width, height=fr.height, encoding=encoding, step=fr.step, data=fr.data
                )
            msg.timestamp.FromNanoseconds(fr.stamp)
            w.write_message(topic, msg, log_time=fr.log, publish_time=fr.publish, sequence=fr.index)
            if camera_info_topic:
                cal = CameraCalibration(
                    frame_id=fid,
                    width=camera.width,
                    height=camera.height,
                    distortion_model=camera.distortion_model,
                    D=list(camera.distortion),
                    K=camera.K.ravel().tolist(),
                    R=_IDENTITY9,
                    P=_p_matrix(camera),
                )
                cal.timestamp.FromNanoseconds(fr.stamp)
                w.write_message(camera_info_topic, cal, log_time=fr.log, publish_time=fr.publish)
            if extra_channels:
                line = Log(
                    level=Log.Level.INFO,
                    message=f"frame {fr.index} captured",
                    name="camera_driver",
                    file="driver.cpp",
                    line=42,
                )
                line.timestamp.FromNanoseconds(fr.stamp)
                w.write_message("/log", line, log_time=fr.log, publish_time=fr.publish)
            n += 1
        _attach(w, opt.start_ns, attachments, metadata or {})
        w.finish()
    return n


def _json_time(ns: int) -> dict[str, int]:
    sec, nsec = _sec_nsec(ns)
    return {"sec": sec, "nsec": nsec}


def write_foxglove_json(
    path: str | Path,
    frames: Iterable[np.ndarray],
    camera: CameraModel,
    *,
    topic: str | None = None,
    camera_info_topic: str | None = "/camera/camera_info",
    encoding: str = "rgb8",
    fps: float = 10.0,
    tf_static: Transform | None = None,
    extra_channels: bool = False,
    attachments: Sequence[tuple[str, str, bytes]] = (),
    metadata: Mapping[str, Mapping[str, str]] | None = None,
    **options: Any,
) -> int:
    """Write a foxglove-schema JSON camera log with mcap's writer and Foxglove's JSON Schemas; return frames written."""
    opt = WriteOptions(**options)
    topic = _default_topic(topic, encoding)
    fid = _frame_id(opt, camera)
    compressed = encoding in COMPRESSED_ENCODINGS
    n = 0

    def dumps(obj: dict[str, Any]) -> bytes:
        return json.dumps(obj, separators=(",", ":")).encode()

    with open(path, "wb") as f:
        w = McapWriter(f, compression=_compression(opt.compression))
        w.start(profile="", library="pedlog.logwriters")

        def channel(topic_: str, schema: dict[str, Any]) -> int:
            sid = w.register_schema(name=schema["title"], encoding="jsonschema", data=dumps(schema))
            return w.register_channel(topic=topic_, message_encoding="json", schema_id=sid)

        image_ch = channel(topic, FOXGLOVE_COMPRESSED_IMAGE_SCHEMA if compressed else FOXGLOVE_RAW_IMAGE_SCHEMA)
        info_ch = channel(camera_info_topic, FOXGLOVE_CAMERA_CALIBRATION_SCHEMA) if camera_info_topic else None
        log_ch = channel("/log", FOXGLOVE_LOG_SCHEMA) if extra_channels else None
        if tf_static is not None:
            t = tf_static
            ft = {
                "timestamp": _json_time(t.stamp_ns or opt.start_ns),
                "parent_frame_id": t.parent,
                "child_frame_id": t.child,
                "translation": dict(zip("xyz", t.translation, strict=True)),
                "rotation": dict(zip("xyzw", t.rotation, strict=True)),
            }
            tf_ch = channel("/tf_static", FOXGLOVE_FRAME_TRANSFORM_SCHEMA)
            w.add_message(tf_ch, log_time=opt.start_ns, data=dumps(ft), publish_time=opt.start_ns)
        for fr in _frames(frames, encoding, fps, opt, ros=False):
            ts = _json_time(fr.stamp)
            data64 = base64.b64encode(fr.data).decode("ascii")  # the schemas' contentEncoding: base64
            if compressed:
                msg: dict[str, Any] = {"timestamp": ts, "frame_id": fid, "data": data64, "format": fr.fmt}
            else:
                msg = {
                    "timestamp": ts,
                    "frame_id": fid,
                    "width": fr.width,
                    "height": fr.height,
                    "encoding": encoding,
                    "step": fr.step,
                    "data": data64,
                }
            w.add_message(image_ch, log_time=fr.log, data=dumps(msg), publish_time=fr.publish, sequence=fr.index)
            if info_ch is not None:
                cal = {
                    "timestamp": ts,
                    "frame_id": fid,
                    "width": camera.width,
                    "height": camera.height,
                    "distortion_model": camera.distortion_model,
                    "D": list(camera.distortion),
                    "K": camera.K.ravel().tolist(),
                    "R": _IDENTITY9,
                    "P": _p_matrix(camera),
                }
                w.add_message(info_ch, log_time=fr.log, data=dumps(cal), publish_time=fr.publish)
            if log_ch is not None:
                line = {
                    "timestamp": ts,
                    "level": 2,
                    "message": f"frame {fr.index} captured",
                    "name": "camera_driver",
                    "file": "driver.cpp",
                    "line": 42,
                }
                w.add_message(log_ch, log_time=fr.log, data=dumps(line), publish_time=fr.publish)
            n += 1
        _attach(w, opt.start_ns, attachments, metadata or {})
        w.finish()
    return n


WRITERS = {
    "ros2": write_ros2,
    "ros1": write_ros1,
    "foxglove_protobuf": write_foxglove_protobuf,
    "foxglove_json": write_foxglove_json,
}
