"""Helpers the rerun tests share: small tracked frames to log, and the `rerun` CLI that rerun-sdk ships to check .rrd files."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from pedlog.types import Detections, Frame

T0 = 1_700_000_000_000_000_000
TOPIC = "/cam/front/image/compressed"


def rerun_cli() -> str:
    """Return the rerun binary installed beside this interpreter (or on PATH); fail the test when there is none."""
    beside = Path(sys.executable).parent / "rerun"
    found = str(beside) if beside.exists() else shutil.which("rerun")
    if found is None:
        # rerun-sdk is a core dependency and ships the CLI: its absence is a broken install, not an optional part.
        pytest.fail(f"the rerun CLI is missing (neither {beside} nor on PATH): rerun-sdk ships it; pip install -e .")
    return found


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    """Run the rerun CLI with args; return its result, output captured as text."""
    return subprocess.run([rerun_cli(), *args], capture_output=True, text=True, timeout=60, check=False)


def frames(n: int, *, jpeg: bool) -> list[tuple[Frame, Detections]]:
    """Return n small frames with 0..2 tracked pedestrians (track 3 unconfirmed at first, one untracked)."""
    img = np.full((48, 64, 3), 90, np.uint8)
    data = cv2.imencode(".jpg", img)[1].tobytes() if jpeg else None
    out = []
    for k in range(n):
        t = T0 + k * 33_000_000
        fr = Frame(
            TOPIC, img, t, t, t - 1000, frame_id="cam", encoding="jpeg" if jpeg else "rgb8", compressed=data, index=k
        )
        m = k % 3  # 0, 1, 2 pedestrians: an empty frame has to clear the previous boxes
        d = Detections(
            np.tile([[10.0, 5.0, 20.0, 40.0]], (m, 1)) + np.arange(m)[:, None] * 25,
            np.full(m, 0.9),
            np.tile([[[15.0, 6.0], [12.0, 39.0], [18.0, 39.0]]], (m, 1, 1)) + np.arange(m)[:, None, None] * 25,
            track_id=np.array([3, -1][:m], np.int64),
            confirmed=np.array([k > 1, False][:m]),
            range_m=np.full(m, 12.0 - k),
            range_sigma_m=np.full(m, 0.5),
            track_range_m=np.full(m, 12.0 - k),
            track_range_sigma_m=np.full(m, 0.4),
            range_rate_mps=np.full(m, -1.0),
            ttc_s=np.full(m, np.nan) if k < 3 else np.full(m, 4.0),
        )
        out.append((fr, d))
    return out


def chunks(rrd: Path) -> list[tuple[int, str, str]]:
    """Return (rows, entity, data columns) of each chunk `rerun rrd print` lists."""
    res = run_cli("rrd", "print", str(rrd))
    assert res.returncode == 0, res.stderr
    pattern = re.compile(r"with (\d+) rows .* - (/\S+) - data columns: \[(.*)\]")
    return [(int(m[1]), m[2], m[3]) for m in pattern.finditer(res.stdout + res.stderr)]


_CONTAINER_KINDS = {1: "tabs", 2: "horizontal", 3: "vertical", 4: "grid"}


def _store_rows(reader: object, store: object) -> dict[str, dict[str, list[object]]]:
    """Return, per entity path of one store, its components' values (and timelines) row by row.

    Values are gathered chunk by chunk, so two components' lists line up only when they were sent together; a
    timeline's list holds every row of the entity that has it.
    """
    out: dict[str, dict[str, list[object]]] = {}
    for chunk in reader.stream(store=store):  # type: ignore[attr-defined]
        batch = chunk.to_record_batch()
        comps = out.setdefault(chunk.entity_path, {})
        for name in batch.schema.names:
            if ":" in name or name in ("blueprint", "frame", "log_time", "time"):
                comps.setdefault(name, []).extend(batch.column(name).to_pylist())
    return out


def _latest_rows(rrd: Path, *, blueprint: bool) -> dict[str, dict[str, list[object]]]:
    """Return the rows of the .rrd's recording, or of the blueprint in force (see _store_rows)."""
    from rerun.chunk import RrdReader  # rerun's own reader of .rrd files

    reader = RrdReader(rrd)
    if not blueprint:
        return _store_rows(reader, reader.recordings()[0])
    # Each send_blueprint writes a blueprint store of its own and makes it active: the one sent last is in force.
    # The reader lists stores in no set order; each blueprint row carries the wall-clock time it was sent.
    stores = [_store_rows(reader, s) for s in reader.blueprints()]
    return max(stores, key=lambda rows: max(rows["/viewport"]["log_time"]))


def layout(rrd: Path) -> dict[str, object]:
    """Return the viewer layout the .rrd's blueprint asks for, as nested dicts from its root container.

    A container: {"kind": "horizontal" | "vertical" | "tabs" | "grid", "name", "shares", "contents": [...]}; a view:
    {"class": "2D" | "TimeSeries" | "TextLog" | ..., "name", "origin", "query", "properties": {archetype: {component:
    value}}}; and "panels": {"blueprint_panel" | "selection_panel" | "time_panel": state}. The latest value of each
    component counts (a blueprint sent again when a camera appears replaces the earlier one).
    """
    import uuid

    rows = _latest_rows(rrd, blueprint=True)

    def last(path: str, comp: str) -> object:
        values = [v for v in rows.get(path, {}).get(comp, []) if v is not None]
        if not values:
            return None
        value = values[-1]
        return value[0] if isinstance(value, list) and len(value) == 1 else value

    def node(path: str) -> dict[str, object]:
        if path.startswith("/container/"):
            kind = last(path, "ContainerBlueprint:container_kind")
            shares = last(path, "ContainerBlueprint:col_shares") or last(path, "ContainerBlueprint:row_shares")
            contents = rows[path]["ContainerBlueprint:contents"][-1]
            return {
                "kind": _CONTAINER_KINDS.get(kind, kind),  # type: ignore[arg-type]
                "name": last(path, "ContainerBlueprint:display_name"),
                "shares": shares,
                "contents": [node("/" + c) for c in contents],
            }
        props = {
            sub.rsplit("/", 1)[-1]: {c.split(":", 1)[1]: last(sub, c) for c in comps if ":" in c}
            for sub, comps in rows.items()
            if sub.startswith(path + "/")
        }
        return {
            "class": last(path, "ViewBlueprint:class_identifier"),
            "name": last(path, "ViewBlueprint:display_name"),
            "origin": last(path, "ViewBlueprint:space_origin"),
            "query": rows.get(path + "/ViewContents", {}).get("ViewContents:query", [None])[-1],
            "properties": props,
        }

    root = uuid.UUID(bytes=bytes(rows["/viewport"]["ViewportBlueprint:root_container"][-1][0]))
    tree = node(f"/container/{root}")
    tree["panels"] = {
        p: last(f"/{p}", c)
        for p, c in (("blueprint_panel", "PanelBlueprint:state"), ("selection_panel", "PanelBlueprint:state"),
                     ("time_panel", "TimePanelBlueprint:state"))
    }
    return tree


def views(tree: dict[str, object]) -> list[dict[str, object]]:
    """Return the views of a layout() tree, depth first."""
    if "contents" not in tree:
        return [tree]
    return [v for child in tree["contents"] for v in views(child)]  # type: ignore[union-attr]


def entity_data(rrd: Path, entity: str) -> dict[str, list[object]]:
    """Return one entity's components (and timelines) in the .rrd's recording, row by row across its chunks."""
    return _latest_rows(rrd, blueprint=False).get(entity, {})
