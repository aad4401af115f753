"""Wire the stages: a log in, frames through the detector, tracker and smoother, an annotated log and rerun out."""

from __future__ import annotations

from pedlog.pipeline.runner import RunConfig, RunSummary, run

__all__ = ["RunConfig", "RunSummary", "run"]
