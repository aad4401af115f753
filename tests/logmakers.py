"""Camera logs for the tests: written by test-only libraries (rosbags, as `ros2 bag record -s mcap` writes, and the
foxglove SDK), and a cheap moving-gradient JPEG log shared by the signal and progress tests."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from pedlog.testing.logwriters import (
    COMPRESSED_ENCODINGS,
    START_NS,
    encode_compressed,
    encode_raw,
    ros_compressed_format,
    write_ros2,
)
from pedlog.types import CameraModel, Transform


def write_rosbag2_mcap(
    bag_dir: str | Path,
    frames: Iterable[np.ndarray],
    camera: CameraModel,
    *,
    topic: str | None = None,
    camera_info_topic: str = "/camera/camera_info",
    encoding: str = "rgb8",
    fps: float = 10.0,
    start_ns: int = START_NS,
    frame_id: str = "camera_optical_frame",
    tf_static: Transform | None = None,
) -> Path:
    """Write a rosbag2 bag with the MCAP storage plugin via rosbags; return the path of its .mcap file.

    rosbag2 records only the receive time, so log_time == publish_time and the header stamp equals it.
    """
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    Time = ts.types["builtin_interfaces/msg/Time"]
    Header = ts.types["std_msgs/msg/Header"]
    Image = ts.types["sensor_msgs/msg/Image"]
    CompressedImage = ts.types["sensor_msgs/msg/CompressedImage"]
    CameraInfo = ts.types["sensor_msgs/msg/CameraInfo"]
    RegionOfInterest = ts.types["sensor_msgs/msg/RegionOfInterest"]
    TFMessage = ts.types["tf2_msgs/msg/TFMessage"]
    TransformStamped = ts.types["geometry_msgs/msg/TransformStamped"]
    Tf = ts.types["geometry_msgs/msg/Transform"]
    Vector3 = ts.types["geometry_msgs/msg/Vector3"]
    Quaternion = ts.types["geometry_msgs/msg/Quaternion"]

    compressed = encoding in COMPRESSED_ENCODINGS
    topic = topic or ("/camera/image_raw/compressed" if compressed else "/camera/image_raw")
    bag_dir = Path(bag_dir)

    def stamp(ns: int) -> object:
        return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)

    with Writer(bag_dir, version=Writer.VERSION_LATEST, storage_plugin=StoragePlugin.MCAP) as writer:
        image_type = "sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image"
        image_conn = writer.add_connection(topic, image_type, typestore=ts)
        info_conn = writer.add_connection(camera_info_topic, "sensor_msgs/msg/CameraInfo", typestore=ts)
        if tf_static is not None:
            t = tf_static
            tf_conn = writer.add_connection("/tf_static", "tf2_msgs/msg/TFMessage", typestore=ts)
            msg = TFMessage(
                transforms=[
                    TransformStamped(
                        header=Header(stamp=stamp(start_ns), frame_id=t.parent),
                        child_frame_id=t.child,
                        transform=Tf(translation=Vector3(*t.translation), rotation=Quaternion(*t.rotation)),
                    )
                ]
            )
            writer.write(tf_conn, start_ns, ts.serialize_cdr(msg, "tf2_msgs/msg/TFMessage"))
        for i, rgb in enumerate(frames):
            t_ns = start_ns + round(i * 1e9 / fps)
            header = Header(stamp=stamp(t_ns), frame_id=frame_id)
            if compressed:
                data = encode_compressed(rgb, encoding)
                img = CompressedImage(
                    header=header, format=ros_compressed_format(encoding), data=np.frombuffer(data, np.uint8)
                )
            else:
                data, step = encode_raw(rgb, encoding)
                img = Image(
                    header=header,
                    height=rgb.shape[0],
                    width=rgb.shape[1],
                    encoding=encoding,
                    is_bigendian=0,
                    step=step,
                    data=np.frombuffer(data, np.uint8),
                )
            writer.write(image_conn, t_ns, ts.serialize_cdr(img, image_type))
            info = CameraInfo(
                header=header,
                height=camera.height,
                width=camera.width,
                distortion_model=camera.distortion_model,
                d=np.asarray(camera.distortion, dtype=np.float64),
                k=camera.K.ravel().astype(np.float64),
                r=np.eye(3).ravel(),
                p=np.array([camera.fx, 0, camera.cx, 0, 0, camera.fy, camera.cy, 0, 0, 0, 1, 0], np.float64),
                binning_x=0,
                binning_y=0,
                roi=RegionOfInterest(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
            )
            writer.write(info_conn, t_ns, ts.serialize_cdr(info, "sensor_msgs/msg/CameraInfo"))
    mcaps = sorted(bag_dir.glob("*.mcap"))
    assert len(mcaps) == 1, mcaps
    return mcaps[0]


def write_foxglove_sdk(
    path: str | Path,
    frames: Iterable[np.ndarray],
    camera: CameraModel,
    *,
    topic: str | None = None,
    camera_info_topic: str = "/camera/camera_info",
    encoding: str = "rgb8",
    fps: float = 10.0,
    start_ns: int = START_NS,
    frame_id: str = "camera_optical_frame",
    tf_static: Transform | None = None,
) -> Path:
    """Write a camera log with the foxglove SDK (protobuf-encoded foxglove schemas); return its path.

    The SDK stamps each message with the log_time given, so log_time == publish_time; the image timestamp is the
    capture time.
    """
    import foxglove
    from foxglove.channels import (
        CameraCalibrationChannel,
        CompressedImageChannel,
        FrameTransformChannel,
        RawImageChannel,
    )
    from foxglove.messages import (
        CameraCalibration,
        CompressedImage,
        FrameTransform,
        Quaternion,
        RawImage,
        Timestamp,
        Vector3,
    )

    compressed = encoding in COMPRESSED_ENCODINGS
    topic = topic or ("/camera/image_raw/compressed" if compressed else "/camera/image_raw")

    def stamp(ns: int) -> Timestamp:
        return Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)

    ctx = foxglove.Context()  # a context of its own, so channels of other tests never leak into this file
    with foxglove.open_mcap(path, allow_overwrite=True, context=ctx):
        image_ch = (CompressedImageChannel if compressed else RawImageChannel)(topic, context=ctx)
        info_ch = CameraCalibrationChannel(camera_info_topic, context=ctx)
        if tf_static is not None:
            t = tf_static
            tf_ch = FrameTransformChannel("/tf_static", context=ctx)
            tf_ch.log(
                FrameTransform(
                    timestamp=stamp(start_ns),
                    parent_frame_id=t.parent,
                    child_frame_id=t.child,
                    translation=Vector3(x=t.translation[0], y=t.translation[1], z=t.translation[2]),
                    rotation=Quaternion(x=t.rotation[0], y=t.rotation[1], z=t.rotation[2], w=t.rotation[3]),
                ),
                log_time=start_ns,
            )
        for i, rgb in enumerate(frames):
            t_ns = start_ns + round(i * 1e9 / fps)
            if compressed:
                img = CompressedImage(
                    timestamp=stamp(t_ns), frame_id=frame_id, format=encoding, data=encode_compressed(rgb, encoding)
                )
            else:
                data, step = encode_raw(rgb, encoding)
                img = RawImage(
                    timestamp=stamp(t_ns),
                    frame_id=frame_id,
                    width=rgb.shape[1],
                    height=rgb.shape[0],
                    encoding=encoding,
                    step=step,
                    data=data,
                )
            image_ch.log(img, log_time=t_ns)
            info_ch.log(
                CameraCalibration(
                    timestamp=stamp(t_ns),
                    frame_id=frame_id,
                    width=camera.width,
                    height=camera.height,
                    distortion_model=camera.distortion_model,
                    D=list(camera.distortion),
                    K=camera.K.ravel().tolist(),
                    R=np.eye(3).ravel().tolist(),
                    P=[camera.fx, 0.0, camera.cx, 0.0, 0.0, camera.fy, camera.cy, 0.0, 0.0, 0.0, 1.0, 0.0],
                ),
                log_time=t_ns,
            )
    return Path(path)


def rewrite_mcap(src: Path, dst: Path, *, profile: str = "", **writer_kw: Any) -> Path:
    """Copy every message of an MCAP, in file order, into a new file written by mcap's own Writer(**writer_kw).

    The tests use it to get the same log in another physical form (no chunks, or chunks without an index).
    """
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with open(src, "rb") as f, open(dst, "wb") as g:
        w = Writer(g, **writer_kw)
        w.start(profile=profile)
        sids: dict[int, int] = {}
        cids: dict[int, int] = {}
        for schema, ch, m in make_reader(f).iter_messages(log_time_order=False):
            if schema.id not in sids:
                sids[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if ch.id not in cids:
                cids[ch.id] = w.register_channel(ch.topic, ch.message_encoding, sids[schema.id])
            w.add_message(cids[ch.id], m.log_time, m.data, m.publish_time, m.sequence)
        w.finish()
    return dst


def merge_mcaps(srcs: Iterable[Path], dst: Path, *, profile: str = "ros2") -> Path:
    """Write the messages of several MCAPs into one, in log-time order, with mcap's own Writer (e.g. a two-camera rig).

    Channels are kept apart by topic; a schema is registered once per (name, encoding, data).
    """
    from mcap.reader import make_reader
    from mcap.writer import Writer

    messages = []
    for src in srcs:
        with open(src, "rb") as f:
            for schema, ch, m in make_reader(f).iter_messages(log_time_order=False):
                messages.append((m.log_time, schema, ch, m))
    messages.sort(key=lambda t: t[0])
    with open(dst, "wb") as g:
        w = Writer(g)
        w.start(profile=profile)
        sids: dict[tuple[str, str, bytes], int] = {}
        cids: dict[str, int] = {}
        for _t, schema, ch, m in messages:
            key = (schema.name, schema.encoding, bytes(schema.data))
            if key not in sids:
                sids[key] = w.register_schema(schema.name, schema.encoding, schema.data)
            if ch.topic not in cids:
                cids[ch.topic] = w.register_channel(ch.topic, ch.message_encoding, sids[key])
            w.add_message(cids[ch.topic], m.log_time, m.data, m.publish_time, m.sequence)
        w.finish()
    return dst


def write_gradient_log(path: Path, n: int, camera: CameraModel, tf: Transform, *, step: int) -> Path:
    """Write a ROS 2 log (pedlog.testing.logwriters, mcap_ros2) of n JPEG frames of a colour gradient whose blue
    channel moves `step` levels a frame, with its calibration and mounting: cheap frames that still take real work."""
    y, x = np.mgrid[: camera.height, : camera.width]
    frames = (np.stack([x % 256, y % 256, (x + y + step * i) % 256], -1).astype(np.uint8) for i in range(n))
    write_ros2(path, frames, camera, encoding="jpeg", tf_static=tf)
    return path
