"""Coarse-to-fine pyramid search: which windows of the in-between pyramid levels are worth scoring at all.

Why: the first stage's cost is the pixels of its pyramid (issue 19), and most windows of a driving frame hold no one.
A pedestrian whose height lies between two levels still scores well above the background at the nearer levels
(the networks were trained with +-12% of scale jitter), so the search scores every COARSE_EVERY-th level and the top
one ("coarse") whole, and each level between them ("fine") only around the windows where its nearest coarse level
scored at least ``COARSE_THRESHOLD``.

On the validation frames (CamVid 0006R0 at 2x), with every other level coarse, every one of the 66 people the full
pyramid proposes had a coarse window of score >= 0.1 within IoU 0.3 of it; every third level at 0.1 kept the
cascade's validation LAMR (pedlog/models/MODEL_CARD.md, "Coarse-to-fine search"). Windows far from any seed are
dropped, and with them the fine levels' isolated false positives (and, on the bundled sample, 2 of 693 detections
of far people). Near the seeds the windows scored are exactly the full pyramid's: the same level pixels, cut at
multiples of the stride, so valid convolutions give the same outputs.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

COARSE_THRESHOLD = 0.1  # a coarse window at least this likely seeds the fine levels around it
COARSE_EVERY = 3  # levels 0, 3, 6, ... are coarse: every fine level is next to one (one 1.25 step of scale away)
MARGIN_CELLS = 2  # cells (stride steps) around a seed's nearest window that the fine levels score
MERGE_CELLS = 2  # seeds' regions this close are scored in one pass (one network call each costs ~0.1 ms)
FULL_SHARE = 0.6  # when the regions cover this share of a band's cells, scoring the band whole is cheaper
# With the ground plane, a coarse level scores the feet rows of people within this many pyramid steps of its height
# (its own band: 0.5), for seeds only: a person of a neighbouring fine level's height stands where the coarse
# level's own band does not reach.
SEED_SPREAD = 1.5


def level_index(person_px: float, min_height_px: float, scale_step: float) -> int:
    """Return a level's index in the full pyramid from the person height it is tuned to (0: the smallest)."""
    return round(math.log(person_px / min_height_px) / math.log(scale_step))


def is_coarse(index: int) -> bool:
    """Coarse levels are scored whole: every COARSE_EVERY-th level, from the smallest people up."""
    return index % COARSE_EVERY == 0


def seed_cells(
    centres: np.ndarray, scale: tuple[float, float], pad: tuple[int, int], window: tuple[int, int], stride: int
) -> np.ndarray:
    """Map seed windows' centres (n, 2) image (x, y) px to the (row, col) of the nearest window of another level.

    scale: the level's (sx, sy); pad: its (top, left) padding; window: (height, width). Pixel centres map as
    cv2.resize maps them, (x + 0.5) * s - 0.5, and a window's centre is half a window from its top-left corner.
    """
    lx = (centres[:, 0] + 0.5) * scale[0] - 0.5 + pad[1] - window[1] / 2
    ly = (centres[:, 1] + 0.5) * scale[1] - 0.5 + pad[0] - window[0] / 2
    return np.stack([np.rint(ly / stride), np.rint(lx / stride)], axis=1).astype(np.int64)


def regions(cells: np.ndarray, rows: tuple[int, int], ncols: int) -> list[tuple[int, int, int, int]]:
    """Return the rectangles of windows to score, (row0, row1, col0, col1) inclusive, around seed cells (n, 2).

    rows: the band's first and last window row; ncols: its number of window columns. Seeds' neighbourhoods of
    MARGIN_CELLS are merged where they come within MERGE_CELLS of each other; one rectangle of the whole band is
    returned when the rectangles would cover FULL_SHARE of it, and none when no seed comes near the band.
    """
    i0, i1 = rows
    nrows = i1 - i0 + 1
    if len(cells) == 0 or nrows <= 0 or ncols <= 0:
        return []
    m = MARGIN_CELLS
    r = cells[:, 0] - i0
    c = cells[:, 1]
    near = (r >= -m) & (r < nrows + m) & (c >= -m) & (c < ncols + m)
    if not near.any():
        return []
    # A mask of the seeds' cells grown by the margin plus half the merging gap: touching neighbourhoods are one
    # component, then each component's box is shrunk back by that half gap.
    grow = m + MERGE_CELLS // 2 + MERGE_CELLS % 2
    mask = np.zeros((nrows + 2 * grow, ncols + 2 * grow), np.uint8)
    mask[r[near] + grow, c[near] + grow] = 1  # near seeds lie within the margin, so inside the grown mask
    mask = cv2.dilate(mask, np.ones((2 * grow + 1, 2 * grow + 1), np.uint8))
    n, _, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    out = []
    shrink = grow - m
    for k in range(1, n):
        x, y, w, h = (int(v) for v in stats[k, :4])
        a0 = max(0, y + shrink - grow)
        a1 = min(nrows - 1, y + h - 1 - shrink - grow)
        b0 = max(0, x + shrink - grow)
        b1 = min(ncols - 1, x + w - 1 - shrink - grow)
        if a1 >= a0 and b1 >= b0:
            out.append((a0 + i0, a1 + i0, b0, b1))
    if sum((a1 - a0 + 1) * (b1 - b0 + 1) for a0, a1, b0, b1 in out) >= FULL_SHARE * nrows * ncols:
        return [(i0, i1, 0, ncols - 1)]
    return out
