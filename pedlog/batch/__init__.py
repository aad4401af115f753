"""Many logs at once: the pipeline over each, in parallel processes (local) or as Ray tasks (`pedlog batch`).

Logs are independent: one that fails is reported with its one-line reason and the others go on. Each log's output is
OUTDIR/<stem>.annotated.mcap (stems that collide get a short hash of the input path), so a re-run finds what an earlier
run finished and skips it when the same options made it (a digest in its metadata) unless its RunConfig's force is set.

    discover.py  inputs (files, folders, globs) -> logs -> one RunConfig each, and whether an output is finished
    engines.py   run the RunConfigs: local process pool or Ray; skip finished outputs
    worker.py    one log inside a worker process, every failure turned into its result
    results.py   Status, LogResult, the exit status, the table and the progress lines
"""

from __future__ import annotations

from pedlog.batch.discover import (
    OUTPUT_SUFFIX,
    RERUN_SUFFIX,
    SIDECAR_SUFFIX,
    discover_logs,
    output_complete,
    output_names,
    output_options,
    output_resumable,
    plan,
    read_sidecar,
    sidecar_path,
)
from pedlog.batch.engines import ENGINES, RAY_EXTRA_HINT, Engine, available_cores, default_jobs, run_batch
from pedlog.batch.results import LogResult, Status, exit_status, format_table
from pedlog.batch.worker import run_one

__all__ = [
    "ENGINES",
    "OUTPUT_SUFFIX",
    "RAY_EXTRA_HINT",
    "RERUN_SUFFIX",
    "SIDECAR_SUFFIX",
    "Engine",
    "LogResult",
    "Status",
    "available_cores",
    "default_jobs",
    "discover_logs",
    "exit_status",
    "format_table",
    "output_complete",
    "output_names",
    "output_options",
    "output_resumable",
    "plan",
    "read_sidecar",
    "run_batch",
    "run_one",
    "sidecar_path",
]
