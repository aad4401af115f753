"""`pedlog batch`'s workers: one process runs log after log and loads its models once (local engine and Ray)."""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path

import numpy as np

from pedlog import batch
from pedlog.pipeline import RunConfig
from pedlog.testing.logwriters import write_ros2
from pedlog.types import CameraModel, Transform

H, W = 120, 160
MIN_HEIGHT = 90.0  # few, large windows: each log well under a second


def _logs(folder: Path, n: int) -> list[Path]:
    cam = CameraModel(W, H, 150.0, 150.0, 79.5, 59.5, "plumb_bob", (0.0, 0.0, 0.0, 0.0, 0.0), "cam_optical")
    tf = Transform("base_footprint", "cam_optical", (1.0, 0.0, 1.5), (-0.5, 0.5, -0.5, 0.5))
    folder.mkdir(parents=True)
    paths = []
    for k in range(n):
        rng = np.random.default_rng(k)
        path = folder / f"drive_{k}.mcap"
        write_ros2(path, [rng.integers(0, 256, (H, W, 3), dtype=np.uint8) for _ in range(3)], cam, encoding="jpeg",
                   tf_static=tf)
        paths.append(path)
    return paths


def _cfgs(tmp_path: Path, model: Path, n: int = 3, **kw: object) -> list[RunConfig]:
    out = tmp_path / "out"
    out.mkdir()
    base = RunConfig(input=Path(), output=Path(), model=model, min_height_px=MIN_HEIGHT, **kw)
    return batch.plan(_logs(tmp_path / "drives", n), out, base)


def test_a_local_worker_runs_every_log_with_the_models_it_loaded_once(tmp_path: Path, shipped_model: Path) -> None:
    results = batch.run_batch(_cfgs(tmp_path, shipped_model), engine="local", jobs=1)
    assert [r.status for r in results] == ["done"] * 3, [r.reason for r in results]
    pids = {r.worker_pid for r in results}
    assert len(pids) == 1 and os.getpid() not in pids  # one spawned worker, reused
    assert [r.models_loaded for r in results] == [1, 1, 1]  # loaded for the first log, reused by the next two


def test_a_log_with_other_detector_options_loads_its_own(tmp_path: Path, shipped_model: Path) -> None:
    cfgs = _cfgs(tmp_path, shipped_model)
    cfgs[1] = replace(cfgs[1], detector_threshold=0.9)  # as a sidecar would set it for one log
    results = batch.run_batch(cfgs, engine="local", jobs=1)
    assert [r.status for r in results] == ["done"] * 3, [r.reason for r in results]
    assert len({r.worker_pid for r in results}) == 1
    assert [r.models_loaded for r in results] == [1, 2, 2]  # the third log reuses the first one's detector


def test_ray_workers_load_their_models_once_across_tasks(local_ray, tmp_path: Path, shipped_model: Path) -> None:
    results = batch.run_batch(_cfgs(tmp_path, shipped_model, n=4), engine="ray", jobs=1)
    assert [r.status for r in results] == ["done"] * 4, [r.reason for r in results]
    pids = [r.worker_pid for r in results]
    # Ray keeps a worker process per CPU (two here) and hands it task after task: some process ran several logs,
    # and none loaded its models more than once.
    assert len(set(pids)) < len(pids) and os.getpid() not in pids, pids
    assert all(r.models_loaded == 1 for r in results), [(r.worker_pid, r.models_loaded) for r in results]


class _Queue:
    """The parent's side of the workers' count queue, as `_Counts.drain` reads it."""

    def __init__(self) -> None:
        self.items: list[tuple[int, int, int | None]] = []

    def empty(self) -> bool:
        return not self.items

    def get(self) -> tuple[int, int, int | None]:
        return self.items.pop(0)


def _lines(events: list) -> list[str]:
    from pedlog.batch.results import LogEnded, LogFrames, LogStarted

    def one(e: object) -> str:
        if isinstance(e, LogStarted):
            return f"start {e.index}"
        if isinstance(e, LogFrames):
            return f"frames {e.index} {e.done}"
        assert isinstance(e, LogEnded)
        return f"end {e.index}"

    return [one(e) for e in events]


def test_a_workers_next_log_is_shown_starting_after_its_last_one_ends() -> None:
    # One worker: it sends log 0's last count and its result, then starts log 1 at once. The parent can read log 1's
    # first count before it has read log 0's result; log 1 is still shown starting after log 0 ends.
    from pedlog.batch.engines import _Counts
    from pedlog.batch.results import LogEnded

    events: list = []
    counts = _Counts(["a.mcap", "b.mcap"], events.append)
    counts.slots = 1
    q = _Queue()
    q.items = [(0, 30, 60)]
    counts.drain(q)
    q.items = [(0, 60, 60), (1, 1, 60)]
    counts.drain(q)  # log 0's result not read yet
    assert _lines(events) == ["start 0", "frames 0 30", "frames 0 60"]
    counts.end(0, LogEnded(0, "[1/2] a.mcap done"))
    counts.drain(q)
    assert _lines(events) == ["start 0", "frames 0 30", "frames 0 60", "end 0", "start 1", "frames 1 1"]


def test_with_free_workers_counts_are_told_as_they_come_and_a_held_start_precedes_its_end() -> None:
    from pedlog.batch.engines import _Counts
    from pedlog.batch.results import LogEnded

    events: list = []
    counts = _Counts(["a", "b", "c"], events.append)
    counts.slots = 2
    q = _Queue()
    q.items = [(0, 1, 9), (1, 1, 9), (2, 1, 9)]  # two workers busy: log 2's first count waits
    counts.drain(q)
    assert _lines(events) == ["start 0", "frames 0 1", "start 1", "frames 1 1"]
    # Log 2 ends before any other: its start is told before its end all the same.
    counts.end(2, LogEnded(2, "[1/3] c done"))
    assert _lines(events)[4:] == ["start 2", "frames 2 1", "end 2"]
    q.items = [(2, 9, 9)]  # a late count of an ended log is dropped
    counts.drain(q)
    assert len(events) == 7
