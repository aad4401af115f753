"""Rules for the files pedlog reads and writes: which paths are refused, and the locked temporary file beside each output.

One rule for every file pedlog writes (the output log, the .rrd, the summary JSON, exports), in check_outputs(): never
an input or another output of the same run (by inode, through symlinks and hard links), never anything but a regular
file, an existing file only with force, never into a missing folder, never a name another pedlog run is writing. Each
output is written under `.NAME.pedlog-tmp` beside it (TempFile), which is created and locked (flock) by the one run
that writes it and held until it is renamed onto the name or removed: a second run on the same name refuses in one
line instead of taking that file over, and a temporary file whose lock is free was left by a run that was killed.

Shared by the output log (pedlog.io.sink), the rerun recording (pedlog.review.viz), the exports and the CLI; stdlib only,
so that the rerun process (pedlog.review.viz_process) can check and name its file without importing the MCAP machinery.
"""

from __future__ import annotations

import contextlib
import errno
import os
import stat
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Self

from pedlog.errors import InputError, OutputError

try:
    import fcntl
except ImportError:  # not POSIX: nothing to lock with; the rest of the rules still hold
    fcntl = None

TEMP_SUFFIX = ".pedlog-tmp"
_TAKE_TRIES = 8  # a temporary file that is renamed away under us again and again: give up rather than spin

PathLike = str | os.PathLike[str]


def temp_path_for(path: PathLike) -> Path:
    """Return the temporary file an output is written to before it is renamed: `.NAME.pedlog-tmp` beside it."""
    p = Path(path)
    return p.with_name(f".{p.name}{TEMP_SUFFIX}")


def file_kind(mode: int) -> str | None:
    """Name what a stat mode is when it is not a regular file ("a FIFO", "a character device", ...); None if it is."""
    for test, name in (
        (stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"), (stat.S_ISLNK, "a symbolic link"),
    ):
        if test(mode):
            return name
    return None if stat.S_ISREG(mode) else "not a regular file"


def check_input_path(path: PathLike) -> None:
    """Raise InputError for an input that is a FIFO, socket or device, before anything opens it (a FIFO would block)."""
    p = Path(path)
    try:
        mode = os.stat(p).st_mode
    except OSError:
        return  # missing or unreadable: the reader says so when it opens the file
    if stat.S_ISREG(mode) or stat.S_ISDIR(mode):
        return  # a folder gets the reader's own message (a rosbag2 folder holds an .mcap)
    msg = f"{p}: is {file_kind(mode)}, not a regular file; give pedlog the .mcap file itself (it reads a log more than once)"
    raise InputError(msg)


def check_outputs(outputs: Mapping[str, PathLike | None], inputs: Sequence[PathLike], *, force: bool) -> None:
    """Raise OutputError unless every output of a run may be written; call it once, with all of them, before any work.

    `outputs` maps what each one is ("output log", "rerun recording", "summary JSON", "export") to its path (None:
    not written this run), in the order they are reported; `inputs` are the files the run reads.
    """
    ins = [Path(i) for i in inputs]
    seen: list[tuple[str, Path]] = []
    for what, path in outputs.items():
        if path is None:
            continue
        p = Path(path)
        _check_one(p, what, ins, force=force)
        for other_what, other in seen:
            # Either way round: one's final name is the other's, or the other's temporary file.
            if _same(p, other) or _same(p, temp_path_for(other)) or _same(temp_path_for(p), other):
                msg = f"{p}: is also the {other_what}; give the {what} a path of its own"
                raise OutputError(msg)
        seen.append((what, p))


def check_output_path(path: PathLike, *, force: bool, input_path: PathLike | None = None, what: str) -> None:
    """Raise OutputError for one output path that check_outputs() refuses (see there); `what` names it in the message."""
    check_outputs({what: path}, [] if input_path is None else [input_path], force=force)


def _check_one(p: Path, what: str, inputs: list[Path], *, force: bool) -> None:
    """Apply the rules to one output, in the order its messages should win."""
    if p.is_dir():
        msg = f"{p}: is a directory; give a file name for the {what}"
        raise OutputError(msg)
    tmp = temp_path_for(p)
    for inp in inputs:
        if _same(p, inp):
            msg = f"{p}: is the input log itself; give a different path for the {what} (pedlog never modifies its input)"
            raise OutputError(msg)
        # The temporary file is truncated when writing starts: an input under (or hard-linked to) that name would go.
        if _same_entry(tmp, inp) or (not tmp.is_symlink() and _same(tmp, inp)):
            msg = f"{inp}: is the temporary file name of the {what} {p.name}; give another output path"
            raise OutputError(msg)
    try:
        mode = os.stat(p).st_mode  # through a symlink: its target is what the user means
    except OSError:
        mode = None
    if mode is not None and not stat.S_ISREG(mode):
        msg = f"{p}: is {file_kind(mode)}, not a regular file; give a file path for the {what} (pedlog never replaces one)"
        raise OutputError(msg)
    if not p.parent.is_dir():
        msg = f"{p}: folder {p.parent} does not exist; create it or choose another path for the {what}"
        raise OutputError(msg)
    if not os.access(p.parent, os.W_OK | os.X_OK):
        msg = f"{p}: folder {p.parent} is not writable; choose another path for the {what}"
        raise OutputError(msg)
    if (p.exists() or p.is_symlink()) and not force:
        msg = f"{p}: {what} exists; pass --force to overwrite it"
        raise OutputError(msg)
    if _locked_by_another(tmp):
        raise OutputError(_busy(p, what))


def same_file(a: PathLike, b: PathLike) -> bool:
    """Say whether two paths name the same file (through symlinks and hard links too)."""
    return _same(Path(a), Path(b))


def _same(a: Path, b: Path) -> bool:
    try:
        if a.exists() and b.exists():
            return os.path.samefile(a, b)  # stat only: a FIFO is never opened here
    except OSError:
        pass
    return a.resolve() == b.resolve()


def _same_entry(a: Path, b: Path) -> bool:
    """Say whether two paths are the same name in the same folder (the link itself, not what it points to)."""
    try:
        return a.parent.resolve() / a.name == b.parent.resolve() / b.name
    except OSError:
        return False


def _busy(p: Path, what: str) -> str:
    return f"another pedlog run is writing {p}; wait for it to finish or choose another path for the {what}"


def _locked_by_another(tmp: Path) -> bool:
    """Say whether a live run holds the lock on this temporary file (a look only: the lock is not kept)."""
    if fcntl is None:
        return False
    try:
        if not stat.S_ISREG(os.lstat(tmp).st_mode):
            return False  # TempFile says what is in the way, with its own message
        fd = os.open(tmp, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    except OSError:
        return False  # no locks on this filesystem: TempFile.take() says so
    finally:
        os.close(fd)  # releases the shared lock, if taken
    return False


class TempFile:
    """The temporary file one output is written to, locked by this run from take() until commit() or discard().

    take() creates `.NAME.pedlog-tmp` (or takes over, emptied, one whose lock is free: a killed run's, named in
    `stale`) and locks it; another run's take() on the same name then raises "another pedlog run is writing". The
    rename in commit() and the removal in discard() happen while the lock is held, so whoever takes the lock next
    finds the name free or truly stale. Writers use `fd` (or reopen `temp` by name, as rerun's file sink does).
    """

    def __init__(self, path: PathLike, what: str) -> None:
        self.path = Path(path)
        self.temp = temp_path_for(self.path)
        self.what = what
        self.fd: int | None = None
        self.stale: Path | None = None  # a killed run's temporary file that take() emptied and took over

    def take(self) -> int:
        """Create and lock the temporary file; return its descriptor. OSError for the system's refusals."""
        try:
            for _ in range(_TAKE_TRIES):
                if self._try_take():
                    assert self.fd is not None
                    return self.fd
        except BaseException:
            if self.fd is None:
                self._sweep()
            raise
        msg = f"{self.temp}: kept being replaced while pedlog tried to take it; is another program writing there?"
        raise OutputError(msg)

    def _sweep(self) -> None:
        """Remove the file an interrupted take() may have created before it held it, unless a live run holds it.

        A stop signal raises between any two steps, also just after the file was created and before its descriptor
        was kept; the file is then unlocked (its descriptor, if lost, holds no lock), and is removed here.
        """
        if fcntl is None:
            return
        with contextlib.suppress(OSError):
            fd = os.open(self.temp, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # BlockingIOError: a live run's; it stays
                now, mine = os.lstat(self.temp), os.fstat(fd)
                if (now.st_dev, now.st_ino) == (mine.st_dev, mine.st_ino):
                    self.temp.unlink()  # while locked: no other run can be taking this very file meanwhile
            finally:
                os.close(fd)

    def _try_take(self) -> bool:
        """One attempt: True once self.fd is the locked file, False when the name changed under us (try again)."""
        try:
            before = os.lstat(self.temp)
        except FileNotFoundError:
            before = None
        if before is not None and stat.S_ISLNK(before.st_mode):
            # Only the link goes (never what it points to); the old code removed it as stale too.
            with contextlib.suppress(FileNotFoundError):
                self.temp.unlink()
            self.stale = self.temp
            return False
        if before is not None and not stat.S_ISREG(before.st_mode):
            msg = (f"{self.temp}: is {file_kind(before.st_mode)}, in the way of the {self.what}'s temporary file; "
                   f"remove it or choose another path")
            raise OutputError(msg)
        flags = os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC
        try:
            fd = os.open(self.temp, flags | (os.O_EXCL if before is None else 0), 0o666)
        except FileExistsError:
            return False  # created since we looked
        except OSError as err:
            if err.errno == errno.ELOOP:
                return False  # a symlink appeared under the name since we looked; the next look removes it
            raise
        try:
            self._lock(fd)
            now = os.lstat(self.temp)
            mine = os.fstat(fd)
            if (now.st_dev, now.st_ino) != (mine.st_dev, mine.st_ino) or not stat.S_ISREG(mine.st_mode):
                # The name is another file now (a newer run's), or something else appeared under it between the
                # look and the open (the next look says what): look again.
                os.close(fd)
                return False
            if before is not None:
                # Its lock was free: the run that wrote it is gone. Emptied, not unlinked, so that the name stays ours.
                os.ftruncate(fd, 0)
                self.stale = self.temp
            self.fd = fd  # kept before returning: from here on discard() removes the file, whatever interrupts
            return True
        except FileNotFoundError:
            os.close(fd)
            return False  # renamed onto its output or removed by the run that held it: the name is free now
        except BaseException:
            os.close(fd)
            raise

    def _lock(self, fd: int) -> None:
        if fcntl is None:
            return
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise OutputError(_busy(self.path, self.what)) from None
        except OSError as err:
            msg = (f"{self.temp}: cannot lock the {self.what}'s temporary file ({err.strerror or err}); "
                   f"write to a filesystem that supports file locks")
            raise OutputError(msg) from err

    def commit(self) -> None:
        """Fsync the temporary file and rename it onto the output name, then release it; on failure discard it and raise."""
        if self.fd is None:
            return
        try:
            os.fsync(self.fd)
            try:
                mode = os.lstat(self.path).st_mode
            except FileNotFoundError:
                mode = None
            if mode is not None and not (stat.S_ISREG(mode) or stat.S_ISLNK(mode)):
                # Checked before the run; something put a FIFO or device there since. The rename would replace it.
                msg = f"{self.path}: became {file_kind(mode)} while pedlog was writing; the {self.what} is not written"
                raise OutputError(msg)
            os.replace(self.temp, self.path)
        except BaseException:
            self.discard()  # nothing is left under either name
            raise
        fsync_dir(self.path.parent)
        self._release()

    def discard(self) -> None:
        """Remove the temporary file (if this run holds it) and release it; never raises for the file system."""
        if self.fd is None:
            return
        with contextlib.suppress(OSError):  # best effort: the next run finds it unlocked and takes it over
            self.temp.unlink()
        self._release()

    def _release(self) -> None:
        fd, self.fd = self.fd, None
        if fd is not None:
            with contextlib.suppress(OSError):
                os.close(fd)  # closing the last descriptor releases the lock


def write_atomic(path: PathLike, data: bytes | str, *, what: str) -> None:
    """Write a small file whole (the summary JSON): into its locked temporary file, fsync, rename onto `path`.

    The path's rules are check_outputs()'s, checked before the run; this only writes. OutputError names the file.
    """
    tf = TempFile(path, what)
    raw = data.encode() if isinstance(data, str) else bytes(data)
    try:
        fd = tf.take()
        view = memoryview(raw)
        while view:
            view = view[os.write(fd, view):]
        tf.commit()
    except OSError as err:
        tf.discard()
        msg = f"{tf.path}: cannot write the {what} ({err.strerror or err}); free disk space or choose another path"
        raise OutputError(msg) from err
    except BaseException:
        tf.discard()
        raise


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


__all__ = [
    "TEMP_SUFFIX", "KeptOnCleanExit", "TempFile", "check_input_path", "check_output_path", "check_outputs",
    "file_kind", "fsync_dir", "same_file", "temp_path_for", "write_atomic",
]
