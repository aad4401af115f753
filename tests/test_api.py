"""The public API: `pedlog.__all__` resolves, `import pedlog` stays light, the version has one source."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

import pedlog

HEAVY = ("numpy", "cv2", "onnxruntime", "mcap", "rerun", "filterpy", "scipy")


@pytest.mark.parametrize("name", pedlog.__all__)
def test_every_public_name_resolves(name: str) -> None:
    assert getattr(pedlog, name) is not None


def test_public_names_are_the_defining_modules_objects() -> None:
    from pedlog.io.source import LogSource
    from pedlog.pipeline.runner import run
    from pedlog.types import Detections

    assert pedlog.run is run and pedlog.LogSource is LogSource and pedlog.Detections is Detections


def test_an_unknown_name_is_an_attribute_error() -> None:
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        _ = pedlog.nope  # type: ignore[attr-defined]


def test_import_pedlog_loads_no_heavy_library() -> None:
    code = f"import sys, pedlog; print(','.join(m for m in {HEAVY!r} if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


def test_version_comes_from_the_package_metadata() -> None:
    pyproject = tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml").read_text())
    assert pedlog.__version__ == pyproject["project"]["version"]


def test_every_subpackage_is_listed_for_the_wheel() -> None:
    """pyproject lists the packages by hand (for the schemas/ mapping): a new room left out would be missing when installed."""
    root = Path(__file__).resolve().parents[1]
    listed = set(tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {".".join(p.parent.relative_to(root).parts) for p in (root / "pedlog").rglob("__init__.py")}
    assert found <= listed, f"add to [tool.setuptools] packages: {sorted(found - listed)}"
