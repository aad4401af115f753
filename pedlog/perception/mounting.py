"""Where the camera sits: its per-camera JSON file, its /tf_static chain and the mounting flags, combined into a Mounting.

The frames are those of ``pedlog.perception.geometry`` (camera optical, level, and a REP-103 ground frame such as
base_footprint). The CLI flag names below appear in the CalibrationError messages, so that each says what to give.
"""

from __future__ import annotations

import json
import math
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pedlog.errors import CalibrationError
from pedlog.types import CameraModel, Mounting, Transform

# Where the CLI takes each mounting value from; named in CalibrationError messages.
HEIGHT_FLAG = "--camera-height"
PITCH_FLAG = "--camera-pitch"
ROLL_FLAG = "--camera-roll"
CAMERA_FILE_FLAG = "--camera-file"
GROUND_FRAME_FLAG = "--ground-frame"
DEFAULT_GROUND_FRAME = "base_footprint"

CAMERA_FILE_KEYS = ("fx", "fy", "cx", "cy", "width", "height")
_CAMERA_FILE_OPTIONAL = ("distortion_model", "distortion", "frame_id")
_MOUNTING_FILE_KEYS = ("height_m", "pitch_deg", "roll_deg", "pitch_sigma_deg", "height_sigma_m")


def quaternion_matrix(q: tuple[float, float, float, float]) -> np.ndarray:
    """Return the 3x3 rotation of a quaternion (x, y, z, w); it is normalised first."""
    x, y, z, w = (float(v) for v in q)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if not np.isfinite(n) or n < 1e-12:
        msg = f"quaternion {q} has zero or non-finite length"
        raise ValueError(msg)
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _norm_frame(name: str) -> str:
    return name.lstrip("/")  # ROS 1 logs often write "/base_link"; tf2 forbids the slash


def mounting_from_transforms(
    transforms: list[Transform], ground_frame: str, camera_frame: str, *, optical: bool | None = None
) -> Mounting | None:
    """Return the camera's height, pitch and roll above ground_frame from a chain of transforms, or None if none links them.

    The chain is composed through any mix of parent->child and child->parent steps. `optical` says whether
    camera_frame follows the ROS optical convention (z forward, x right, y down) or the body one (x forward, y left,
    z up, as camera_link); None decides from the name ("optical" in it) and else from which axis is closest to vertical.
    """
    ground, camera = _norm_frame(ground_frame), _norm_frame(camera_frame)
    if not ground or not camera:
        return None
    # 1. One transform per edge: static ones win (they are what /tf_static means), then the latest stamp.
    edges: dict[tuple[str, str], Transform] = {}
    for tf in transforms:
        key = (_norm_frame(tf.parent), _norm_frame(tf.child))
        old = edges.get(key)
        if old is None or (tf.static, tf.stamp_ns) >= (old.static, old.stamp_ns):
            edges[key] = tf
    # 2. Breadth-first search from the ground frame; each step carries the 4x4 pose of the reached frame in ground.
    adj: dict[str, list[tuple[str, np.ndarray]]] = {}
    for (parent, child), tf in edges.items():
        t_pc = np.eye(4)  # pose of child in parent: p_parent = R p_child + t
        t_pc[:3, :3] = quaternion_matrix(tf.rotation)
        t_pc[:3, 3] = np.asarray(tf.translation, dtype=float)
        adj.setdefault(parent, []).append((child, t_pc))
        adj.setdefault(child, []).append((parent, np.linalg.inv(t_pc)))
    poses = {ground: np.eye(4)}
    queue = deque([ground])
    while queue and camera not in poses:
        frame = queue.popleft()
        for nxt, t_step in adj.get(frame, []):
            if nxt not in poses:
                poses[nxt] = poses[frame] @ t_step
                queue.append(nxt)
    if camera not in poses:
        return None
    pose = poses[camera]
    rot, height = pose[:3, :3], float(pose[2, 3])
    source = f"/tf_static {ground} -> {camera}"
    if not np.isfinite(height) or height <= 0:
        msg = (
            f"{source} puts the camera {height:g} m above the ground: a height above {ground} must be positive; "
            f"give {HEIGHT_FLAG} METRES or {GROUND_FRAME_FLAG} with a frame on the ground"
        )
        raise CalibrationError(msg)
    # 3. The optical axes (x right, y down, z forward) expressed in the ground frame.
    if optical is None:
        optical = "optical" in camera.lower() or abs(rot[2, 1]) > abs(rot[2, 2])
    if optical:
        x_opt, y_opt, z_opt = rot[:, 0], rot[:, 1], rot[:, 2]
    else:  # camera_link: x forward, y left, z up
        x_opt, y_opt, z_opt = -rot[:, 1], -rot[:, 2], rot[:, 0]
    # 4. Row "down" of level_from_camera is (sin(phi) cos(theta), cos(phi) cos(theta), sin(theta)).
    down = np.array([0.0, 0.0, -1.0])
    pitch = math.asin(float(np.clip(down @ z_opt, -1.0, 1.0)))
    roll = math.atan2(float(down @ x_opt), float(down @ y_opt))
    return Mounting(height_m=height, pitch_rad=pitch, roll_rad=roll, source=source)


# A camera file's per-camera section, and how its keys name a camera: a topic as it is, or "frame_id:NAME".
CAMERAS_KEY = "cameras"
FRAME_ID_PREFIX = "frame_id:"
TOPIC_PREFIX = "topic:"
_YAML_SUFFIXES = (".yaml", ".yml")
# cv2.undistortPoints takes up to 14 coefficients; the fisheye model exactly 4 (geometry.undistort_points).
_MAX_DISTORTION = 14
_FISHEYE_MODELS = ("equidistant", "kannala_brandt")


@dataclass(frozen=True)
class CameraFileEntry:
    """One camera's parameters from a camera file: its intrinsics and its mounting (either may be None)."""

    camera: CameraModel | None
    mounting: Mounting | None


@dataclass(frozen=True)
class CameraFile:
    """A camera file: parameters for every camera (its top level) and per topic or frame id (its "cameras" object)."""

    where: str  # the file's path (or the sidecar that held it), for messages and sources
    default: CameraFileEntry | None  # the top-level keys (the single-camera format): cameras no entry names
    entries: dict[str, CameraFileEntry]  # "cameras": {"/cam/left": {...}, "frame_id:t265_fisheye1": {...}}

    def entry_for(self, topic: str, frame_id: str) -> tuple[str | None, CameraFileEntry | None]:
        """Return the key and entry that apply to a camera: its topic's, else its frame id's, else the default."""
        for key in (topic, TOPIC_PREFIX + topic):
            if key in self.entries:
                return key, self.entries[key]
        for key, entry in self.entries.items():
            if key.startswith(FRAME_ID_PREFIX) and _names(key, topic, frame_id):
                return key, entry
        return None, self.default

    def unmatched(self, cameras: list[tuple[str, str]]) -> list[str]:
        """Return the keys of "cameras" that name none of these (topic, frame_id) cameras."""
        return [k for k in self.entries if not any(_names(k, topic, frame_id) for topic, frame_id in cameras)]


def _names(key: str, topic: str, frame_id: str) -> bool:
    """Tell whether a camera file's key names the camera of this topic and frame id."""
    if key.startswith(FRAME_ID_PREFIX):
        wanted = _norm_frame(frame_id)
        return bool(wanted) and _norm_frame(key[len(FRAME_ID_PREFIX):]) == wanted
    return key in (topic, TOPIC_PREFIX + topic)


def load_camera_file(path: str | Path) -> tuple[CameraModel | None, Mounting | None]:
    """Read a single-camera file; return its intrinsics and its mounting (either None when the file has none)."""
    cf = read_camera_file(path)
    if cf.default is None:
        msg = f"camera file {cf.where}: has only per-camera entries under {CAMERAS_KEY!r}, no parameters for every camera"
        raise CalibrationError(msg)
    return cf.default.camera, cf.default.mounting


def read_camera_file(path: str | Path) -> CameraFile:
    """Read a camera file (JSON, or YAML when named .yaml / .yml): its parameters for every camera and per camera.

    Keys (at the top level for every camera, or in an entry of "cameras" keyed by topic or "frame_id:NAME"): fx fy cx
    cy width height (all or none), distortion_model, distortion (list), frame_id; height_m, pitch_deg, roll_deg,
    pitch_sigma_deg, height_sigma_m (height_m makes a mounting; angles default to 0). Keys starting with "_" are
    comments.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError as err:
        msg = f"camera file {p}: not found; give {CAMERA_FILE_FLAG} an existing JSON or YAML file"
        raise CalibrationError(msg) from err
    except (OSError, UnicodeDecodeError) as err:
        msg = f"camera file {p}: cannot be read ({err})"
        raise CalibrationError(msg) from err
    if p.suffix.lower() in _YAML_SUFFIXES:
        import yaml  # only for YAML camera files

        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as err:
            mark = getattr(err, "problem_mark", None)
            where = f"line {mark.line + 1}: " if mark is not None else ""
            msg = f"camera file {p}: not valid YAML ({where}{getattr(err, 'problem', None) or err})"
            raise CalibrationError(msg) from err
    else:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as err:
            msg = (
                f"camera file {p}: not valid JSON (line {err.lineno}: {err.msg}); "
                "name a YAML file .yaml or .yml"
            )
            raise CalibrationError(msg) from err
    return camera_file_from(data, str(p))


def camera_file_from(data: object, where: str) -> CameraFile:
    """Check a camera file's parsed contents (named `where` in messages) and return them as a CameraFile."""
    if not isinstance(data, dict):
        msg = (
            f"camera file {where}: expected a JSON object (YAML mapping) with keys {', '.join(CAMERA_FILE_KEYS)}, "
            f"height_m, ... or {CAMERAS_KEY!r}"
        )
        raise CalibrationError(msg)
    entries: dict[str, CameraFileEntry] = {}
    per_camera = data.get(CAMERAS_KEY)
    if per_camera is not None:
        if not isinstance(per_camera, dict) or not per_camera:
            msg = (
                f"camera file {where}: {CAMERAS_KEY!r} must map topics or \"{FRAME_ID_PREFIX}NAME\" to objects of "
                f"camera keys, got {per_camera!r}"
            )
            raise CalibrationError(msg)
        for key, value in per_camera.items():
            name = str(key)
            if not name or name in (FRAME_ID_PREFIX, TOPIC_PREFIX) or not isinstance(value, dict):
                msg = (
                    f"camera file {where}: {CAMERAS_KEY} entry {name!r} must be a topic or \"{FRAME_ID_PREFIX}NAME\" "
                    "with an object of camera keys"
                )
                raise CalibrationError(msg)
            entries[name] = _entry(value, f"{where} [{name}]", allow_empty=False)
    top = {k: v for k, v in data.items() if k != CAMERAS_KEY}
    default = _entry(top, where, allow_empty=bool(entries))
    return CameraFile(where=where, default=default, entries=entries)


def _entry(data: dict, where: str, *, allow_empty: bool) -> CameraFileEntry | None:
    """Check one camera's keys; return its intrinsics and mounting (None when it has neither and may be empty)."""
    known = set(CAMERA_FILE_KEYS) | set(_CAMERA_FILE_OPTIONAL) | set(_MOUNTING_FILE_KEYS)
    unknown = sorted(str(k) for k in data if k not in known and not str(k).startswith("_"))
    if unknown:
        msg = (
            f"camera file {where}: unknown key(s) {', '.join(unknown)}; known keys: {', '.join(sorted(known))} "
            f"(and {CAMERAS_KEY!r} at the top level)"
        )
        raise CalibrationError(msg)
    if allow_empty and not any(k in known for k in data):
        return None

    def number(key: str) -> float:
        val = data[key]
        if isinstance(val, bool) or not isinstance(val, (int, float)) or not math.isfinite(val):
            msg = f"camera file {where}: {key} must be a finite number, got {val!r}"
            raise CalibrationError(msg)
        return float(val)

    camera = None
    present = [k for k in CAMERA_FILE_KEYS if k in data]
    if present:
        missing = [k for k in CAMERA_FILE_KEYS if k not in data]
        if missing:
            msg = f"camera file {where}: has {', '.join(present)} but lacks {', '.join(missing)}; intrinsics need all six"
            raise CalibrationError(msg)
        dist = data.get("distortion", [])
        if not isinstance(dist, list) or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in dist):
            msg = f"camera file {where}: distortion must be a list of numbers, got {dist!r}"
            raise CalibrationError(msg)
        model = str(data.get("distortion_model", "plumb_bob" if dist else ""))
        camera = CameraModel(
            width=int(number("width")),
            height=int(number("height")),
            fx=number("fx"),
            fy=number("fy"),
            cx=number("cx"),
            cy=number("cy"),
            distortion_model=model,
            distortion=tuple(float(v) for v in dist),
            frame_id=str(data.get("frame_id", "")),
            source=where,
        )
        problem = camera.problem()
        if problem is None and (camera.width <= 0 or camera.height <= 0):
            problem = f"image size must be positive (width={camera.width}, height={camera.height})"
        if problem is None and model in _FISHEYE_MODELS and len(dist) != 4:
            problem = f"{model} distortion needs 4 coefficients (k1 k2 k3 k4), got {len(dist)}"
        if problem is None and len(dist) > _MAX_DISTORTION:
            problem = f"{len(dist)} distortion coefficients, at most {_MAX_DISTORTION} are supported"
        if problem:
            msg = f"camera file {where}: {problem}"
            raise CalibrationError(msg)
    mounting = None
    if "height_m" in data:
        height = number("height_m")
        if height <= 0:
            msg = f"camera file {where}: height_m must be positive (metres above the ground), got {height:g}"
            raise CalibrationError(msg)
        kw = {}
        if "pitch_sigma_deg" in data:
            kw["pitch_sigma_rad"] = math.radians(number("pitch_sigma_deg"))
        if "height_sigma_m" in data:
            kw["height_sigma_m"] = number("height_sigma_m")
        for key in ("pitch_deg", "roll_deg"):
            if key in data and abs(number(key)) >= 90:
                msg = f"camera file {where}: {key} must be an angle in degrees between -90 and 90, got {number(key):g}"
                raise CalibrationError(msg)
        mounting = Mounting(
            height_m=height,
            pitch_rad=math.radians(number("pitch_deg")) if "pitch_deg" in data else 0.0,
            roll_rad=math.radians(number("roll_deg")) if "roll_deg" in data else 0.0,
            source=where,
            **kw,
        )
    elif any(k in data for k in _MOUNTING_FILE_KEYS):
        msg = f"camera file {where}: has a pitch or roll but no height_m; add height_m (metres above the ground)"
        raise CalibrationError(msg)
    if camera is None and mounting is None:
        msg = f"camera file {where}: has neither intrinsics ({', '.join(CAMERA_FILE_KEYS)}) nor height_m"
        raise CalibrationError(msg)
    return CameraFileEntry(camera, mounting)


def resolve_mounting(
    *,
    height_m: float | None = None,
    pitch_deg: float | None = None,
    roll_deg: float | None = None,
    file_mounting: Mounting | None = None,
    tf_mounting: Mounting | None = None,
    what: str = "the camera",
    flags_override: bool = True,
) -> Mounting:
    """Combine the mounting sources, flags first, then the camera file, then /tf_static; raise if no height.

    With flags_override False (batch without --override-mounting) the flags are only a fallback: a camera with a
    mounting from its camera file or /tf_static keeps it whole.
    """
    base = file_mounting or tf_mounting
    if not flags_override and base is not None:
        return base
    if height_m is None and base is None:
        msg = (
            f"no mounting height for {what}: give {HEIGHT_FLAG} METRES, a {CAMERA_FILE_FLAG} JSON with height_m, "
            f"or record a /tf_static chain from {DEFAULT_GROUND_FRAME} (or {GROUND_FRAME_FLAG}) to its frame_id"
        )
        raise CalibrationError(msg)
    if height_m is not None and (not math.isfinite(height_m) or height_m <= 0):
        msg = f"{HEIGHT_FLAG} must be a positive number of metres, got {height_m:g}"
        raise CalibrationError(msg)
    for flag, val in ((PITCH_FLAG, pitch_deg), (ROLL_FLAG, roll_deg)):
        if val is not None and (not math.isfinite(val) or abs(val) >= 90):
            msg = f"{flag} must be an angle in degrees between -90 and 90, got {val:g}"
            raise CalibrationError(msg)
    sources = []
    if height_m is not None or pitch_deg is not None or roll_deg is not None:
        sources.append("flags")
    if base is not None:
        sources.append(base.source)
    kw = {}
    if base is not None:
        kw = {"pitch_sigma_rad": base.pitch_sigma_rad, "height_sigma_m": base.height_sigma_m}
    return Mounting(
        height_m=float(height_m) if height_m is not None else base.height_m,
        pitch_rad=math.radians(pitch_deg) if pitch_deg is not None else (base.pitch_rad if base else 0.0),
        roll_rad=math.radians(roll_deg) if roll_deg is not None else (base.roll_rad if base else 0.0),
        source=" + ".join(sources),
        **kw,
    )
