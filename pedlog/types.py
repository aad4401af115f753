"""Plain data passed between pedlog's stages. numpy only; no stage imports another stage's library through here."""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np

# Distortion models pedlog understands (ROS names; foxglove uses the same strings).
# The version of the JSON messages pedlog writes (schemas/README.md: minor versions only add optional fields). Their
# writers sit in two rooms (review.annotate, tracking.events) that may not import each other, so it lives here.
SCHEMA_VERSION = "1.0"

DISTORTION_MODELS = ("", "none", "plumb_bob", "rational_polynomial", "equidistant", "kannala_brandt")


@dataclass(frozen=True)
class CameraModel:
    """Pinhole intrinsics plus distortion of one camera, in pixels of the image as recorded."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion_model: str = ""
    distortion: tuple[float, ...] = ()
    frame_id: str = ""
    source: str = ""  # where it came from, for messages and metadata: "/cam/camera_info", "--fx/--fy/--cx/--cy", a file

    @property
    def K(self) -> np.ndarray:
        """Return the 3x3 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def problem(self) -> str | None:
        """Return why these intrinsics cannot be used, or None when they can."""
        vals = np.array([self.fx, self.fy, self.cx, self.cy], dtype=float)
        if not np.all(np.isfinite(vals)):
            return "focal length or principal point is not a finite number"
        if self.fx <= 0 or self.fy <= 0:
            return f"focal length must be positive (fx={self.fx:g}, fy={self.fy:g})"
        if self.distortion_model not in DISTORTION_MODELS:
            supported = "plumb_bob, rational_polynomial, equidistant"
            return f"unsupported distortion model {self.distortion_model!r} (supported: {supported})"
        if not np.all(np.isfinite(np.asarray(self.distortion, dtype=float))):
            return "distortion coefficients are not finite"
        return None


@dataclass(frozen=True)
class Mounting:
    """Where the camera sits above the ground: height (m), pitch (rad, positive = looking down), roll (rad)."""

    height_m: float
    pitch_rad: float = 0.0
    roll_rad: float = 0.0
    pitch_sigma_rad: float = np.deg2rad(0.5)  # how well the pitch is known; range error grows with its square
    height_sigma_m: float = 0.05
    source: str = ""


@dataclass(frozen=True)
class Transform:
    """A rigid transform parent -> child at a time (ns): translation (3,) m and quaternion (x, y, z, w)."""

    parent: str
    child: str
    translation: tuple[float, float, float]
    rotation: tuple[float, float, float, float]
    stamp_ns: int = 0
    static: bool = False


@dataclass
class Frame:
    """One decoded camera image and its times (ns). `image` is (H, W, 3) uint8 RGB."""

    topic: str
    image: np.ndarray
    log_time: int
    publish_time: int
    header_stamp: int | None
    frame_id: str = ""
    encoding: str = ""  # the encoding as recorded: "rgb8", "bayer_rggb8", "jpeg", ...
    compressed: bytes | None = None  # the recorded JPEG / PNG bytes, passed through to rerun unchanged
    index: int = 0  # position of this frame within its channel

    def time(self, source: str) -> int:
        """Return the time that orders and labels output: 'log', 'publish' or 'header' (falls back to log)."""
        if source == "publish":
            return self.publish_time
        if source == "header" and self.header_stamp is not None:
            return self.header_stamp
        return self.log_time


_OPTIONAL_PER_DET = (
    "track_id",
    "confirmed",
    "range_m",
    "range_sigma_m",
    "position_m",
    "track_range_m",
    "track_range_sigma_m",
    "range_rate_mps",
    "ttc_s",
)


@dataclass
class Detections:
    """Pedestrians in one frame as a struct of arrays (n detections).

    xyxy (n, 4) px; score (n,); parts (n, 3, 2) px: head, left foot, right foot (x, y).
    Optional, filled by later stages (NaN / -1 where undefined): track_id (n,) int64 (-1 = none), confirmed (n,) bool,
    range_m, range_sigma_m (n,), position_m (n, 2) (lateral x, forward z), track_range_m, track_range_sigma_m,
    range_rate_mps, ttc_s (n,).
    """

    xyxy: np.ndarray
    score: np.ndarray
    parts: np.ndarray
    track_id: np.ndarray | None = None
    confirmed: np.ndarray | None = None
    range_m: np.ndarray | None = None
    range_sigma_m: np.ndarray | None = None
    position_m: np.ndarray | None = None
    track_range_m: np.ndarray | None = None
    track_range_sigma_m: np.ndarray | None = None
    range_rate_mps: np.ndarray | None = None
    ttc_s: np.ndarray | None = None
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.xyxy = np.asarray(self.xyxy, dtype=np.float32)
        self.score = np.asarray(self.score, dtype=np.float32)
        self.parts = np.asarray(self.parts, dtype=np.float32)
        if self.xyxy.size == 0:  # empty in, empty out, whatever shape the empty list had
            self.xyxy = self.xyxy.reshape(0, 4)
            self.parts = self.parts.reshape(0, 3, 2)
        n = self.xyxy.shape[0]
        _check("xyxy", self.xyxy, (n, 4))
        _check("score", self.score, (n,))
        _check("parts", self.parts, (n, 3, 2))
        for name in _OPTIONAL_PER_DET:
            v = getattr(self, name)
            if v is None:
                continue
            v = np.asarray(v)
            setattr(self, name, v)
            _check(name, v, (n, 2) if name == "position_m" else (n,))
        for k, v in self.extra.items():
            if len(v) != n:
                msg = f"Detections.extra[{k!r}] has length {len(v)}, expected {n}"
                raise ValueError(msg)

    def __len__(self) -> int:
        return int(self.xyxy.shape[0])

    @classmethod
    def empty(cls) -> Detections:
        """Return zero detections."""
        return cls(np.zeros((0, 4), np.float32), np.zeros(0, np.float32), np.zeros((0, 3, 2), np.float32))

    def __getitem__(self, index: np.ndarray | slice | list[int]) -> Detections:
        """Select detections by boolean mask, index array or slice; every per-detection array follows."""
        kw = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "extra":
                kw["extra"] = {k: a[index] for k, a in v.items()}
            elif v is not None:
                kw[f.name] = v[index]
        return Detections(**kw)

    def with_fields(self, **arrays: np.ndarray) -> Detections:
        """Return a copy with some per-detection arrays set (shapes are checked)."""
        kw = {f.name: getattr(self, f.name) for f in fields(self)}
        kw.update(arrays)
        return Detections(**kw)

    @property
    def head(self) -> np.ndarray:
        """Head points (n, 2)."""
        return self.parts[:, 0]

    @property
    def feet(self) -> np.ndarray:
        """Mid-point of the two feet (n, 2): the ground contact."""
        return self.parts[:, 1:].mean(axis=1)


def _check(name: str, arr: np.ndarray, shape: tuple[int, ...]) -> None:
    if arr.shape != shape:
        msg = f"Detections.{name} must have shape {shape}, got {arr.shape}"
        raise ValueError(msg)
