"""Pedestrian box math on plain arrays: overlap, non-maximum suppression, boxes from head and feet; pure (numpy only).

Boxes are xyxy pixels (n, 4); head and feet are parts (n, 3, 2): head, left foot, right foot as (x, y). Every function
takes and returns arrays, and an empty input gives an empty output of the right shape.
"""

from __future__ import annotations

import numpy as np

BOX_ASPECT = 0.41  # width / height of a pedestrian box, as in the Caltech protocol (Dollar et al.)
# The nominal pedestrian's head point and ankles sit 3/52 of its height inside the box (rows 13 and 59 of 10..62).
PART_INSET = 3.0 / 52.0


def box_area(xyxy: np.ndarray) -> np.ndarray:
    """Return the area of boxes (n, 4) -> (n,); an inverted side counts as zero."""
    b = np.asarray(xyxy, np.float64).reshape(-1, 4)
    return np.clip(b[:, 2] - b[:, 0], 0, None) * np.clip(b[:, 3] - b[:, 1], 0, None)


def intersection_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Return the intersection area of every pair of boxes: (n, 4), (m, 4) -> (n, m)."""
    a = np.asarray(a, np.float64).reshape(-1, 4)
    b = np.asarray(b, np.float64).reshape(-1, 4)
    w = np.minimum(a[:, None, 2], b[None, :, 2]) - np.maximum(a[:, None, 0], b[None, :, 0])
    h = np.minimum(a[:, None, 3], b[None, :, 3]) - np.maximum(a[:, None, 1], b[None, :, 1])
    return np.clip(w, 0, None) * np.clip(h, 0, None)


def iou_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Return the intersection over union of every pair of boxes: (n, 4), (m, 4) -> (n, m); 0 where the union is empty."""
    inter = intersection_matrix(a, b)
    union = box_area(a)[:, None] + box_area(b)[None, :] - inter
    # NaN or infinite corners give NaN or inf / inf here; np.where keeps the 0 of an empty union without a warning.
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(union > 0, inter / union, 0.0)


def ioa_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Return the intersection over the area of the first box of every pair: (n, 4), (m, 4) -> (n, m); 0 for an empty a."""
    inter = intersection_matrix(a, b)
    area_a = box_area(a)[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(area_a > 0, inter / area_a, 0.0)


def nms(xyxy: np.ndarray, score: np.ndarray, iou: float, contained: float | None = None) -> np.ndarray:
    """Return the indices kept by greedy non-maximum suppression, best score first: (n, 4), (n,) -> (k,).

    A box is suppressed by a better-scoring kept box when their IoU exceeds `iou`, or, with `contained`, when more
    than that fraction of the smaller of the two lies inside the other (the 'min' overlap of Dollar's ACF detector):
    this removes detections of a person's torso or legs that sit inside the whole-person detection.
    """
    n = len(score)
    if n == 0:
        return np.zeros(0, np.int64)
    b = np.asarray(xyxy, np.float64).reshape(-1, 4)
    area = box_area(b)
    order = np.argsort(-np.asarray(score, np.float64), kind="stable")
    keep: list[int] = []
    # One vectorised pass per kept box: a frame keeps tens of boxes, so the loop is short.
    while order.size:
        i = order[0]
        keep.append(int(i))
        rest = order[1:]
        w = np.clip(np.minimum(b[i, 2], b[rest, 2]) - np.maximum(b[i, 0], b[rest, 0]), 0, None)
        h = np.clip(np.minimum(b[i, 3], b[rest, 3]) - np.maximum(b[i, 1], b[rest, 1]), 0, None)
        inter = w * h
        union = area[i] + area[rest] - inter
        drop = inter > iou * np.where(union > 0, union, np.inf)
        if contained is not None:
            drop |= inter > contained * np.where(
                np.minimum(area[i], area[rest]) > 0, np.minimum(area[i], area[rest]), np.inf
            )
        order = rest[~drop]
    return np.array(keep, np.int64)


def boxes_from_parts(parts: np.ndarray) -> np.ndarray:
    """Return pedestrian boxes (n, 4) from head and feet (n, 3, 2): the head and ankles sit 3/46 of their span inside."""
    head = parts[:, 0]
    ankle = parts[:, 1:].mean(axis=1)
    span = ankle[:, 1] - head[:, 1]
    top = head[:, 1] - 3.0 / 46.0 * span
    bottom = ankle[:, 1] + 3.0 / 46.0 * span
    cx = (head[:, 0] + ankle[:, 0]) / 2
    half = BOX_ASPECT * (bottom - top) / 2
    return np.stack([cx - half, top, cx + half, bottom], axis=1)


def fitted_boxes(parts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return the boxes (n, 4) of head and feet (n, 3, 2), and which (n,) are usable (finite, head above the feet)."""
    fitted = boxes_from_parts(parts)
    return fitted, np.isfinite(fitted).all(axis=1) & (fitted[:, 3] > fitted[:, 1])


def calibrate_parts(parts: np.ndarray, gain: float, shift: float) -> np.ndarray:
    """Return head and feet (n, 3, 2) with their rows stretched by `gain` about their middle and moved by `shift` spans.

    The middle and the span are those of the head and the feet's mid-point; columns are kept.
    """
    if gain == 1.0 and shift == 0.0:
        return parts
    out = np.array(parts, np.float32)
    head_y = out[:, 0, 1]
    feet_y = out[:, 1:, 1].mean(axis=1)
    mid = (head_y + feet_y) / 2
    span = feet_y - head_y
    out[:, :, 1] = mid[:, None] + shift * span[:, None] + gain * (out[:, :, 1] - mid[:, None])
    return out


def image_order_feet(parts: np.ndarray) -> np.ndarray:
    """Return parts (n, 3, 2) with the left foot being the one further left in the image (a copy)."""
    out = np.array(parts, copy=True)
    swap = out[:, 1, 0] > out[:, 2, 0]
    out[swap, 1], out[swap, 2] = parts[swap, 2], parts[swap, 1]
    return out
