"""A rosbag2 folder (metadata.yaml beside its storage files) as an input: the one MCAP file it holds.

`ros2 bag record -s mcap` writes a folder, not a file. pedlog reads such a folder when its metadata.yaml says the
storage is MCAP and lists exactly one uncompressed file: that file is the log. A bag split into several files
(--max-bag-size / --max-bag-duration) is refused with a line that says how to join it: reading several files as one
log would need one channel numbering over files that each number their own, and the output is one MCAP copy of one.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from pedlog.errors import InputError

METADATA = "metadata.yaml"
_ROOT_KEY = "rosbag2_bagfile_information"
# How to turn a split or compressed bag into one .mcap that pedlog reads (rosbag2's own tool, or mcap's CLI).
_JOIN_HINT = "join it into one file first (`ros2 bag convert` with storage_id mcap, or `mcap merge`)"


def is_bag_folder(path: str | os.PathLike[str]) -> bool:
    """Tell whether `path` is a folder holding a rosbag2 metadata.yaml."""
    p = Path(path)
    return p.is_dir() and (p / METADATA).is_file()


def bag_log(folder: str | os.PathLike[str]) -> Path:
    """Return the one MCAP file of a rosbag2 folder; raise InputError (one line, naming the folder) otherwise."""
    folder = Path(folder)
    meta_path = folder / METADATA
    if not meta_path.is_file():
        msg = (
            f"{folder}: is a folder without a rosbag2 {METADATA}; give the .mcap file itself, or a rosbag2 folder "
            f"(`ros2 bag record -s mcap` writes one)"
        )
        raise InputError(msg)
    info = _read_metadata(meta_path)
    storage = info.get("storage_identifier")
    if storage != "mcap":
        msg = (
            f"{meta_path}: storage_identifier is {storage!r}, not 'mcap'; pedlog reads MCAP bags only "
            f"(convert it with `ros2 bag convert` and storage_id mcap)"
        )
        raise InputError(msg)
    mode = str(info.get("compression_mode") or "").upper()
    if mode not in ("", "NONE"):
        msg = (
            f"{meta_path}: the bag is compressed by rosbag2 (compression_mode {mode}, format "
            f"{info.get('compression_format') or '?'}); {_JOIN_HINT}, uncompressed, or record with MCAP's own chunk "
            f"compression instead"
        )
        raise InputError(msg)
    files = info.get("relative_file_paths")
    if not isinstance(files, list) or not files or not all(isinstance(f, str) and f for f in files):
        msg = f"{meta_path}: relative_file_paths lists no storage file; the bag's metadata is damaged or incomplete"
        raise InputError(msg)
    if len(files) > 1:
        msg = (
            f"{meta_path}: the bag is split into {len(files)} files ({', '.join(files[:3])}{', ...' if len(files) > 3 else ''}); "
            f"pedlog reads one .mcap per log: {_JOIN_HINT}, or give one of the files"
        )
        raise InputError(msg)
    name = files[0]
    log = (folder / name).resolve()
    if Path(name).is_absolute() or not log.is_relative_to(folder.resolve()):
        msg = f"{meta_path}: relative_file_paths names {name!r}, which is not inside the bag's folder; fix the metadata"
        raise InputError(msg)
    if not log.is_file():
        msg = f"{meta_path}: lists {name}, which is not in {folder}; the bag is incomplete (copy the file too)"
        raise InputError(msg)
    return folder / name


def resolve_log(path: str | os.PathLike[str]) -> Path:
    """Return the MCAP file a run reads: `path` itself, or the one file of the rosbag2 folder `path` names."""
    p = Path(path)
    return bag_log(p) if p.is_dir() else p


def _read_metadata(meta_path: Path) -> dict[str, Any]:
    """Return the bag's information mapping from metadata.yaml; raise InputError when it is not one."""
    import yaml  # only for rosbag2 folders

    try:
        with open(meta_path, encoding="utf-8") as f:
            doc = yaml.safe_load(f)
    except OSError as err:
        msg = f"{meta_path}: cannot read: {err.strerror or err}"
        raise InputError(msg) from err
    except (yaml.YAMLError, UnicodeDecodeError) as err:
        where = getattr(err, "problem_mark", None)
        at = f" (line {where.line + 1})" if where is not None else ""
        msg = f"{meta_path}: not valid YAML{at}; the bag's metadata is damaged"
        raise InputError(msg) from err
    info = doc.get(_ROOT_KEY) if isinstance(doc, dict) else None
    if not isinstance(info, dict):
        msg = f"{meta_path}: has no {_ROOT_KEY} mapping; it is not a rosbag2 metadata file"
        raise InputError(msg)
    return info
