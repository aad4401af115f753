"""A batch's inputs and outputs: logs found in files, folders and globs, their output names, one RunConfig per log."""

from __future__ import annotations

import glob
import hashlib
import json
import os
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pedlog.errors import InputError

if TYPE_CHECKING:
    from pedlog.pipeline import RunConfig

OUTPUT_SUFFIX = ".annotated.mcap"
SIDECAR_SUFFIX = ".pedlog.json"  # LOG.pedlog.json beside LOG.mcap: run options for that log alone
RERUN_SUFFIX = ".rrd"
# Glob characters: an input holding one that is not an existing path is expanded by pedlog (quoted or Windows shells).
_GLOB_CHARS = frozenset("*?[")


def discover_logs(inputs: Iterable[str | os.PathLike[str]], exclude: Path | None = None) -> list[Path]:
    """Expand files, folders (every *.mcap inside, recursively; a rosbag2 folder is one log) and globs into logs.

    Order: the inputs as given, each folder's or glob's files sorted; a log named twice is kept once. Files under
    `exclude` (the output folder) and hidden files (`.name`: temporary files, macOS `._name` forks) found inside
    folders are left out, so a re-run never takes pedlog's own outputs for inputs.
    """
    exclude = exclude.resolve() if exclude is not None else None
    out: list[Path] = []
    seen: set[Path] = set()

    def add(p: Path, *, explicit: bool) -> None:
        p = p.resolve()
        if p in seen:
            return
        if not explicit and (_is_within(p, exclude) or p.name.startswith(".")):
            return
        seen.add(p)
        out.append(p)

    for item in inputs:
        text = os.fspath(item)
        p = Path(text).expanduser()
        if p.is_dir():
            for q in _mcaps_in(p):
                add(q, explicit=False)
        elif p.is_file():
            add(p, explicit=True)
        elif _GLOB_CHARS & set(text):
            matches = sorted(Path(m) for m in glob.glob(os.path.expanduser(text), recursive=True))
            if not matches:
                msg = f"{text}: the pattern matches no file; check it (quote it so that pedlog expands it)"
                raise InputError(msg)
            for m in matches:
                if m.is_dir():
                    for q in _mcaps_in(m):
                        add(q, explicit=False)
                elif m.is_file():
                    add(m, explicit=False)
        else:
            msg = f"{text}: no such file or folder; check the path"
            raise InputError(msg)
    if not out:
        msg = f"no .mcap logs found in {' '.join(os.fspath(i) for i in inputs)}"
        raise InputError(msg)
    return out


def _mcaps_in(folder: Path) -> list[Path]:
    """Return every log under `folder`, sorted: each rosbag2 folder as one log, every other *.mcap file (any case)."""
    from pedlog.io.rosbag2 import is_bag_folder

    if is_bag_folder(folder):
        return [folder]
    bags = sorted(q.parent for q in folder.rglob("metadata.yaml") if is_bag_folder(q.parent))
    loose = [
        q for q in folder.rglob("*")
        if q.suffix.lower() == ".mcap" and q.is_file() and not any(_is_within(q, b) for b in bags)
    ]
    return sorted([*bags, *loose])


def _is_within(p: Path, folder: Path | None) -> bool:
    if folder is None:
        return False
    try:
        p.relative_to(folder)
    except ValueError:
        return False
    return True


def output_names(logs: Sequence[Path]) -> dict[Path, str]:
    """Return each log's output base name: its stem, or stem-<8 hex of sha1(path)> where stems collide.

    Collisions are found case-insensitively (macOS and Windows folders are) and every colliding log gets a hash, so a
    name depends only on the log's own path and on which other logs share its stem, never on the order given.
    """
    stem = {p: p.name if p.is_dir() else p.stem for p in logs}  # a rosbag2 folder is named for itself
    stems = Counter(s.casefold() for s in stem.values())
    names: dict[Path, str] = {}
    for p in logs:
        if stems[stem[p].casefold()] > 1:
            digest = hashlib.sha1(os.fsencode(str(p.resolve()))).hexdigest()[:8]
            names[p] = f"{stem[p]}-{digest}"
        else:
            names[p] = stem[p]
    return names


def output_complete(path: Path) -> bool:
    """Tell whether `path` is a finished pedlog output: an indexed, undamaged MCAP holding pedlog's metadata record."""
    from pedlog.io.source import LogSource

    if not path.is_file():
        return False
    try:
        with LogSource(path) as src:
            if not src.indexed:
                return False
            has_meta = any(m.name == "pedlog" and "pedlog_version" in m.metadata for m in src.metadata())
            return has_meta and src.damage is None
    except Exception:  # anything unreadable is simply not a finished output; it is redone
        return False


def output_options(path: Path) -> str | None:
    """Return the options digest recorded in a finished output's metadata record, or None when it has none."""
    from pedlog.io.source import LogSource

    try:
        with LogSource(path) as src:
            for m in src.metadata():
                if m.name == "pedlog" and "pedlog_version" in m.metadata:
                    return m.metadata.get("options_sha256")
    except Exception:  # unreadable: not a finished output (output_complete says so too)
        return None
    return None


def output_resumable(cfg: RunConfig) -> bool:
    """Tell whether a batch may keep cfg's existing output: finished, and made with the same options (digest)."""
    return output_complete(cfg.output) and output_options(cfg.output) == cfg.options_digest()


def sidecar_path(log: Path) -> Path:
    """Return where a log's sidecar of per-log options is: LOG.pedlog.json beside LOG.mcap."""
    return log.with_name(log.stem + SIDECAR_SUFFIX)


def read_sidecar(log: Path) -> tuple[Path, dict[str, Any]] | None:
    """Return a log's sidecar path and its JSON object, None when it has none; raise InputError for a bad one."""
    path = sidecar_path(log)
    if not path.exists():
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as err:
        msg = f"{path}: cannot read the log's sidecar of options ({err}); fix or remove it"
        raise InputError(msg) from err
    except json.JSONDecodeError as err:
        msg = f"{path}: the log's sidecar is not valid JSON (line {err.lineno}: {err.msg}); fix or remove it"
        raise InputError(msg) from err
    if not isinstance(data, dict):
        msg = f'{path}: the log\'s sidecar must be a JSON object of run options, e.g. {{"camera_height": 1.5}}'
        raise InputError(msg)
    return path, data


def plan(logs: Sequence[Path], outdir: Path, base: RunConfig, rerun_save_dir: Path | None = None) -> list[RunConfig]:
    """Return one RunConfig per log, copied from `base` with its input, output (and rerun recording) set."""
    names = output_names(logs)
    outdir = outdir.resolve()
    cfgs = []
    for p in logs:
        rrd = (rerun_save_dir.resolve() / f"{names[p]}{RERUN_SUFFIX}") if rerun_save_dir is not None else None
        cfgs.append(replace(base, input=p, output=outdir / f"{names[p]}{OUTPUT_SUFFIX}", rerun_save=rrd, progress=None))
    return cfgs
