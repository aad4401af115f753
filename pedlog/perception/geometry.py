"""Camera geometry: undistortion, rays to the ground, range per detection; pure functions (numpy and cv2).

Where a Mounting comes from (a camera file, /tf_static, the flags) is ``pedlog.perception.mounting``.

Frames used here
- camera (ROS optical): x right, y down, z forward along the optical axis.
- level: the camera's origin, y down along gravity, z forward along the horizontal projection of the optical axis,
  x right. The ground is the plane y = height_m. A camera with pitch theta (positive = looking down) and roll phi has
  v_level = R_x(-theta) @ R_z(phi) @ v_camera; roll is about the optical axis, positive = the image's right side down.
- ground (REP-103, e.g. base_footprint): x forward, y left, z up, origin on the ground.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from pedlog.errors import CalibrationError
from pedlog.perception.mounting import HEIGHT_FLAG
from pedlog.types import CameraModel, Detections, Mounting

# Human-body priors for the height estimate (metres).
PERSON_HEIGHT_M = 1.70
PERSON_HEIGHT_SIGMA_M = 0.10
# Where the detector's points sit on the body: its training targets put the head point and the feet 3/52 of the
# person's height inside the top of the head and the soles (pedlog.perception.boxes.PART_INSET; the part calibration fits
# the reported points to that), which for the prior's 1.70 m is 0.098 m. An anatomical ankle (about 0.08 m up) would
# make the ground range of a detection about 1% long, and the height prior's span 1% long too.
PART_INSET_OF_HEIGHT = 3.0 / 52.0
HEAD_POINT_BELOW_TOP_M = PART_INSET_OF_HEIGHT * PERSON_HEIGHT_M  # the head point below the top of the head
ANKLE_HEIGHT_M = PART_INSET_OF_HEIGHT * PERSON_HEIGHT_M  # the foot points above the ground
MAX_RANGE_M = 150.0  # beyond this a flat-ground range is not believable
PIXEL_SIGMA_PX = 2.0  # part-point error: this many pixels ...
PIXEL_SIGMA_BOX_FRACTION = 0.03  # ... plus this fraction of the box height
EDGE_MARGIN_PX = 3.0  # feet this close to the bottom edge are taken as cut off

# range_source values in Detections.extra["range_source"].
SOURCE_NONE, SOURCE_GROUND, SOURCE_HEIGHT, SOURCE_FUSED = 0, 1, 2, 3

_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)
_CV_DIST_LENGTHS = (4, 5, 8, 12, 14)  # coefficient counts cv2.undistortPoints accepts


# --------------------------------------------------------------------------------------------------------------------
# Rotations


def level_from_camera(mounting: Mounting, pitch_rad: float | None = None) -> np.ndarray:
    """Return the 3x3 rotation R with v_level = R @ v_camera for this mounting (pitch optionally overridden)."""
    th = mounting.pitch_rad if pitch_rad is None else pitch_rad
    ph = mounting.roll_rad
    c, s = math.cos(th), math.sin(th)
    rx = np.array([[1.0, 0.0, 0.0], [0.0, c, s], [0.0, -s, c]])  # R_x(-theta): turns the optical axis downwards
    cr, sr = math.cos(ph), math.sin(ph)
    rz = np.array([[cr, -sr, 0.0], [sr, cr, 0.0], [0.0, 0.0, 1.0]])  # R_z(phi): roll about the optical axis
    return rx @ rz


def _dlevel_dpitch(mounting: Mounting) -> np.ndarray:
    """Return dR/dtheta (3x3) of level_from_camera, for the pitch term of the range uncertainty."""
    th, ph = mounting.pitch_rad, mounting.roll_rad
    c, s = math.cos(th), math.sin(th)
    drx = np.array([[0.0, 0.0, 0.0], [0.0, -s, c], [0.0, -c, -s]])
    cr, sr = math.cos(ph), math.sin(ph)
    rz = np.array([[cr, -sr, 0.0], [sr, cr, 0.0], [0.0, 0.0, 1.0]])
    return drx @ rz


# --------------------------------------------------------------------------------------------------------------------
# Undistortion and rays


def _cv_distortion(camera: CameraModel) -> np.ndarray:
    dist = np.asarray(camera.distortion, dtype=np.float64)
    size = next((n for n in _CV_DIST_LENGTHS if n >= dist.size), None)
    if size is None:
        msg = (
            f"camera {camera.source or camera.frame_id}: {dist.size} distortion coefficients, at most 14 are supported"
        )
        raise CalibrationError(msg)
    return np.concatenate([dist, np.zeros(size - dist.size)])


def undistort_points(points: np.ndarray, camera: CameraModel) -> np.ndarray:
    """Map pixels (n, 2) of the recorded image to normalised pinhole coordinates (n, 2); NaN in, NaN out."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    out = np.full(pts.shape, np.nan)
    ok = np.all(np.isfinite(pts), axis=1)
    if not ok.any():
        return out
    model = camera.distortion_model
    dist = np.asarray(camera.distortion, dtype=np.float64)
    src = pts[ok].reshape(-1, 1, 2)
    if model in ("", "none") or not np.any(dist):
        out[ok] = (pts[ok] - [camera.cx, camera.cy]) / [camera.fx, camera.fy]
    elif model in ("equidistant", "kannala_brandt"):
        if dist.size < 4:
            msg = f"camera {camera.source or camera.frame_id}: {model} distortion needs 4 coefficients, got {dist.size}"
            raise CalibrationError(msg)
        out[ok] = cv2.fisheye.undistortPoints(src, camera.K, dist[:4], criteria=_CRITERIA).reshape(-1, 2)
    else:  # plumb_bob, rational_polynomial: OpenCV's own model, more iterations than the default 5 for wide lenses
        out[ok] = cv2.undistortPointsIter(src, camera.K, _cv_distortion(camera), None, None, _CRITERIA).reshape(-1, 2)
    return out


def distort_points(normalised: np.ndarray, camera: CameraModel) -> np.ndarray:
    """Map normalised pinhole coordinates (n, 2) to pixels (n, 2) of the recorded image (inverse of undistort_points)."""
    uv = np.asarray(normalised, dtype=np.float64).reshape(-1, 2)
    out = np.full(uv.shape, np.nan)
    ok = np.all(np.isfinite(uv), axis=1)
    if not ok.any():
        return out
    model = camera.distortion_model
    dist = np.asarray(camera.distortion, dtype=np.float64)
    if model in ("", "none") or not np.any(dist):
        out[ok] = uv[ok] * [camera.fx, camera.fy] + [camera.cx, camera.cy]
        return out
    obj = np.column_stack([uv[ok], np.ones(int(ok.sum()))]).reshape(-1, 1, 3)
    rvec = tvec = np.zeros(3)
    if model in ("equidistant", "kannala_brandt"):
        img, _ = cv2.fisheye.projectPoints(obj, rvec, tvec, camera.K, dist[:4])
    else:
        img, _ = cv2.projectPoints(obj, rvec, tvec, camera.K, _cv_distortion(camera))
    out[ok] = img.reshape(-1, 2)
    return out


def level_rays(normalised: np.ndarray, mounting: Mounting) -> np.ndarray:
    """Turn normalised image points (n, 2) into ray directions (n, 3) in the level frame (x right, y down, z forward)."""
    uv = np.asarray(normalised, dtype=np.float64).reshape(-1, 2)
    rays = np.column_stack([uv, np.ones(len(uv))])
    return rays @ level_from_camera(mounting).T


def ground_points(normalised: np.ndarray, mounting: Mounting, point_height_m: float = 0.0) -> np.ndarray:
    """Intersect rays through normalised points (n, 2) with the plane point_height_m above the ground: (n, 2) x, z m.

    NaN where the ray does not point below the horizon. Level camera: z = (h - point_height) / v = f h / (y - c_y).
    """
    d = level_rays(normalised, mounting)
    drop = mounting.height_m - point_height_m  # the plane is this far below the camera
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(d[:, 1] > 1e-9, drop / d[:, 1], np.nan)
    return np.column_stack([t * d[:, 0], t * d[:, 2]])


# --------------------------------------------------------------------------------------------------------------------
# Range per detection


def _range_derivative(d: np.ndarray, e: np.ndarray, drop: float) -> np.ndarray:
    """Return dr/ds (n,) of the ground range r = drop * rho / d_y, for ray d (n, 3) changing as dd/ds = e (n, 3)."""
    # rho = hypot(d_x, d_z);  dr = drop * (drho * d_y - rho * de_y) / d_y^2,  drho = (d_x e_x + d_z e_z) / rho
    rho = np.hypot(d[:, 0], d[:, 2])
    drho = (d[:, 0] * e[:, 0] + d[:, 2] * e[:, 2]) / rho
    return drop * (drho * d[:, 1] - rho * e[:, 1]) / d[:, 1] ** 2


def fuse_estimates(
    r_a: np.ndarray | float, var_a: np.ndarray | float, r_b: np.ndarray | float, var_b: np.ndarray | float
) -> tuple[np.ndarray | float, np.ndarray | float]:
    """Fuse two estimates by inverse variance: (r_a / v_a + r_b / v_b) / (1 / v_a + 1 / v_b), and its variance."""
    w_a, w_b = 1.0 / var_a, 1.0 / var_b
    return (r_a * w_a + r_b * w_b) / (w_a + w_b), 1.0 / (w_a + w_b)


def _check_calibration(camera: CameraModel, mounting: Mounting) -> None:
    """Raise CalibrationError for intrinsics that cannot be used or a mounting height that is not positive."""
    problem = camera.problem()
    if problem:
        msg = f"camera {camera.source or camera.frame_id or '?'}: {problem}"
        raise CalibrationError(msg)
    if not math.isfinite(mounting.height_m) or mounting.height_m <= 0:
        msg = f"mounting {mounting.source or '?'}: height {mounting.height_m:g} m must be positive; give {HEIGHT_FLAG}"
        raise CalibrationError(msg)


def _no_ranges(dets: Detections) -> Detections:
    """Return empty detections (0,) with every field and extra array of estimate_range, empty."""
    z = np.zeros(0)
    extra = {**dets.extra, "range_ground_m": z, "range_height_m": z, "range_source": np.zeros(0, np.int8)}
    extra.update(lateral_sigma_m=z, range_ground_sigma_m=z, range_height_noise_sigma_m=z)
    return dets.with_fields(range_m=z, range_sigma_m=z, position_m=np.zeros((0, 2)), extra=extra)


def _part_rays(dets: Detections, camera: CameraModel, rot: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Undistort each foot mid-point and head point: normalised feet (n, 2), foot and head rays (n, 3) in level."""
    n = len(dets)
    feet_px = dets.feet.astype(np.float64)
    head_px = dets.head.astype(np.float64)
    uv = undistort_points(np.concatenate([feet_px, head_px]), camera)
    uv_f, uv_h = uv[:n], uv[n:]
    d_f = np.column_stack([uv_f, np.ones(n)]) @ rot.T
    d_h = np.column_stack([uv_h, np.ones(n)]) @ rot.T
    return uv_f, d_f, d_h


def _part_sigma(dets: Detections, camera: CameraModel) -> tuple[np.ndarray, np.ndarray]:
    """Return a part point's error (n,) across and down the image in normalised units: a floor plus a share of box height."""
    box_h = np.abs(dets.xyxy[:, 3] - dets.xyxy[:, 1]).astype(np.float64)
    sigma_px = PIXEL_SIGMA_PX + PIXEL_SIGMA_BOX_FRACTION * box_h
    return sigma_px / camera.fx, sigma_px / camera.fy


def _ground_range(
    uv_f: np.ndarray,
    d_f: np.ndarray,
    mounting: Mounting,
    foot_height_m: float,
    sigma_u: np.ndarray,
    sigma_v: np.ndarray,
    max_range_m: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Range along the foot rays d_f (n, 3) to the feet's plane: range, variance and where it holds, (n,) each.

    r = drop * rho / d_y; its variance sums the row, column, pitch and height errors, each through dr/ds.
    """
    n = len(d_f)
    rot = level_from_camera(mounting)
    rho_f = np.hypot(d_f[:, 0], d_f[:, 2])
    drop = mounting.height_m - foot_height_m
    with np.errstate(divide="ignore", invalid="ignore"):
        below = d_f[:, 1] > 1e-9
        r_g = np.where(below, drop * rho_f / d_f[:, 1], np.nan)
        dr_dv = _range_derivative(d_f, np.broadcast_to(rot[:, 1], (n, 3)), drop)
        dr_du = _range_derivative(d_f, np.broadcast_to(rot[:, 0], (n, 3)), drop)
        e_pitch = np.column_stack([uv_f, np.ones(n)]) @ _dlevel_dpitch(mounting).T
        dr_dth = _range_derivative(d_f, e_pitch, drop)  # ~ -(r^2 + h^2) / h for a level camera
        dr_dh = r_g / drop
        var_g = (
            (dr_dv * sigma_v) ** 2
            + (dr_du * sigma_u) ** 2
            + (dr_dth * mounting.pitch_sigma_rad) ** 2
            + (dr_dh * mounting.height_sigma_m) ** 2
        )
    ok = below & np.isfinite(r_g) & (r_g > 0) & (r_g <= max_range_m) & np.isfinite(var_g)
    return r_g, var_g, ok


def _feet_cut(dets: Detections, img_h: float, edge_margin_px: float) -> np.ndarray:
    """Return which detections (n,) have a foot or the box bottom within edge_margin_px of the image's bottom edge."""
    return (np.nanmax(dets.parts[:, 1:, 1], axis=1) >= img_h - edge_margin_px) | (
        dets.xyxy[:, 3] >= img_h - edge_margin_px
    )


def _height_range(
    d_f: np.ndarray, d_h: np.ndarray, sigma_v: np.ndarray, span: float, span_sigma: float, max_range_m: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Range from the angle foot and head rays (n, 3) subtend on a person span m tall: range, variance, its pixel part, ok.

    A vertical segment of span S at horizontal distance D subtends tan(a_f) - tan(a_h) = S / D, a = depression angle
    of each ray (tan a = d_y / rho); for a level camera D = f S / (y_foot - y_head). span_sigma is the prior's error.
    """
    rho_f = np.hypot(d_f[:, 0], d_f[:, 2])
    rho_h = np.hypot(d_h[:, 0], d_h[:, 2])
    with np.errstate(divide="ignore", invalid="ignore"):
        dtan = d_f[:, 1] / rho_f - d_h[:, 1] / rho_h
        r_hgt = span / dtan
        # dD/D = dS/S (the person's height) and dD = D^2/S * d(dtan), d(dtan) ~ sqrt(2) sigma_v (two points)
        var_noise = (r_hgt**2 / span) ** 2 * 2 * sigma_v**2  # the pixels' part, without the prior's
        var_hgt = (r_hgt * span_sigma / span) ** 2 + var_noise
    ok = np.isfinite(r_hgt) & (dtan > 0) & (r_hgt > 0) & (r_hgt <= max_range_m) & np.isfinite(var_hgt)
    return r_hgt, var_hgt, var_noise, ok


def _choose_or_fuse(
    ground: tuple[np.ndarray, np.ndarray, np.ndarray],
    height: tuple[np.ndarray, np.ndarray, np.ndarray],
    feet_cut: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pick or fuse the (range, variance, ok) (n,) of the two estimates: range, variance and range_source, (n,) each.

    The height estimate alone where the feet are cut off or the ground ray fails, the ground one alone where the
    height one fails, else both by inverse variance: r = (r_g / s_g^2 + r_h / s_h^2) / (1 / s_g^2 + 1 / s_h^2).
    """
    (r_g, var_g, ground_ok), (r_hgt, var_hgt, height_ok) = ground, height
    n = len(feet_cut)
    use_g = ground_ok & ~(feet_cut & height_ok)
    use_h = height_ok & (feet_cut | ~ground_ok)
    fuse = ground_ok & height_ok & ~feet_cut
    rng = np.full(n, np.nan)
    var = np.full(n, np.nan)
    src = np.zeros(n, np.int8)
    only_g = use_g & ~fuse
    rng[only_g], var[only_g], src[only_g] = r_g[only_g], var_g[only_g], SOURCE_GROUND
    only_h = use_h & ~fuse
    rng[only_h], var[only_h], src[only_h] = r_hgt[only_h], var_hgt[only_h], SOURCE_HEIGHT
    rng[fuse], var[fuse] = fuse_estimates(r_g[fuse], var_g[fuse], r_hgt[fuse], var_hgt[fuse])
    src[fuse] = SOURCE_FUSED
    return rng, var, src


def _positions(d_f: np.ndarray, d_h: np.ndarray, feet_cut: np.ndarray, rng: np.ndarray) -> np.ndarray:
    """Return (lateral x, forward z) m (n, 2) at range rng (n,) along the foot ray's bearing (the head's if feet cut)."""
    rho_f = np.hypot(d_f[:, 0], d_f[:, 2])
    rho_h = np.hypot(d_h[:, 0], d_h[:, 2])
    bearing = np.where(feet_cut[:, None], d_h[:, [0, 2]] / rho_h[:, None], d_f[:, [0, 2]] / rho_f[:, None])
    return bearing * rng[:, None]


def estimate_range(
    dets: Detections,
    camera: CameraModel,
    mounting: Mounting,
    image_size: tuple[int, int] | None = None,
    *,
    foot_height_m: float = ANKLE_HEIGHT_M,
    head_offset_m: float = HEAD_POINT_BELOW_TOP_M,
    person_height_m: float = PERSON_HEIGHT_M,
    person_height_sigma_m: float = PERSON_HEIGHT_SIGMA_M,
    max_range_m: float = MAX_RANGE_M,
    edge_margin_px: float = EDGE_MARGIN_PX,
) -> Detections:
    """Fill range_m, range_sigma_m (n,) and position_m (n, 2) (lateral x right, forward z) for n detections.

    Two estimates: the ground ray through the foot point (parts 1, 2 mid, foot_height_m above the ground), and the
    head-to-foot pixel span against a person_height_m prior (head point head_offset_m below the top of the head).
    The height estimate alone is used where the feet are within edge_margin_px of the image's bottom edge or the
    ground ray misses (at/above the horizon, beyond max_range_m); elsewhere the two are fused by inverse variance.
    image_size is (width, height) of the image the parts are in (default: the camera's). Extra arrays (n,):
    range_ground_m, range_height_m, range_source (0 none, 1 ground, 2 height, 3 fused), lateral_sigma_m,
    range_ground_sigma_m, range_height_noise_sigma_m (the height estimate's error less the prior's).
    """
    _check_calibration(camera, mounting)
    if len(dets) == 0:
        return _no_ranges(dets)
    img_h = float(image_size[1] if image_size is not None else camera.height)
    # 1. Rays through the foot mid-point and the head point, in the level frame; 2. a part point's error.
    uv_f, d_f, d_h = _part_rays(dets, camera, level_from_camera(mounting))
    sigma_u, sigma_v = _part_sigma(dets, camera)
    # 3. The ground estimate, and where the feet are cut off by the bottom edge.
    r_g, var_g, ground_ok = _ground_range(uv_f, d_f, mounting, foot_height_m, sigma_u, sigma_v, max_range_m)
    feet_cut = _feet_cut(dets, img_h, edge_margin_px)
    # 4. The height estimate over the head-point-to-foot-point span of the prior's person.
    span = person_height_m - head_offset_m - foot_height_m
    r_hgt, var_hgt, var_hgt_noise, height_ok = _height_range(d_f, d_h, sigma_v, span, person_height_sigma_m, max_range_m)
    # 5. Choose or fuse; 6. the position along the bearing.
    rng, var, src = _choose_or_fuse((r_g, var_g, ground_ok), (r_hgt, var_hgt, height_ok), feet_cut)
    position = _positions(d_f, d_h, feet_cut, rng)
    extra = {
        **dets.extra,
        "range_ground_m": np.where(ground_ok, r_g, np.nan),
        "range_height_m": np.where(height_ok, r_hgt, np.nan),
        "range_source": src,
        "lateral_sigma_m": rng * sigma_u,  # bearing error times range
        # The two estimates' own errors, for a tracker that learns each person's height (pedlog.tracking.smoothing): the
        # ground one's, and the height one's without the prior's (the part a per-person height removes).
        "range_ground_sigma_m": np.where(ground_ok, np.sqrt(var_g), np.nan),
        "range_height_noise_sigma_m": np.where(height_ok, np.sqrt(var_hgt_noise), np.nan),
    }
    return dets.with_fields(range_m=rng, range_sigma_m=np.sqrt(var), position_m=position, extra=extra)


def feet_rows(
    camera: CameraModel,
    mounting: Mounting,
    person_px_height: float | np.ndarray,
    h_min: float = 1.0,
    h_max: float = 2.1,
    *,
    n_sigma: float = 3.0,
    margin_px: float = 4.0,
) -> tuple[float | np.ndarray, float | np.ndarray]:
    """Return the rows (y_lo, y_hi) where a standing person person_px_height px tall (top of head to soles) has feet.

    For people h_min..h_max m tall, pitch within n_sigma of its sigma, height within n_sigma of its sigma, anywhere
    across the image (roll tilts the ground line), plus margin_px. Scalar in, floats out; array (k,) in, (k,) out.
    Where no standing person fits (the horizon is in the way), the interval is (-inf, inf): nothing is skipped.
    """
    px = np.asarray(person_px_height, dtype=np.float64)
    scalar = px.ndim == 0
    px = px.reshape(-1)
    lo = np.full(px.shape, np.inf)
    hi = np.full(px.shape, -np.inf)
    bad = np.zeros(px.shape, bool)
    pitches = mounting.pitch_rad + np.array([-n_sigma, n_sigma]) * mounting.pitch_sigma_rad
    heights = mounting.height_m + np.array([-n_sigma, n_sigma]) * mounting.height_sigma_m
    for pitch in pitches:
        r_cl = level_from_camera(mounting, pitch_rad=float(pitch)).T  # camera from level
        for raw_h in heights:
            cam_h = max(float(raw_h), 0.05)
            for person_h in (h_min, h_max):
                # A person straight ahead at horizontal distance D: soles at (0, cam_h, D), top at (0, cam_h - H, D).
                def project(dist: np.ndarray, y_level: float, r_cl: np.ndarray = r_cl) -> np.ndarray:
                    p = np.stack([np.zeros_like(dist), np.full_like(dist, y_level), dist], axis=1) @ r_cl.T
                    with np.errstate(divide="ignore", invalid="ignore"):
                        return np.where(p[:, 2] > 1e-6, p[:, 1] / p[:, 2], np.nan)

                # Solve fy * (v_soles(D) - v_top(D)) = px by bisection on log D (the span falls with distance).
                a = np.full(px.shape, math.log(0.3))
                b = np.full(px.shape, math.log(1000.0))
                for _ in range(50):
                    m = 0.5 * (a + b)
                    dist = np.exp(m)
                    span = camera.fy * (project(dist, cam_h) - project(dist, cam_h - person_h))
                    far = ~(span > px)  # NaN (behind the camera) counts as too far
                    a = np.where(far, a, m)
                    b = np.where(far, m, b)
                dist = np.exp(0.5 * (a + b))
                v = project(dist, cam_h)
                span = camera.fy * (v - project(dist, cam_h - person_h))
                fits = np.isfinite(v) & (np.abs(span - px) <= 0.05 * px + 0.5)
                row = distort_points(np.column_stack([np.zeros_like(v), v]), camera)[:, 1]
                bad |= ~fits | ~np.isfinite(row)
                lo = np.fmin(lo, row)
                hi = np.fmax(hi, row)
    tilt = abs(math.sin(mounting.roll_rad)) * camera.width / 2  # roll lifts one side of the ground line
    lo = np.where(bad, -np.inf, lo - tilt - margin_px)
    hi = np.where(bad, np.inf, hi + tilt + margin_px)
    if scalar:
        return float(lo[0]), float(hi[0])
    return lo, hi
