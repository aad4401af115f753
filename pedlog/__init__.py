"""pedlog: pedestrians, their head and feet, range and tracks in recorded drives (MCAP), for review in rerun.

The public API. Names load on first use (PEP 562), so `import pedlog` and `pedlog --version` stay light: the
pipeline, OpenCV, onnxruntime and mcap are imported only when a name that needs them is touched.

    import pedlog
    summary = pedlog.run(pedlog.RunConfig(input="drive.mcap", output="drive.annotated.mcap"))
    for topic, log_time, msg in pedlog.read_pedestrians("drive.annotated.mcap"): ...
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from pedlog.errors import CalibrationError, DecodeError, InputError, ModelError, OutputError, PedlogError, UsageError

# name -> the module that defines it. The version too: importlib.metadata costs 50-300 ms, and `pedlog` runs this
# file before its CLI can install the signal handlers (pedlog.signals).
_LAZY = {
    "__version__": "pedlog.version",
    "run": "pedlog.pipeline",
    "RunConfig": "pedlog.pipeline",
    "RunSummary": "pedlog.pipeline",
    "LogSource": "pedlog.io.source",
    "OutputLog": "pedlog.io.sink",
    "Detector": "pedlog.perception.detector",
    "Tracker": "pedlog.tracking.tracker",
    "RangeSmoother": "pedlog.tracking.smoothing",
    "read_pedestrians": "pedlog.review.reader",
    "read_ranges": "pedlog.review.reader",
    "read_events": "pedlog.review.reader",
    "tracks_table": "pedlog.review.reader",
    "CameraModel": "pedlog.types",
    "Detections": "pedlog.types",
    "Frame": "pedlog.types",
    "Mounting": "pedlog.types",
    "Transform": "pedlog.types",
}

if TYPE_CHECKING:
    from pedlog.io.sink import OutputLog
    from pedlog.io.source import LogSource
    from pedlog.perception.detector import Detector
    from pedlog.pipeline import RunConfig, RunSummary, run
    from pedlog.review.reader import read_events, read_pedestrians, read_ranges, tracks_table
    from pedlog.tracking.smoothing import RangeSmoother
    from pedlog.tracking.tracker import Tracker
    from pedlog.types import CameraModel, Detections, Frame, Mounting, Transform
    from pedlog.version import __version__


def __getattr__(name: str) -> Any:
    """Import the module of a public name on first use and return the name."""
    module = _LAZY.get(name)
    if module is None:
        msg = f"module 'pedlog' has no attribute {name!r}"
        raise AttributeError(msg)
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later lookups skip __getattr__
    return value


def __dir__() -> list[str]:
    return sorted(__all__)


__all__ = [
    "CalibrationError",
    "CameraModel",
    "DecodeError",
    "Detections",
    "Detector",
    "Frame",
    "InputError",
    "LogSource",
    "ModelError",
    "Mounting",
    "OutputError",
    "OutputLog",
    "PedlogError",
    "RangeSmoother",
    "RunConfig",
    "RunSummary",
    "Tracker",
    "Transform",
    "UsageError",
    "__version__",
    "read_events",
    "read_pedestrians",
    "read_ranges",
    "run",
    "tracks_table",
]
