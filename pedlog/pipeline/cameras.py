"""Per-camera setup: which calibration and mounting apply to each camera, and the state each one keeps over a run."""

from __future__ import annotations

import functools
import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

from pedlog.errors import CalibrationError, InputError, UsageError
from pedlog.io import decode
from pedlog.io.source import CameraChannel, LogSource
from pedlog.perception import geometry
from pedlog.perception.mounting import (
    FRAME_ID_PREFIX,
    GROUND_FRAME_FLAG,
    HEIGHT_FLAG,
    CameraFile,
    CameraFileEntry,
    camera_file_from,
    mounting_from_transforms,
    read_camera_file,
    resolve_mounting,
)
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


@dataclass(frozen=True)
class CameraSetup:
    """What one camera would run with: its intrinsics and mounting, where each comes from, and what is missing."""

    channel: CameraChannel
    camera: CameraModel | None
    camera_source: str  # "flags", "camera file", "log" (its calibration channel) or "none"
    mounting: Mounting | None
    mounting_source: str  # "flags", "camera file", "tf", "flags + camera file", "flags + tf" or "none"
    problems: tuple[str, ...] = ()  # each missing or unusable input, saying what to give

    def describe(self) -> dict[str, Any]:
        """Return the setup as plain values (for `pedlog info` and its JSON): sources, intrinsics, mounting, problems."""
        cam, m = self.camera, self.mounting
        intrinsics = None
        if cam is not None:
            intrinsics = {
                "fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy, "width": cam.width, "height": cam.height,
                "distortion_model": cam.distortion_model, "distortion": list(cam.distortion), "from": cam.source,
            }
        mounting: dict[str, Any] = {"height_m": None, "pitch_deg": None, "roll_deg": None, "source": self.mounting_source,
                                    "from": None}
        if m is not None:
            mounting.update(height_m=round(m.height_m, 4), pitch_deg=round(math.degrees(m.pitch_rad), 3),
                            roll_deg=round(math.degrees(m.roll_rad), 3), **{"from": m.source})
        return {
            "calibration_source": self.camera_source,
            "intrinsics": intrinsics,
            "mounting": mounting,
            "problems": list(self.problems),
        }


def open_cameras(cfg: RunConfig, src: LogSource) -> dict[int, CameraRun]:
    """Set up every camera the run processes, by input channel id; raise when a camera cannot be used.

    Every missing input of every camera is found first and reported in one error, so that one try shows all that
    the log lacks.
    """
    try:
        setups = plan_cameras(cfg, src)
        missing = [s for s in setups if s.problems]
        if missing:
            parts = "; ".join(f"camera {s.channel.topic}: {' and '.join(s.problems)}" for s in missing)
            shown = f"{len(missing)} of {len(setups)} cameras" if len(setups) > 1 else "its camera"
            msg = f"{cfg.input}: cannot process {shown}: {parts}"
            raise CalibrationError(msg)
    except InputError as err:  # no camera, calibration or mounting (CalibrationError): damage may have taken it
        note = src.damage_note()
        if note is None:
            raise
        msg = f"{err}; the log is damaged, which may be why: {note}"
        raise type(err)(msg) from err
    return {
        s.channel.channel_id: CameraRun(
            s.channel, s.camera, s.mounting, Tracker(), RangeSmoother(),
            EventDetector(range_threshold_m=cfg.range_event_m, ttc_threshold_s=cfg.ttc_event_s),
        )
        for s in setups
    }


def plan_cameras(cfg: RunConfig, src: LogSource) -> list[CameraSetup]:
    """Return what each camera of the run would use (`pedlog info` shows it); raise only for bad options or files.

    A camera that lacks an input is returned with its problems, not raised for, so that every problem of every
    camera can be reported at once.
    """
    cams = src.cameras(cfg.topics)
    if not cams:
        msg = (
            f"{cfg.input}: no camera channels (sensor_msgs Image/CompressedImage, foxglove RawImage/CompressedImage/"
            f"CompressedVideo) found; see `pedlog info {cfg.input}`"
        )
        raise InputError(msg)
    flags = (cfg.fx, cfg.fy, cfg.cx, cfg.cy)
    if any(v is not None for v in flags) and any(v is None for v in flags):
        msg = "--fx, --fy, --cx and --cy must be given together"
        raise UsageError(msg)
    camera_file = _camera_file(cfg)
    if camera_file is not None and camera_file.entries:
        # A key naming no camera is a typo or another rig's file: that camera would silently keep the log's values.
        every = [(c.topic, c.frame_id) for c in src.cameras()]
        stray = camera_file.unmatched(every)
        if stray:
            known = ", ".join(f"{t} ({FRAME_ID_PREFIX}{f})" if f else t for t, f in every)
            msg = (
                f"camera file {camera_file.where}: {', '.join(stray)} names no camera of {cfg.input} (its cameras: "
                f"{known}); key each entry by a camera's topic or \"{FRAME_ID_PREFIX}\" and its frame_id"
            )
            raise CalibrationError(msg)
    decoder = decode.MessageDecoder()
    tfs = _static_transforms(src, decoder)
    return [_setup(cfg, src, cam, decoder, tfs, camera_file) for cam in cams]


def _camera_file(cfg: RunConfig) -> CameraFile | None:
    """Read the run's camera file once: given inline (a batch sidecar's) or by path."""
    if cfg.camera_file_data is not None:
        return camera_file_from(cfg.camera_file_data, str(cfg.sidecar or "(inline)"))
    if cfg.camera_file is not None:
        return read_camera_file(cfg.camera_file)
    return None


def _setup(
    cfg: RunConfig, src: LogSource, cam: CameraChannel, decoder: decode.MessageDecoder, tfs: list[Transform],
    camera_file: CameraFile | None,
) -> CameraSetup:
    """Pick one camera's intrinsics and mounting and note what is missing."""
    problems: list[str] = []
    frame_id = cam.frame_id
    entry = camera_file.entry_for(cam.topic, frame_id)[1] if camera_file is not None else None
    model, model_source = None, "none"
    try:
        model, model_source = _camera_for(cfg, src, cam, decoder, entry)
    except CalibrationError as err:
        problems.append(str(err).removeprefix(f"{cfg.input}: "))
    if model is None and not problems:
        problems.append(
            "no calibration (no camera_info / calibration channel found); give --fx --fy --cx --cy, or --camera-file "
            f"with its intrinsics (an entry keyed {cam.topic} or {FRAME_ID_PREFIX}{frame_id or 'FRAME'} for this camera)"
        )
    frame_id = frame_id or (model.frame_id if model is not None else "")
    mount, mount_source = None, "none"
    try:
        mount, mount_source = _mounting_for(cfg, cam, frame_id, tfs, entry)
    except CalibrationError as err:
        problems.append(str(err))
    return CameraSetup(cam, model, model_source, mount, mount_source, tuple(problems))


def _camera_for(
    cfg: RunConfig, src: LogSource, cam: CameraChannel, decoder: decode.MessageDecoder, entry: CameraFileEntry | None
) -> tuple[CameraModel | None, str]:
    """Pick the intrinsics and say from where: flags, then the camera file, then the log's calibration channel."""
    if cfg.fx is not None:
        flags = CameraModel(0, 0, cfg.fx, cfg.fy, cfg.cx, cfg.cy, frame_id=cam.frame_id, source="--fx/--fy/--cx/--cy")
        return flags, "flags"
    if entry is not None and entry.camera is not None:
        return entry.camera, "camera file"
    if cam.calibration_topic is None:
        return None, "none"
    first = src.first_message(cam.calibration_topic)
    if first is None:
        return None, "none"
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
    return model, "log"


def _static_transforms(src: LogSource, decoder: decode.MessageDecoder) -> list[Transform]:
    """Collect every transform on /tf_static (they are few, and latched at the start of a recording)."""
    out: list[Transform] = []
    for ch in src.channels():
        if ch.kind == "tf" and ch.topic.endswith("tf_static"):
            for schema, channel, message in src.topic_messages(ch.topic):
                obj = decoder.decode(schema, channel, message.data)
                out.extend(decode.transforms_from(obj, schema.name if schema else "", static=True))
    return out


def _mounting_for(
    cfg: RunConfig, cam: CameraChannel, frame_id: str, tfs: list[Transform], entry: CameraFileEntry | None
) -> tuple[Mounting, str]:
    """Pick the mounting and say from where: flags, then the camera file, then /tf_static from the ground frame."""
    file_mount = entry.mounting if entry is not None else None
    tf_mount = mounting_from_transforms(tfs, cfg.ground_frame, frame_id) if tfs and frame_id else None
    flags = (cfg.camera_height, cfg.camera_pitch_deg, cfg.camera_roll_deg)
    base_kind = "camera file" if file_mount is not None else "tf" if tf_mount is not None else None
    if base_kind is None and cfg.camera_height is None:
        where = f"{frame_id}" if frame_id else "its frame_id (its images name none)"
        msg = (
            f"no mounting height (no /tf_static chain from {cfg.ground_frame} to {where}); give {HEIGHT_FLAG} METRES, "
            f"--camera-file with height_m, or {GROUND_FRAME_FLAG} with a frame that /tf_static links to it"
        )
        raise CalibrationError(msg)
    mount = resolve_mounting(
        height_m=cfg.camera_height, pitch_deg=cfg.camera_pitch_deg, roll_deg=cfg.camera_roll_deg,
        file_mounting=file_mount, tf_mounting=tf_mount, what=f"camera {cam.topic} of {cfg.input}",
        flags_override=cfg.override_mounting,
    )
    flags_used = any(v is not None for v in flags) and (cfg.override_mounting or base_kind is None)
    kinds = [k for k in ("flags" if flags_used else None, base_kind) if k]
    return mount, " + ".join(kinds)
