"""Synthetic walkers with known truth, rendered to Detections, run through range + Tracker + RangeSmoother.

`python -m pedlog.evaluation.simulate` prints, per scenario, the raw and smoothed range RMSE against the truth and the id
switches. Scenarios cover several walking speeds, crossing paths with occlusion, missed detections, dropped frames,
frame-rate jitter and pitch bounce of the vehicle (which the range estimate does not know about).
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass, field, replace

import numpy as np

from pedlog.perception.boxes import iou_matrix
from pedlog.perception.geometry import (
    ANKLE_HEIGHT_M,
    HEAD_POINT_BELOW_TOP_M,
    distort_points,
    estimate_range,
    level_from_camera,
)
from pedlog.tracking.smoothing import RangeSmoother
from pedlog.tracking.tracker import Tracker
from pedlog.types import CameraModel, Detections, Mounting

SIM_CAMERA = CameraModel(
    width=1280,
    height=720,
    fx=1000.0,
    fy=1000.0,
    cx=640.0,
    cy=360.0,
    distortion_model="plumb_bob",
    distortion=(-0.05, 0.01, 0.0, 0.0, 0.0),
    frame_id="sim_camera_optical_frame",
    source="pedlog.evaluation.simulate",
)
SIM_MOUNTING = Mounting(
    height_m=1.4,
    pitch_rad=math.radians(2.0),
    roll_rad=math.radians(0.5),
    pitch_sigma_rad=math.radians(0.15),  # what the estimate is told: the bounce below
    height_sigma_m=0.02,
    source="pedlog.evaluation.simulate",
)


@dataclass(frozen=True)
class Walker:
    """A person walking a straight line on the ground: position (x right, z forward) m at t=0, velocity m/s."""

    start: tuple[float, float]
    velocity: tuple[float, float]
    height_m: float = 1.70
    t_from_s: float = 0.0
    t_to_s: float = math.inf

    def position(self, t_s: float) -> np.ndarray:
        """Return the ground position (2,) at time t_s."""
        return np.asarray(self.start) + np.asarray(self.velocity) * t_s


@dataclass(frozen=True)
class Scenario:
    """What to simulate: walkers, timing faults and detector faults."""

    name: str
    walkers: tuple[Walker, ...]
    crossing: bool  # whether some walkers cross in the image (id switches are then possible)
    height_bias: bool = False  # walkers far from the 1.70 m prior: a per-person bias each track must learn
    duration_s: float = 12.0
    fps: float = 15.0
    jitter_s: float = 0.008  # sigma of each frame's time around its nominal slot
    drop_rate: float = 0.1  # frames lost entirely
    miss_rate: float = 0.1  # detections lost in frames that arrive
    pixel_sigma_px: float = 1.0  # part-point noise: this plus pixel_sigma_fraction of the box height
    pixel_sigma_fraction: float = 0.015
    pitch_bounce_deg: float = 0.15  # the vehicle's pitch wobbles by this sigma per frame
    occlusion: float = 0.5  # a walker mostly behind a nearer one (this share of its box covered) is not detected
    seed: int = 0


@dataclass
class SimResult:
    """Figures of one simulated run."""

    name: str
    frames: int
    detections: int
    raw_rmse_m: float
    smoothed_rmse_m: float
    id_switches: int
    tracks: int
    max_truth_iou: float  # the largest overlap of two truth boxes: 0 means nobody crossed
    per_walker_switches: dict[int, int] = field(default_factory=dict)

    @property
    def ratio(self) -> float:
        """Return smoothed RMSE / raw RMSE."""
        return self.smoothed_rmse_m / self.raw_rmse_m


def default_scenarios() -> list[Scenario]:
    """Return the scenarios the tests and `python -m pedlog.evaluation.simulate` run."""
    separate = (
        Walker((-3.0, 30.0), (0.0, -1.5)),  # approaching at 1.5 m/s
        Walker((4.0, 8.0), (0.0, 1.0)),  # receding slowly
        Walker((1.0, 40.0), (0.0, -0.8)),  # far, approaching slowly
        Walker((-5.0, 18.0), (-0.6, -1.9), t_to_s=6.0),  # diagonal at 2 m/s, leaves the image
    )
    heights = tuple(
        Walker(w.start, w.velocity, height_m=h, t_from_s=w.t_from_s, t_to_s=w.t_to_s)
        for w, h in zip(separate, (1.75, 1.60, 1.85, 1.55), strict=True)
    )
    crossing = (
        Walker((-4.0, 10.0), (1.4, 0.0)),  # left to right, near
        Walker((5.0, 14.0), (-1.2, 0.0), height_m=1.75),  # right to left, farther: passes behind
        Walker((-2.0, 25.0), (0.3, -1.1), height_m=1.65),  # approaching, off to the side
    )
    return [
        Scenario("separate", separate, crossing=False),
        Scenario("separate-faulty", separate, crossing=False, drop_rate=0.25, miss_rate=0.2, jitter_s=0.02, seed=1),
        Scenario("crossing", crossing, crossing=True, seed=2),
        Scenario("separate-heights", heights, crossing=False, height_bias=True, seed=3),
    ]


def _project(points_level: np.ndarray, mounting: Mounting, camera: CameraModel) -> np.ndarray:
    """Project level-frame points (k, 3) to pixels (k, 2) of the distorted image; NaN behind the camera."""
    p_cam = points_level @ level_from_camera(mounting)  # v_camera = R^T v_level, row-wise
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.where(p_cam[:, 2:3] > 0.1, p_cam[:, :2] / p_cam[:, 2:3], np.nan)
    return distort_points(uv, camera)


def render(
    walkers: tuple[Walker, ...], t_s: float, mounting: Mounting, camera: CameraModel
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Return noiseless boxes (k, 4), parts (k, 3, 2), truth ranges (k,) and walker indices (k,) of visible walkers."""
    h = mounting.height_m
    boxes, parts, ranges, index = [], [], [], []
    for i, w in enumerate(walkers):
        if not (w.t_from_s <= t_s <= w.t_to_s):
            continue
        x, z = w.position(t_s)
        if z < 1.0:
            continue
        hw = 0.2 * w.height_m  # half the box width
        pts = np.array(
            [
                [x - hw, h, z],
                [x + hw, h, z],
                [x - hw, h - w.height_m, z],
                [x + hw, h - w.height_m, z],  # box corners: soles and top of head
                [x, h - (w.height_m - HEAD_POINT_BELOW_TOP_M), z],  # head point
                [x - 0.1, h - ANKLE_HEIGHT_M, z],  # left ankle (the person's left is image right when facing us;
                [x + 0.1, h - ANKLE_HEIGHT_M, z],  # which is which does not matter for range)
            ]
        )
        px = _project(pts, mounting, camera)
        if not np.all(np.isfinite(px)):
            continue
        box = np.array([px[:4, 0].min(), px[:4, 1].min(), px[:4, 0].max(), px[:4, 1].max()])
        clipped = np.clip(box, [0, 0, 0, 0], [camera.width, camera.height, camera.width, camera.height])
        if (clipped[2] - clipped[0]) < 0.5 * (box[2] - box[0]) or clipped[3] - clipped[1] < 0.5 * (box[3] - box[1]):
            continue  # mostly outside the image: a detector would not fire
        boxes.append(clipped)
        parts.append(px[4:7])
        ranges.append(math.hypot(x, z))
        index.append(i)
    return (
        np.array(boxes).reshape(-1, 4),
        np.array(parts).reshape(-1, 3, 2),
        np.array(ranges),
        np.array(index, dtype=np.int64),
    )


def _occluded_share(boxes: np.ndarray, ranges: np.ndarray) -> np.ndarray:
    """Return for each box (k, 4) the largest share of its area covered by a single nearer box."""
    k = len(boxes)
    share = np.zeros(k)
    area = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    for i in range(k):
        for j in range(k):
            if i == j or ranges[j] >= ranges[i]:
                continue
            ix = max(0.0, min(boxes[i, 2], boxes[j, 2]) - max(boxes[i, 0], boxes[j, 0]))
            iy = max(0.0, min(boxes[i, 3], boxes[j, 3]) - max(boxes[i, 1], boxes[j, 1]))
            share[i] = max(share[i], ix * iy / max(area[i], 1e-9))
    return share


def run_scenario(
    sc: Scenario,
    camera: CameraModel = SIM_CAMERA,
    mounting: Mounting = SIM_MOUNTING,
    tracker: Tracker | None = None,
    smoother: RangeSmoother | None = None,
) -> SimResult:
    """Simulate one scenario through estimate_range, Tracker and RangeSmoother; return its figures."""
    rng = np.random.default_rng(sc.seed)  # a local generator: no global seeding
    tracker = tracker or Tracker()
    smoother = smoother or RangeSmoother()
    n_frames = int(sc.duration_s * sc.fps)
    raw_err, smooth_err = [], []
    last_track: dict[int, int] = {}
    switches: dict[int, int] = dict.fromkeys(range(len(sc.walkers)), 0)
    track_ids: set[int] = set()
    frames = dets_total = 0
    max_iou = 0.0
    t_prev_ns = -1
    for k in range(n_frames):
        t_s = k / sc.fps + (rng.normal(0.0, sc.jitter_s) if k else 0.0)
        t_ns = max(round(t_s * 1e9), t_prev_ns + 1)  # stamps stay increasing however large the jitter
        t_prev_ns = t_ns
        # 1. The vehicle's real pitch this frame (the estimate only knows the nominal one).
        bounce = math.radians(rng.normal(0.0, sc.pitch_bounce_deg)) if sc.pitch_bounce_deg else 0.0
        actual = Mounting(mounting.height_m, mounting.pitch_rad + bounce, mounting.roll_rad)
        boxes, parts, truth, index = render(sc.walkers, t_ns * 1e-9, actual, camera)
        if len(boxes) > 1:
            iou = iou_matrix(boxes, boxes)
            np.fill_diagonal(iou, 0.0)
            max_iou = max(max_iou, float(iou.max()))
        if rng.random() < sc.drop_rate:
            continue  # the frame never arrives: the tracker sees a longer dt
        # 2. Detector faults: occlusion, misses, pixel noise; partly covered people get a low score.
        share = _occluded_share(boxes, truth)
        keep = (share < sc.occlusion) & (rng.random(len(boxes)) >= sc.miss_rate)
        boxes, parts, truth, index, share = boxes[keep], parts[keep], truth[keep], index[keep], share[keep]
        box_h = boxes[:, 3] - boxes[:, 1]
        sigma = sc.pixel_sigma_px + sc.pixel_sigma_fraction * box_h
        boxes = boxes + rng.normal(0.0, 1.0, boxes.shape) * sigma[:, None]
        parts = parts + rng.normal(0.0, 1.0, parts.shape) * sigma[:, None, None]
        score = np.where(share > 0.2, 0.35, 0.9) + rng.normal(0.0, 0.03, len(boxes))
        dets = Detections(boxes, np.clip(score, 0.0, 1.0), parts)
        # 3. The pipeline's stages.
        dets = estimate_range(dets, camera, mounting, (camera.width, camera.height))
        dets = tracker.update(dets, t_ns)
        smoother.drop(tracker.removed_ids)
        dets = smoother.update(dets, t_ns)
        frames += 1
        dets_total += len(dets)
        # 4. Score against the truth.
        for j in range(len(dets)):
            if np.isfinite(dets.range_m[j]) and np.isfinite(dets.track_range_m[j]):
                raw_err.append(float(dets.range_m[j]) - truth[j])
                smooth_err.append(float(dets.track_range_m[j]) - truth[j])
            if dets.confirmed[j]:
                tid, wi = int(dets.track_id[j]), int(index[j])
                track_ids.add(tid)
                if wi in last_track and last_track[wi] != tid:
                    switches[wi] += 1
                last_track[wi] = tid
    raw = np.asarray(raw_err)
    smooth = np.asarray(smooth_err)
    return SimResult(
        name=sc.name,
        frames=frames,
        detections=dets_total,
        raw_rmse_m=float(np.sqrt(np.mean(raw**2))) if raw.size else math.nan,
        smoothed_rmse_m=float(np.sqrt(np.mean(smooth**2))) if smooth.size else math.nan,
        id_switches=int(sum(switches.values())),
        tracks=len(track_ids),
        max_truth_iou=max_iou,
        per_walker_switches=switches,
    )


def main(argv: list[str] | None = None) -> int:
    """Print the simulation figures for every default scenario."""
    parser = argparse.ArgumentParser(prog="python -m pedlog.evaluation.simulate", description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=None, help="override every scenario's seed")
    parser.add_argument("--duration", type=float, default=None, help="override every scenario's length (s)")
    args = parser.parse_args(argv)
    print(
        f"{'scenario':<16} {'frames':>6} {'dets':>5} {'raw RMSE m':>10} {'smooth m':>9} {'ratio':>6} "
        f"{'id sw':>5} {'tracks':>6} {'walkers':>7} {'max IoU':>7}"
    )
    for default in default_scenarios():
        sc = default if args.seed is None else replace(default, seed=args.seed)
        if args.duration is not None:
            sc = replace(sc, duration_s=args.duration)
        res = run_scenario(sc)
        print(
            f"{res.name:<16} {res.frames:>6} {res.detections:>5} {res.raw_rmse_m:>10.3f} {res.smoothed_rmse_m:>9.3f} "
            f"{res.ratio:>6.2f} {res.id_switches:>5} {res.tracks:>6} {len(sc.walkers):>7} {res.max_truth_iou:>7.2f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
