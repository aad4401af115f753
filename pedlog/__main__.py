"""`python -m pedlog` is the `pedlog` command."""

from __future__ import annotations

from pedlog.cli import entry

entry()
