"""pedlog: pedestrians, their head and feet, range and tracks in recorded drives (MCAP), for review in rerun."""

from __future__ import annotations

__version__ = "0.1.0"

from pedlog.errors import CalibrationError, DecodeError, InputError, ModelError, OutputError, PedlogError, UsageError
from pedlog.types import CameraModel, Detections, Frame, Mounting, Transform

__all__ = [
    "CalibrationError",
    "CameraModel",
    "DecodeError",
    "Detections",
    "Frame",
    "InputError",
    "ModelError",
    "Mounting",
    "OutputError",
    "PedlogError",
    "Transform",
    "UsageError",
    "__version__",
]
