"""The bundled sample log (see README.md beside it for its source, licence and how it was made)."""

from __future__ import annotations

from pathlib import Path

SAMPLE_LOG = Path(__file__).with_name("vtest-ros2.mcap")
