"""Where the camera sits: its per-camera JSON file, its /tf_static chain and the mounting flags, combined into a Mounting.

The frames are those of ``pedlog.perception.geometry`` (camera optical, level, and a REP-103 ground frame such as
base_footprint). The CLI flag names below appear in the CalibrationError messages, so that each says what to give.
"""

from __future__ import annotations

import json
import math
from collections import deque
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


def load_camera_file(path: str | Path) -> tuple[CameraModel | None, Mounting | None]:
    """Read a per-camera JSON file; return its intrinsics and its mounting (either None when the file has none).

    Keys: fx fy cx cy width height (all or none), distortion_model, distortion (list), frame_id; height_m, pitch_deg,
    roll_deg, pitch_sigma_deg, height_sigma_m (height_m makes a mounting; angles default to 0). Keys starting with "_"
    are comments.
    """
    p = Path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError as err:
        msg = f"camera file {p}: not found; give {CAMERA_FILE_FLAG} an existing JSON file"
        raise CalibrationError(msg) from err
    except (OSError, UnicodeDecodeError) as err:
        msg = f"camera file {p}: cannot be read ({err})"
        raise CalibrationError(msg) from err
    except json.JSONDecodeError as err:
        msg = f"camera file {p}: not valid JSON (line {err.lineno}: {err.msg}); only JSON camera files are supported"
        raise CalibrationError(msg) from err
    if not isinstance(data, dict):
        msg = f"camera file {p}: expected a JSON object with keys {', '.join(CAMERA_FILE_KEYS)}, height_m, ..."
        raise CalibrationError(msg)
    known = set(CAMERA_FILE_KEYS) | set(_CAMERA_FILE_OPTIONAL) | set(_MOUNTING_FILE_KEYS)
    unknown = sorted(k for k in data if k not in known and not str(k).startswith("_"))
    if unknown:
        msg = f"camera file {p}: unknown key(s) {', '.join(unknown)}; known keys: {', '.join(sorted(known))}"
        raise CalibrationError(msg)

    def number(key: str) -> float:
        val = data[key]
        if isinstance(val, bool) or not isinstance(val, (int, float)) or not math.isfinite(val):
            msg = f"camera file {p}: {key} must be a finite number, got {val!r}"
            raise CalibrationError(msg)
        return float(val)

    camera = None
    present = [k for k in CAMERA_FILE_KEYS if k in data]
    if present:
        missing = [k for k in CAMERA_FILE_KEYS if k not in data]
        if missing:
            msg = f"camera file {p}: has {', '.join(present)} but lacks {', '.join(missing)}; intrinsics need all six"
            raise CalibrationError(msg)
        dist = data.get("distortion", [])
        if not isinstance(dist, list) or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in dist):
            msg = f"camera file {p}: distortion must be a list of numbers, got {dist!r}"
            raise CalibrationError(msg)
        model = data.get("distortion_model", "plumb_bob" if dist else "")
        camera = CameraModel(
            width=int(number("width")),
            height=int(number("height")),
            fx=number("fx"),
            fy=number("fy"),
            cx=number("cx"),
            cy=number("cy"),
            distortion_model=str(model),
            distortion=tuple(float(v) for v in dist),
            frame_id=str(data.get("frame_id", "")),
            source=str(p),
        )
        problem = camera.problem()
        if problem is None and (camera.width <= 0 or camera.height <= 0):
            problem = f"image size must be positive (width={camera.width}, height={camera.height})"
        if problem:
            msg = f"camera file {p}: {problem}"
            raise CalibrationError(msg)
    mounting = None
    if "height_m" in data:
        height = number("height_m")
        if height <= 0:
            msg = f"camera file {p}: height_m must be positive (metres above the ground), got {height:g}"
            raise CalibrationError(msg)
        kw = {}
        if "pitch_sigma_deg" in data:
            kw["pitch_sigma_rad"] = math.radians(number("pitch_sigma_deg"))
        if "height_sigma_m" in data:
            kw["height_sigma_m"] = number("height_sigma_m")
        mounting = Mounting(
            height_m=height,
            pitch_rad=math.radians(number("pitch_deg")) if "pitch_deg" in data else 0.0,
            roll_rad=math.radians(number("roll_deg")) if "roll_deg" in data else 0.0,
            source=str(p),
            **kw,
        )
    elif any(k in data for k in _MOUNTING_FILE_KEYS):
        msg = f"camera file {p}: has a pitch or roll but no height_m; add height_m (metres above the ground)"
        raise CalibrationError(msg)
    if camera is None and mounting is None:
        msg = f"camera file {p}: has neither intrinsics ({', '.join(CAMERA_FILE_KEYS)}) nor height_m"
        raise CalibrationError(msg)
    return camera, mounting


def resolve_mounting(
    *,
    height_m: float | None = None,
    pitch_deg: float | None = None,
    roll_deg: float | None = None,
    file_mounting: Mounting | None = None,
    tf_mounting: Mounting | None = None,
    what: str = "the camera",
) -> Mounting:
    """Combine the mounting sources, flags first, then the camera file, then /tf_static; raise if no height."""
    base = file_mounting or tf_mounting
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
