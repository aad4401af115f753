"""Per-camera setup: which calibration and mounting apply to each camera, and the state each one keeps over a run."""

from __future__ import annotations

import functools
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field, replace

from pedlog.errors import CalibrationError, InputError, UsageError
from pedlog.io import decode
from pedlog.io.source import CameraChannel, LogSource
from pedlog.perception import geometry
from pedlog.perception.mounting import load_camera_file, mounting_from_transforms, resolve_mounting
from pedlog.pipeline.config import RunConfig
from pedlog.tracking.events import EventDetector
from pedlog.tracking.smoothing import RangeSmoother
from pedlog.tracking.tracker import Tracker
from pedlog.types import CameraModel, Mounting, Transform

# Relative difference of width / height ratios taken as the same aspect ratio (a rounded downscale: 1242x375 -> 621x188).
ASPECT_TOLERANCE = 0.01


@dataclass
class CameraRun:
    """Per-camera state of one run: its geometry, its tracker and filter, its output channels and counters."""

    channel: CameraChannel
    camera: CameraModel | None
    mounting: Mounting | None
    tracker: Tracker
    smoother: RangeSmoother
    events: EventDetector
    out_ids: dict[str, int] = field(default_factory=dict)
    frames: int = 0
    detections: int = 0
    skipped: Counter[str] = field(default_factory=Counter)

    feet_rows: Callable[[float], tuple[float, float]] | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        self._set_feet_rows()

    def _set_feet_rows(self) -> None:
        # One partial per camera: the detector caches its row bands per (equal) constraint.
        if self.camera is not None and self.mounting is not None:
            self.feet_rows = functools.partial(geometry.feet_rows, self.camera, self.mounting)

    def fit_camera(self, width: int, height: int, warn: Callable[[str], None]) -> None:
        """Make the intrinsics match an image of width x height, or raise CalibrationError when they cannot.

        A calibration for another size of the same aspect ratio (a camera_info recorded at full resolution over
        downscaled images) is scaled, with a warning: fx, cx by the width ratio, fy, cy by the height ratio, as
        image_proc's resize does. Another aspect ratio is a different image geometry: refused. A calibration with no
        size (0 x 0, which some drivers publish) takes the images' size, with a warning.
        """
        cam = self.camera
        if cam is None or (cam.width, cam.height) == (width, height):
            return
        where = f"{self.channel.topic}: calibration {cam.source or cam.frame_id or '?'}"
        if cam.width <= 0 or cam.height <= 0:
            warn(f"pedlog: warning: {where} gives no image size ({cam.width}x{cam.height}); taking the images' {width}x{height}")
            self.camera = replace(cam, width=width, height=height)
        elif abs(cam.width * height - width * cam.height) <= ASPECT_TOLERANCE * cam.width * height:
            sx, sy = width / cam.width, height / cam.height
            warn(f"pedlog: warning: {where} is for {cam.width}x{cam.height} images but they are {width}x{height}: "
                 f"scaled by {sx:.4g} x {sy:.4g}")
            self.camera = replace(cam, width=width, height=height, fx=cam.fx * sx, fy=cam.fy * sy, cx=cam.cx * sx,
                                  cy=cam.cy * sy)
        else:
            msg = (
                f"{where} is for {cam.width}x{cam.height} images but they are {width}x{height}, another aspect ratio; "
                "give this camera's intrinsics with --camera-file or --fx --fy --cx --cy"
            )
            raise CalibrationError(msg)
        self._set_feet_rows()


def open_cameras(cfg: RunConfig, src: LogSource) -> dict[int, CameraRun]:
    """Set up every camera the run processes, by input channel id; raise when a camera cannot be used."""
    try:
        return _open_cameras(cfg, src)
    except InputError as err:  # no camera, calibration or mounting (CalibrationError): damage may have taken it
        note = src.damage_note()
        if note is None:
            raise
        msg = f"{err}; the log is damaged, which may be why: {note}"
        raise type(err)(msg) from err


def _open_cameras(cfg: RunConfig, src: LogSource) -> dict[int, CameraRun]:
    cams = src.cameras(cfg.topics)
    if not cams:
        msg = (
            f"{cfg.input}: no camera channels (sensor_msgs Image/CompressedImage, foxglove RawImage/CompressedImage/"
            f"CompressedVideo) found; see `pedlog info {cfg.input}`"
        )
        raise InputError(msg)
    decoder = decode.MessageDecoder()
    tfs = _static_transforms(src, decoder)
    runs: dict[int, CameraRun] = {}
    for cam in cams:
        model = _camera_for(cfg, src, cam, decoder)
        if model is None:
            msg = (
                f"{cfg.input}: camera channel {cam.topic} has no calibration (no camera_info / calibration channel "
                "found); give --fx --fy --cx --cy or --camera-file"
            )
            raise CalibrationError(msg)
        mount = _mounting_for(cfg, cam, cam.frame_id or model.frame_id, tfs)
        runs[cam.channel_id] = CameraRun(
            cam, model, mount, Tracker(), RangeSmoother(),
            EventDetector(range_threshold_m=cfg.range_event_m, ttc_threshold_s=cfg.ttc_event_s),
        )
    return runs


def _camera_for(cfg: RunConfig, src: LogSource, cam: CameraChannel, decoder: decode.MessageDecoder) -> CameraModel | None:
    """Pick the intrinsics: flags, then the camera file, then the log's calibration channel."""
    flags = (cfg.fx, cfg.fy, cfg.cx, cfg.cy)
    if any(v is not None for v in flags):
        if any(v is None for v in flags):
            msg = "--fx, --fy, --cx and --cy must be given together"
            raise UsageError(msg)
        return CameraModel(0, 0, cfg.fx, cfg.fy, cfg.cx, cfg.cy, frame_id=cam.frame_id, source="--fx/--fy/--cx/--cy")
    if cfg.camera_file is not None:
        model, _ = load_camera_file(cfg.camera_file)
        if model is not None:
            return model
    if cam.calibration_topic is None:
        return None
    first = src.first_message(cam.calibration_topic)
    if first is None:
        return None
    schema, channel, message = first
    obj = decoder.decode(schema, channel, message.data)
    model = decode.camera_from(obj, schema.name if schema else "", cam.calibration_topic)
    problem = model.problem()
    if problem:
        msg = (
            f"{cfg.input}: calibration on {cam.calibration_topic} is unusable: {problem}; "
            "give the intrinsics with --fx --fy --cx --cy or --camera-file"
        )
        raise CalibrationError(msg)
    return model


def _static_transforms(src: LogSource, decoder: decode.MessageDecoder) -> list[Transform]:
    """Collect every transform on /tf_static (they are few, and latched at the start of a recording)."""
    out: list[Transform] = []
    for ch in src.channels():
        if ch.kind == "tf" and ch.topic.endswith("tf_static"):
            for schema, channel, message in src.topic_messages(ch.topic):
                obj = decoder.decode(schema, channel, message.data)
                out.extend(decode.transforms_from(obj, schema.name if schema else "", static=True))
    return out


def _mounting_for(cfg: RunConfig, cam: CameraChannel, frame_id: str, tfs: list[Transform]) -> Mounting:
    """Pick the mounting: flags, then the camera file, then /tf_static from the ground frame to the camera."""
    file_mount = load_camera_file(cfg.camera_file)[1] if cfg.camera_file is not None else None
    tf_mount = mounting_from_transforms(tfs, cfg.ground_frame, frame_id) if tfs and frame_id else None
    return resolve_mounting(
        height_m=cfg.camera_height, pitch_deg=cfg.camera_pitch_deg, roll_deg=cfg.camera_roll_deg,
        file_mounting=file_mount, tf_mounting=tf_mount, what=f"camera {cam.topic} of {cfg.input}",
    )
