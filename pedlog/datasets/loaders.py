"""The sources in the shared data folder (../shared/data) and their splits: Market-1501 crops with head and ankle
points, INRIA positives, and person-free frames for negatives.

Splits are made so that no validation or test score is inflated: Market-1501 by person id (its own train/test folders
hold disjoint ids; 10% of the train ids are kept for validation), INRIA by source image (mirrors and the other people of
one photo stay together), CamVid by sequence, the negative frames by index.
"""

from __future__ import annotations

import hashlib
import os
import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

SPLITS = ("train", "val", "test")
# OpenPose COCO-18 indices.
HEAD_POINTS = (0, 14, 15, 16, 17)  # nose, eyes, ears
RIGHT_ANKLE = 10
LEFT_ANKLE = 13


def default_data_root() -> Path:
    """Return the shared data folder (PEDLOG_DATA overrides)."""
    env = os.environ.get("PEDLOG_DATA")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[3] / "shared" / "data"


def _bucket(key: str, val: float = 0.1, test: float = 0.1) -> str:
    """Assign a stable split from a hash of the grouping key."""
    h = int(hashlib.sha1(key.encode()).hexdigest()[:8], 16) / 0xFFFFFFFF
    if h < test:
        return "test"
    if h < test + val:
        return "val"
    return "train"


@dataclass
class PartCrop:
    """One Market-1501 crop (128x64 pixels, RGB) with head and ankle points in crop coordinates."""

    image: np.ndarray  # (128, 64, 3) uint8 RGB
    head: np.ndarray  # (2,) x, y
    left_foot: np.ndarray  # (2,)
    right_foot: np.ndarray  # (2,)


def _parse_keypoints(path: Path) -> dict[str, tuple[list[int], list[int]]]:
    out: dict[str, tuple[list[int], list[int]]] = {}
    with path.open() as fh:
        next(fh)
        for line in fh:
            name, ys, xs = line.strip().split(": ")
            out[name] = (
                [int(v) for v in ys.strip("[]").split(",")],
                [int(v) for v in xs.strip("[]").split(",")],
            )
    return out


def load_market(root: Path, split: str, feet_order: str = "anatomical") -> list[PartCrop]:
    """Load Market-1501 crops that have a head point and both ankles, for one split.

    feet_order "image" makes left_foot the ankle with the smaller x (the foot on the image's left): anatomical left
    and right swap with the walking direction, which a 40 px wide window barely shows, so a network asked for them
    regresses both feet towards their midpoint; the image order is unambiguous.
    """
    folder = "test" if split == "test" else "train"
    kp = _parse_keypoints(root / "market1501" / f"keypoints-{folder}.csv")
    crops: list[PartCrop] = []
    for name, (ys, xs) in sorted(kp.items()):
        pid = name.split("_")[0]
        if pid in ("0000", "-1"):
            continue  # distractors and junk
        if folder == "train" and _bucket("market" + pid, val=0.1, test=0.0) != split:
            continue
        head = [(xs[i], ys[i]) for i in HEAD_POINTS if xs[i] >= 0 and ys[i] >= 0]
        if not head or min(xs[LEFT_ANKLE], ys[LEFT_ANKLE], xs[RIGHT_ANKLE], ys[RIGHT_ANKLE]) < 0:
            continue
        hp = np.mean(np.array(head, dtype=np.float32), axis=0)
        lf = np.array([xs[LEFT_ANKLE], ys[LEFT_ANKLE]], dtype=np.float32)
        rf = np.array([xs[RIGHT_ANKLE], ys[RIGHT_ANKLE]], dtype=np.float32)
        if feet_order == "image" and lf[0] > rf[0]:
            lf, rf = rf, lf
        span = (lf[1] + rf[1]) / 2 - hp[1]
        if span < 60:  # sitting, bent or mis-detected: not a standing pedestrian's geometry
            continue
        path = root / "market1501" / "images" / folder / name
        if not path.exists():  # the keypoint files list more crops than the image folders hold
            continue
        img = cv2.imread(str(path))
        if img is None:
            continue
        # Columns 32..95 are the real 128x64 crop; the rest is edge replication (see the data README).
        crop = cv2.cvtColor(img[:, 32:96], cv2.COLOR_BGR2RGB)
        crops.append(PartCrop(crop, hp, lf, rf))
    return crops


def load_inria(root: Path, split: str) -> list[np.ndarray]:
    """Load INRIA 96x160 positives (RGB) of one split, grouped by source image."""
    out: list[np.ndarray] = []
    for p in sorted((root / "inria_pos").glob("*.jpg")):
        group = re.sub(r"[a-z]+$", "", p.stem)
        if _bucket("inria" + group) != split:
            continue
        img = cv2.imread(str(p))
        if img is not None:
            out.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
    return out


@dataclass
class NegativeFrame:
    """A frame with no pedestrian pixels, or with a mask of where windows may not go."""

    image: np.ndarray  # (H, W, 3) uint8 RGB (grey frames replicated lazily)
    forbidden: np.ndarray | None  # integral image of a dilated person mask, (H+1, W+1) int32, or None


def load_negatives(root: Path, split: str) -> list[NegativeFrame]:
    """Load street, INRIA and CamVid frames for negative windows of one split."""
    frames: list[NegativeFrame] = []
    street = sorted((root / "negatives" / "street_gray").glob("*.jpg"))
    for i, p in enumerate(street):
        s = "test" if i % 10 == 0 else "val" if i % 10 == 1 else "train"
        if s != split:
            continue
        g = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if g is not None:
            frames.append(NegativeFrame(cv2.cvtColor(g, cv2.COLOR_GRAY2RGB), None))
    for i, p in enumerate(sorted((root / "negatives" / "inria").glob("*.jpg"))):
        s = "test" if i in (0, 5) else "val" if i == 3 else "train"
        if s == split:
            img = cv2.imread(str(p))
            frames.append(NegativeFrame(cv2.cvtColor(img, cv2.COLOR_BGR2RGB), None))
    camvid_split = {"Seq05VD": "test", "0006R0": "val"}
    kernel = np.ones((25, 25), np.uint8)
    for p in sorted((root / "camvid" / "images").glob("*.jpg")):
        if camvid_split.get(p.stem.split("_")[0], "train") != split:
            continue
        img = cv2.imread(str(p))
        lab = cv2.imread(str(root / "camvid" / "labels" / (p.stem + ".png")), cv2.IMREAD_GRAYSCALE)
        if img is None or lab is None:
            continue
        # Pedestrians (9), cyclists (10) and unlabelled pixels (11), grown by a margin, are off limits.
        mask = cv2.dilate(((lab >= 9) & (lab <= 11)).astype(np.uint8), kernel)
        frames.append(NegativeFrame(cv2.cvtColor(img, cv2.COLOR_BGR2RGB), cv2.integral(mask)))
    return frames
