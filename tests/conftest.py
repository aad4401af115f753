"""Shared fixtures: a small known image sequence, its camera, a base -> camera static transform, the shipped model, a
local Ray instance."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pedlog.perception.contract import default_model_path
from pedlog.types import CameraModel, Transform

H, W = 48, 64


def pattern(i: int, h: int = H, w: int = W) -> np.ndarray:
    """Return frame i of a smooth, frame-dependent RGB uint8 (h, w, 3) test pattern."""
    y, x = np.mgrid[:h, :w]
    return np.stack([x * 255 // max(w - 1, 1), y * 255 // max(h - 1, 1), (x + y + 40 * i) % 256], -1).astype(np.uint8)


@pytest.fixture
def frames() -> list[np.ndarray]:
    """Three 48x64 RGB frames."""
    return [pattern(i) for i in range(3)]


@pytest.fixture
def camera() -> CameraModel:
    """A plumb_bob camera matching the frames."""
    return CameraModel(W, H, 52.5, 51.0, 31.5, 23.5, "plumb_bob", (-0.1, 0.01, 0.001, -0.002, 0.0), "cam_optical")


@pytest.fixture
def tf_static() -> Transform:
    """base_footprint -> camera: 1.5 m up, 1 m forward, optical axes (z forward, x right, y down)."""
    return Transform("base_footprint", "cam_optical", (1.0, 0.0, 1.5), (-0.5, 0.5, -0.5, 0.5))


@pytest.fixture(scope="session")
def shipped_model() -> Path:
    """Return the detector model shipped in the package; a missing one fails the test (it is part of the product)."""
    path = default_model_path()
    assert path.is_file(), f"the shipped model {path} is missing from the package (pedlog/models/); restore it"
    return path


@pytest.fixture
def local_ray():
    """A real local Ray instance with two CPUs, shut down after the test."""
    import ray  # in the test extra: a missing ray fails the test rather than skipping the engine

    ray.init(num_cpus=2, include_dashboard=False, logging_level="WARNING")
    try:
        yield ray
    finally:
        ray.shutdown()
