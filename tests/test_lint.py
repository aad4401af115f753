"""ruff's rule set (pyproject.toml) holds for the whole code base; CI runs it through this test."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_ruff_finds_nothing() -> None:
    ruff = shutil.which("ruff") or shutil.which("ruff", path=str(Path(sys.executable).parent))
    assert ruff is not None, "ruff is missing: it comes with pedlog's test extra (pip install -e '.[test]')"
    out = subprocess.run([ruff, "check", "--no-cache", "pedlog", "tests"], cwd=ROOT, capture_output=True, text=True, check=False)
    assert out.returncode == 0, out.stdout + out.stderr
