"""Tests of pedlog.perception.geometry and .mounting: undistortion, ground and height ranges, feet rows, tf and camera files."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from pedlog.errors import CalibrationError
from pedlog.evaluation import range_eval
from pedlog.perception.geometry import (
    ANKLE_HEIGHT_M,
    HEAD_POINT_BELOW_TOP_M,
    SOURCE_FUSED,
    SOURCE_GROUND,
    SOURCE_HEIGHT,
    distort_points,
    estimate_range,
    feet_rows,
    ground_points,
    level_from_camera,
    undistort_points,
)
from pedlog.perception.mounting import load_camera_file, mounting_from_transforms, resolve_mounting
from pedlog.types import CameraModel, Detections, Mounting, Transform

CAM = CameraModel(width=1242, height=375, fx=707.0, fy=707.0, cx=604.0, cy=180.5, source="test")
LEVEL = Mounting(height_m=1.65)


def person(
    camera: CameraModel,
    mounting: Mounting,
    x: float,
    z: float,
    height: float = 1.70,
    foot_h: float = ANKLE_HEIGHT_M,
    head_off: float = HEAD_POINT_BELOW_TOP_M,
) -> Detections:
    """Render one standing person at ground (x, z) to a detection with exact parts (feet points, head point)."""
    h = mounting.height_m
    pts = np.array(
        [
            [x, h - (height - head_off), z],
            [x - 0.1, h - foot_h, z],
            [x + 0.1, h - foot_h, z],
            [x - 0.3, h, z],
            [x + 0.3, h - height, z],
        ]
    )
    cam_pts = pts @ level_from_camera(mounting)  # v_camera = R^T v_level
    px = distort_points(cam_pts[:, :2] / cam_pts[:, 2:3], camera)
    box = [px[3:, 0].min(), px[3:, 1].min(), px[3:, 0].max(), px[3:, 1].max()]
    return Detections([box], [0.9], [px[:3]])


def test_level_ground_range_is_f_h_over_row_offset() -> None:
    y = 250.0
    dets = Detections([[600, 150, 620, y]], [0.9], [[[610, 150], [605, y], [615, y]]])
    out = estimate_range(dets, CAM, LEVEL, foot_height_m=0.0)
    expected_z = CAM.fy * 1.65 / (y - CAM.cy)  # the paper's d = f h / (y - c_y)
    x = (610 - CAM.cx) / CAM.fx * expected_z
    assert out.extra["range_ground_m"][0] == pytest.approx(math.hypot(x, expected_z), rel=1e-9)
    assert out.range_m.shape == (1,) and out.position_m.shape == (1, 2)


# Ground ranges worked out by hand, without level_from_camera: person() renders with the same rotation that
# estimate_range inverts, so a flipped pitch or roll sign cancels out there; these numbers do not.
# Conventions (geometry.py, types.Mounting): camera x right, y down, z forward; pitch theta > 0 looks down; roll
# phi > 0 puts the image's right side down. Camera 1000 px focal length, principal point (640, 360), height h = 1.5 m,
# feet on the ground (foot height 0). A pixel (px, py) has normalised u = (px - 640) / 1000, v = (py - 360) / 1000.
HAND_CAM = CameraModel(1280, 720, 1000.0, 1000.0, 640.0, 360.0, source="hand")
HAND_H = 1.5
HAND_CASES = [
    # (pitch deg, roll deg, feet pixel, (lateral x, forward z) m)
    # Pitch 5, feet on the principal point: the optical axis meets the ground at z = h / tan(5 deg) = 1.5 / 0.0874887.
    (5.0, 0.0, (640, 360), (0.0, 17.1450785)),
    # Pitch 5, feet 50 px below it: the ray dips 5 deg + atan(0.05) = 7.8624 deg; z = h / tan(7.8624 deg).
    (5.0, 0.0, (640, 410), (0.0, 10.8622654)),
    # Pitch -5 (looking up), 100 px below: the ray dips atan(0.1) - 5 deg = 0.7106 deg; z = h / tan(0.7106 deg).
    # (A flipped pitch sign gives 5 deg + 5.7106 deg and 7.93 m.)
    (-5.0, 0.0, (640, 460), (0.0, 120.940181)),
    # Roll 10, centre column, 100 px below the centre (u = 0, v = 0.1): rolled right-side-down, the image's down
    # direction leans left, so the ray is (-v sin phi, v cos phi, 1): z = h / (v cos phi) = 1.5 / 0.0984808,
    # x = -v sin phi * z = -h tan phi = -1.5 * 0.176327.
    (0.0, 10.0, (640, 460), (-0.26449047, 15.2313992)),
    # Roll 10, centre row, 400 px right (u = 0.4, v = 0): the right side is the low side, the ray is
    # (u cos phi, u sin phi, 1): z = h / (u sin phi) = 1.5 / 0.0694593, x = u cos phi * z = h / tan phi.
    (0.0, 10.0, (1040, 360), (8.50692273, 21.5953893)),
    # Roll does not move the principal point: pitch 5 and roll 10 there is pitch 5 alone.
    (5.0, 10.0, (640, 360), (0.0, 17.1450785)),
    # Pitch 5, roll 10, centre column 100 px below: roll first, (-v sin phi, v cos phi, 1), then pitch down:
    # y' = cos theta v cos phi + sin theta = 0.185262, z' = cos theta - sin theta v cos phi = 0.987612,
    # x' = -v sin phi = -0.0173648; the ground is h / y' along it: z = 7.99635, x = -0.140597.
    (5.0, 10.0, (640, 460), (-0.14059688, 7.99634651)),
]


@pytest.mark.parametrize(("pitch_deg", "roll_deg", "feet_px", "expected"), HAND_CASES)
def test_ground_range_of_pitched_and_rolled_cameras_by_hand(
    pitch_deg: float, roll_deg: float, feet_px: tuple[int, int], expected: tuple[float, float]
) -> None:
    mount = Mounting(HAND_H, pitch_rad=math.radians(pitch_deg), roll_rad=math.radians(roll_deg))
    x, y = feet_px
    # No head point: only the ground estimate applies, so range and position are the ground ray's alone.
    dets = Detections([[x - 10, y - 100, x + 10, y]], [0.9], [[[np.nan, np.nan], [x, y], [x, y]]])
    out = estimate_range(dets, HAND_CAM, mount, foot_height_m=0.0)
    assert out.extra["range_source"][0] == SOURCE_GROUND
    assert out.extra["range_ground_m"][0] == pytest.approx(math.hypot(*expected), rel=1e-6)
    assert out.range_m[0] == pytest.approx(math.hypot(*expected), rel=1e-6)
    assert out.position_m[0] == pytest.approx(expected, rel=1e-6, abs=1e-9)
    uv = np.array([[(x - HAND_CAM.cx) / HAND_CAM.fx, (y - HAND_CAM.cy) / HAND_CAM.fy]])
    assert ground_points(uv, mount)[0] == pytest.approx(expected, rel=1e-6, abs=1e-9)


def test_rolled_camera_sees_sky_on_its_high_side() -> None:
    # Roll 10 deg lifts the image's left side: the centre row's left half looks above the horizon (u sin phi < 0).
    mount = Mounting(HAND_H, roll_rad=math.radians(10.0))
    left, right = ground_points(np.array([[-0.4, 0.0], [0.4, 0.0]]), mount)
    assert np.all(np.isnan(left))
    assert right == pytest.approx((8.50692273, 21.5953893), rel=1e-6)


@pytest.mark.parametrize(
    ("model", "dist"),
    [
        ("", ()),
        ("plumb_bob", (-0.2, 0.05, 0.001, -0.001, 0.0)),
        ("rational_polynomial", (-0.1, 0.02, 0.0, 0.0, 0.0, 0.01, 0.0, 0.0)),
        ("equidistant", (0.05, -0.01, 0.002, 0.0)),
    ],
)
def test_ground_range_round_trips_through_pitch_roll_and_distortion(model: str, dist: tuple[float, ...]) -> None:
    cam = CameraModel(1280, 720, 900.0, 900.0, 650.0, 350.0, model, dist)
    mount = Mounting(1.4, pitch_rad=math.radians(3.0), roll_rad=math.radians(-2.0))
    for x, z in [(-3.0, 8.0), (0.5, 15.0), (2.0, 30.0)]:
        out = estimate_range(person(cam, mount, x, z), cam, mount)
        assert out.extra["range_ground_m"][0] == pytest.approx(math.hypot(x, z), rel=1e-4)
        assert out.extra["range_height_m"][0] == pytest.approx(math.hypot(x, z), rel=1e-4)  # height = prior
        assert out.position_m[0] == pytest.approx([x, z], rel=1e-4, abs=1e-4)
        assert out.extra["range_source"][0] == SOURCE_FUSED


def test_undistort_inverts_distort() -> None:
    cam = CameraModel(640, 480, 500.0, 500.0, 320.0, 240.0, "plumb_bob", (-0.3, 0.1, 0.0, 0.0, 0.0))
    px = np.array([[10.0, 10.0], [320.0, 240.0], [600.0, 400.0], [np.nan, 5.0]])
    back = distort_points(undistort_points(px, cam), cam)
    assert np.allclose(back[:3], px[:3], atol=1e-3)
    assert np.all(np.isnan(back[3]))
    assert undistort_points(np.zeros((0, 2)), cam).shape == (0, 2)


def test_sigma_grows_with_range_squared_from_pitch() -> None:
    mount = Mounting(1.65, pitch_sigma_rad=math.radians(0.5), height_sigma_m=0.0)
    near = estimate_range(person(CAM, mount, 0.0, 10.0), CAM, mount)
    far = estimate_range(person(CAM, mount, 0.0, 20.0), CAM, mount)
    s_near, s_far = near.range_sigma_m[0], far.range_sigma_m[0]
    assert s_far > 1.8 * s_near
    # dd ~ d^2 / h * dtheta dominates at 20 m: the fused sigma is below the ground-only pitch term
    assert s_far < 20.0**2 / 1.65 * math.radians(0.5) * 1.05


def test_cut_off_feet_use_the_height_prior() -> None:
    dets = person(CAM, LEVEL, 0.0, 4.0)  # feet well below the bottom of a 375 px image
    assert dets.feet[0, 1] > CAM.height
    out = estimate_range(dets, CAM, LEVEL)
    assert out.extra["range_source"][0] == SOURCE_HEIGHT
    assert out.range_m[0] == pytest.approx(4.0, rel=1e-4)


def test_ray_above_horizon_falls_back_to_height() -> None:
    dets = Detections([[600, 100, 620, 170]], [0.9], [[[610, 100], [608, 170], [612, 170]]])  # feet above c_y
    out = estimate_range(dets, CAM, LEVEL)
    assert np.isnan(out.extra["range_ground_m"][0])
    assert out.extra["range_source"][0] == SOURCE_HEIGHT
    assert out.range_m[0] == pytest.approx(CAM.fy * (1.70 - HEAD_POINT_BELOW_TOP_M - ANKLE_HEIGHT_M) / 70.0, rel=1e-3)


def test_no_head_and_flat_ground_gives_ground_only() -> None:
    dets = Detections([[600, 150, 620, 250]], [0.9], [[[610, 260], [605, 250], [615, 250]]])  # head below feet
    out = estimate_range(dets, CAM, LEVEL)
    assert out.extra["range_source"][0] == SOURCE_GROUND
    assert np.isnan(out.extra["range_height_m"][0])


def test_empty_in_empty_out() -> None:
    out = estimate_range(Detections.empty(), CAM, LEVEL)
    assert len(out) == 0 and out.range_m.shape == (0,) and out.position_m.shape == (0, 2)


def test_bad_intrinsics_raise_calibration_error() -> None:
    bad = CameraModel(640, 480, 0.0, 500.0, 320.0, 240.0, source="/cam/camera_info")
    with pytest.raises(CalibrationError, match="/cam/camera_info: focal length must be positive"):
        estimate_range(Detections.empty(), bad, LEVEL)


def test_feet_rows_contain_true_feet_and_exclude_others() -> None:
    mount = Mounting(1.4, pitch_rad=math.radians(2.0))
    cam = CameraModel(1280, 720, 1000.0, 1000.0, 640.0, 360.0)
    for z in (6.0, 12.0, 25.0):
        d = person(cam, mount, 0.0, z, height=1.70, foot_h=0.0, head_off=0.0)
        px_h = float(d.xyxy[0, 3] - d.xyxy[0, 1])
        lo, hi = feet_rows(cam, mount, px_h)
        assert lo < d.xyxy[0, 3] < hi
        assert hi < cam.height * 2 and lo > 0  # a real constraint, not everything
    lo, hi = feet_rows(cam, mount, np.array([30.0, 100.0, 300.0]))
    assert lo.shape == (3,) and np.all(np.diff(lo) > 0) and np.all(hi > lo)


def _tf(parent: str, child: str, xyz: tuple[float, float, float], quat: tuple[float, float, float, float]) -> Transform:
    return Transform(parent, child, xyz, quat, static=True)


def _quat_about(axis: str, angle: float) -> tuple[float, float, float, float]:
    s, c = math.sin(angle / 2), math.cos(angle / 2)
    return {"x": (s, 0.0, 0.0, c), "y": (0.0, s, 0.0, c), "z": (0.0, 0.0, s, c)}[axis]


OPTICAL_Q = (-0.5, 0.5, -0.5, 0.5)  # camera_link (x fwd, y left, z up) -> optical (z fwd, x right, y down)


def test_mounting_from_transform_chain_optical_and_link() -> None:
    tfs = [
        _tf("base_footprint", "base_link", (0.0, 0.0, 0.3), (0.0, 0.0, 0.0, 1.0)),
        _tf("base_link", "camera_link", (1.5, 0.0, 1.1), _quat_about("y", math.radians(5.0))),  # nose down 5 deg
        _tf("camera_link", "camera_optical_frame", (0.0, 0.0, 0.0), OPTICAL_Q),
    ]
    m = mounting_from_transforms(tfs, "base_footprint", "camera_optical_frame")
    assert m is not None
    assert m.height_m == pytest.approx(1.4)
    assert m.pitch_rad == pytest.approx(math.radians(5.0))
    assert m.roll_rad == pytest.approx(0.0, abs=1e-9)
    m2 = mounting_from_transforms(tfs, "/base_footprint", "camera_link")
    assert m2.pitch_rad == pytest.approx(math.radians(5.0)) and m2.height_m == pytest.approx(1.4)
    assert "base_footprint -> camera_link" in m2.source


def test_mounting_roll_sign_and_reversed_edges() -> None:
    roll = math.radians(3.0)  # about the forward axis: the left side up, the right side down
    tfs = [
        _tf("base_footprint", "camera_link", (0.0, 0.0, 1.2), _quat_about("x", roll)),
        # given child -> parent: the optical frame as parent of nothing; composed backwards
        Transform("camera_optical_frame", "camera_link", (0.0, 0.0, 0.0), (0.5, -0.5, 0.5, 0.5), static=True),
    ]
    m = mounting_from_transforms(tfs, "base_footprint", "camera_optical_frame")
    assert m.roll_rad == pytest.approx(roll)
    assert m.pitch_rad == pytest.approx(0.0, abs=1e-9)
    # the sign agrees with estimate_range's model: a ground point projected with this roll comes back
    cam = CameraModel(1280, 720, 1000.0, 1000.0, 640.0, 360.0)
    out = estimate_range(person(cam, m, 2.0, 10.0), cam, m)
    assert out.position_m[0] == pytest.approx([2.0, 10.0], rel=1e-4)


def test_mounting_missing_chain_is_none_and_below_ground_raises() -> None:
    tfs = [_tf("map", "camera_link", (0.0, 0.0, 1.0), (0.0, 0.0, 0.0, 1.0))]
    assert mounting_from_transforms(tfs, "base_footprint", "camera_link") is None
    low = [_tf("base_footprint", "camera_link", (0.0, 0.0, -0.2), (0.0, 0.0, 0.0, 1.0))]
    with pytest.raises(
        CalibrationError, match=r"base_footprint -> camera_link puts the camera -0.2 m .*--camera-height"
    ):
        mounting_from_transforms(low, "base_footprint", "camera_link")


def test_load_camera_file(tmp_path) -> None:
    p = tmp_path / "cam.json"
    p.write_text(
        json.dumps(
            {
                "fx": 700,
                "fy": 700,
                "cx": 320,
                "cy": 240,
                "width": 640,
                "height": 480,
                "distortion_model": "plumb_bob",
                "distortion": [-0.1, 0.01, 0, 0, 0],
                "height_m": 1.5,
                "pitch_deg": 2.0,
                "roll_deg": -1.0,
                "_comment": "front camera",
            }
        )
    )
    cam, mount = load_camera_file(p)
    assert cam.fx == 700 and cam.distortion_model == "plumb_bob" and cam.source == str(p)
    assert mount.height_m == 1.5 and mount.pitch_rad == pytest.approx(math.radians(2.0))
    q = tmp_path / "mount.json"
    q.write_text(json.dumps({"height_m": 1.2}))
    assert load_camera_file(q)[0] is None


@pytest.mark.parametrize(
    ("content", "match"),
    [
        ("{not json", r"bad\.json: not valid JSON"),
        ('{"fx": 1, "fy": 1, "height_m": 1}', r"bad\.json: has fx, fy but lacks cx, cy, width, height"),
        ('{"height_m": -1}', r"bad\.json: height_m must be positive"),
        ('{"pitch_deg": 2}', r"bad\.json: has a pitch or roll but no height_m"),
        ('{"heigth_m": 1.5}', r"bad\.json: unknown key\(s\) heigth_m"),
        ('{"height_m": "1.5"}', r"bad\.json: height_m must be a finite number"),
        ("[]", r"bad\.json: expected a JSON object"),
    ],
)
def test_bad_camera_files(tmp_path, content: str, match: str) -> None:
    p = tmp_path / "bad.json"
    p.write_text(content)
    with pytest.raises(CalibrationError, match=match):
        load_camera_file(p)


def test_missing_camera_file(tmp_path) -> None:
    with pytest.raises(CalibrationError, match=r"nope\.json: not found; give --camera-file"):
        load_camera_file(tmp_path / "nope.json")


def test_resolve_mounting_priorities_and_errors() -> None:
    tf_m = Mounting(1.3, pitch_rad=0.02, source="/tf_static base_footprint -> cam")
    m = resolve_mounting(pitch_deg=1.0, tf_mounting=tf_m)
    assert m.height_m == 1.3 and m.pitch_rad == pytest.approx(math.radians(1.0))
    assert resolve_mounting(height_m=2.0, tf_mounting=tf_m).height_m == 2.0
    with pytest.raises(CalibrationError, match=r"no mounting height for /cam/image: give --camera-height"):
        resolve_mounting(what="/cam/image")
    with pytest.raises(CalibrationError, match=r"--camera-pitch must be an angle"):
        resolve_mounting(height_m=1.0, pitch_deg=120.0)


def test_range_eval_on_a_generated_kitti_folder(tmp_path, capsys) -> None:
    for sub in ("image_2", "label_2", "calib"):
        (tmp_path / sub).mkdir()
    cv2.imwrite(str(tmp_path / "image_2" / "000000.png"), np.zeros((375, 1242, 3), np.uint8))
    p2 = "707 0 604 45 0 707 180.5 -0.3 0 0 1 0.005"
    (tmp_path / "calib" / "000000.txt").write_text(f"P0: {p2}\nP2: {p2}\n")
    lines = []
    for x, z in [(-2.0, 8.0), (1.0, 12.0), (3.0, 25.0)]:  # flat ground at 1.65 m: label boxes give exact ranges
        y1 = 180.5 + 707 * (1.65 - 1.70) / z
        y2 = 180.5 + 707 * 1.65 / z
        xc = 604 + 707 * x / z
        lines.append(f"Pedestrian 0 0 0 {xc - 10:.4f} {y1:.6f} {xc + 10:.4f} {y2:.6f} 1.70 0.5 0.5 {x} 1.65 {z} 0")
    lines.append("Car 0 0 0 10 10 50 50 1.5 1.6 4 0 1.65 20 0")
    (tmp_path / "label_2" / "000000.txt").write_text("\n".join(lines) + "\n")
    assert range_eval.main(["--kitti", str(tmp_path), "--use-labels", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    total = res["labels"][-1]
    assert total["n"] == 3 and total["ground"]["median"] < 1e-3 and total["fused"]["median"] < 1e-3
    assert range_eval.main(["--kitti", str(tmp_path / "missing")]) == 1
    assert "no image_2/ folder" in capsys.readouterr().err


def test_part_offsets_follow_the_detectors_part_convention() -> None:
    # The geometry must put the head point and the feet where the detector's training targets (and its part
    # calibration) put them, or every range carries the difference as a bias.
    from pedlog.perception import boxes, geometry

    assert pytest.approx(boxes.PART_INSET) == geometry.PART_INSET_OF_HEIGHT
    inset_m = boxes.PART_INSET * geometry.PERSON_HEIGHT_M
    assert pytest.approx(inset_m) == geometry.ANKLE_HEIGHT_M and pytest.approx(inset_m) == geometry.HEAD_POINT_BELOW_TOP_M
