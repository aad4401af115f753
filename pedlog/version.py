"""pedlog's version, read from the installed package's metadata: pyproject.toml is the only place it is written."""

from __future__ import annotations

from importlib import metadata

try:
    __version__ = metadata.version("pedlog")
except metadata.PackageNotFoundError:  # a source tree that was never installed
    __version__ = "0+unknown"
