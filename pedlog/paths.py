"""Rules for the files pedlog writes: temporary names beside them, and which output paths are refused.

Shared by the output log (pedlog.io.sink) and the rerun recording (pedlog.review.viz); stdlib only, so that the
rerun process (pedlog.review.viz_process) can check and name its file without importing the MCAP machinery.
"""

from __future__ import annotations

import os
from pathlib import Path
from types import TracebackType
from typing import Self

from pedlog.errors import OutputError

TEMP_SUFFIX = ".pedlog-tmp"


def temp_path_for(path: str | os.PathLike[str]) -> Path:
    """Return the temporary file an output is written to before it is renamed: `.NAME.pedlog-tmp` beside it."""
    p = Path(path)
    return p.with_name(f".{p.name}{TEMP_SUFFIX}")


def check_output_path(
    path: str | os.PathLike[str], *, force: bool, input_path: str | os.PathLike[str] | None = None, what: str
) -> None:
    """Raise OutputError for an output path that is the input, a folder, inside a missing folder, or exists unforced.

    `what` names the output in the message ("output log", "rerun recording").
    """
    p = Path(path)
    if p.is_dir():
        msg = f"{p}: is a directory; give a file name for the {what}"
        raise OutputError(msg)
    if input_path is not None and same_file(p, Path(input_path)):
        msg = f"{p}: is the input log itself; give a different path for the {what} (pedlog never modifies its input)"
        raise OutputError(msg)
    if not p.parent.is_dir():
        msg = f"{p}: folder {p.parent} does not exist; create it or choose another path for the {what}"
        raise OutputError(msg)
    if (p.exists() or p.is_symlink()) and not force:
        msg = f"{p}: {what} exists; pass --force to overwrite it"
        raise OutputError(msg)


def same_file(a: Path, b: Path) -> bool:
    """Say whether two paths name the same file (through symlinks and hard links too)."""
    try:
        if a.exists() and b.exists():
            return os.path.samefile(a, b)
    except OSError:
        pass
    return a.resolve() == b.resolve()


def fsync_dir(folder: Path) -> None:
    """Make a rename durable (POSIX); ignored where folders cannot be opened."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass  # some filesystems refuse fsync on a folder; the rename itself already happened
    finally:
        os.close(fd)


class KeptOnCleanExit:
    """An output used in a `with` block: kept (close()) when the block ends cleanly, discarded (abort()) otherwise.

    Any exception counts, KeyboardInterrupt included: no partial output is left behind under its name.
    Subclasses define close() and abort(); OutputLog also opens itself on entry.
    """

    def close(self) -> None:
        raise NotImplementedError

    def abort(self) -> None:
        raise NotImplementedError

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()
