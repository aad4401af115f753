"""Tracks -> events: a pedlog.Event when a confirmed track first comes closer than a range or below a time to collision.

The events are decided here, from the tracker's and the smoother's output; they leave as pedlog.Event messages
(JSON-ready dicts) because the run's summary and its metadata record list them in that form too.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np

from pedlog.types import SCHEMA_VERSION, Detections, Frame

EVENT_KINDS = ("range_below", "ttc_below")


def event_message(kind: str, track_id: int, value: float, threshold: float, image_topic: str, time_ns: int) -> dict:
    """Return a pedlog.Event message (a JSON-ready dict)."""
    if kind not in EVENT_KINDS:
        msg = f"unknown event kind {kind!r} (expected one of {', '.join(EVENT_KINDS)})"
        raise ValueError(msg)
    sec, nsec = divmod(int(time_ns), 1_000_000_000)  # foxglove-style {sec, nsec}, as annotate.timestamp() writes it
    return {
        "schema_version": SCHEMA_VERSION,
        "kind": kind,
        "track_id": int(track_id),
        "value": float(value),
        "threshold": float(threshold),
        "image_topic": image_topic,
        "timestamp": {"sec": sec, "nsec": nsec},
    }


def _finite(arr: np.ndarray | None, i: int) -> float | None:
    """Return arr[i] as a float, or None where there is no array or the value is NaN or infinite."""
    if arr is None:
        return None
    v = float(arr[i])
    return v if math.isfinite(v) else None


def _tracked(dets: Detections, confirmed_only: bool) -> Iterator[tuple[int, float | None, float | None]]:
    """Yield (track id, range shown, time to collision) of each tracked (and, if asked, confirmed) detection."""
    for i in range(len(dets)):
        if dets.track_id is None or int(dets.track_id[i]) < 0:
            continue
        if confirmed_only and dets.confirmed is not None and not bool(dets.confirmed[i]):
            continue
        # The smoothed range, when there is one, keeps single noisy measurements from firing.
        track_range = _finite(dets.track_range_m, i)
        shown = track_range if track_range is not None else _finite(dets.range_m, i)
        yield int(dets.track_id[i]), shown, _finite(dets.ttc_s, i)


class EventDetector:
    """Emit a pedlog.Event when a track first comes closer than a range or below a time to collision.

    Each (image topic, track, kind) fires once per crossing: it re-arms only after the value has gone back beyond the
    threshold by `rearm_margin` (relative), so noise around the threshold does not fire every frame.
    """

    def __init__(
        self,
        range_threshold_m: float = 10.0,
        ttc_threshold_s: float = 2.0,
        *,
        rearm_margin: float = 0.1,
        confirmed_only: bool = True,
    ) -> None:
        self.range_threshold_m = float(range_threshold_m)
        self.ttc_threshold_s = float(ttc_threshold_s)
        self.rearm_margin = float(rearm_margin)
        self.confirmed_only = confirmed_only
        self.summary: list[dict] = []  # every event emitted so far, in order
        self._fired: set[tuple[str, int, str]] = set()  # crossings currently "below", waiting to re-arm

    def update(self, frame: Frame, dets: Detections, time_ns: int) -> list[dict]:
        """Feed one frame's tracked detections; return the events that fired in it (usually none)."""
        events = []
        for track_id, shown_range, ttc_s in _tracked(dets, self.confirmed_only):
            checks = (
                ("range_below", shown_range, self.range_threshold_m),
                ("ttc_below", ttc_s, self.ttc_threshold_s),
            )
            for kind, value, threshold in checks:
                if value is None:
                    continue
                key = (frame.topic, track_id, kind)
                if key in self._fired:
                    if value > threshold * (1.0 + self.rearm_margin):
                        self._fired.discard(key)
                elif 0.0 <= value < threshold:
                    self._fired.add(key)
                    events.append(event_message(kind, track_id, value, threshold, frame.topic, time_ns))
        self.summary.extend(events)
        return events
