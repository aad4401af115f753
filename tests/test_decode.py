"""decode: logs of every flavour and encoding written with the real writers, read back through MessageDecoder."""

from __future__ import annotations

import base64
import json
import struct
import tracemalloc
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from conftest import pattern
from mcap.reader import make_reader

from logmakers import write_foxglove_sdk, write_rosbag2_mcap
from pedlog.errors import DecodeError
from pedlog.io.decode import KINDS, ChannelKind, MessageDecoder, camera_from, classify, frame_from, transforms_from
from pedlog.io.pixels import decode_compressed, jpeg_size, png_size
from pedlog.testing import logwriters as lw
from pedlog.types import CameraModel, Frame, Transform

FLAVOURS = list(lw.WRITERS)


@dataclass
class Decoded:
    """Everything pedlog's decode stage made of one log."""

    frames: list[Frame] = field(default_factory=list)
    cameras: list[CameraModel] = field(default_factory=list)
    transforms: list[Transform] = field(default_factory=list)
    others: list[str] = field(default_factory=list)  # topics of channels decode does not classify


def read(path: Path) -> Decoded:
    """Decode every message of a log the way the pipeline will."""
    out = Decoded()
    dec = MessageDecoder()
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=True):
            kind = classify(schema.name if schema else "", channel.message_encoding)
            if kind is None:
                out.others.append(channel.topic)
                continue
            obj = dec.decode(schema, channel, message.data)
            if kind in ("image", "compressed_image"):
                out.frames.append(
                    frame_from(kind, obj, channel.topic, message.log_time, message.publish_time, len(out.frames))
                )
            elif kind == "camera_info":
                out.cameras.append(camera_from(obj, schema.name, channel.topic))
            else:
                out.transforms.extend(transforms_from(obj, schema.name, channel.topic == "/tf_static"))
    return out


def gray(rgb: np.ndarray) -> np.ndarray:
    return np.repeat(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)[..., None], 3, axis=2)


# ---------------------------------------------------------------------------------------------------------------------
# classify


@pytest.mark.parametrize(
    ("schema", "encoding", "kind"),
    [
        ("sensor_msgs/msg/Image", "cdr", "image"),
        ("sensor_msgs/msg/CompressedImage", "cdr", "compressed_image"),
        ("sensor_msgs/msg/CameraInfo", "cdr", "camera_info"),
        ("tf2_msgs/msg/TFMessage", "cdr", "tf"),
        ("sensor_msgs/Image", "ros1", "image"),
        ("sensor_msgs/CompressedImage", "ros1", "compressed_image"),
        ("sensor_msgs/CameraInfo", "ros1", "camera_info"),
        ("tf2_msgs/TFMessage", "ros1", "tf"),
        ("tf/tfMessage", "ros1", "tf"),
        ("foxglove.RawImage", "protobuf", "image"),
        ("foxglove.CompressedImage", "protobuf", "compressed_image"),
        ("foxglove.CameraCalibration", "protobuf", "camera_info"),
        ("foxglove.FrameTransform", "protobuf", "tf"),
        ("foxglove.FrameTransforms", "json", "tf"),
        ("foxglove.RawImage", "json", "image"),
        ("foxglove.CameraCalibration", "json", "camera_info"),
        ("sensor_msgs/msg/Imu", "cdr", None),
        ("foxglove.RawImage", "cdr", None),
        ("sensor_msgs/msg/Image", "protobuf", None),
        ("foxglove.Log", "json", None),
        ("sensor_msgs/msg/Image", "flatbuffer", None),
    ],
)
def test_classify(schema: str, encoding: str, kind: str | None) -> None:
    assert classify(schema, encoding) == kind


def test_channel_kinds_are_strings_that_read_as_their_values() -> None:
    """Check ChannelKind members stand in for the old bare strings: equal, formatted and serialised as their values."""
    kind = classify("sensor_msgs/msg/Image", "cdr")
    assert kind is ChannelKind.IMAGE
    assert kind == "image" and f"{kind}" == "image" and json.dumps({"kind": kind}) == '{"kind": "image"}'
    assert KINDS == ("image", "compressed_image", "compressed_video", "camera_info", "tf") == tuple(ChannelKind)


# ---------------------------------------------------------------------------------------------------------------------
# Every flavour x raw encoding, through the real writers


EXACT = ("rgb8", "bgr8", "rgba8", "bgra8")
GRAY = ("mono8", "mono16", "32FC1")
BAYER = ("bayer_rggb8", "bayer_bggr8", "bayer_gbrg8", "bayer_grbg8")
YUV = ("yuv422", "uyvy", "yuv422_yuy2", "yuyv")


def check_pixels(encoding: str, got: np.ndarray, src: np.ndarray) -> None:
    assert got.shape == src.shape and got.dtype == np.uint8 and got.flags.c_contiguous
    if encoding in EXACT or encoding == "png":
        np.testing.assert_array_equal(got, src)
    elif encoding in GRAY:
        np.testing.assert_array_equal(got, gray(src))
    elif encoding in BAYER:
        # Each pixel keeps the colour its filter measured; the other two are interpolated from a smooth pattern.
        pat = encoding[6:10]
        for k, letter in enumerate(pat):
            dy, dx = divmod(k, 2)
            c = "rgb".index(letter)
            np.testing.assert_array_equal(
                got[2 + dy : -2 : 2, 2 + dx : -2 : 2, c], src[2 + dy : -2 : 2, 2 + dx : -2 : 2, c]
            )
        assert np.abs(got[2:-2, 2:-2].astype(int) - src[2:-2, 2:-2]).mean() < 1.0
    elif encoding in YUV or encoding == "jpeg":  # 4:2:2 chroma subsampling and limited-range rounding
        assert np.abs(got.astype(int) - src).mean() < 2.0
    else:
        raise AssertionError(encoding)


@pytest.mark.parametrize("encoding", EXACT + GRAY + BAYER + YUV)
@pytest.mark.parametrize("flavour", FLAVOURS)
def test_raw_round_trip(
    tmp_path: Path, flavour: str, encoding: str, frames: list[np.ndarray], camera: CameraModel
) -> None:
    path = tmp_path / "log.mcap"
    assert lw.WRITERS[flavour](path, frames, camera, encoding=encoding) == 3
    got = read(path)
    assert len(got.frames) == 3
    for i, (fr, src) in enumerate(zip(got.frames, frames, strict=True)):
        check_pixels(encoding, fr.image, src)
        assert fr.topic == "/camera/image_raw"
        assert fr.encoding == encoding
        assert fr.compressed is None
        assert fr.index == i


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "mono8", "mono16", "bayer_grbg8", "yuv422"])
@pytest.mark.parametrize("flavour", FLAVOURS)
def test_row_padding_is_skipped(
    tmp_path: Path, flavour: str, encoding: str, frames: list[np.ndarray], camera: CameraModel
) -> None:
    path = tmp_path / "log.mcap"
    lw.WRITERS[flavour](path, frames[:1], camera, encoding=encoding, row_padding=13)
    check_pixels(encoding, read(path).frames[0].image, frames[0])


@pytest.mark.parametrize("encoding", ["mono16", "32FC1"])
@pytest.mark.parametrize("flavour", ["ros2", "ros1"])
def test_big_endian(tmp_path: Path, flavour: str, encoding: str, frames: list[np.ndarray], camera: CameraModel) -> None:
    path = tmp_path / "log.mcap"
    lw.WRITERS[flavour](path, frames[:1], camera, encoding=encoding, bigendian=True)
    np.testing.assert_array_equal(read(path).frames[0].image, gray(frames[0]))


# ---------------------------------------------------------------------------------------------------------------------
# Compressed images


@pytest.mark.parametrize("encoding", ["jpeg", "png"])
@pytest.mark.parametrize("flavour", FLAVOURS)
def test_compressed_round_trip(
    tmp_path: Path, flavour: str, encoding: str, frames: list[np.ndarray], camera: CameraModel
) -> None:
    path = tmp_path / "log.mcap"
    lw.WRITERS[flavour](path, frames, camera, encoding=encoding)
    got = read(path)
    assert len(got.frames) == 3
    for fr, src in zip(got.frames, frames, strict=True):
        check_pixels(encoding, fr.image, src)
        assert fr.topic == "/camera/image_raw/compressed"
        assert fr.encoding == encoding
        assert fr.compressed is not None
        assert fr.compressed[:2] == (b"\xff\xd8" if encoding == "jpeg" else b"\x89P")
        # The bytes kept for rerun are the recorded ones, re-decodable to the same pixels.
        np.testing.assert_array_equal(decode_compressed(fr.compressed, encoding)[0], fr.image)


@pytest.mark.parametrize(
    ("flavour", "encoding", "fmt"),
    [
        ("ros2", "jpeg", "jpeg"),
        ("ros2", "png", "png"),
        ("ros2", "png", "bgr8; png compressed bgr8"),
        ("ros1", "jpeg", "rgb8; jpeg compressed bgr8"),
        ("ros1", "jpeg", "mono8; jpeg compressed mono8"),
        ("ros2", "png", "mono8; png compressed mono8"),
        ("foxglove_protobuf", "jpeg", "jpg"),
        ("foxglove_json", "png", "PNG"),
    ],
)
def test_compressed_format_strings(
    tmp_path: Path, flavour: str, encoding: str, fmt: str, frames: list[np.ndarray], camera: CameraModel
) -> None:
    path = tmp_path / "log.mcap"
    lw.WRITERS[flavour](path, frames[:1], camera, encoding=encoding, compressed_format=fmt)
    fr = read(path).frames[0]
    src = gray(frames[0]) if "mono" in fmt else frames[0]
    check_pixels(encoding, fr.image, src)
    assert fr.encoding == encoding


def test_compressed_rgb_ordered_pixels_are_not_swapped(frames: list[np.ndarray]) -> None:
    # A producer that fed RGB pixels to the encoder says so with "... compressed rgb8".
    ok, buf = cv2.imencode(".png", frames[0])
    assert ok
    image, kind = decode_compressed(buf.tobytes(), "rgb8; png compressed rgb8")
    assert kind == "png"
    np.testing.assert_array_equal(image, frames[0])


def test_sixteen_bit_png_is_scaled(frames: list[np.ndarray]) -> None:
    mono16 = cv2.cvtColor(frames[0], cv2.COLOR_RGB2GRAY).astype(np.uint16) * 257
    ok, buf = cv2.imencode(".png", mono16)
    assert ok
    image, _ = decode_compressed(buf.tobytes(), "16UC1; png compressed mono16")
    np.testing.assert_array_equal(image, gray(frames[0]))


# ---------------------------------------------------------------------------------------------------------------------
# Times, frame ids, calibration and transforms


@pytest.mark.parametrize("encoding", ["rgb8", "jpeg"])
@pytest.mark.parametrize("flavour", FLAVOURS)
def test_times_and_frame_id(
    tmp_path: Path, flavour: str, encoding: str, frames: list[np.ndarray], camera: CameraModel
) -> None:
    path = tmp_path / "log.mcap"
    lw.WRITERS[flavour](path, frames, camera, encoding=encoding, fps=20.0, start_ns=5_000_000_123)
    got = read(path).frames
    for i, fr in enumerate(got):
        stamp = 5_000_000_123 + i * 50_000_000
        assert fr.header_stamp == stamp
        assert fr.publish_time == stamp + lw.PUBLISH_DELAY_NS
        assert fr.log_time == stamp + lw.LOG_DELAY_NS
        assert fr.frame_id == "cam_optical"
        assert fr.time("header") == stamp


@pytest.mark.parametrize("flavour", FLAVOURS)
@pytest.mark.parametrize(
    ("model", "dist"),
    [
        ("plumb_bob", (-0.1, 0.01, 0.001, -0.002, 0.0)),
        ("rational_polynomial", (-0.1, 0.01, 0.001, -0.002, 0.0, 0.1, 0.02, 0.003)),
        ("equidistant", (0.1, -0.02, 0.003, -0.0004)),
        ("kannala_brandt", (0.1, -0.02, 0.003, -0.0004)),
        ("", ()),
    ],
)
def test_camera_from(
    tmp_path: Path,
    flavour: str,
    model: str,
    dist: tuple[float, ...],
    frames: list[np.ndarray],
    camera: CameraModel,
) -> None:
    cam = CameraModel(640, 480, 500.5, 501.0, 320.25, 239.75, model, dist, "cam_optical")
    path = tmp_path / "log.mcap"
    lw.WRITERS[flavour](path, frames[:2], cam)
    got = read(path).cameras
    assert len(got) == 2
    assert got[0] == CameraModel(
        640, 480, 500.5, 501.0, 320.25, 239.75, model, dist, "cam_optical", "/camera/camera_info"
    )
    assert got[0].problem() is None


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_tf_static(
    tmp_path: Path, flavour: str, frames: list[np.ndarray], camera: CameraModel, tf_static: Transform
) -> None:
    path = tmp_path / "log.mcap"
    lw.WRITERS[flavour](path, frames[:1], camera, tf_static=tf_static, start_ns=7_000_000_000)
    got = read(path).transforms
    assert got == [
        Transform("base_footprint", "cam_optical", (1.0, 0.0, 1.5), (-0.5, 0.5, -0.5, 0.5), 7_000_000_000, True)
    ]


def test_foxglove_frame_transforms_json() -> None:
    # FrameTransforms (an array of FrameTransform) as a JSON producer sends it; one item leaves rotation unset.
    obj = json.loads(
        json.dumps(
            {
                "transforms": [
                    {
                        "timestamp": {"sec": 3, "nsec": 4},
                        "parent_frame_id": "map",
                        "child_frame_id": "base_footprint",
                        "translation": {"x": 1, "y": 2, "z": 0},
                        "rotation": {"x": 0, "y": 0, "z": 0, "w": 1},
                    },
                    {"parent_frame_id": "base_footprint", "child_frame_id": "cam", "translation": {"x": 0.5}},
                ]
            }
        )
    )
    got = transforms_from(obj, "foxglove.FrameTransforms", static=False)
    assert got == [
        Transform("map", "base_footprint", (1.0, 2.0, 0.0), (0.0, 0.0, 0.0, 1.0), 3_000_000_004, False),
        Transform("base_footprint", "cam", (0.5, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), 0, False),
    ]


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_extra_channels_attachments_metadata(
    tmp_path: Path, flavour: str, frames: list[np.ndarray], camera: CameraModel
) -> None:
    path = tmp_path / "log.mcap"
    lw.WRITERS[flavour](
        path,
        iter(frames),  # an iterator works as well as a list
        camera,
        extra_channels=True,
        attachments=[("calib.yaml", "application/yaml", b"fx: 1\n")],
        metadata={"drive": {"vehicle": "test"}},
    )
    got = read(path)
    assert len(got.frames) == 3
    assert set(got.others) == {"/rosout" if flavour.startswith("ros") else "/log"}
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert [(a.name, a.data) for a in reader.iter_attachments()] == [("calib.yaml", b"fx: 1\n")]
        assert [(m.name, m.metadata) for m in reader.iter_metadata()] == [("drive", {"vehicle": "test"})]


def test_json_schemas_validate_the_messages(tmp_path: Path, frames: list[np.ndarray], camera: CameraModel) -> None:
    import jsonschema  # the test extra
    for encoding in ("rgb8", "jpeg"):
        path = tmp_path / f"{encoding}.mcap"
        lw.write_foxglove_json(
            path,
            frames[:1],
            camera,
            encoding=encoding,
            tf_static=Transform("a", "b", (0, 0, 0), (0, 0, 0, 1)),
            extra_channels=True,
        )
        with open(path, "rb") as f:
            for schema, _, message in make_reader(f).iter_messages():
                assert schema.encoding == "jsonschema"
                spec = json.loads(schema.data)
                assert spec["title"] == schema.name
                jsonschema.validate(json.loads(message.data), spec)


# ---------------------------------------------------------------------------------------------------------------------
# Logs from rosbags (`ros2 bag record -s mcap` layout) and the foxglove SDK


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "mono8", "bayer_rggb8", "jpeg", "png"])
def test_rosbags_rosbag2_mcap(
    tmp_path: Path, encoding: str, frames: list[np.ndarray], camera: CameraModel, tf_static: Transform
) -> None:
    path = write_rosbag2_mcap(tmp_path / "bag", frames, camera, encoding=encoding, tf_static=tf_static)
    got = read(path)
    assert len(got.frames) == 3
    for i, (fr, src) in enumerate(zip(got.frames, frames, strict=True)):
        check_pixels(encoding, fr.image, src)
        assert fr.header_stamp == fr.log_time == lw.START_NS + i * 100_000_000
        assert fr.frame_id == "camera_optical_frame"
    assert got.cameras[0].fx == camera.fx and got.cameras[0].distortion == camera.distortion
    assert got.transforms[0].parent == "base_footprint" and got.transforms[0].rotation == tf_static.rotation


@pytest.mark.parametrize("encoding", ["rgb8", "bgra8", "mono16", "yuv422", "jpeg", "png"])
def test_foxglove_sdk(
    tmp_path: Path, encoding: str, frames: list[np.ndarray], camera: CameraModel, tf_static: Transform
) -> None:
    path = write_foxglove_sdk(tmp_path / "sdk.mcap", frames, camera, encoding=encoding, tf_static=tf_static)
    got = read(path)
    assert len(got.frames) == 3
    for i, (fr, src) in enumerate(zip(got.frames, frames, strict=True)):
        check_pixels(encoding, fr.image, src)
        assert fr.header_stamp == fr.log_time == lw.START_NS + i * 100_000_000
        assert fr.frame_id == "camera_optical_frame"
    assert got.cameras[0] == CameraModel(
        camera.width,
        camera.height,
        camera.fx,
        camera.fy,
        camera.cx,
        camera.cy,
        camera.distortion_model,
        camera.distortion,
        "camera_optical_frame",
        "/camera/camera_info",
    )
    assert got.transforms[0].translation == tf_static.translation


def test_one_decoder_across_files(tmp_path: Path, frames: list[np.ndarray], camera: CameraModel) -> None:
    # Channel and schema ids restart in every file; a decoder reused on another file must not mix them up.
    dec = MessageDecoder()
    for flavour in FLAVOURS:
        path = tmp_path / f"{flavour}.mcap"
        lw.WRITERS[flavour](path, frames[:1], camera, camera_info_topic=None)
        with open(path, "rb") as f:
            ((schema, channel, message),) = make_reader(f).iter_messages()
        obj = dec.decode(schema, channel, message.data)
        fr = frame_from("image", obj, channel.topic, message.log_time, message.publish_time, 0)
        np.testing.assert_array_equal(fr.image, frames[0])


# ---------------------------------------------------------------------------------------------------------------------
# Damaged content


def ros2_image_message(tmp_path: Path, msg: dict[str, Any], compressed: bool = False) -> tuple[Any, str]:
    """Write one (possibly damaged) image message with mcap_ros2's writer and return it decoded, and its kind."""
    from mcap_ros2.writer import Writer

    path = tmp_path / "bad.mcap"
    name, text = (
        ("sensor_msgs/msg/CompressedImage", lw.ROS2_COMPRESSED_IMAGE)
        if compressed
        else ("sensor_msgs/msg/Image", lw.ROS2_IMAGE)
    )
    header = {"stamp": {"sec": 1, "nanosec": 0}, "frame_id": "cam"}
    with open(path, "wb") as f:
        w = Writer(f)
        w.write_message("/cam/image", w.register_msgdef(name, text), {"header": header, **msg}, log_time=1)
        w.finish()
    with open(path, "rb") as f:
        ((schema, channel, message),) = make_reader(f).iter_messages()
    return MessageDecoder().decode(schema, channel, message.data), classify(schema.name, "cdr")  # type: ignore[return-value]


def raw(tmp_path: Path, **fields: Any) -> Frame:
    msg = {"height": 48, "width": 64, "encoding": "rgb8", "is_bigendian": 0, "step": 64 * 3, "data": bytes(48 * 64 * 3)}
    msg.update(fields)
    obj, kind = ros2_image_message(tmp_path, msg)
    return frame_from(kind, obj, "/cam/image", 1, 1, 0)


def compressed(tmp_path: Path, data: bytes, fmt: str = "rgb8; jpeg compressed bgr8") -> Frame:
    obj, kind = ros2_image_message(tmp_path, {"format": fmt, "data": data}, compressed=True)
    return frame_from(kind, obj, "/cam/image", 1, 1, 0)


def jpeg_bytes(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    return buf.tobytes()


def test_raw_short_data(tmp_path: Path) -> None:
    with pytest.raises(DecodeError, match=r"/cam/image: field 'data' has 9215 bytes, expected height\*step = 48\*192"):
        raw(tmp_path, data=bytes(48 * 64 * 3 - 1))


def test_raw_step_too_small(tmp_path: Path) -> None:
    with pytest.raises(DecodeError, match=r"/cam/image: field 'step' is 100, less than width\*bytes_per_pixel = 64\*3"):
        raw(tmp_path, step=100, data=bytes(4800))


def test_raw_step_disagrees_with_data(tmp_path: Path) -> None:
    with pytest.raises(DecodeError, match=r"field 'data' has 9216 bytes, expected height\*step = 48\*200"):
        raw(tmp_path, step=200)


def test_raw_unknown_encoding(tmp_path: Path) -> None:
    with pytest.raises(DecodeError, match=r"/cam/image: field 'encoding' is 'nv12', .*supported: rgb8, bgr8"):
        raw(tmp_path, encoding="nv12")


def test_yuv_odd_width(tmp_path: Path) -> None:
    with pytest.raises(DecodeError, match="needs an even width"):
        raw(tmp_path, encoding="yuv422", width=63, step=126, data=bytes(48 * 126))


@pytest.mark.parametrize(("width", "height"), [(100_000, 100_000), (16_385, 1), (16_000, 16_000)])
def test_raw_huge_dimensions_refused_without_allocating(tmp_path: Path, width: int, height: int) -> None:
    tracemalloc.start()
    try:
        with pytest.raises(
            DecodeError, match=rf"/cam/image: image claims {width}x{height} pixels, over pedlog's limit"
        ):
            raw(tmp_path, width=width, height=height, step=width * 3, data=b"\0" * 16)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 5_000_000


def test_json_huge_image_refused_before_base64(camera: CameraModel) -> None:
    obj = {"width": 100_000, "height": 100_000, "encoding": "rgb8", "step": 300_000, "data": "not base64 !"}
    with pytest.raises(DecodeError, match="claims 100000x100000 pixels"):
        frame_from("image", obj, "/cam", 0, 0, 0)


def test_json_bad_base64() -> None:
    obj = {"width": 2, "height": 1, "encoding": "mono8", "step": 2, "data": "@@@"}
    with pytest.raises(DecodeError, match="/cam: field 'data' is not valid base64"):
        frame_from("image", obj, "/cam", 0, 0, 0)


def test_truncated_jpeg(tmp_path: Path, frames: list[np.ndarray]) -> None:
    data = jpeg_bytes(frames[0])
    sos = data.index(b"\xff\xda")
    for cut in (sos - 10, sos + 40, len(data) - 2):  # in the tables, just into the scan, just before EOI
        with pytest.raises(DecodeError, match=r"/cam/image: field 'data' is a truncated JPEG \(no scan or no end-of"):
            compressed(tmp_path, data[:cut])


def test_jpeg_with_zero_padding_after_eoi(tmp_path: Path, frames: list[np.ndarray]) -> None:
    # UVC MJPEG drivers hand over fixed-size buffers: the JPEG ends early and zeros follow.
    fr = compressed(tmp_path, jpeg_bytes(cv2.cvtColor(frames[0], cv2.COLOR_RGB2BGR)) + bytes(1000))
    check_pixels("jpeg", fr.image, frames[0])


def test_truncated_png(tmp_path: Path, frames: list[np.ndarray]) -> None:
    ok, buf = cv2.imencode(".png", frames[0])
    assert ok
    with pytest.raises(DecodeError, match=r"/cam/image: field 'data' is a corrupt PNG"):
        compressed(tmp_path, buf.tobytes()[: buf.size // 2], "png")


def _opencv_rgb(data: bytes) -> np.ndarray:
    """What pedlog decoded a JPEG to before simplejpeg: cv2.imdecode, then BGR (or grey) -> RGB."""
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    return cv2.cvtColor(img, cv2.COLOR_GRAY2RGB if img.ndim == 2 else cv2.COLOR_BGR2RGB)


@pytest.mark.parametrize(
    ("what", "params"),
    [
        ("4:2:0", [cv2.IMWRITE_JPEG_QUALITY, 90]),
        ("4:4:4", [cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444]),
        ("progressive", [cv2.IMWRITE_JPEG_PROGRESSIVE, 1]),
        ("restart markers", [cv2.IMWRITE_JPEG_RST_INTERVAL, 2]),
        ("grey", []),
    ],
)
def test_jpeg_pixels_are_opencvs_to_the_bit(what: str, params: list[int]) -> None:
    # The detector's goldens were made from OpenCV's pixels: the decoder that replaced it must give the same ones.
    rng = np.random.default_rng(7)
    img = cv2.GaussianBlur(rng.integers(0, 256, (97, 131, 3), dtype=np.uint8), (5, 5), 0)  # odd sizes: edge blocks
    if what == "grey":
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    ok, buf = cv2.imencode(".jpg", img, params)
    assert ok
    data = buf.tobytes()
    got, kind = decode_compressed(data, "jpeg", topic="/cam")
    assert kind == "jpeg" and got.shape == (97, 131, 3) and got.flags.c_contiguous
    np.testing.assert_array_equal(got, _opencv_rgb(data))
    stored_rgb, _ = decode_compressed(data, "rgb8; jpeg compressed rgb8", topic="/cam")  # channels as stored
    np.testing.assert_array_equal(stored_rgb, got[..., ::-1])


def test_jpeg_with_a_damaged_scan_is_refused_in_libjpegs_words(
    tmp_path: Path, frames: list[np.ndarray], capfd: pytest.CaptureFixture[str]
) -> None:
    # 200 bytes cut from the middle of the scan: SOI, tables, SOS and EOI are all there. OpenCV printed libjpeg's
    # warning on stderr and returned the frame with its lost blocks made up; pedlog reported nothing.
    big = cv2.resize(frames[0], (320, 240))
    data = jpeg_bytes(big)
    sos = data.index(b"\xff\xda")
    mid = (sos + len(data)) // 2
    damaged = data[:mid] + data[mid + 200 :]
    assert cv2.imdecode(np.frombuffer(damaged, np.uint8), cv2.IMREAD_COLOR) is not None  # OpenCV's made-up frame
    capfd.readouterr()
    with pytest.raises(DecodeError, match=r"/cam/image: field 'data' is a corrupt JPEG \(\d+ bytes; libjpeg: Corrupt JPEG"):
        compressed(tmp_path, damaged)
    assert capfd.readouterr() == ("", "")  # nothing of libjpeg's own on stderr


def test_jpeg_with_extraneous_bytes_before_a_marker_decodes_whole(tmp_path: Path, frames: list[np.ndarray]) -> None:
    # Junk between the scan and EOI: libjpeg warns ("N extraneous bytes before marker 0xd9") and loses no pixel.
    data = jpeg_bytes(cv2.cvtColor(frames[0], cv2.COLOR_RGB2BGR))
    fr = compressed(tmp_path, data[:-2] + b"\x00\x01\x02\x03" + data[-2:])
    np.testing.assert_array_equal(fr.image, compressed(tmp_path, data).image)


def test_jpeg_and_png_decodes_leave_stderr_alone(monkeypatch: pytest.MonkeyPatch, frames: list[np.ndarray]) -> None:
    # fd 2 belongs to the whole process: while it pointed at /dev/null, another thread's fatal message (a C++
    # library's abort) was lost. JPEGs (simplejpeg) and PNGs (Pillow) no longer take that path, damaged ones neither.
    from pedlog.io import pixels

    monkeypatch.setattr(pixels, "_fd2_silenced", lambda: pytest.fail("a decode silenced fd 2"))
    img, _ = decode_compressed(jpeg_bytes(frames[0]), "jpeg", topic="/cam")
    assert img.shape == frames[0].shape
    ok, png = cv2.imencode(".png", frames[0])
    assert ok
    img, _ = decode_compressed(png.tobytes(), "png", topic="/cam")
    assert img.shape == frames[0].shape
    with pytest.raises(DecodeError, match="corrupt PNG"):
        decode_compressed(png.tobytes()[: png.size // 2], "png", topic="/cam")


def _libpng_rgb(data: bytes, stored_as_rgb: bool) -> np.ndarray:
    """What pedlog made of a PNG through OpenCV (libpng) until session 15: the reference for Pillow's pixels."""
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    if img.ndim == 2 or img.shape[2] == 1:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    if img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_RGBA2RGB if stored_as_rgb else cv2.COLOR_BGRA2RGB)
    return np.ascontiguousarray(img) if stored_as_rgb else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _png_variants(rgb: np.ndarray) -> dict[str, bytes]:
    """The same picture as PNGs of every colour type and bit depth a camera driver or a converter writes."""
    import io

    from PIL import Image

    def cv(img: np.ndarray, *params: int) -> bytes:
        ok, buf = cv2.imencode(".png", img, list(params))
        assert ok
        return buf.tobytes()

    def pil(img: Image.Image, **kw: object) -> bytes:
        out = io.BytesIO()
        img.save(out, format="PNG", **kw)
        return out.getvalue()

    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    alpha = np.linspace(0, 255, rgb.shape[1], dtype=np.uint8)[None].repeat(rgb.shape[0], 0)
    im = Image.fromarray(rgb)
    return {
        "rgb8": cv(bgr),
        "rgba8": cv(np.dstack([bgr, alpha])),
        "grey8": cv(grey),
        "grey16": cv(grey.astype(np.uint16) * 257 + 3),
        "rgb16": cv(bgr.astype(np.uint16) * 257 + 5),
        "rgba16": cv(np.dstack([bgr, alpha]).astype(np.uint16) * 256),
        "bilevel": cv(grey, cv2.IMWRITE_PNG_BILEVEL, 1),
        "grey+alpha": pil(Image.fromarray(np.dstack([grey, alpha]), "LA")),
        "palette": pil(im.quantize(64)),
        "palette+transparency": pil(im.quantize(16), transparency=3),
        "grey4": pil(Image.fromarray(grey // 17 * 17), bits=4),
        "grey2": pil(Image.fromarray(grey // 85 * 85), bits=2),
    }


@pytest.mark.parametrize("stored_as_rgb", [False, True])
def test_png_pixels_are_libpng_s_for_every_colour_type(frames: list[np.ndarray], stored_as_rgb: bool) -> None:
    fmt = "rgb8; png compressed rgb8" if stored_as_rgb else "bgr8; png compressed bgr8"
    for name, data in _png_variants(frames[0]).items():
        image, kind = decode_compressed(data, fmt, topic="/cam")
        assert kind == "png" and image.dtype == np.uint8 and image.flags.c_contiguous, name
        np.testing.assert_array_equal(image, _libpng_rgb(data, stored_as_rgb), err_msg=name)


def test_a_png_with_a_damaged_stream_is_refused_with_the_reason(frames: list[np.ndarray]) -> None:
    ok, buf = cv2.imencode(".png", frames[0])
    assert ok
    data = bytearray(buf.tobytes())
    idat = data.index(b"IDAT")
    data[idat + 10] ^= 0xFF  # one flipped byte inside the compressed pixels: zlib cannot inflate them
    with pytest.raises(DecodeError, match=r"^/cam: field 'data' is a corrupt PNG \(\d+ bytes, header says 64x48\): \w"):
        decode_compressed(bytes(data), "png", topic="/cam")


def test_garbage_jpeg(tmp_path: Path) -> None:
    with pytest.raises(DecodeError, match=r"/cam/image: field 'data' is not a valid JPEG"):
        compressed(tmp_path, b"this is not an image at all")


def test_jpeg_with_damaged_tables(tmp_path: Path, frames: list[np.ndarray]) -> None:
    data = bytearray(jpeg_bytes(frames[0]))
    sos = data.index(b"\xff\xda")
    data[20:sos] = b"\x00" * (sos - 20)  # wipe the quantisation / Huffman tables, keep SOI, SOS and EOI
    with pytest.raises(DecodeError, match=r"/cam/image: field 'data' is (not a valid|a corrupt) JPEG"):
        compressed(tmp_path, bytes(data))


def test_corrupt_png(tmp_path: Path, frames: list[np.ndarray]) -> None:
    ok, buf = cv2.imencode(".png", frames[0])
    assert ok
    data = bytearray(buf.tobytes())
    data[40:-12] = bytes(len(data) - 52)  # zero the compressed image data, keep signature, IHDR and IEND
    with pytest.raises(
        DecodeError, match=r"/cam/image: field 'data' is a corrupt PNG \(\d+ bytes, header says 64x48\)"
    ):
        compressed(tmp_path, bytes(data), "bgr8; png compressed bgr8")


def test_unknown_compressed_format(tmp_path: Path, frames: list[np.ndarray]) -> None:
    with pytest.raises(
        DecodeError, match=r"field 'format' is 'webp', which pedlog cannot decode \(supported: jpeg, png\)"
    ):
        compressed(tmp_path, jpeg_bytes(frames[0]), "webp")


def patched_jpeg(img: np.ndarray, width: int, height: int) -> bytes:
    data = bytearray(jpeg_bytes(img))
    sof = data.index(b"\xff\xc0")
    struct.pack_into(">HH", data, sof + 5, height, width)
    return bytes(data)


def patched_png(img: np.ndarray, width: int, height: int) -> bytes:
    ok, buf = cv2.imencode(".png", img)
    assert ok
    data = bytearray(buf.tobytes())
    struct.pack_into(">II", data, 16, width, height)
    return bytes(data)


@pytest.mark.parametrize("kind", ["jpeg", "png"])
def test_compressed_huge_header_refused_before_decoding(tmp_path: Path, kind: str, frames: list[np.ndarray]) -> None:
    data = (patched_jpeg if kind == "jpeg" else patched_png)(frames[0], 60_000, 60_000)
    assert (jpeg_size if kind == "jpeg" else png_size)(data) == (60_000, 60_000)
    tracemalloc.start()
    try:
        with pytest.raises(DecodeError, match=rf"/cam/image: {kind.upper()} header claims 60000x60000 pixels, over"):
            compressed(tmp_path, data, f"rgb8; {kind} compressed bgr8")
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 5_000_000


def test_undecodable_message_names_the_topic() -> None:
    from mcap.records import Channel, Schema

    schema = Schema(id=1, name="sensor_msgs/msg/Image", encoding="ros2msg", data=lw.ROS2_IMAGE.encode())
    channel = Channel(id=1, topic="/cam/image", message_encoding="cdr", schema_id=1, metadata={})
    with pytest.raises(DecodeError, match=r"/cam/image: cannot decode message"):
        MessageDecoder().decode(schema, channel, b"\x00\x01\x00\x00\x05")


def test_unparseable_schema_names_the_topic() -> None:
    from mcap.records import Channel, Schema

    schema = Schema(id=1, name="sensor_msgs/msg/Image", encoding="ros2msg", data=b"floaty32 x\n")
    channel = Channel(id=1, topic="/cam/image", message_encoding="cdr", schema_id=1, metadata={})
    with pytest.raises(DecodeError, match=r"/cam/image: cannot parse schema 'sensor_msgs/msg/Image'"):
        MessageDecoder().decode(schema, channel, b"\x00\x01\x00\x00")


@pytest.mark.parametrize(
    "text", [b"floaty32 x\n", b"int32[x] a\n", b"bogus\n", b"uint8 a b c\n", b"int32 a\n===\nMSG: foo\nint33[ x\n"]
)
def test_unparseable_schema_prints_nothing(text: bytes, capfd: pytest.CaptureFixture[str]) -> None:
    """mcap_ros2's parser prints "Error processing ..." before it raises; pedlog's DecodeError is the only report."""
    from mcap.records import Channel, Schema

    schema = Schema(id=1, name="pkg/msg/T", encoding="ros2msg", data=text)
    channel = Channel(id=1, topic="/t", message_encoding="cdr", schema_id=1, metadata={})
    with pytest.raises(DecodeError, match=r"^/t: cannot parse schema 'pkg/msg/T' \(\w+: .+\)$"):
        MessageDecoder().decode(schema, channel, b"\x00\x01\x00\x00")
    out, err = capfd.readouterr()
    assert (out, err) == ("", "")


def test_decoders_write_nothing_to_stderr_in_a_plain_process(tmp_path: Path) -> None:
    """Outside pytest (no log handlers): a bad ROS 2 schema and a ROS 1 string that is not UTF-8 print nothing.

    genpy logs the replaced characters on logger "rosout"; without a handler, logging would print it on stderr.
    """
    import subprocess
    import sys

    code = (
        "import struct\n"
        "from mcap.records import Channel, Schema\n"
        "from pedlog.io.decode import MessageDecoder\n"
        "from pedlog.errors import DecodeError\n"
        "s = Schema(id=1, name='pkg/msg/T', encoding='ros2msg', data=b'bogus\\n')\n"
        "c = Channel(id=1, topic='/t', message_encoding='cdr', schema_id=1, metadata={})\n"
        "try:\n"
        "    MessageDecoder().decode(s, c, b'\\0\\1\\0\\0')\n"
        "except DecodeError:\n"
        "    pass\n"
        "s = Schema(id=1, name='std_msgs/String', encoding='ros1msg', data=b'string data\\n')\n"
        "c = Channel(id=1, topic='/s', message_encoding='ros1', schema_id=1, metadata={})\n"
        "obj = MessageDecoder().decode(s, c, struct.pack('<I', 5) + b'\\xff\\xfeabc')\n"
        "assert obj.data.endswith('abc'), obj.data\n"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=tmp_path, check=False)
    assert p.returncode == 0, p.stderr
    assert (p.stdout, p.stderr) == ("", "")


def test_camera_info_with_short_k() -> None:
    obj = {"width": 64, "height": 48, "K": [1.0, 0.0, 2.0], "D": [], "distortion_model": ""}
    with pytest.raises(DecodeError, match="/cam/info: field 'K' has 3 values, expected 9"):
        camera_from(obj, "foxglove.CameraCalibration", "/cam/info")


def test_json_compressed_is_base64(frames: list[np.ndarray]) -> None:
    data = jpeg_bytes(cv2.cvtColor(frames[1], cv2.COLOR_RGB2BGR))
    obj = {
        "timestamp": {"sec": 1, "nsec": 2},
        "frame_id": "c",
        "format": "jpeg",
        "data": base64.b64encode(data).decode(),
    }
    fr = frame_from("compressed_image", obj, "/cam", 10, 9, 4)
    assert fr.compressed == data and fr.header_stamp == 1_000_000_002 and fr.index == 4
    check_pixels("jpeg", fr.image, pattern(1))
