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
