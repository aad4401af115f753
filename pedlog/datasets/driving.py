"""Driving-scene windows from CamVid: real pedestrians of a car's camera, Market people pasted where the ground puts
them, and the objects that the detector confuses with people (poles, sign posts, trees), as the networks meet them.

Why: the positives of the first recipes were surveillance crops (Market-1501, INRIA) and the negatives grey street
frames and CamVid windows drawn at random, so poles, sign posts and tree trunks at pedestrian size were rare among the
negatives, and people seen from a car at the sizes they have there rare among the positives. Scores then did not
separate a sign post from a person on driving frames (issue 16).

Only CamVid's training sequences (0001TP, 0016E5) are used here; 0006R0 is the validation sequence and Seq05VD the test
one (pedlog.datasets.loaders). CamVid classes: 2 pole, 3 road, 4 pavement, 5 tree, 6 sign, 9 pedestrian, 10 cyclist,
11 unlabelled.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from pedlog.datasets.loaders import PartCrop
from pedlog.datasets.window import CANONICAL, HEAD_Y, PERSON_BOTTOM, PERSON_HEIGHT, PERSON_TOP, Geometry
from pedlog.datasets.windowsets import Jitter, market_positive

POLE, ROAD, PAVEMENT, TREE, SIGN, PEDESTRIAN, CYCLIST, UNLABELLED = 2, 3, 4, 5, 6, 9, 10, 11
TRAIN_SEQUENCES = ("0001TP", "0016E5")
VALIDATION_SEQUENCES = ("0006R0",)
MIN_PERSON_PX = 24  # at CamVid's 480x360; upsampled about 2x to the window, as the pyramid does for far people
# Where a part target sits inside the person's extent (the training targets' convention, pedlog.datasets.window).
HEAD_INSET = (HEAD_Y - PERSON_TOP) / PERSON_HEIGHT
FEET_INSET = (PERSON_BOTTOM - 59.0) / PERSON_HEIGHT


@dataclass
class DrivingFrame:
    """One CamVid frame (RGB), its class labels and the integral image of its dilated people / cyclist / unlabelled mask."""

    name: str
    image: np.ndarray
    label: np.ndarray
    forbidden: np.ndarray  # (H+1, W+1) int32
    ground: np.ndarray | None = None  # (n, 2) row, col of road / pavement pixels on a grid, filled on first use
    objects: list[np.ndarray] | None = None  # connected-component stats of poles, signs, trees, filled on first use
    posts: list[np.ndarray] | None = None  # the same of the poles that stand on road or pavement, filled on first use


@dataclass
class DrivingPerson:
    """A labelled pedestrian who stands alone and whole: its frame, box and the part targets in frame pixels."""

    frame: int  # index into the frames list
    box: np.ndarray  # x0, y0, x1, y1
    parts: np.ndarray  # (3, 2) head, left foot, right foot (image order)


def load_frames(root: Path, sequences: tuple[str, ...]) -> list[DrivingFrame]:
    """Load the CamVid frames of some sequences with their labels."""
    out: list[DrivingFrame] = []
    kernel = np.ones((25, 25), np.uint8)
    for p in sorted((root / "camvid" / "images").glob("*.jpg")):
        if p.stem.split("_")[0] not in sequences:
            continue
        img = cv2.imread(str(p))
        lab = cv2.imread(str(root / "camvid" / "labels" / (p.stem + ".png")), cv2.IMREAD_GRAYSCALE)
        if img is None or lab is None:
            continue
        mask = cv2.dilate(((lab >= PEDESTRIAN) & (lab <= UNLABELLED)).astype(np.uint8), kernel)
        out.append(DrivingFrame(p.stem, cv2.cvtColor(img, cv2.COLOR_BGR2RGB), lab, cv2.integral(mask)))
    return out


def person_boxes(label: np.ndarray, min_px: int = MIN_PERSON_PX) -> tuple[np.ndarray, np.ndarray]:
    """Return (single people (n, 4), other pedestrian / cyclist / unlabelled blobs (m, 4)) of one CamVid label image.

    A blob of pedestrian pixels is one person when it is 1.8-4.5 times as tall as wide, at least `min_px` tall and
    touches neither the top nor the bottom edge; groups, fragments, cyclists and unlabelled pixels are the other blobs
    (an evaluation ignores detections on them; training keeps windows off them).
    """
    people, other = [], []
    k, _, stats, _ = cv2.connectedComponentsWithStats((label == PEDESTRIAN).astype(np.uint8), connectivity=8)
    for x, y, w, h, _a in stats[1:k]:
        box = [x, y, x + w, y + h]
        if h >= min_px and 1.8 <= h / w <= 4.5 and y > 0 and y + h < label.shape[0] - 1:
            people.append(box)
        else:
            other.append(box)
    k, _, stats, _ = cv2.connectedComponentsWithStats(((label == CYCLIST) | (label == UNLABELLED)).astype(np.uint8), 8)
    other.extend([x, y, x + w, y + h] for x, y, w, h, _a in stats[1:k] if h >= 8)
    return np.array(people, np.float32).reshape(-1, 4), np.array(other, np.float32).reshape(-1, 4)


def _parts_from_mask(label: np.ndarray, box: np.ndarray) -> np.ndarray:
    """Return head and feet (image order) of the person in `box`: from the top rows and the bottom rows of its mask."""
    x0, y0, x1, y1 = (int(v) for v in box)
    m = label[y0:y1, x0:x1] == PEDESTRIAN
    h = y1 - y0
    top = m[: max(2, h // 8)]
    _, xs = np.nonzero(top)
    head_x = x0 + (float(xs.mean()) if len(xs) else (x1 - x0) / 2)
    bottom = m[h - max(2, h // 10) :]
    _, xs = np.nonzero(bottom)
    if len(xs):
        left, right = x0 + float(np.percentile(xs, 15)), x0 + float(np.percentile(xs, 85))
    else:
        left = right = (x0 + x1) / 2
    return np.array(
        [[head_x, y0 + HEAD_INSET * h], [left, y1 - FEET_INSET * h], [right, y1 - FEET_INSET * h]], np.float32
    )


def load_people(frames: list[DrivingFrame]) -> list[DrivingPerson]:
    """Return the single, whole pedestrians of the frames with their part targets."""
    out = []
    for i, f in enumerate(frames):
        people, _ = person_boxes(f.label)
        out.extend(DrivingPerson(i, b, _parts_from_mask(f.label, b)) for b in people)
    return out


def _window_affine(
    center_x: float, top: float, height: float, log_s: float, shift: np.ndarray, geo: Geometry = CANONICAL
) -> np.ndarray:
    """Return the 2x3 matrix mapping frame pixels to a window where a person of `height` from `top` is nominal."""
    s = PERSON_HEIGHT / height * np.exp(log_s)
    m = np.array([[s, 0.0, 0.0], [0.0, s, 0.0]])
    m[:, 2] = np.array([geo.center_x, geo.person_top]) + shift - s * np.array([center_x, top])
    return m


def _window_box(cx: float, top: float, height: float, geo: Geometry) -> tuple[float, float, float, float]:
    """Return the frame px (x0, y0, x1, y1) of the window in which a person of `height` from `top` at `cx` is nominal."""
    scale = height / PERSON_HEIGHT
    wx0, wy0 = cx - geo.center_x * scale, top - geo.person_top * scale
    return wx0, wy0, wx0 + geo.win_w * scale, wy0 + geo.win_h * scale


def person_windows(
    frames: list[DrivingFrame], people: list[DrivingPerson], n: int, rng: np.random.Generator, jit: Jitter,
    geo: Geometry = CANONICAL,
) -> tuple[np.ndarray, np.ndarray]:
    """Draw n jittered windows on CamVid people: (n, h, w, 3) uint8 and their part targets (n, 6) px, some mirrored."""
    xs = np.zeros((n, geo.win_h, geo.win_w, 3), np.uint8)
    parts = np.zeros((n, 6), np.float32)
    for i in range(n):
        p = people[int(rng.integers(len(people)))]
        f = frames[p.frame]
        x0, y0, x1, y1 = p.box
        m = _window_affine((x0 + x1) / 2, y0, y1 - y0, rng.uniform(-jit.log_scale, jit.log_scale),
                           rng.uniform(-jit.shift, jit.shift, 2), geo)
        interp = cv2.INTER_AREA if m[0, 0] < 1 else cv2.INTER_LINEAR
        win = cv2.warpAffine(f.image, m, (geo.win_w, geo.win_h), flags=interp, borderMode=cv2.BORDER_REFLECT_101)
        pts = np.hstack([p.parts, np.ones((3, 1), np.float32)]) @ m.T
        if rng.random() < 0.5:  # mirrored: x -> W-1-x, and the image-order feet swap
            win = win[:, ::-1]
            pts[:, 0] = geo.win_w - 1 - pts[:, 0]
            pts = pts[[0, 2, 1]]
        xs[i], parts[i] = win, pts.reshape(-1)
    return xs, parts


def fit_height_row(people: list[DrivingPerson]) -> tuple[float, float]:
    """Fit height = a * (feet row - horizon) on the labelled people: return (a, horizon row) at CamVid's size.

    CamVid's camera has no published calibration; on flat ground a standing person's height in pixels grows linearly
    with how far below the horizon the feet are, and the people of the training sequences give that line.
    """
    feet = np.array([p.box[3] for p in people], np.float64)
    h = np.array([p.box[3] - p.box[1] for p in people], np.float64)
    a, c = np.polyfit(feet, h, 1)  # h = a * feet + c  =>  horizon = -c / a
    return float(a), float(-c / a)


def pasted_windows(
    frames: list[DrivingFrame], market: list[PartCrop], n: int, rng: np.random.Generator, jit: Jitter,
    height_row: tuple[float, float], geo: Geometry = CANONICAL,
) -> tuple[np.ndarray, np.ndarray]:
    """Paste Market people into CamVid frames where the ground puts a standing person's feet, at the height it gives.

    A road or pavement pixel clear of people is drawn as the feet; the height at that row comes from `height_row`
    (with +-10% for people's heights); the window a canonical person of that height would have there is cut from the
    frame and the Market crop is pasted into it with the usual jitter. Returns windows (n, h, w, 3) and parts (n, 6).
    """
    a, horizon = height_row
    xs = np.zeros((n, geo.win_h, geo.win_w, 3), np.uint8)
    parts = np.zeros((n, 6), np.float32)
    ground = [_ground_pixels(f) for f in frames]
    usable = [k for k, g in enumerate(ground) if len(g)]
    i = 0
    for _ in range(n * 50):
        if i == n or not usable:
            break
        k = usable[int(rng.integers(len(usable)))]
        f, g = frames[k], ground[k]
        fy, fx = (float(v) for v in g[int(rng.integers(len(g)))])
        height = a * (fy - horizon) * float(np.exp(rng.normal(0, 0.1)))
        if not 20 <= height <= 300:
            continue
        top = fy - height
        if top < 0:
            continue
        # The window around such a person, in frame pixels; refuse it where it meets a real person.
        wx0, wy0, wx1, wy1 = _window_box(fx, top, height, geo)
        hh, ww = f.label.shape
        if wx0 < 0 or wy0 < 0 or wx1 > ww or wy1 > hh:
            continue
        ii = f.forbidden
        bx0, by0, bx1, by1 = int(wx0), int(wy0), int(wx1), int(wy1)
        if ii[by1, bx1] - ii[by0, bx1] - ii[by1, bx0] + ii[by0, bx0] > 0:
            continue
        patch = f.image[by0:by1, bx0:bx1]
        interp = cv2.INTER_AREA if patch.shape[0] > geo.win_h else cv2.INTER_LINEAR
        bg = cv2.resize(patch, (geo.win_w, geo.win_h), interpolation=interp)
        win, p = market_positive(market[int(rng.integers(len(market)))], bg, rng, jit, geo=geo)
        xs[i], parts[i] = win, p.reshape(-1)
        i += 1
    return xs[:i], parts[:i]


def _ground_pixels(f: DrivingFrame, step: int = 3) -> np.ndarray:
    """Return (row, col) of the frame's road and pavement pixels on a grid of `step` px (cached on the frame)."""
    if f.ground is None:
        lab = f.label[::step, ::step]
        ys, xs = np.nonzero((lab == ROAD) | (lab == PAVEMENT))
        f.ground = np.stack([ys * step, xs * step], axis=1)
    return f.ground


def _object_blobs(f: DrivingFrame) -> list[np.ndarray]:
    """Return the stats (x, y, w, h, area) of the frame's upright poles, trees and its signs (cached on the frame)."""
    if f.objects is None:
        f.objects = []
        for cls in (POLE, SIGN, TREE):
            k, _, stats, _ = cv2.connectedComponentsWithStats((f.label == cls).astype(np.uint8), connectivity=8)
            f.objects.extend(
                st for st in stats[1:k] if (st[3] >= 16 and st[3] >= 1.5 * st[2]) or (cls == SIGN and st[3] >= 8)
            )
    return f.objects


def _grounded_posts(f: DrivingFrame) -> list[np.ndarray]:
    """Return the stats (x, y, w, h, area) of the frame's upright poles whose foot is on road or pavement (cached).

    Bollards, sign posts and lamp posts standing on the ground; not a sign on a wall nor a pole cut by a car.
    """
    if f.posts is None:
        f.posts = []
        k, _, stats, _ = cv2.connectedComponentsWithStats((f.label == POLE).astype(np.uint8), connectivity=8)
        for st in stats[1:k]:
            x, y, w, h, _a = (int(v) for v in st)
            below = f.label[y + h : y + h + 3, x : x + w]
            if h >= 8 and h >= 1.5 * w and below.size and np.isin(below, (ROAD, PAVEMENT)).mean() >= 0.5:
                f.posts.append(st)
    return f.posts


def object_windows(
    frames: list[DrivingFrame], n: int, rng: np.random.Generator, geo: Geometry = CANONICAL, standing: float = 0.0
) -> np.ndarray:
    """Cut n windows centred on poles, sign posts and tree trunks at pedestrian sizes, clear of people: (n, h, w, 3).

    These are what the first recipes' cascade fired on in driving frames (a round sign on a post reads as a head on a
    body). The window's person box spans 0.5-1.3 of the object's visible height, so both "the whole post" and "the top
    of a post" are shown.

    A share `standing` of the windows instead stands the person box on the foot of a post that stands on the road or
    pavement (`_grounded_posts`), 1.0-2.4 times its height: a short post (a bollard) read as a person's legs and body
    with the head in the empty air above. That is where v12's cascade put its false positives on CamVid's validation
    bollards (box bottoms within 4 px of the post's, box 1.1-2.2 times its height), and the draws above never show it.
    With `standing` 0 the draws (and the generator's sequence) are exactly those of the recipes before it.
    """
    blobs: list[tuple[int, np.ndarray]] = []
    for i, f in enumerate(frames):
        blobs.extend((i, st) for st in _object_blobs(f))
    posts = [(i, st) for i, f in enumerate(frames) for st in _grounded_posts(f)] if standing > 0 else []
    out = np.zeros((n, geo.win_h, geo.win_w, 3), np.uint8)
    got = 0
    for _ in range(n * 20):
        if got == n or not blobs:
            break
        on_foot = bool(posts) and rng.random() < standing  # (no draw at all without posts: the recipes' sequence)
        pool = posts if on_foot else blobs
        fi, (x, y, w, h, _a) = pool[int(rng.integers(len(pool)))]
        f = frames[fi]
        span = (1.0, 2.4) if on_foot else (0.5, 1.3)
        height = max(h, 12) * float(np.exp(rng.uniform(np.log(span[0]), np.log(span[1]))))
        if height < 16:
            continue
        cx = x + w / 2 + rng.uniform(-0.15, 0.15) * height * 40 / 72  # within 0.15 of the canonical window's width
        # On foot, the box's bottom is the post's foot; else its top is near the post's top.
        top = y + h + rng.uniform(-0.05, 0.05) * height - height if on_foot else y + rng.uniform(-0.15, 0.3) * height
        bx0, by0, bx1, by1 = (int(v) for v in _window_box(cx, top, height, geo))
        hh, ww = f.label.shape
        if bx0 < 0 or by0 < 0 or bx1 > ww or by1 > hh or bx1 - bx0 < 4:
            continue
        ii = f.forbidden
        if ii[by1, bx1] - ii[by0, bx1] - ii[by1, bx0] + ii[by0, bx0] > 0:
            continue
        patch = f.image[by0:by1, bx0:bx1]
        interp = cv2.INTER_AREA if patch.shape[0] > geo.win_h else cv2.INTER_LINEAR
        win = cv2.resize(patch, (geo.win_w, geo.win_h), interpolation=interp)
        out[got] = win[:, ::-1] if rng.random() < 0.5 else win
        got += 1
    return out[:got]
