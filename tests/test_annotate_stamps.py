"""Annotations as Foxglove-compatible viewers pair and draw them: stamped with the image's header stamp (its log time
when it has none), whatever clock the tracker ran on, and every shape inside the image."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from pedlog.pipeline import RunConfig, run
from pedlog.review import annotate
from pedlog.sample import SAMPLE_LOG
from pedlog.testing.logwriters import LOG_DELAY_NS, PUBLISH_DELAY_NS, write_ros2
from pedlog.testing.messages import ROS2_IMAGE
from pedlog.types import CameraModel, Detections, Frame

H, W = 48, 64
CAMERA = CameraModel(W, H, 60.0, 60.0, 31.5, 23.5, "plumb_bob", (0.0,) * 5, "cam_optical")
FLAGS = {"fx": 60.0, "fy": 60.0, "cx": 31.5, "cy": 23.5, "camera_height": 1.5}
SAMPLE_TOPIC = "/camera/image_raw/compressed"


def _stamp(ts: dict | object) -> int:
    if isinstance(ts, dict):
        return ts["sec"] * 1_000_000_000 + ts["nsec"]
    return ts.seconds * 1_000_000_000 + ts.nanos  # type: ignore[attr-defined]


def _outputs(path: Path, image_topic: str) -> dict[str, list]:
    """Return the image messages (log time, header stamp) and pedlog's three channels of one camera, decoded."""
    got: dict[str, list] = {"images": [], "pedestrians": [], "annotations": [], "ranges": []}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _s, _ch, msg, obj in reader.iter_decoded_messages(topics=[image_topic]):
            got["images"].append((msg.log_time, obj.header.stamp.sec * 1_000_000_000 + obj.header.stamp.nanosec))
        for kind in ("pedestrians", "annotations", "ranges"):
            for _s, _ch, msg in reader.iter_messages(topics=[annotate.output_topic(image_topic, kind)]):
                got[kind].append(ImageAnnotations.FromString(msg.data) if kind == "annotations" else json.loads(msg.data))
    return got


@pytest.mark.parametrize("time_source", ["log", "publish"])
def test_outputs_carry_the_images_header_stamp_whatever_the_tracker_clock(tmp_path: Path, time_source: str) -> None:
    log, out = tmp_path / "in.mcap", tmp_path / "out.mcap"
    rng = np.random.default_rng(3)
    write_ros2(log, [rng.integers(0, 255, (H, W, 3), dtype=np.uint8) for _ in range(3)], CAMERA)
    run(RunConfig(input=log, output=out, time_source=time_source, **FLAGS))
    got = _outputs(out, "/camera/image_raw")
    assert len(got["images"]) == len(got["pedestrians"]) == len(got["annotations"]) == len(got["ranges"]) == 3
    for (log_time, header), ped, ann, rng_msg in zip(
        got["images"], got["pedestrians"], got["annotations"], got["ranges"], strict=True
    ):
        assert header == log_time - LOG_DELAY_NS  # the writer tells the three times apart
        assert _stamp(ped["timestamp"]) == _stamp(rng_msg["timestamp"]) == _stamp(ann.timestamp) == header


def test_an_image_without_a_header_stamp_is_stamped_with_its_log_time(tmp_path: Path) -> None:
    """A driver that never sets the stamp (zero): the log time stands in, as the tracker's clock already does."""
    from mcap_ros2.writer import Writer

    log, out = tmp_path / "in.mcap", tmp_path / "out.mcap"
    times = [5_000_000_000 + k * 100_000_000 for k in range(3)]
    with open(log, "wb") as f:
        w = Writer(f)
        schema = w.register_msgdef("sensor_msgs/msg/Image", ROS2_IMAGE)
        for t in times:
            msg = {"header": {"stamp": {"sec": 0, "nanosec": 0}, "frame_id": "cam"}, "height": H, "width": W,
                   "encoding": "mono8", "is_bigendian": 0, "step": W, "data": bytes(range(256)) * (H * W // 256)}
            w.write_message("/cam/image_raw", schema, msg, log_time=t, publish_time=t + PUBLISH_DELAY_NS)
        w.finish()
    run(RunConfig(input=log, output=out, time_source="publish", **FLAGS))
    got = _outputs(out, "/cam/image_raw")
    assert [h for _t, h in got["images"]] == [0, 0, 0]
    assert [_stamp(p["timestamp"]) for p in got["pedestrians"]] == times
    assert [_stamp(a.timestamp) for a in got["annotations"]] == times


def test_shapes_are_clipped_to_the_image_and_the_pedestrian_array_keeps_the_detection() -> None:
    frame = Frame("/cam", np.zeros((48, 64, 3), np.uint8), 10, 11, 9)
    # A pedestrian cut by the left, top and right edges, its feet below the image.
    dets = Detections(np.array([[-5.0, -3.0, 70.5, 52.0]]), np.array([0.9]),
                      np.array([[[30.0, -2.0], [-4.0, 55.0], [66.0, 49.0]]])).with_fields(
        track_id=np.array([3]), confirmed=np.array([True]))
    msg = ImageAnnotations.FromString(annotate.image_annotations(frame, dets, 9))
    points = [(p.x, p.y) for shape in msg.points for p in shape.points]
    assert len(points) == 4 + 3 + 3  # box, the three parts, the head-to-feet strip
    assert all(0.0 <= x <= 64.0 and 0.0 <= y <= 48.0 for x, y in points)
    assert [(p.x, p.y) for p in msg.points[0].points] == [(0.0, 0.0), (64.0, 0.0), (64.0, 48.0), (0.0, 48.0)]
    assert [(p.x, p.y) for p in msg.points[1].points] == [(30.0, 0.0), (0.0, 48.0), (64.0, 48.0)]
    assert all(0.0 <= t.position.x <= 64.0 and 0.0 <= t.position.y <= 48.0 for t in msg.texts)
    ped = annotate.pedestrian_array(frame, dets, 9)["pedestrians"][0]
    assert ped["box"] == {"x1": -5.0, "y1": -3.0, "x2": 70.5, "y2": 52.0}
    assert ped["left_foot"] == {"x": -4.0, "y": 55.0}


def test_on_the_sample_boxes_past_the_right_edge_are_drawn_inside_and_stamped_by_header(tmp_path: Path) -> None:
    """Frames 72-75 of the sample hold a pedestrian walking out on the right: its box ends past the 768 px edge."""
    out = tmp_path / "out.mcap"
    run(RunConfig(input=Path(SAMPLE_LOG), output=out, start_s=7.2, end_s=7.6, threads=1))
    got = _outputs(out, SAMPLE_TOPIC)
    assert [m["frame_index"] for m in got["pedestrians"]] == [72, 73, 74, 75]
    assert max(p["box"]["x2"] for m in got["pedestrians"] for p in m["pedestrians"]) > 768.0  # the case is there
    points = [(q.x, q.y) for a in got["annotations"] for shape in a.points for q in shape.points]
    assert points and all(0.0 <= x <= 768.0 and 0.0 <= y <= 576.0 for x, y in points)
    stamps = dict(got["images"])  # log time -> header stamp
    assert all(h != t for t, h in stamps.items())  # the sample's stamps differ from its log times
    ann_stamps = [_stamp(a.timestamp) for a in got["annotations"]]
    assert set(ann_stamps) <= set(stamps.values()) and len(set(ann_stamps)) == 4
    assert all(_stamp(s.timestamp) == _stamp(a.timestamp) for a in got["annotations"] for s in [*a.points, *a.texts])
    assert ann_stamps == [_stamp(m["timestamp"]) for m in got["pedestrians"]]
