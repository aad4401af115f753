"""viz: what a reviewer meets in the viewer (layout, labels, plots, events), read back from real .rrd files."""

from __future__ import annotations

import colorsys
import dataclasses
from pathlib import Path

import cv2
import numpy as np
import pytest

from pedlog.errors import UsageError
from pedlog.review.viz import KEYPOINTS, RerunSink, _entity, _rgb8, box_label, event_text
from pedlog.review.viz_process import RerunProcess
from pedlog.types import Frame
from rrd_helpers import TOPIC, entity_data, frames, layout, views

CAM = _entity(TOPIC)
RANGE_EVENT = {"kind": "range_below", "track_id": 3, "value": 9.5, "threshold": 10.0}
TTC_EVENT = {"kind": "ttc_below", "track_id": 3, "value": 1.5, "threshold": 2.0}


def record(rrd: Path, n: int = 5, *, events_at: int = 3, sink: type = RerunSink, **options: object) -> Path:
    """Save n of rrd_helpers' frames, with a range and a TTC event on frame `events_at`."""
    with sink(save=rrd, **options) as s:
        for fr, d in frames(n, jpeg=True):
            s.log_frame(fr, d, fr.log_time, [RANGE_EVENT, TTC_EVENT] if fr.index == events_at else ())
    return rrd


def test_one_camera_layout_gives_the_image_most_of_the_window(tmp_path: Path) -> None:
    tree = layout(record(tmp_path / "one.rrd"))
    assert tree["kind"] == "horizontal" and tree["name"] == TOPIC  # named after its camera, not "Horizontal container"
    image, side = tree["contents"]
    assert image["class"] == "2D" and image["origin"] == CAM
    shares = tree["shares"]
    assert shares[0] / sum(shares) >= 0.7  # it had 3/5 of a window whose side panels took another third
    # The blueprint and selection panels start collapsed; the time panel, where the events are, stays open.
    assert tree["panels"] == {"blueprint_panel": 2, "selection_panel": 2, "time_panel": 3}
    assert [(v["class"], v["origin"]) for v in side["contents"]] == [
        ("TimeSeries", f"{CAM}/range"),
        ("TimeSeries", f"{CAM}/ttc"),
        ("TextLog", f"events/{CAM}"),
    ]


def test_range_plot_has_no_legend_and_ttc_is_held_to_the_horizon(tmp_path: Path) -> None:
    tree = layout(record(tmp_path / "plots.rrd", ttc_horizon_s=8.0))
    by_origin = {v["origin"]: v for v in views(tree)}
    assert by_origin[f"{CAM}/range"]["properties"]["PlotLegend"] == {"visible": False}
    ttc = by_origin[f"{CAM}/ttc"]
    assert ttc["properties"]["ScalarAxis"] == {"range": [0.0, 8.0], "zoom_lock": True}
    assert "8 s" in ttc["name"]
    log = by_origin[f"events/{CAM}"]["properties"]["TextLogColumns"]["text_log_columns"]
    assert [c["visible"] for c in log] == [False, False, True]  # entity path and level hidden, the text shown


@pytest.mark.parametrize("sink", [RerunSink, RerunProcess])
def test_cameras_are_tabs_named_after_their_topics_and_a_wide_image_spans_the_width(tmp_path: Path, sink: type) -> None:
    rrd = tmp_path / "two.rrd"
    wide = np.full((30, 100, 3), 90, np.uint8)
    jpeg = cv2.imencode(".jpg", wide)[1].tobytes()  # in the child, an encoded frame brings its size, not its pixels
    with sink(save=rrd) as s:
        for fr, d in frames(2, jpeg=False):
            s.log_frame(fr, d, fr.log_time)
            side = Frame("/cam/wide/image", wide, fr.log_time, fr.publish_time, None, "wide", "jpeg", jpeg, fr.index)
            s.log_frame(side, d, fr.log_time)
    tree = layout(rrd)
    assert tree["kind"] == "tabs" and tree["name"] == "cameras"
    assert [t["name"] for t in tree["contents"]] == [TOPIC, "/cam/wide/image"]
    tall, spread = tree["contents"]
    assert tall["kind"] == "horizontal"
    # 100x30: the image on top at the full width, the three plots in a row under it.
    assert spread["kind"] == "vertical" and spread["contents"][0]["class"] == "2D"
    assert spread["contents"][0]["origin"] == "cam/wide/image"
    assert [v["class"] for v in spread["contents"][1]["contents"]] == ["TimeSeries", "TimeSeries", "TextLog"]


def test_keypoint_names_show_on_hover_only_and_box_labels_are_short(tmp_path: Path) -> None:
    rrd = record(tmp_path / "labels.rrd")
    peds = entity_data(rrd, f"/{CAM}/pedestrians")
    assert peds["Points2D:show_labels"] == [[False]]  # static: no "head" / "left foot" text on any pedestrian
    # One context per row, each a list of (class id, description) entries.
    classes = [e["class_description"] for row in peds["AnnotationContext:context"] for ctx in row for e in ctx]
    assert classes and all([k["label"] for k in c["keypoint_annotations"]] == list(KEYPOINTS) for c in classes)
    assert list(KEYPOINTS) == ["head", "left foot", "right foot"]
    assert {c["info"]["label"] for c in classes} == {"track 3 (tentative)", "track 3", "untracked"}
    labels = [lab for row in peds["Boxes2D:labels"] for lab in row]
    # Frame 1: track 3 tentative at 11 m; frames 2 and 4: confirmed, with an untracked detection beside it.
    assert labels == ["#3? 11.0m", "#3 10.0m", "10.0m", "#3 8.0m"]
    assert max(len(lab) for lab in labels) <= 9
    # Tentative outlines are thinner than confirmed ones (UI points, so the same on any image size).
    assert peds["Boxes2D:radii"][1] == [-0.75] and peds["Boxes2D:radii"][2] == [-1.5, -0.75]


def test_box_label_and_event_text() -> None:
    assert box_label(12, True, 23.456) == "#12 23.5m"
    assert box_label(12, False, None) == "#12?"
    assert box_label(None, False, None) == "?"
    assert event_text(RANGE_EVENT) == "track 3: range 9.5 m, under 10 m"
    assert event_text(TTC_EVENT) == "track 3: time to collision 1.5 s, under 2 s"


@pytest.mark.parametrize("track_id", range(12))
def test_tentative_tracks_keep_their_hue_and_are_not_grey(track_id: int) -> None:
    conf = colorsys.rgb_to_hsv(*(c / 255 for c in _rgb8(track_id, True)))
    tent = colorsys.rgb_to_hsv(*(c / 255 for c in _rgb8(track_id, False)))
    assert abs(conf[0] - tent[0]) < 0.01  # the colour it will have once confirmed, and in the range plot
    assert tent[1] >= 0.8 and tent[2] <= 0.75  # saturated and darker: the label reads on the viewer's pale plate
    assert _rgb8(None, False) == _rgb8(-1, True)  # untracked detections stay grey


def test_ttc_above_the_horizon_is_left_out(tmp_path: Path) -> None:
    rrd = tmp_path / "ttc.rrd"
    ttcs = [np.nan, 3.0, 12.0, 9.5, -1.0, 4.0]
    with RerunSink(save=rrd) as sink:
        for (fr, d), ttc in zip(frames(6, jpeg=True), ttcs, strict=True):
            sink.log_frame(fr, dataclasses.replace(d, ttc_s=np.full(len(d), ttc)), fr.log_time)
    series = entity_data(rrd, f"/{CAM}/ttc/track_3")
    # Frames with a pedestrian are 1, 2, 4 and 5: TTC 3.0, 12.0 (over 10 s), -1.0 (not closing), 4.0.
    assert series["frame"] == [1, 5] and series["Scalars:scalars"] == [[3.0], [4.0]]
    with pytest.raises(UsageError, match="ttc_horizon_s must be a positive number of seconds"):
        RerunSink(save=tmp_path / "x.rrd", ttc_horizon_s=0)
    with pytest.raises(UsageError, match="ttc_horizon_s must be a positive number of seconds"):
        RerunProcess(save=tmp_path / "x.rrd", ttc_horizon_s=float("nan"))


def test_range_series_are_named_for_hovering(tmp_path: Path) -> None:
    rrd = record(tmp_path / "names.rrd")
    names = {
        kind: entity_data(rrd, f"/{CAM}/range/track_3/{kind}")
        for kind in ("measured", "smoothed", "upper", "lower")
    }
    assert names["measured"]["SeriesPoints:names"] == [["track 3 measured"]]
    assert names["smoothed"]["SeriesLines:names"] == [["track 3 smoothed"]]
    assert names["upper"]["SeriesLines:names"] == [["track 3 +1 sigma"]]
    assert names["lower"]["SeriesLines:names"] == [["track 3 -1 sigma"]]


@pytest.mark.parametrize("sink", [RerunSink, RerunProcess])
def test_events_are_a_text_log_and_markers_at_their_frame(tmp_path: Path, sink: type) -> None:
    rrd = record(tmp_path / "events.rrd", sink=sink, n=6, events_at=4)
    log = entity_data(rrd, f"/events/{CAM}")
    assert log["TextLog:text"] == [["track 3: range 9.5 m, under 10 m"], ["track 3: time to collision 1.5 s, under 2 s"]]
    assert log["TextLog:level"] == [["WARN"], ["WARN"]]
    assert log["frame"] == [4, 4]  # at the frame they fired on: a click in the event log or the time panel goes there
    range_marks = entity_data(rrd, f"/{CAM}/range/events")
    ttc_marks = entity_data(rrd, f"/{CAM}/ttc/events")
    assert range_marks["Scalars:scalars"] == [[9.5]] and range_marks["frame"] == [4]
    assert ttc_marks["Scalars:scalars"] == [[1.5]] and ttc_marks["frame"] == [4]
    assert range_marks["SeriesPoints:names"] == [["event"]]
