"""Stream frames, pedestrians and per-track ranges to rerun (file, spawned viewer, gRPC, web viewer); the only rerun import."""

from __future__ import annotations

import colorsys
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.parse
import uuid
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import numpy as np

from pedlog.errors import OutputError, UsageError
from pedlog.io.limits import RERUN_BUFFER_BYTES
from pedlog.paths import KeptOnCleanExit, TempFile, check_output_path
from pedlog.review.annotate import GREY, track_color
from pedlog.types import Detections, Frame

try:
    import pyarrow as pa  # rerun-sdk's own dependency
    import rerun as rr
    import rerun.blueprint as rrb
except ImportError:  # rerun-sdk is a core dependency; a broken or stripped install still gets a one-line message
    pa = None
    rr = None
    rrb = None

# The keypoints' names, as the viewer shows them when one is hovered (they are never drawn as text on the image).
KEYPOINTS = ("head", "left foot", "right foot")
# Head to each foot: the two lines rerun draws between a pedestrian's keypoints.
KEYPOINT_CONNECTIONS = ((0, 1), (0, 2))
DEFAULT_GRPC_PORT = 9876  # rerun's own default, where a spawned viewer listens
TTC_HORIZON_S = 10.0  # time to collision is plotted only below this; longer ones say nothing a reviewer acts on
EVENT_COLOR = (230, 40, 40)
# Box outlines in UI points (negative radii in rerun): tentative tracks thinner than confirmed ones.
BOX_RADIUS = {True: -1.5, False: -0.75}
# A Frame whose `encoding` is one of these carries its video packet in `compressed`: logged as a VideoStream sample.
VIDEO_CODECS = {"h264": "H264", "h265": "H265", "vp9": "VP9", "av1": "AV1"}


def _entity(topic: str) -> str:
    """Return the rerun entity path for an image topic ('/cam/front/image' -> 'cam/front/image')."""
    parts = [p for p in topic.split("/") if p]
    # rerun escapes odd characters itself, but plain names keep the viewer's tree readable.
    return "/".join("".join(c if c.isalnum() or c in "_-" else "_" for c in p) for p in parts) or "camera"


def blob_column(blobs: list[bytes]) -> object:
    """Return encoded images as rerun's blob column: one arrow list array over the joined bytes.

    rerun's own conversion of a list of bytes makes a numpy array and an arrow array of each blob and concatenates
    them, several times the cost of this one join (BENCHMARKS.md, session 5). rerun takes an arrow array of its exact
    type as it is; where a rerun version changes that type, the list goes to rerun's conversion as before.
    """
    blob_type = getattr(getattr(rr.components, "BlobBatch", None), "_ARROW_DATATYPE", None)
    if blob_type != pa.list_(pa.field("item", pa.uint8(), nullable=False)):
        return blobs
    offsets = np.zeros(len(blobs) + 1, np.int32)
    np.cumsum([len(b) for b in blobs], out=offsets[1:])
    values = pa.Array.from_buffers(pa.uint8(), int(offsets[-1]), [None, pa.py_buffer(b"".join(blobs))])
    return pa.ListArray.from_arrays(pa.array(offsets, pa.int32()), values, type=blob_type)


def _rgb8(track_id: int | None, confirmed: bool) -> tuple[int, int, int]:
    """Return a track's colour in the viewer: its own hue whether confirmed or not, darker while tentative.

    The viewer writes a label in its box's colour on a pale (or, in its dark theme, dark) plate: the grey that the
    output log's annotations give tentative tracks was grey on grey there. A tentative track keeps the hue it will
    have once confirmed, with the saturation up and the value down so that its label reads on either plate; its
    outline is thinner and its label says "?".
    """
    if track_id is None or track_id < 0:
        r, g, b = GREY
    elif confirmed:
        r, g, b = track_color(track_id, True)
    else:
        h, _, _ = colorsys.rgb_to_hsv(*track_color(track_id, True))
        r, g, b = colorsys.hsv_to_rgb(h, 0.9, 0.7)
    return round(r * 255), round(g * 255), round(b * 255)


def box_label(track_id: int | None, confirmed: bool, range_m: float | None) -> str:
    """Return the short text drawn at a box, e.g. '#7 12.3m' ('#7?' while tentative); short, so it does not wrap."""
    ident = "" if track_id is None else f"#{track_id}" + ("" if confirmed else "?")
    dist = "" if range_m is None else f"{range_m:.1f}m"  # no space before the unit: it never wraps onto a line alone
    return " ".join(p for p in (ident, dist) if p) or "?"


def _class_label(track_id: int | None, confirmed: bool) -> str:
    """Return what the viewer shows for a hovered pedestrian: 'track 7', 'track 7 (tentative)' or 'untracked'."""
    if track_id is None:
        return "untracked"
    return f"track {track_id}" if confirmed else f"track {track_id} (tentative)"


def event_text(event: dict) -> str:
    """Return one line for an event in the viewer's event log, e.g. 'track 7: range 9.8 m, under 10 m'."""
    if event.get("kind") == "ttc_below":
        what, unit = "time to collision", "s"
    else:
        what, unit = "range", "m"
    return f"track {event.get('track_id')}: {what} {float(event['value']):.1f} {unit}, under {float(event['threshold']):g} {unit}"


@dataclass
class _Times:
    """The three timelines of buffered rows, sent as rerun time columns."""

    log_time: list[int] = field(default_factory=list)
    frame: list[int] = field(default_factory=list)
    time: list[int] = field(default_factory=list)

    def indexes(self) -> list[object]:
        """Return the three timelines of the buffered rows as rerun time columns."""
        return [
            rr.TimeColumn("log_time", timestamp=np.array(self.log_time, dtype="datetime64[ns]")),
            rr.TimeColumn("frame", sequence=np.array(self.frame, dtype=np.int64)),
            rr.TimeColumn("time", timestamp=np.array(self.time, dtype="datetime64[ns]")),
        ]

    def add_time(self, frame: Frame, time_ns: int) -> None:
        """Append one row's times."""
        self.log_time.append(int(frame.log_time))
        self.frame.append(int(frame.index))
        self.time.append(int(time_ns))


@dataclass
class _Series(_Times):
    """Buffered scalar samples of one entity, sent with one send_columns call per flush."""

    values: list[float] = field(default_factory=list)


@dataclass
class _FrameRows:
    """Buffered per-frame rows of one camera: encoded images, and boxes + keypoints (any number per row).

    Sent with one send_columns call per entity per flush: building rerun's arrow batches a frame at a time was most
    of what saving an .rrd cost (about 4 ms a frame at 1280x720 against about 1 ms in columns).
    """

    blobs: list[bytes] = field(default_factory=list)
    media: list[str] = field(default_factory=list)
    image_times: _Times = field(default_factory=_Times)
    pedestrian_times: _Times = field(default_factory=_Times)
    counts: list[int] = field(default_factory=list)
    xyxy: list[np.ndarray] = field(default_factory=list)
    colors: list[np.ndarray] = field(default_factory=list)
    labels: list[str] = field(default_factory=list)
    parts: list[np.ndarray] = field(default_factory=list)
    radii: list[np.ndarray] = field(default_factory=list)
    samples: list[bytes] = field(default_factory=list)  # video packets, as recorded, for `video_entity`
    sample_times: _Times = field(default_factory=_Times)
    video_entity: str = ""


class RerunSink(KeptOnCleanExit):
    """Log camera frames, pedestrians (boxes, head/feet keypoints) and per-track range and TTC series to rerun.

    Sinks (any combination, at least one): `save` an .rrd file, `spawn` a native viewer, `connect` to a viewer's gRPC
    URL, `serve_web` a gRPC server plus web viewer (both bound to `web_host`, localhost unless told otherwise; it
    stops at close(), so a caller that wants people to keep watching waits before closing; `web_url` says where).
    `thin` logs only every Nth frame's image per camera; detections and ranges are logged for every frame. A video
    channel's packets are logged as VideoStream samples, every one of them (a decoder needs them all): there `thin`
    thins the boxes and keypoints instead. Time to
    collision is plotted only below `ttc_horizon_s`. Events passed to log_frame go to an event log per camera
    ('events/CAMERA', a row in the time panel to jump from) and as markers on its range or TTC plot.
    Timelines: 'log_time' (the image message's MCAP log time), 'frame' (its index in the channel) and 'time'
    (`time_ns`: the run's clock, which --time-source chooses and the tracker runs on). The .rrd appears under its
    name only at close(); abort() (or leaving a `with` block by an exception) discards it. pedlog.review.viz_process
    runs this sink in a child process.
    """

    def __init__(
        self,
        application_id: str = "pedlog",
        *,
        save: Path | None = None,
        spawn: bool = False,
        connect: str | None = None,
        serve_web: bool = False,
        web_host: str = "127.0.0.1",
        thin: int = 1,
        grpc_port: int = DEFAULT_GRPC_PORT,
        web_port: int = 9090,
        flush_every: int = 30,
        ttc_horizon_s: float = TTC_HORIZON_S,
        lock_name: bool = True,
    ) -> None:
        if rr is None:
            msg = "the rerun viewer output needs rerun-sdk: pip install 'pedlog[rerun]'"
            raise UsageError(msg)
        if int(thin) < 1:
            msg = f"thin must be a whole number >= 1 (log every Nth image), got {thin}"
            raise UsageError(msg)
        if not (save or spawn or connect or serve_web):
            msg = "the rerun output needs a destination: save to an .rrd file, spawn a viewer, connect or serve_web"
            raise UsageError(msg)
        if not (isinstance(ttc_horizon_s, int | float) and 0 < ttc_horizon_s < math.inf):
            msg = f"ttc_horizon_s must be a positive number of seconds, got {ttc_horizon_s!r}"
            raise UsageError(msg)
        self.thin = int(thin)
        self.ttc_horizon_s = float(ttc_horizon_s)
        self.flush_every = max(1, int(flush_every))
        self.web_url: str | None = None  # where the web viewer can be opened, when serve_web
        self._server: subprocess.Popen[bytes] | None = None  # the `rerun --serve-web` process, when serve_web
        self._server_log: IO[bytes] | None = None
        # The .rrd is written under a temporary name beside it and renamed at close(): a failed run leaves no
        # half-written recording under the name the user gave (abort() removes it).
        self._save: Path | None = Path(save) if save is not None else None
        self._lock_name = lock_name  # False in the rerun child: its parent holds the .rrd's name lock for it
        self._partial: TempFile | None = None  # the locked .rrd being written, until close() renames it
        self._rec = rr.RecordingStream(application_id, recording_id=uuid.uuid4())
        # rerun would add its own wall-clock 'log_time' timeline; ours is the recording's log time.
        self._rec.set_log_time_enabled(False)
        try:
            self._rec.set_sinks(*self._make_sinks(save, spawn, connect, serve_web, web_host, grpc_port, web_port))
        except BaseException:
            self._stop_server()  # never leave a server of ours running behind a failed start
            self._discard()
            raise
        self._cameras: dict[str, tuple[str, float]] = {}  # entity root -> (topic, aspect), in the order first seen
        self._images_seen: dict[str, int] = {}
        self._context_key: dict[str, tuple] = {}  # per camera: the (track, colour) slots of the last context logged
        self._series: dict[str, _Series] = {}
        self._rows: dict[str, _FrameRows] = {}  # per camera: frames buffered until the next flush
        self._styled: set[str] = set()
        self._video: dict[str, tuple[str, tuple[int, int]]] = {}  # per camera: the video entity in use and its size
        self._video_codecs: set[str] = set()  # video entities whose codec was logged
        self._video_first: dict[str, tuple[int, int]] = {}  # per camera: the size of its first picture
        self._frames_since_flush = 0
        self._blob_bytes = 0  # JPEG / PNG bytes buffered in _rows since the last flush
        self._closed = False

    def _make_sinks(
        self,
        save: Path | None,
        spawn: bool,
        connect: str | None,
        serve_web: bool,
        web_host: str,
        grpc_port: int,
        web_port: int,
    ) -> list[object]:
        sinks: list[object] = []
        if save is not None:
            save = Path(save)
            check_output_path(save, force=True, what="rerun recording")  # a library caller may overwrite
            # Created and locked here, in the process that writes and renames it (the rerun child, by default): a
            # second run saving to the same .rrd refuses (the name's lock); killed runs' files are removed.
            self._partial = TempFile(save, "rerun recording", lock_name=self._lock_name)
            try:
                self._partial.take()
            except OSError as err:
                self._partial = None
                msg = f"{save}: cannot write the rerun recording ({err.strerror or err}); check the folder"
                raise OutputError(msg) from err
            sinks.append(rr.FileSink(self._partial.temp))  # rerun opens the same (locked) file by its name
        urls = []
        if spawn:
            try:
                self._rec.spawn(port=DEFAULT_GRPC_PORT, connect=False)
            except Exception as err:  # the viewer binary is missing or cannot start (no display, port taken)
                msg = f"cannot start the rerun viewer ({err}); save to an .rrd file instead and open it later"
                raise OutputError(msg) from err
            urls.append(f"rerun+http://127.0.0.1:{DEFAULT_GRPC_PORT}/proxy")
        if connect and connect not in urls:
            urls.append(connect)
        for url in urls:
            try:
                sinks.append(rr.GrpcSink(url))
            except (ValueError, RuntimeError) as err:
                msg = f"cannot connect to rerun at {url!r} ({err}); give a URL like rerun+http://127.0.0.1:9876/proxy"
                raise UsageError(msg) from err
        if serve_web:
            # A spawned viewer already listens on the default port; the server then takes the next one.
            port = grpc_port + 1 if spawn and grpc_port == DEFAULT_GRPC_PORT else grpc_port
            sinks.append(rr.GrpcSink(self._start_web_server(web_host, port, web_port)))
        return sinks

    def _start_web_server(self, host: str, grpc_port: int, web_port: int) -> str:
        """Start `rerun --serve-web` bound to host (gRPC and HTTP); return the gRPC URL to log to."""
        # The SDK's serve_web_viewer() binds its HTTP server to every interface with no way to narrow it; the CLI
        # binds both servers to --bind, so the recording stays on localhost unless the user asks otherwise.
        exe = Path(sys.executable).parent / "rerun"
        cli = str(exe) if exe.exists() else shutil.which("rerun")
        if cli is None:
            msg = "cannot serve the web viewer: the `rerun` command of rerun-sdk is not on PATH; reinstall rerun-sdk"
            raise OutputError(msg)
        for port in (grpc_port, web_port):
            # A server already there would answer our readiness check below while ours fails to start.
            try:
                with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as probe:
                    probe.bind((host, port))
            except OSError as err:
                msg = f"cannot serve rerun on {host}:{port} ({err.strerror or err}); choose another port or host"
                raise OutputError(msg) from err
        args = [cli, "--serve-web", "--bind", host, "--port", str(grpc_port), "--web-viewer-port", str(web_port)]
        # Its log goes to a file, not a pipe: nobody drains a pipe while frames are logged, and a full one would stall it.
        log = tempfile.TemporaryFile()  # noqa: SIM115 - lives as long as the server; closed in _stop_server
        self._server_log = log
        # Its own session: the `rerun` on PATH is a Python wrapper that runs the real binary as a child, and close()
        # has to stop both.
        self._server = subprocess.Popen(
            args, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT, start_new_session=os.name == "posix"
        )
        deadline = time.monotonic() + 10.0
        while True:
            if self._server.poll() is not None:
                log.seek(0)
                err = log.read().decode(errors="replace").strip()
                last = err.splitlines()[-1] if err else f"exit code {self._server.returncode}"
                msg = f"cannot serve rerun on {host}:{grpc_port} / web {web_port} ({last}); choose other ports"
                raise OutputError(msg)
            try:
                with socket.create_connection((host, grpc_port), timeout=0.2):
                    break
            except OSError:
                if time.monotonic() > deadline:
                    self._stop_server()
                    msg = f"rerun's web server did not start listening on {host}:{grpc_port} within 10 s"
                    raise OutputError(msg) from None
                time.sleep(0.1)
        url = f"rerun+http://{host}:{grpc_port}/proxy"
        self.web_url = f"http://{host}:{web_port}/?url={urllib.parse.quote(url, safe='')}"
        return url

    def _stop_server(self) -> None:
        proc, self._server = self._server, None
        if proc is None:
            return
        if self._server_log is not None:
            self._server_log.close()  # the process keeps its own descriptor until it exits
            self._server_log = None
        if os.name != "posix":
            proc.terminate()
            proc.wait(timeout=10)
            return
        # Signal the group we started (wrapper and binary, nothing else) and wait until all of it is gone, so the
        # ports are free when close() returns.
        for sig, wait_s in ((signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
            try:
                os.killpg(proc.pid, sig)
            except ProcessLookupError:
                break
            deadline = time.monotonic() + wait_s
            while time.monotonic() < deadline:
                proc.poll()  # reap the wrapper so that it does not keep the group alive as a zombie
                try:
                    os.killpg(proc.pid, 0)
                except ProcessLookupError:
                    return
                time.sleep(0.05)

    def _camera(self, frame: Frame) -> str:
        """Return the camera's entity root, announcing it (blueprint) on first sight."""
        cam = _entity(frame.topic)
        if cam not in self._cameras:
            h, w = frame.image.shape[:2]
            self._cameras[cam] = (frame.topic, w / h if h and w else 4 / 3)
            # The keypoints' names come from the annotation context and show on hover; drawn as text on every
            # pedestrian they covered each other and the box's label. Static: it holds at every time.
            self._rec.log(f"{cam}/pedestrians", rr.Points2D.from_fields(show_labels=False), static=True)
            self._send_blueprint()
        return cam

    def _send_blueprint(self) -> None:
        tabs = [self._camera_layout(cam, topic, aspect) for cam, (topic, aspect) in self._cameras.items()]
        layout = tabs[0] if len(tabs) == 1 else rrb.Tabs(*tabs, name="cameras")
        # The blueprint and selection panels start collapsed (a click opens them): the image gets the width. The time
        # panel stays open: its rows show where the events are, and a click there jumps to one.
        self._rec.send_blueprint(
            rrb.Blueprint(
                layout,
                rrb.BlueprintPanel(state="collapsed"),
                rrb.SelectionPanel(state="collapsed"),
                rrb.TimePanel(state="expanded"),
                collapse_panels=False,
            )
        )

    def _camera_layout(self, cam: str, topic: str, aspect: float) -> object:
        """Return one camera's views: the image large, range and TTC plots and the event log beside or below it."""
        image = rrb.Spatial2DView(origin=cam, contents=["$origin/image/**", "$origin/pedestrians/**"], name=topic)
        horizon = self.ttc_horizon_s
        plots = [
            # No legend: one entry per series of every track covered the plot. Each line has its track's colour (the
            # box's), and hovering one names it.
            rrb.TimeSeriesView(origin=f"{cam}/range", name="range (m)", plot_legend=rrb.PlotLegend(visible=False)),
            rrb.TimeSeriesView(
                origin=f"{cam}/ttc",
                name=f"time to collision (s), under {horizon:g} s",
                axis_y=rrb.ScalarAxis(range=(0.0, horizon), zoom_lock=True),
                plot_legend=rrb.PlotLegend(visible=False),
            ),
            # Time and text only: the entity path (the camera's) and the level (always WARN) took the row's width.
            rrb.TextLogView(
                origin=f"events/{cam}",
                name="events",
                columns=rrb.archetypes.TextLogColumns(
                    text_log_columns=[
                        rrb.encodings.TextLogColumn("EntityPath", visible=False),
                        rrb.encodings.TextLogColumn("LogLevel", visible=False),
                        rrb.encodings.TextLogColumn("Body"),
                    ]
                ),
            ),
        ]
        if aspect >= 2.0:
            # A wide image (1242x375 and the like) fills the width; the plots go in a row under it.
            return rrb.Vertical(image, rrb.Horizontal(*plots, column_shares=[2, 2, 1]), row_shares=[3, 2], name=topic)
        return rrb.Horizontal(image, rrb.Vertical(*plots, row_shares=[3, 2, 2]), column_shares=[5, 2], name=topic)

    def log_frame(self, frame: Frame, dets: Detections, time_ns: int, events: Sequence[dict] = ()) -> None:
        """Log one processed frame: its image (every `thin`th), boxes, keypoints, range samples per track, and the
        pedlog.Event messages that fired on it.

        Encoded images, boxes and keypoints are buffered and sent in columns every `flush_every` frames (and at
        close); raw images, annotation contexts and events are logged at once.
        """
        cam = self._camera(frame)
        rows = self._rows.setdefault(cam, _FrameRows())
        seen = self._images_seen.get(cam, 0)
        self._images_seen[cam] = seen + 1
        video = frame.compressed is not None and frame.encoding in VIDEO_CODECS
        if video:
            self._buffer_sample(cam, rows, frame, time_ns)
            rows = self._rows[cam]  # a new picture size sent what was buffered: new rows
        elif seen % self.thin == 0:
            if frame.compressed is not None:
                # Passed through undecoded: the viewer decodes JPEG / PNG itself, and the .rrd stays small.
                rows.blobs.append(frame.compressed)
                self._blob_bytes += len(frame.compressed)
                rows.media.append("image/png" if frame.compressed[:4] == b"\x89PNG" else "image/jpeg")
                rows.image_times.add_time(frame, time_ns)
            else:
                self._set_time(frame, time_ns)
                self._rec.log(f"{cam}/image", rr.Image(frame.image, color_model="RGB"))

        if not video or seen % self.thin == 0:
            self._buffer_pedestrians(cam, rows, frame, dets, time_ns)
        self._buffer_series(cam, frame, dets, time_ns)
        if events:
            self._log_events(cam, frame, time_ns, events)
        self._frames_since_flush += 1
        # Also by bytes: 30 large JPEGs would be held whole until the flush (pedlog.io.limits).
        if self._frames_since_flush >= self.flush_every or self._blob_bytes >= RERUN_BUFFER_BYTES:
            self.flush()

    def _log_events(self, cam: str, frame: Frame, time_ns: int, events: Sequence[dict]) -> None:
        """Log events as lines of the camera's event log and as markers on its range or TTC plot, at the frame's time."""
        self._set_time(frame, time_ns)
        for ev in events:
            self._rec.log(f"events/{cam}", rr.TextLog(event_text(ev), level=rr.TextLogLevel.WARN))
            plot = "ttc" if ev.get("kind") == "ttc_below" else "range"
            path = f"{cam}/{plot}/events"
            if path not in self._styled:
                self._styled.add(path)
                style = rr.SeriesPoints(colors=[EVENT_COLOR], names=["event"], markers=["cross"], marker_sizes=[6.0])
                self._rec.log(path, style, static=True)
            self._rec.log(path, rr.Scalars(float(ev["value"])))

    def _buffer_sample(self, cam: str, rows: _FrameRows, frame: Frame, time_ns: int) -> None:
        """Buffer one video packet, passed through as recorded; a new picture size goes to an entity of its own.

        rerun decodes one entity's samples as one stream, which must keep its resolution: the first size plays at
        CAM/image, another at CAM/image/WxH, and the entity left is cleared there, so one picture shows at a time.
        """
        size = (int(frame.image.shape[1]), int(frame.image.shape[0]))
        entity, old = self._video.get(cam, (f"{cam}/image", size))
        if size != old:
            first = self._video_first.setdefault(cam, old)
            new = f"{cam}/image" if size == first else f"{cam}/image/{size[0]}x{size[1]}"
            self._send_rows(cam, rows)  # the samples so far go to the entity they belong to
            rows = self._rows[cam]
            self._set_time(frame, time_ns)
            self._rec.log(entity, rr.Clear(recursive=False))
            entity = new
        self._video_first.setdefault(cam, size)
        self._video[cam] = (entity, size)
        if entity not in self._video_codecs:
            self._video_codecs.add(entity)
            self._rec.log(entity, rr.VideoStream(codec=VIDEO_CODECS[frame.encoding]), static=True)
        if rows.video_entity not in ("", entity):
            self._send_rows(cam, rows)
            rows = self._rows[cam]
        rows.video_entity = entity
        rows.samples.append(bytes(frame.compressed or b""))
        rows.sample_times.add_time(frame, time_ns)

    def _set_time(self, frame: Frame, time_ns: int) -> None:
        rec = self._rec
        rec.set_time("log_time", timestamp=np.datetime64(int(frame.log_time), "ns"))
        rec.set_time("frame", sequence=int(frame.index))
        rec.set_time("time", timestamp=np.datetime64(int(time_ns), "ns"))

    def _buffer_pedestrians(self, cam: str, rows: _FrameRows, frame: Frame, dets: Detections, time_ns: int) -> None:
        """Buffer one frame's boxes and keypoints; log the annotation context now when the frame's tracks changed."""
        n = len(dets)
        if n and dets.track_id is not None:
            # Tracked pedestrians first, by id: the same tracks then keep the same slots, and the context its key.
            tid_arr = np.asarray(dets.track_id, dtype=np.int64)
            dets = dets[np.lexsort((tid_arr, tid_arr < 0))]
        tids = [None if dets.track_id is None or dets.track_id[i] < 0 else int(dets.track_id[i]) for i in range(n)]
        conf = [bool(dets.confirmed[i]) if dets.confirmed is not None else False for i in range(n)]
        ranges = []
        for i in range(n):
            r = math.nan
            for arr in (dets.track_range_m, dets.range_m):
                if arr is not None and math.isfinite(float(arr[i])):
                    r = float(arr[i])
                    break
            ranges.append(None if math.isnan(r) else r)
        colors = np.array([_rgb8(tids[i], conf[i]) for i in range(n)], dtype=np.uint8).reshape(n, 3)
        # rerun joins keypoints per (entity, class id), so each pedestrian of this frame gets its own class id (its
        # slot); the context gives that class the track's colour and the head-to-feet connections. The context is
        # latest-at in the viewer: it is logged only when the slots' tracks or colours change.
        key = tuple((tids[i], tuple(int(c) for c in colors[i])) for i in range(n))
        if key != self._context_key.get(cam):
            self._context_key[cam] = key
            self._set_time(frame, time_ns)
            context = rr.AnnotationContext(
                [
                    rr.ClassDescription(
                        info=rr.AnnotationInfo(id=i, label=_class_label(tids[i], conf[i]), color=tuple(colors[i])),
                        keypoint_annotations=[rr.AnnotationInfo(id=k, label=name) for k, name in enumerate(KEYPOINTS)],
                        keypoint_connections=KEYPOINT_CONNECTIONS,
                    )
                    for i in range(n)
                ]
            )
            self._rec.log(f"{cam}/pedestrians", context)
        rows.pedestrian_times.add_time(frame, time_ns)
        rows.counts.append(n)
        rows.xyxy.append(np.asarray(dets.xyxy, np.float32).reshape(n, 4))
        rows.colors.append(colors)
        rows.labels.extend(box_label(tids[i], conf[i], ranges[i]) for i in range(n))
        rows.parts.append(np.asarray(dets.parts, np.float32).reshape(n * 3, 2))
        rows.radii.append(np.array([BOX_RADIUS[c] for c in conf], np.float32))

    def _send_rows(self, cam: str, rows: _FrameRows) -> None:
        """Send a camera's buffered images, video samples and pedestrians in columns (one call per entity)."""
        if rows.samples:
            self._rec.send_columns(
                rows.video_entity,
                indexes=rows.sample_times.indexes(),
                columns=rr.VideoStream.columns(sample=blob_column(rows.samples)),
            )
        if rows.blobs:
            self._rec.send_columns(
                f"{cam}/image",
                indexes=rows.image_times.indexes(),
                columns=rr.EncodedImage.columns(blob=blob_column(rows.blobs), media_type=rows.media),
            )
        if rows.counts:
            counts = np.array(rows.counts, dtype=np.int64)
            xyxy = np.concatenate(rows.xyxy)
            colors = np.concatenate(rows.colors)
            slots = np.concatenate([np.arange(k, dtype=np.uint16) for k in rows.counts])
            boxes = rr.Boxes2D.columns(
                centers=(xyxy[:, :2] + xyxy[:, 2:]) / 2,
                half_sizes=(xyxy[:, 2:] - xyxy[:, :2]) / 2,
                colors=colors,
                radii=np.concatenate(rows.radii),
                labels=rows.labels,
                class_ids=slots,
            ).partition(counts)
            points = rr.Points2D.columns(
                positions=np.concatenate(rows.parts),
                colors=np.repeat(colors, 3, axis=0),
                radii=np.full(3 * len(slots), 3.0, np.float32),
                class_ids=np.repeat(slots, 3),
                keypoint_ids=np.tile(np.arange(3, dtype=np.uint16), len(slots)),
            ).partition(3 * counts)
            self._rec.send_columns(
                f"{cam}/pedestrians", indexes=rows.pedestrian_times.indexes(), columns=[*boxes, *points]
            )
        self._rows[cam] = _FrameRows()

    def _buffer_series(self, cam: str, frame: Frame, dets: Detections, time_ns: int) -> None:
        if dets.track_id is None:
            return
        for i in range(len(dets)):
            tid = int(dets.track_id[i])
            if tid < 0:
                continue
            confirmed = bool(dets.confirmed[i]) if dets.confirmed is not None else True
            smoothed = _at(dets.track_range_m, i)
            sigma = _at(dets.track_range_sigma_m, i)
            ttc = _at(dets.ttc_s, i)
            samples = {
                f"{cam}/range/track_{tid}/measured": _at(dets.range_m, i),
                f"{cam}/range/track_{tid}/smoothed": smoothed,
                f"{cam}/range/track_{tid}/upper": smoothed + sigma,
                f"{cam}/range/track_{tid}/lower": smoothed - sigma,
                # Only below the horizon (a gap above it): one long TTC of a track that barely closes would otherwise
                # set the plot's scale, and the seconds that matter would be squashed at its bottom.
                f"{cam}/ttc/track_{tid}": ttc if 0.0 <= ttc <= self.ttc_horizon_s else math.nan,
            }
            for path, value in samples.items():
                if not math.isfinite(value):
                    continue  # leave a gap rather than a NaN sample
                if path not in self._styled:
                    self._style(path, tid, confirmed)
                s = self._series.setdefault(path, _Series())
                s.add_time(frame, time_ns)
                s.values.append(value)

    def _style(self, path: str, tid: int, confirmed: bool) -> None:
        """Log the static look of one series: the track's colour; points for measurements, lines for the filter.

        The names are what hovering a series shows ('track 7 smoothed', 'track 7 +1 sigma'); the plots draw no
        legend, which with four series per track covered them.
        """
        self._styled.add(path)
        color = _rgb8(tid, True)  # series keep the track's colour even while it is still unconfirmed
        kind = path.rsplit("/", 1)[-1]
        name = {"upper": f"track {tid} +1 sigma", "lower": f"track {tid} -1 sigma"}.get(kind, f"track {tid} {kind}")
        if kind == "measured":
            style = rr.SeriesPoints(colors=[color], names=[name], marker_sizes=[2.0])
        elif kind in ("upper", "lower"):
            style = rr.SeriesLines(colors=[(*color, 110)], names=[name], widths=[0.5])
        else:
            style = rr.SeriesLines(colors=[color], names=[f"track {tid}" if "/ttc/" in path else name], widths=[1.5])
        self._rec.log(path, style, static=True)

    def flush(self) -> None:
        """Send the buffered frames and range samples (one send_columns call per entity) and flush the stream."""
        for cam, rows in list(self._rows.items()):
            self._send_rows(cam, rows)
        for path, s in self._series.items():
            if not s.values:
                continue
            self._rec.send_columns(
                path, indexes=s.indexes(), columns=rr.Scalars.columns(scalars=np.array(s.values, dtype=np.float64))
            )
            self._series[path] = _Series()
        self._frames_since_flush = 0
        self._blob_bytes = 0

    def close(self) -> None:
        """Send what is buffered and close every sink (the .rrd file is complete; the web server, if any, stops)."""
        if self._closed:
            return
        self._closed = True
        try:
            self.flush()
            self._rec.flush()
            self._rec.disconnect()  # drops the file sink: the recording is complete on disk
        except BaseException:
            self._discard()
            raise
        finally:
            self._stop_server()
        if self._partial is not None and self._save is not None:
            partial, self._partial = self._partial, None
            try:
                partial.commit()  # fsync, rename onto the name, release the lock; discards it on failure
            except OSError as err:
                msg = f"{self._save}: cannot write the rerun recording ({err.strerror or err}); check the folder"
                raise OutputError(msg) from err

    def abort(self) -> None:
        """Stop without keeping the recording: the .rrd is not written (its partial file is removed)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._rec.disconnect()
        finally:
            self._stop_server()
            self._discard()

    def _discard(self) -> None:
        if self._partial is not None:
            self._partial.discard()
            self._partial = None


def _at(arr: np.ndarray | None, i: int) -> float:
    return math.nan if arr is None else float(arr[i])
