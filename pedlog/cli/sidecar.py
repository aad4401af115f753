"""`pedlog batch`'s per-log sidecars: LOG.pedlog.json beside LOG.mcap sets any run option for that log alone.

A sidecar is a JSON object keyed by the options' names, as on the command line without the dashes (`camera_height`,
`camera-height`), with JSON values: numbers, strings, true / false for switches, a list for `topics`, null to unset
what the batch's command line gave. `camera_file` is a path (relative to the sidecar) or the camera file's contents
inline. Each value goes through the same checks as the flag it names, so a sidecar can set no value that the
command line could not.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pedlog.cli.options import Parser, add_run_options, per_log_config, run_option_groups
from pedlog.errors import CalibrationError, InputError

if TYPE_CHECKING:
    from pedlog.pipeline import RunConfig

# Options a batch sets for all its logs at once (or that belong to a single `pedlog run`): not per log.
_BATCH_ONLY = frozenset({"force", "rerun_save", "rerun_spawn", "rerun_web", "rerun_in_process"})
_PATHS = ("camera_file", "model", "verifier")  # relative to the sidecar's folder


def add_override_mounting(p: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    """Add --override-mounting (batch only: `run` always lets the mounting flags win)."""
    p.add_argument("--override-mounting", action="store_true",
                   help="let --camera-height/--camera-pitch/--camera-roll override every log's mounting (default: "
                        "they are a fallback for logs with no /tf_static or camera-file mounting)")


def _parser() -> argparse.ArgumentParser:
    p = Parser(prog="pedlog batch")
    groups = run_option_groups(p)
    add_run_options(groups, single_log=False)
    add_override_mounting(groups["mounting"])
    return p


def apply_sidecars(cfgs: list[RunConfig], args: argparse.Namespace) -> list[RunConfig]:
    """Return the configs with each log's sidecar applied over the batch's options; raise InputError for a bad one."""
    from pedlog.batch import read_sidecar

    actions = {a.dest: a for a in _parser()._actions if a.dest not in _BATCH_ONLY and a.dest != "help"}
    out = []
    for cfg in cfgs:
        found = read_sidecar(cfg.input)
        if found is None:
            out.append(cfg)
            continue
        path, data = found
        ns = argparse.Namespace(**vars(args))
        inline = None
        for key, value in data.items():
            dest = str(key).replace("-", "_")
            if str(key).startswith("_"):  # a comment
                continue
            if dest == "camera_file" and isinstance(value, dict):
                inline = _checked_camera_file(value, path)
                ns.camera_file = None
                continue
            action = actions.get(dest)
            if action is None:
                known = ", ".join(sorted(actions))
                msg = f"{path}: unknown option {key!r} in the log's sidecar; known: {known}"
                raise InputError(msg)
            converted = _value(action, value, path, str(key))
            if dest in _PATHS and isinstance(converted, Path):
                converted = (path.parent / converted).resolve()  # relative to the sidecar, not to where pedlog runs
            setattr(ns, dest, converted)
            if dest == "verifier" and value is not None:
                ns.no_verifier = False
            elif dest == "no_verifier" and value:
                ns.verifier = None
        options = per_log_config(ns)
        for name in _PATHS:  # the command line's, absolute as in the batch's template (every worker finds them)
            if isinstance(options.get(name), Path):
                options[name] = options[name].resolve()
        options["override_mounting"] = bool(ns.override_mounting)
        options.pop("force", None)
        out.append(replace(cfg, **options, camera_file_data=inline, sidecar=path))
    return out


def _value(action: argparse.Action, value: Any, path: Path, key: str) -> Any:
    """Check one sidecar value as its flag's parser would, and return it converted."""
    if value is None:
        return action.default
    flag = action.option_strings[-1] if action.option_strings else key
    try:
        if action.nargs == 0:  # a switch
            if not isinstance(value, bool):
                msg = f"expected true or false, got {value!r}"
                raise argparse.ArgumentTypeError(msg)
            return value
        if action.nargs in ("+", "*"):
            items = value if isinstance(value, list) else [value]
            return [_one(action, v) for v in items]
        return _one(action, value)
    except (argparse.ArgumentTypeError, ValueError, TypeError) as err:
        msg = f"{path}: {key} (as {flag}): {err}; fix the log's sidecar"
        raise InputError(msg) from err


def _one(action: argparse.Action, value: Any) -> Any:
    """Convert one scalar as argparse would convert its text."""
    if isinstance(value, (bool, dict, list)) or value is None:
        msg = f"expected a {'number' if action.type not in (None, str, Path) else 'string'}, got {value!r}"
        raise argparse.ArgumentTypeError(msg)
    converted = action.type(str(value)) if action.type is not None else str(value)
    if action.choices is not None and converted not in action.choices:
        msg = f"expected one of {', '.join(map(str, action.choices))}, got {value!r}"
        raise argparse.ArgumentTypeError(msg)
    return converted


def _checked_camera_file(data: dict[str, Any], path: Path) -> dict[str, Any]:
    """Check an inline camera file before any log runs; return it unchanged."""
    from pedlog.perception.mounting import camera_file_from

    try:
        camera_file_from(data, str(path))
    except CalibrationError as err:
        msg = f"{err}; fix the log's sidecar"
        raise InputError(msg) from err
    return data


__all__ = ["add_override_mounting", "apply_sidecars"]
