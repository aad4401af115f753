"""Labelled 72x40 windows drawn from the loaded sources: jittered positives with part targets, clean and pasted
negatives, misaligned people; the same draws for training and for the evaluation's fixed test windows.

Every draw takes a `geo` (pedlog.datasets.window.Geometry): the canonical window, or one grown by some px of context
on every side around the same nominal pedestrian (a context verifier's). The person's placement, jitter and
misplacements are in px of the person, so they are the same in either.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from pedlog.datasets.loaders import NegativeFrame, PartCrop
from pedlog.datasets.window import CANONICAL, HEAD_TO_ANKLE, PERSON_HEIGHT, Geometry


def random_background(
    frames: list[NegativeFrame], rng: np.random.Generator, tries: int = 20, geo: Geometry = CANONICAL
) -> np.ndarray:
    """Cut one clean window (72x40, or geo's) from a random negative frame at a random scale."""
    win_h, win_w = geo.win_h, geo.win_w
    for _ in range(tries):
        f = frames[rng.integers(len(frames))]
        h, w = f.image.shape[:2]
        max_h = min(h, int(w * win_h / win_w), 420)
        if max_h < win_h * 0.75:
            continue
        wh = int(np.exp(rng.uniform(np.log(win_h * 0.75), np.log(max_h))))
        ww = max(round(wh * win_w / win_h), 2)
        y = int(rng.integers(0, h - wh + 1))
        x = int(rng.integers(0, w - ww + 1))
        if f.forbidden is not None:
            ii = f.forbidden
            if ii[y + wh, x + ww] - ii[y, x + ww] - ii[y + wh, x] + ii[y, x] > 0:
                continue
        patch = f.image[y : y + wh, x : x + ww]
        interp = cv2.INTER_AREA if wh > win_h else cv2.INTER_LINEAR
        return cv2.resize(patch, (win_w, win_h), interpolation=interp)
    return np.full((win_h, win_w, 3), 127, np.uint8)


def _similarity(scale: float, angle_deg: float, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Return the 2x3 matrix that scales and rotates about src and moves src to dst."""
    a = np.deg2rad(angle_deg)
    c, s = scale * np.cos(a), scale * np.sin(a)
    m = np.array([[c, -s, 0.0], [s, c, 0.0]], dtype=np.float64)
    m[:, 2] = dst - m[:, :2] @ src
    return m


def _feather(h: int, w: int, edge: int) -> np.ndarray:
    """Return an alpha mask of ones that ramps to zero over `edge` px at the border: (h, w) float32."""
    ys = np.minimum(np.arange(h), np.arange(h)[::-1]) + 1
    xs = np.minimum(np.arange(w), np.arange(w)[::-1]) + 1
    return np.clip(np.minimum(ys[:, None], xs[None, :]) / edge, 0, 1).astype(np.float32)


@dataclass
class Jitter:
    """Geometric augmentation ranges, matched to the detector's grid (stride 8) and pyramid step (1.25)."""

    shift: float = 4.5
    log_scale: float = 0.12
    angle: float = 5.0


def market_positive(
    crop: PartCrop,
    bg: np.ndarray,
    rng: np.random.Generator,
    jit: Jitter,
    placement: tuple[float, np.ndarray] | None = None,
    geo: Geometry = CANONICAL,
) -> tuple[np.ndarray, np.ndarray]:
    """Warp one Market crop into a window over a real background (of geo's size); return it and 6 part targets (px).

    `placement` (log scale offset, (dx, dy) px) overrides the jitter: misaligned negatives use it.
    """
    feet = (crop.left_foot + crop.right_foot) / 2
    span = feet[1] - crop.head[1]
    log_s, shift = placement if placement is not None else (
        rng.uniform(-jit.log_scale, jit.log_scale), rng.uniform(-jit.shift, jit.shift, 2)
    )
    scale = HEAD_TO_ANKLE / span * np.exp(log_s)
    mid = (crop.head + feet) / 2
    dst = np.array([geo.center_x, (geo.head_y + geo.ankle_y) / 2]) + shift
    m = _similarity(scale, rng.uniform(-jit.angle, jit.angle), mid, dst)
    size = (geo.win_w, geo.win_h)
    fg = cv2.warpAffine(crop.image, m, size, flags=cv2.INTER_AREA, borderMode=cv2.BORDER_REPLICATE)
    # The feather also hides the crop's edge replication: around the person the window shows the background.
    alpha = cv2.warpAffine(_feather(128, 64, 6), m, size, flags=cv2.INTER_LINEAR)[..., None]
    win = (fg * alpha + bg * (1 - alpha)).astype(np.uint8)
    pts = np.stack([crop.head, crop.left_foot, crop.right_foot]).astype(np.float64)
    pts = pts @ m[:, :2].T + m[:, 2]
    return win, pts.reshape(-1).astype(np.float32)


def inria_positive(
    img: np.ndarray, rng: np.random.Generator, jit: Jitter, placement: tuple[float, np.ndarray] | None = None,
    geo: Geometry = CANONICAL,
) -> np.ndarray:
    """Warp one INRIA 96x160 positive (person 96 px tall from row 32, centred at column 48) into a window."""
    log_s, shift = placement if placement is not None else (
        rng.uniform(-jit.log_scale, jit.log_scale), rng.uniform(-jit.shift, jit.shift, 2)
    )
    scale = PERSON_HEIGHT / 96.0 * np.exp(log_s)
    src = np.array([48.0, 80.0])
    dst = np.array([geo.center_x, geo.person_top + PERSON_HEIGHT / 2]) + shift
    m = _similarity(scale, rng.uniform(-jit.angle, jit.angle), src, dst)
    return cv2.warpAffine(img, m, (geo.win_w, geo.win_h), flags=cv2.INTER_AREA, borderMode=cv2.BORDER_REFLECT101)


def pasted_negative(frames: list[NegativeFrame], rng: np.random.Generator, geo: Geometry = CANONICAL) -> np.ndarray:
    """Paste a feathered background patch over another, as Market positives are pasted.

    Without these the network could learn 'a feathered rectangle means pedestrian'.
    """
    win_h, win_w = geo.win_h, geo.win_w
    bg = random_background(frames, rng, geo=geo)
    patch = random_background(frames, rng, geo=geo)
    scale = rng.uniform(0.6, 1.0)
    h, w = int(win_h * scale), min(int(win_w * scale * rng.uniform(0.8, 1.2)), win_w)
    patch = cv2.resize(patch, (max(w, 4), max(h, 4)))
    alpha = _feather(patch.shape[0], patch.shape[1], 3)[..., None]
    y = int(rng.integers(0, win_h - patch.shape[0] + 1))
    x = int(rng.integers(0, max(win_w - patch.shape[1], 0) + 1))
    out = bg.astype(np.float32)
    ph, pw = min(patch.shape[0], win_h - y), min(patch.shape[1], win_w - x)
    region = out[y : y + ph, x : x + pw]
    out[y : y + ph, x : x + pw] = patch[:ph, :pw] * alpha[:ph, :pw] + region * (1 - alpha[:ph, :pw])
    return out.astype(np.uint8)


def misplacement(rng: np.random.Generator, allow_smaller: bool = True) -> tuple[float, np.ndarray]:
    """Draw a placement well outside the positives' jitter: the wrong scale, or the person off centre.

    These windows hold (part of) a real person but are not the window the detector should fire on: without them a
    sliding-window network fires on every scale and offset around a pedestrian (torso-only, legs-only, a person half
    in the window), which NMS cannot clean up. Between the positives' jitter (4.5 px, 12%) and these (>= 12 px, >= 45%)
    lies a band that is neither, so labels never contradict each other.
    """
    mode = rng.integers(3)
    log_s = 0.0
    shift = rng.uniform(-3, 3, 2)
    if mode == 0:  # too big (zoomed in on the torso or legs) or, for pasted crops, too small
        mag = rng.uniform(0.45, 1.1)
        log_s = mag if (not allow_smaller or rng.random() < 0.7) else -mag
        shift = rng.uniform(-12, 12, 2)
    elif mode == 1:  # beside the window's axis
        shift = np.array([rng.choice([-1, 1]) * rng.uniform(12, 26), rng.uniform(-6, 6)])
    else:  # above or below the window's nominal position
        shift = np.array([rng.uniform(-6, 6), rng.choice([-1, 1]) * rng.uniform(16, 40)])
    return log_s, shift


@dataclass
class WindowSet:
    """Windows with labels: x (n, h, w, 3) uint8 RGB (72x40, or a Geometry's), y (n,) 1 = pedestrian, parts (n, 6) px,
    has_parts (n,)."""

    x: np.ndarray
    y: np.ndarray
    parts: np.ndarray
    has_parts: np.ndarray

    @staticmethod
    def negatives(x: np.ndarray) -> WindowSet:
        """Return background windows (n, 72, 40, 3): class 0, no part targets."""
        k = len(x)
        return WindowSet(x, np.zeros(k, np.int64), np.zeros((k, 6), np.float32), np.zeros(k, bool))

    @staticmethod
    def concat(sets: list[WindowSet]) -> WindowSet:
        """Join several sets."""
        return WindowSet(
            np.concatenate([s.x for s in sets]),
            np.concatenate([s.y for s in sets]),
            np.concatenate([s.parts for s in sets]),
            np.concatenate([s.has_parts for s in sets]),
        )


IGNORE = -100  # a window's class label that the classification loss skips (torch's default ignore_index)


def regression_windows(
    market: list[PartCrop],
    negatives: list[NegativeFrame],
    n: int,
    rng: np.random.Generator,
    max_log_scale: float = 0.35,
    max_shift: float = 10.0,
    geo: Geometry = CANONICAL,
) -> WindowSet:
    """Draw Market pedestrians placed anywhere within +-max_log_scale and +-max_shift px: parts targets, no class.

    The positives' jitter (+-12%, +-4.5 px) is what a window must hold to count as a pedestrian; trained on those
    alone, the part regression reports about the nominal span of whatever window it sees, so a detection won by a
    window on a person a quarter larger than nominal gets a box a quarter short. These windows teach the regression
    to follow the person out to where the misaligned negatives begin, without saying what their class is.
    """
    xs, parts = [], []
    for i in rng.integers(len(market), size=n):
        placement = (rng.uniform(-max_log_scale, max_log_scale), rng.uniform(-max_shift, max_shift, 2))
        w, pts = market_positive(market[i], random_background(negatives, rng, geo=geo), rng, Jitter(), placement, geo)
        xs.append(w)
        parts.append(pts)
    if not xs:
        return WindowSet(
            np.zeros((0, geo.win_h, geo.win_w, 3), np.uint8), np.zeros(0, np.int64), np.zeros((0, 6), np.float32),
            np.zeros(0, bool),
        )
    return WindowSet(np.stack(xs), np.full(n, IGNORE, np.int64), np.stack(parts), np.ones(n, bool))


def flip(ws: WindowSet, which: np.ndarray) -> None:
    """Mirror the chosen windows in place, swapping the left and right foot."""
    ws.x[which] = ws.x[which][:, :, ::-1]
    p = ws.parts[which].reshape(-1, 3, 2).copy()
    p[:, :, 0] = (ws.x.shape[2] - 1) - p[:, :, 0]  # about the window's own axis, whatever its width
    p = p[:, [0, 2, 1]]
    ws.parts[which] = p.reshape(-1, 6)


def make_windows(
    market: list[PartCrop],
    inria: list[np.ndarray],
    negatives: list[NegativeFrame],
    n_market: int,
    n_inria: int,
    n_neg: int,
    rng: np.random.Generator,
    jit: Jitter | None = None,
    hard: np.ndarray | None = None,
    n_misaligned: int = 0,
    geo: Geometry = CANONICAL,
) -> WindowSet:
    """Draw a fresh augmented set of windows (the paper grew its positives the same way).

    `n_misaligned` of the negatives are real pedestrians at the wrong scale or offset (see `misplacement`).
    """
    jit = jit or Jitter()
    xs: list[np.ndarray] = []
    parts: list[np.ndarray] = []
    for i in rng.integers(len(market), size=n_market):
        w, p = market_positive(market[i], random_background(negatives, rng, geo=geo), rng, jit, geo=geo)
        xs.append(w)
        parts.append(p)
    for i in rng.integers(len(inria), size=n_inria):
        xs.append(inria_positive(inria[i], rng, jit, geo=geo))
        parts.append(np.zeros(6, np.float32))
    for k in range(n_misaligned):
        if k % 3 == 2 and inria:  # INRIA has real context, but only enough of it for zooming in
            xs.append(inria_positive(inria[rng.integers(len(inria))], rng, jit, misplacement(rng, allow_smaller=False), geo))
        else:
            c = market[rng.integers(len(market))]
            bg = random_background(negatives, rng, geo=geo)
            xs.append(market_positive(c, bg, rng, jit, misplacement(rng), geo)[0])
        parts.append(np.zeros(6, np.float32))
    n_neg = max(n_neg - n_misaligned, 0)
    n_paste = n_neg // 4
    for _ in range(n_neg - n_paste):
        xs.append(random_background(negatives, rng, geo=geo))
        parts.append(np.zeros(6, np.float32))
    for _ in range(n_paste):
        xs.append(pasted_negative(negatives, rng, geo))
        parts.append(np.zeros(6, np.float32))
    n_pos = n_market + n_inria
    n_all_neg = n_neg + n_misaligned
    y = np.r_[np.ones(n_pos, np.int64), np.zeros(n_all_neg, np.int64)]
    has = np.r_[np.ones(n_market, bool), np.zeros(n_inria + n_all_neg, bool)]
    ws = WindowSet(np.stack(xs), y, np.stack(parts), has)
    if hard is not None and len(hard):
        ws = WindowSet.concat([ws, WindowSet.negatives(hard)])
    flip(ws, rng.random(len(ws.y)) < 0.5)
    return ws
