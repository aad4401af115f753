"""The CPU cores this process may use: how many logs `pedlog batch` runs at once, and frames `pedlog run` detects."""

from __future__ import annotations

import os


def available_cores() -> int:
    """Return the cores this process may use (its affinity mask where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # macOS, Windows
        return os.cpu_count() or 1
