"""Wire the stages: a log in, frames through the detector, tracker and smoother, an annotated log and rerun out."""

from __future__ import annotations

from pedlog.pipeline.clock import Clock
from pedlog.pipeline.config import RunConfig, RunSummary
from pedlog.pipeline.runner import run

__all__ = ["Clock", "RunConfig", "RunSummary", "run"]
