"""notebooks/review.ipynb, run as Jupyter runs it (nbclient, a real kernel) on outputs other than the sample."""

from __future__ import annotations

import importlib.util
import json
import os
import sys
from pathlib import Path

import nbformat
import numpy as np
import pytest
from mcap.writer import Writer

from pedlog.pipeline import RunConfig, run
from pedlog.review import annotate
from pedlog.review.reader import confirmed_tracks, track_series, tracks_table
from pedlog.testing.logwriters import write_ros2
from pedlog.tracking.events import EventDetector
from pedlog.types import CameraModel, Detections, Frame, Transform

NOTEBOOK = Path(__file__).resolve().parents[1] / "notebooks" / "review.ipynb"
T0 = 1_700_000_000_000_000_000
FRONT, REAR = "/cam/front/image", "/cam/rear/image"
# Appended to the notebook by the test: what its figures hold, read from the objects the notebook drew.
PROBE = """
import json
rfig = axes.flat[0].figure
rfig.canvas.draw()
panels = [a for a in axes.flat if a.get_visible()]
legend = rfig.legends[0].get_window_extent()
side = ax_v.get_legend().get_window_extent()
print("PROBE " + json.dumps({
    "panels": [a.get_title() for a in panels],
    "range_legend_over_data": any(legend.overlaps(a.get_window_extent()) for a in panels),
    "side_legend_over_data": any(side.overlaps(a.get_window_extent()) for a in (ax_v, ax_t)),
    "ttc_ylim": list(ax_t.get_ylim()),
    "ttc_max": max((float(np.nanmax(y)) for y in (ln.get_ydata() for ln in ax_t.lines) if np.isfinite(y).any()),
                   default=None),
}))
"""


def track_dets(tracks: list[tuple[int, bool, float, float]]) -> Detections:
    """Return one frame's detections: (track id, confirmed, range m, TTC s) each, side by side."""
    n = len(tracks)
    x = 10.0 + 30.0 * np.arange(n)
    xyxy = np.stack([x, np.full(n, 20.0), x + 20, np.full(n, 80.0)], axis=1)
    parts = np.stack([np.stack([x + 10, np.full(n, 22.0)], 1), np.stack([x + 5, np.full(n, 79.0)], 1),
                      np.stack([x + 15, np.full(n, 79.0)], 1)], axis=1)
    rng = np.array([t[2] for t in tracks], float)
    return Detections(
        xyxy, np.full(n, 0.8), parts, track_id=np.array([t[0] for t in tracks], np.int64),
        confirmed=np.array([t[1] for t in tracks], bool), range_m=rng + 0.2, range_sigma_m=np.full(n, 0.5),
        position_m=np.stack([np.zeros(n), rng], 1), track_range_m=rng, track_range_sigma_m=np.full(n, 0.3),
        range_rate_mps=np.full(n, -1.5), ttc_s=np.array([t[3] for t in tracks], float),
    )


def write_output(path: Path) -> None:
    """Write an annotated output as pedlog's sink does (mcap's Writer, pedlog's JSON Schemas), not the sample's.

    Two cameras; on the front one, 14 tracks confirmed from their third frame, track k seen for 3 + 2k frames (so
    "the longest dozen" leaves out tracks 1 and 2), with TTCs up to 40 s; tracks 50-52 never confirmed; a rear
    camera with track 7 (the same id, another pedestrian) over 20 frames.
    """
    with path.open("wb") as f:
        writer = Writer(f)
        writer.start(profile="", library="pedlog-test")
        ids = {n: writer.register_schema(name=n, encoding="jsonschema", data=annotate.load_schema(n))
               for n in annotate.SCHEMA_NAMES}
        channels: dict[str, int] = {}

        def write(topic: str, schema: str, t: int, data: bytes) -> None:
            if topic not in channels:
                channels[topic] = writer.register_channel(topic=topic, message_encoding="json", schema_id=ids[schema])
            writer.add_message(channels[topic], log_time=t, data=data, publish_time=t)

        events = EventDetector(range_threshold_m=6.0)
        for k in range(32):
            t = T0 + k * 100_000_000
            front = [(tid, k >= 2, 30.0 - k * 0.8 - tid * 0.3, 40.0 - k * 1.2) for tid in range(1, 15) if k < 3 + 2 * tid]
            front += [(tid, False, 25.0, np.nan) for tid in (50, 51, 52) if k in (tid - 45, tid - 44)]
            cams = [(FRONT, track_dets(front))]
            if k < 20:
                cams.append((REAR, track_dets([(7, k >= 2, 12.0 + k * 0.1, np.nan)])))
            for topic, d in cams:
                fr = Frame(topic, np.zeros((4, 4, 3), np.uint8), t, t, None, frame_id="cam", index=k)
                data = annotate.encode_json(annotate.pedestrian_array(fr, d, t))
                write(annotate.output_topic(topic, "pedestrians"), annotate.PEDESTRIAN_ARRAY, t, data)
                for event in events.update(fr, d, t):
                    write(annotate.EVENTS_TOPIC, annotate.EVENT, t, annotate.encode_json(event))
        writer.finish()


def execute(mp: pytest.MonkeyPatch, cwd: Path, mcap: str, *, probe: bool = False) -> tuple[str, list[list[dict]]]:
    """Run the notebook in a kernel whose working directory is cwd, on PEDLOG_REVIEW_MCAP=mcap; return its text
    output and each code cell's outputs. Fails on any error in a cell."""
    from nbclient import NotebookClient

    assert importlib.util.find_spec("ipykernel") is not None, "ipykernel (the test extra) is missing: pip install -e '.[test]'"
    nb = nbformat.read(NOTEBOOK, as_version=4)
    if probe:
        nb.cells.append(nbformat.v4.new_code_cell(PROBE))
    # The kernel inherits this environment: this checkout's pedlog, and this interpreter (its kernelspec runs plain
    # `python`); Jupyter's own inline backend, so that the figures are in the outputs.
    mp.setenv("PEDLOG_REVIEW_MCAP", mcap)
    mp.setenv("PYTHONPATH", os.pathsep.join(p for p in (str(NOTEBOOK.parents[1]), os.environ.get("PYTHONPATH")) if p))
    mp.setenv("PATH", os.pathsep.join((str(Path(sys.executable).parent), os.environ.get("PATH", ""))))
    mp.delenv("MPLBACKEND", raising=False)
    NotebookClient(nb, timeout=180, kernel_name="python3", resources={"metadata": {"path": str(cwd)}}).execute()
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    errors = [f"{o['ename']}: {o['evalue']}" for o in outputs if o.get("output_type") == "error"]
    assert not errors, errors
    text = "".join(o.get("text", "") for o in outputs)
    return text, [c.get("outputs", []) for c in nb.cells if c.cell_type == "code"]


def figures(cell_outputs: list[dict]) -> int:
    return sum("image/png" in o.get("data", {}) for o in cell_outputs)


def test_notebook_finds_a_relative_path_from_the_repository_root_and_from_notebooks(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # tmp_path stands for the repository: out/ beside notebooks/, as the README's first command leaves them.
    (tmp_path / "out").mkdir()
    (tmp_path / "notebooks").mkdir()
    write_output(tmp_path / "out" / "drive.mcap")
    n = len(tracks_table(tmp_path / "out" / "drive.mcap"))
    text, _ = execute(monkeypatch, tmp_path, "out/drive.mcap")
    assert text.startswith(f"out/drive.mcap: {n} detections on {FRONT}, {REAR}, 18 tracks")
    text, _ = execute(monkeypatch, tmp_path / "notebooks", "out/drive.mcap")
    assert text.startswith(f"{tmp_path / 'out' / 'drive.mcap'}: {n} detections")


def test_notebook_draws_the_longest_dozen_confirmed_tracks_in_one_figure(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    mcap = tmp_path / "drive.mcap"
    write_output(mcap)
    series = track_series(tracks_table(mcap))
    expected = confirmed_tracks(series, 12)
    text, cells = execute(monkeypatch, tmp_path, str(mcap), probe=True)
    assert "18 tracks (15 confirmed, 3 never confirmed)" in text
    probe = json.loads(text.split("PROBE ", 1)[1].splitlines()[0])
    # Both cameras' tracks compete; the rear track 7 (20 frames) is among the longest; front tracks 1 to 3 are not.
    assert probe["panels"] == [f"{topic}  track {tid}  ({len(series[(topic, tid)]['time_s'])} frames)"
                               for topic, tid in expected]
    assert len(probe["panels"]) == 12 and f"{REAR}  track 7  (20 frames)" in probe["panels"]
    assert not any(f"track {tid} " in title for tid in (50, 51, 52) for title in probe["panels"])  # never confirmed
    assert not probe["range_legend_over_data"] and not probe["side_legend_over_data"]
    assert probe["ttc_ylim"] == [0.0, 10.0] and probe["ttc_max"] <= 10.0  # TTCs up to 40 s went in
    # One figure of range panels (not one per track), one of range rate and TTC.
    assert [figures(c) for c in cells if figures(c)] == [1, 1]
    assert "events" in text and "range_below" in text


def test_notebook_on_a_pedlog_output_without_detections(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, camera: CameraModel, tf_static: Transform
) -> None:
    log, out = tmp_path / "empty.mcap", tmp_path / "empty.annotated.mcap"
    grey = np.full((camera.height, camera.width, 3), 128, np.uint8)
    write_ros2(log, [grey] * 3, camera, encoding="jpeg", tf_static=tf_static)
    summary = run(RunConfig(input=log, output=out))
    assert sum(summary.frames.values()) == 3 and sum(summary.detections.values()) == 0
    text, cells = execute(monkeypatch, tmp_path, str(out))
    topic = next(iter(summary.frames))
    assert f"{out}: 0 detections on {topic}, 0 tracks (0 confirmed, 0 never confirmed)" in text
    assert "no confirmed track: nothing to plot" in text and "0 events" in text
    assert sum(figures(c) for c in cells) == 0


def test_notebook_names_a_missing_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from nbclient.exceptions import CellExecutionError

    with pytest.raises(CellExecutionError, match=r"out/none.mcap: no such file; give the annotated MCAP that pedlog wrote"):
        execute(monkeypatch, tmp_path, "out/none.mcap")
