"""A batch's inputs and outputs: logs found in files, folders and globs, their output names, one RunConfig per log."""

from __future__ import annotations

import glob
import hashlib
import os
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

from pedlog.errors import InputError

if TYPE_CHECKING:
    from pedlog.pipeline import RunConfig

OUTPUT_SUFFIX = ".annotated.mcap"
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


def plan(logs: Sequence[Path], outdir: Path, base: RunConfig, rerun_save_dir: Path | None = None) -> list[RunConfig]:
    """Return one RunConfig per log, copied from `base` with its input, output (and rerun recording) set."""
    names = output_names(logs)
    outdir = outdir.resolve()
    cfgs = []
    for p in logs:
        rrd = (rerun_save_dir.resolve() / f"{names[p]}{RERUN_SUFFIX}") if rerun_save_dir is not None else None
        cfgs.append(replace(base, input=p, output=outdir / f"{names[p]}{OUTPUT_SUFFIX}", rerun_save=rrd, progress=None))
    return cfgs
