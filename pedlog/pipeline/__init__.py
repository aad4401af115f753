"""Wire the stages: a log in, frames through the detector, tracker and smoother, an annotated log and rerun out."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from pedlog.pipeline.clock import Clock
from pedlog.pipeline.config import RunConfig, RunSummary

if TYPE_CHECKING:
    from pedlog.pipeline.runner import run

__all__ = ["Clock", "RunConfig", "RunSummary", "run"]


def __getattr__(name: str) -> Any:
    # run() loads the detector (onnxruntime) and the sinks: only when it is asked for, so that `pedlog info` can use
    # the per-camera setup (pedlog.pipeline.cameras) without them.
    if name == "run":
        from pedlog.pipeline.runner import run

        return run
    msg = f"module {__name__!r} has no attribute {name!r}"
    raise AttributeError(msg)
