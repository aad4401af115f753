"""annotate: pedlog's JSON messages against their JSON Schemas, foxglove.ImageAnnotations decoded with Foxglove's classes."""

from __future__ import annotations

import copy
import io
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation
from jsonschema import Draft202012Validator
from mcap.reader import make_reader
from mcap.writer import Writer
from mcap_protobuf.decoder import DecoderFactory
from mcap_protobuf.schema import build_file_descriptor_set

from pedlog.review import annotate
from pedlog.review.annotate import (
    encode_json,
    image_annotations,
    image_annotations_schema,
    load_schema,
    pedestrian_array,
    range_series,
    track_color,
)
from pedlog.tracking.events import EventDetector, event_message
from pedlog.types import Detections, Frame

T0 = 1_700_000_000_123_456_789
TOPIC = "/cam/front/image_raw"


def make_frame(index: int = 0, topic: str = TOPIC) -> Frame:
    """Return a small frame that holds make_dets' pedestrians; annotate looks only at its size (shapes are clipped)."""
    t = T0 + index * 50_000_000
    return Frame(topic, np.zeros((100, 160, 3), np.uint8), t, t + 1, t - 5, frame_id="cam_front", index=index)


def make_dets(
    track_id: list[int] | None = (7, 8),
    *,
    confirmed: list[bool] | None = None,
    range_m: float | list[float] = 12.3,
    ttc_s: float | list[float] = math.nan,
) -> Detections:
    """Return tracked detections with every optional field filled (one pedestrian per track id)."""
    n = 2 if track_id is None else len(track_id)
    xyxy = np.array([[10 + 30 * i, 5, 30 + 30 * i, 60] for i in range(n)], float)
    parts = np.array([[[20 + 30 * i, 7], [15 + 30 * i, 59], [25 + 30 * i, 59]] for i in range(n)], float)
    d = Detections(xyxy.reshape(n, 4), np.full(n, 0.8), parts.reshape(n, 3, 2))
    if track_id is None:
        return d
    rng = np.broadcast_to(np.asarray(range_m, float), (n,)).copy()
    return d.with_fields(
        track_id=np.array(track_id, np.int64),
        confirmed=np.array(confirmed if confirmed is not None else [True] * n),
        range_m=rng + 0.2,
        range_sigma_m=np.full(n, 0.6),
        position_m=np.stack([np.full(n, 1.5), rng], axis=1),
        track_range_m=rng,
        track_range_sigma_m=np.full(n, 0.4),
        range_rate_mps=np.full(n, -1.5),
        ttc_s=np.broadcast_to(np.asarray(ttc_s, float), (n,)).copy(),
    )


def event(kind: str, track_id: int, value: float, threshold: float, topic: str, nsec: int) -> dict:
    """Return the pedlog.Event message expected, written out in full (every time here is in second 1_700_000_000)."""
    return {
        "schema_version": "1.0",
        "kind": kind,
        "track_id": track_id,
        "value": value,
        "threshold": threshold,
        "image_topic": topic,
        "timestamp": {"sec": 1_700_000_000, "nsec": nsec},
    }


def validator(name: str) -> Draft202012Validator:
    schema = json.loads(load_schema(name))
    Draft202012Validator.check_schema(schema)
    return Draft202012Validator(schema)


@pytest.mark.parametrize("name", annotate.SCHEMA_NAMES)
def test_schema_files_are_valid_draft_2020_12(name: str) -> None:
    schema = json.loads(load_schema(name))
    assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    assert schema["title"] == name
    Draft202012Validator.check_schema(schema)
    repo_file = Path(__file__).resolve().parent.parent / "schemas" / f"{name}.json"
    assert load_schema(name) == repo_file.read_bytes()


def test_load_schema_rejects_unknown_name() -> None:
    with pytest.raises(ValueError, match=re.escape("unknown pedlog schema 'pedlog.Nope'")):
        load_schema("pedlog.Nope")


def test_pedestrian_array_matches_schema_and_values() -> None:
    msg = pedestrian_array(make_frame(3), make_dets(), T0)
    validator(annotate.PEDESTRIAN_ARRAY).validate(msg)
    assert msg["schema_version"] == annotate.SCHEMA_VERSION
    assert msg["image_topic"] == TOPIC and msg["frame_id"] == "cam_front" and msg["frame_index"] == 3
    assert msg["timestamp"] == {"sec": 1_700_000_000, "nsec": 123_456_789}
    p = msg["pedestrians"][0]
    assert p["track_id"] == 7 and p["confirmed"] is True
    assert p["box"] == {"x1": 10.0, "y1": 5.0, "x2": 30.0, "y2": 60.0}
    assert p["head"] == {"x": 20.0, "y": 7.0} and p["right_foot"] == {"x": 25.0, "y": 59.0}
    assert p["position_m"] == pytest.approx({"x": 1.5, "z": 12.3})
    assert p["track_range_m"] == pytest.approx(12.3) and p["range_m"] == pytest.approx(12.5)
    assert p["ttc_s"] is None  # NaN -> null
    # The encoded bytes are compact JSON that parse back to the same message.
    data = encode_json(msg)
    assert b" " not in data.replace(b"cam_front", b"")
    assert json.loads(data) == msg


def test_pedestrian_array_empty_and_untracked_frames_match_schema() -> None:
    v = validator(annotate.PEDESTRIAN_ARRAY)
    empty = pedestrian_array(make_frame(), Detections.empty(), T0)
    v.validate(empty)
    assert empty["pedestrians"] == []
    untracked = pedestrian_array(make_frame(), make_dets(None), T0)
    v.validate(untracked)
    p = untracked["pedestrians"][0]
    assert p["track_id"] is None and p["confirmed"] is False
    assert p["range_m"] is None and p["position_m"] is None and p["ttc_s"] is None


OPTIONAL_NUMBERS = ("range_m", "range_sigma_m", "track_range_m", "track_range_sigma_m", "range_rate_mps", "ttc_s")


def test_nan_everywhere_becomes_null() -> None:
    nan = np.array([math.nan])
    d = make_dets([3]).with_fields(
        range_m=nan, range_sigma_m=nan, track_range_m=nan, track_range_sigma_m=nan, range_rate_mps=nan, ttc_s=nan
    )
    d.parts[0, 0] = np.nan  # the head is missing
    d.parts[0, 2, 1] = np.nan  # half a right foot is no foot
    d.position_m[0, 0] = np.nan  # half a position is no position
    msg = pedestrian_array(make_frame(), d, T0)
    validator(annotate.PEDESTRIAN_ARRAY).validate(msg)
    p = msg["pedestrians"][0]
    assert {k: p[k] for k in (*OPTIONAL_NUMBERS, "head", "right_foot", "position_m")} == dict.fromkeys(
        (*OPTIONAL_NUMBERS, "head", "right_foot", "position_m")
    )
    assert p["left_foot"] == {"x": 15.0, "y": 59.0}
    assert json.loads(encode_json(msg)) == msg
    ranges = track_ranges_of(d)
    assert {k: ranges["tracks"][0][k] for k in ("range_m", "track_range_m", "ttc_s")} == dict.fromkeys(
        ("range_m", "track_range_m", "ttc_s")
    )


def track_ranges_of(d: Detections) -> dict:
    """Return the TrackRanges message of one frame as it is written (encoded, then parsed back)."""
    return json.loads(range_series(make_frame(), d, T0))


def test_encode_json_refuses_nan() -> None:
    with pytest.raises(ValueError, match="Out of range float values are not JSON compliant"):
        encode_json({"x": math.nan})


@pytest.mark.parametrize(
    "where",
    [("pedestrians", 0, "range_m"), ("pedestrians", 0, "ttc_s"), ("pedestrians", 0, "box", "x1"), ("pedestrians", 0, "score")],
)
def test_a_nan_in_a_message_is_refused_not_written(where: tuple) -> None:
    # The contract (schemas/README.md, the schemas' descriptions): an undefined number is null, never NaN. JSON Schema
    # cannot say "finite" (jsonschema takes float('nan') for a number, and json.loads reads the token NaN), so the
    # writer holds the contract: pedestrian_array writes null for NaN, and encode_json refuses a NaN left anywhere
    # instead of writing the non-JSON token NaN.
    msg = pedestrian_array(make_frame(), make_dets([1]), T0)
    assert b"NaN" not in encode_json(msg)
    bad = copy.deepcopy(msg)
    node = bad
    for key in where[:-1]:
        node = node[key]
    node[where[-1]] = math.nan
    with pytest.raises(ValueError, match="Out of range float values are not JSON compliant"):
        encode_json(bad)


def test_schema_rejects_missing_fields_wrong_types_and_another_major_version() -> None:
    v = validator(annotate.PEDESTRIAN_ARRAY)
    assert v.is_valid(pedestrian_array(make_frame(), make_dets([1]), T0))
    msg = pedestrian_array(make_frame(), make_dets([1]), T0)
    del msg["pedestrians"][0]["ttc_s"]
    assert not v.is_valid(msg)
    msg = pedestrian_array(make_frame(), make_dets([1]), T0)
    msg["pedestrians"][0]["range_m"] = "12.5"
    assert not v.is_valid(msg)
    msg = pedestrian_array(make_frame(), make_dets([1]), T0)
    msg["schema_version"] = "2.0"
    assert not v.is_valid(msg)


def test_image_annotations_decode_with_foxglove_classes() -> None:
    dets = make_dets([7, 8], confirmed=[True, False])
    msg = ImageAnnotations.FromString(image_annotations(make_frame(), dets, T0))
    assert msg.timestamp.seconds == 1_700_000_000 and msg.timestamp.nanos == 123_456_789
    assert [p.type for p in msg.points] == [
        PointsAnnotation.LINE_LOOP,
        PointsAnnotation.POINTS,
        PointsAnnotation.LINE_STRIP,
    ] * 2
    box, parts, strip = msg.points[:3]
    assert [(p.x, p.y) for p in box.points] == [(10, 5), (30, 5), (30, 60), (10, 60)]
    assert [(p.x, p.y) for p in parts.points] == [(20, 7), (15, 59), (25, 59)]
    assert [(p.x, p.y) for p in strip.points] == [(15, 59), (20, 7), (25, 59)]  # left foot, head, right foot
    # Track 7 has its own colour; unconfirmed track 8 is grey.
    c = box.outline_color
    assert (c.r, c.g, c.b) == pytest.approx(track_color(7))
    assert track_color(7) != annotate.GREY
    c8 = msg.points[3].outline_color
    assert (c8.r, c8.g, c8.b) == pytest.approx(annotate.GREY)
    assert [t.text for t in msg.texts] == ["id 7  12.3 m", "id 8  12.3 m"]


def test_track_colours_are_stable_and_distinct() -> None:
    a = ImageAnnotations.FromString(image_annotations(make_frame(0), make_dets([4, 5]), T0))
    b = ImageAnnotations.FromString(image_annotations(make_frame(1), make_dets([5, 4]), T0))
    colour = {t.text.split()[1]: (p.outline_color.r, p.outline_color.g) for t, p in zip(a.texts, a.points[::3], strict=True)}
    colour_b = {t.text.split()[1]: (p.outline_color.r, p.outline_color.g) for t, p in zip(b.texts, b.points[::3], strict=True)}
    assert colour == colour_b
    assert colour["4"] != colour["5"]
    assert track_color(None) == track_color(-1) == track_color(3, confirmed=False) == annotate.GREY


def test_image_annotations_empty_and_untracked() -> None:
    assert ImageAnnotations.FromString(image_annotations(make_frame(), Detections.empty(), T0)).points == []
    msg = ImageAnnotations.FromString(image_annotations(make_frame(), make_dets(None), T0))
    assert [t.text for t in msg.texts] == ["id -", "id -"]


def test_image_annotations_schema_round_trips_through_mcap() -> None:
    name, data = image_annotations_schema()
    assert name == "foxglove.ImageAnnotations"
    assert data == build_file_descriptor_set(ImageAnnotations).SerializeToString()
    buf = io.BytesIO()
    writer = Writer(buf)
    writer.start()
    sid = writer.register_schema(name=name, encoding="protobuf", data=data)
    cid = writer.register_channel(topic=f"{TOPIC}/pedlog/annotations", message_encoding="protobuf", schema_id=sid)
    writer.add_message(cid, log_time=T0, data=image_annotations(make_frame(), make_dets([7]), T0), publish_time=T0)
    writer.finish()
    buf.seek(0)
    decoded = [m for _, _, _, m in make_reader(buf, decoder_factories=[DecoderFactory()]).iter_decoded_messages()]
    assert decoded[0].texts[0].text == "id 7  12.3 m"


def test_range_series_matches_schema() -> None:
    d = make_dets([9, 2, 5]).with_fields(track_id=np.array([9, -1, 5]))
    msg = json.loads(range_series(make_frame(), d, T0))
    validator(annotate.TRACK_RANGES).validate(msg)
    assert [t["track_id"] for t in msg["tracks"]] == [5, 9]  # untracked left out, sorted
    assert msg["tracks"][0]["range_rate_mps"] == -1.5 and msg["tracks"][0]["ttc_s"] is None
    assert json.loads(range_series(make_frame(), Detections.empty(), T0))["tracks"] == []


def test_event_message_matches_schema() -> None:
    msg = event_message("ttc_below", 3, 1.5, 2.0, TOPIC, T0)
    validator(annotate.EVENT).validate(msg)
    with pytest.raises(ValueError, match="unknown event kind 'closer'"):
        event_message("closer", 3, 1.5, 2.0, TOPIC, T0)


def test_event_detector_fires_once_per_crossing() -> None:
    det = EventDetector(range_threshold_m=10.0, ttc_threshold_s=2.0)
    ranges = [15.0, 12.0, 9.5, 9.0, 10.5, 9.2, 12.0, 9.8, 8.0]  # crosses at 9.5; 10.5 is inside the re-arm margin
    fired = []
    for k, r in enumerate(ranges):
        fired.append(det.update(make_frame(k), make_dets([7], range_m=r), T0 + k))
    assert [len(f) for f in fired] == [0, 0, 1, 0, 0, 0, 0, 1, 0]
    first, second = fired[2][0], fired[7][0]
    validator(annotate.EVENT).validate(first)
    assert first == event("range_below", 7, 9.5, 10.0, TOPIC, 123_456_791)
    assert second == event("range_below", 7, 9.8, 10.0, TOPIC, 123_456_796)  # re-armed by 12.0, beyond 10 + 10 %
    assert det.summary == [first, second]


def test_event_detector_ttc_per_track_and_topic() -> None:
    det = EventDetector(range_threshold_m=1.0, ttc_threshold_s=2.0)  # 30 m never fires: only time to collision
    first = det.update(make_frame(0), make_dets([1, 2], range_m=30.0, ttc_s=[5.0, 1.5]), T0)
    assert first == [event("ttc_below", 2, 1.5, 2.0, TOPIC, 123_456_789)]
    # Track 1 crosses now; track 2 is still below from frame 0 and does not fire again.
    second = det.update(make_frame(1), make_dets([1, 2], range_m=30.0, ttc_s=[1.9, 1.2]), T0 + 1)
    assert second == [event("ttc_below", 1, 1.9, 2.0, TOPIC, 123_456_790)]
    assert det.update(make_frame(2), make_dets([1, 2], range_m=30.0, ttc_s=[1.0, 1.0]), T0 + 2) == []
    # The same track id on another camera is another track.
    other = det.update(make_frame(3, "/cam/rear"), make_dets([1], range_m=30.0, ttc_s=1.0), T0 + 3)
    assert other == [event("ttc_below", 1, 1.0, 2.0, "/cam/rear", 123_456_792)]
    assert det.summary == first + second + other


def test_event_detector_ignores_unconfirmed_and_untracked() -> None:
    det = EventDetector()
    assert det.update(make_frame(), make_dets([1], confirmed=[False], range_m=3.0), T0) == []
    assert det.update(make_frame(), make_dets(None), T0) == []
    # The smoothed range (3.0; the frame's own is 3.2) against the default 10 m; no ttc (NaN) means no ttc event.
    fired = det.update(make_frame(), make_dets([1], confirmed=[True], range_m=3.0), T0)
    assert fired == [event("range_below", 1, 3.0, 10.0, TOPIC, 123_456_789)]
