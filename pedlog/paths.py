"""Rules for the files pedlog reads and writes: which paths are refused, the lock on each output's name, and the
temporary file each output is written to.

One rule for every file pedlog writes (the output log, the .rrd, the summary JSON, exports), in check_outputs(): never
an input or another output of the same run (by inode, through symlinks and hard links), never anything but a regular
file, an existing file only with force, never into a missing folder.

Two runs on one output: the run that writes an output holds an advisory lock (flock) on `.NAME.pedlog-lock` beside it
for its whole life (hold_outputs(), taken before any work, and again by each writer: the locks are reentrant within a
process). A second run on the same name finds it locked and refuses in one line before it does anything. A lock file,
not the output itself: the output may not exist yet and is replaced by a rename (a new inode, a lock that would not
carry over), and a lock on the folder would serialise every output in it. The lock file is removed when the lock is
released; whoever takes a lock checks, once it holds it, that the name still names the file it locked, and tries again
if a releasing run removed it meanwhile (the usual lock-file race).

Each writer writes to a name of its own, `.NAME.<pid>-<random>.pedlog-tmp` (TempFile), which it also locks, and renames
it onto NAME when complete: nothing but a complete, fsynced file is ever under NAME. A temporary file of NAME is stale
when its writer is gone: the name's lock was free when this run took it, and the file's own lock is free (a rerun child
that outlived a killed parent still holds its own). Only those are removed (and reported), by the run that took the
name's lock.

Shared by the output log (pedlog.io.sink), the rerun recording (pedlog.review.viz), the exports and the CLI; stdlib only,
so that the rerun process (pedlog.review.viz_process) can check and name its file without importing the MCAP machinery.
"""

from __future__ import annotations

import contextlib
import errno
import os
import re
import stat
import threading
import time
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
LOCK_SUFFIX = ".pedlog-lock"
_TAKE_TRIES = 8  # a name that is replaced under us again and again: give up rather than spin
_TEMP_TAG = r"\.\d+-[0-9a-f]+"  # what makes a temporary name unique: .<pid>-<random hex>; never a dot inside

PathLike = str | os.PathLike[str]


def lock_path_for(path: PathLike) -> Path:
    """Return the lock file that a run writing this output holds: `.NAME.pedlog-lock` beside it."""
    p = Path(path)
    return p.with_name(f".{p.name}{LOCK_SUFFIX}")


def new_temp_path(path: PathLike) -> Path:
    """Return a fresh temporary name for this output: `.NAME.<pid>-<random>.pedlog-tmp` beside it."""
    p = Path(path)
    return p.with_name(f".{p.name}.{os.getpid()}-{os.urandom(4).hex()}{TEMP_SUFFIX}")


def is_temp_of(candidate: PathLike, path: PathLike) -> bool:
    """Say whether a file name is one of this output's temporary names (any run's), by name alone."""
    c, p = Path(candidate), Path(path)
    return re.fullmatch(rf"\.{re.escape(p.name)}{_TEMP_TAG}{re.escape(TEMP_SUFFIX)}", c.name) is not None


def temp_paths_for(path: PathLike) -> list[Path]:
    """Return the temporary files of this output that exist now (any run's, live or stale), sorted by name."""
    p = Path(path)
    try:
        names = os.listdir(p.parent)
    except OSError:
        return []
    return sorted(p.with_name(n) for n in names if is_temp_of(n, p))


def aux_paths_for(path: PathLike) -> list[Path]:
    """Return this output's temporary files and its lock file, those that exist now: what a run leaves while it runs."""
    lock = lock_path_for(path)
    return temp_paths_for(path) + ([lock] if lock.exists() or lock.is_symlink() else [])


def remove_leftovers(path: PathLike, wait_s: float = 0.0) -> list[Path]:
    """Remove this output's temporary files and lock file whose locks are free (their runs are gone); return them.

    For a batch that has stopped its workers: one killed where it stood (Ray's forced cancel, or a local cluster shut
    down while the worker was still removing its files) leaves them behind. Its locks are free only once the kernel
    has reaped the process, a moment after the kill, so files still locked are tried again until `wait_s` has passed;
    any still locked then belong to a live run (a task on another node finishing its own clean-up) and stay.
    """
    deadline = time.monotonic() + wait_s
    removed: list[Path] = []
    while True:
        left = []
        for q in aux_paths_for(path):  # the temporary files, then the lock file
            (removed if _unlink_if_unlocked(q) else left).append(q)
        if not left or time.monotonic() >= deadline:
            return removed
        time.sleep(0.05)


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
    not written this run), in the order they are reported; `inputs` are the files the run reads. Whether another run
    is writing one of them is hold_outputs()'s to say (a look here could not be kept: the answer may change at once).
    """
    ins = [Path(i) for i in inputs]
    seen: list[tuple[str, Path]] = []
    for what, path in outputs.items():
        if path is None:
            continue
        p = Path(path)
        _check_one(p, what, ins, force=force)
        for other_what, other in seen:
            # Either way round: one's final name is the other's, or one of the other's temporary or lock names.
            if _same(p, other) or _is_aux_of(p, other) or _is_aux_of(other, p):
                msg = f"{p}: is also the {other_what}; give the {what} a path of its own"
                raise OutputError(msg)
        seen.append((what, p))


def check_output_path(path: PathLike, *, force: bool, input_path: PathLike | None = None, what: str) -> None:
    """Raise OutputError for one output path that check_outputs() refuses (see there); `what` names it in the message."""
    check_outputs({what: path}, [] if input_path is None else [input_path], force=force)


def _is_aux_of(candidate: Path, path: Path) -> bool:
    """Say whether `candidate` is, by name in the same folder, a temporary file or the lock file of output `path`."""
    try:
        if candidate.parent.resolve() != path.parent.resolve():
            return False
    except OSError:
        return False
    return candidate.name == lock_path_for(path).name or is_temp_of(candidate, path)


def _check_one(p: Path, what: str, inputs: list[Path], *, force: bool) -> None:
    """Apply the rules to one output, in the order its messages should win."""
    if p.is_dir():
        msg = f"{p}: is a directory; give a file name for the {what}"
        raise OutputError(msg)
    for inp in inputs:
        if _same(p, inp):
            msg = f"{p}: is the input log itself; give a different path for the {what} (pedlog never modifies its input)"
            raise OutputError(msg)
        # A stale temporary file of the output is removed, and the lock file is removed after the run: an input under
        # one of those names would go.
        if _is_aux_of(inp, p):
            msg = f"{inp}: is a temporary or lock file name of the {what} {p.name}; give another output path"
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


def _busy(p: Path, what: str) -> str:
    return f"another pedlog run is writing {p}; wait for it to finish or choose another path for the {what}"


def _same_inode(path: Path, fd: int) -> bool:
    """Say whether `path` (not followed) still names the file open as `fd`."""
    try:
        now = os.lstat(path)
    except OSError:
        return False
    mine = os.fstat(fd)
    return (now.st_dev, now.st_ino) == (mine.st_dev, mine.st_ino)


def _unlink_if_unlocked(path: Path) -> bool:
    """Remove a lock or temporary file whose lock is free (its holder is gone); True if it was removed.

    Locked first, then checked to be still the file under the name, then unlinked while locked: a run that takes the
    same file meanwhile is refused by the lock, and one that opened it just before finds the name gone and retries.
    Never a symlink or anything but a regular file: those pedlog never made.
    """
    if fcntl is None:
        return False
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError:
        return False
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            return False
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # BlockingIOError: its writer is alive; it stays
        if not _same_inode(path, fd):
            return False
        path.unlink()
        return True
    except OSError:
        return False
    finally:
        os.close(fd)  # releases the lock, if taken


class NameLock:
    """The lock one process holds on one output name; `removed`: the stale temporary files its taking removed.

    A plain class: dataclasses imports inspect, which the CLI's start-up (before the signal handlers) does without.
    """

    def __init__(self, path: Path, lock: Path, fd: int) -> None:
        self.path = path  # the output
        self.lock = lock  # its lock file
        self.fd = fd
        self.count = 1  # holders in this process (the CLI, the pipeline, each writer): released when the last lets go
        self.removed: list[Path] = []


_held: dict[Path, NameLock] = {}
_held_mutex = threading.Lock()


def _after_fork() -> None:
    """Forget the parent's locks in a forked child: the child did not take them and must not remove their files."""
    global _held_mutex  # noqa: PLW0603 - a mutex another thread held at the fork would stay locked forever
    _held.clear()
    _held_mutex = threading.Lock()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_after_fork)


def _key(path: Path) -> Path:
    return Path(os.path.realpath(path.parent)) / path.name


def hold(path: PathLike, what: str) -> NameLock:
    """Take (or, in this process, take once more) the lock on an output's name; OutputError if another run holds it.

    The first taking removes the name's stale temporary files (listed in `removed`). Give each back with release().
    OSError for the system's refusals (a read-only folder).
    """
    p = Path(path)
    key = _key(p)
    with _held_mutex:
        entry = _held.get(key)
        if entry is not None:
            entry.count += 1
            return entry
        entry = NameLock(p, lock_path_for(p), -1)
        # No call between the two stores: a stop signal (raised only where the interpreter checks, at calls and
        # loops) cannot fall between the lock taken and its entry kept, where nobody would remove its file.
        entry.fd = _take_lock(p, what)
        _held[key] = entry
    try:
        entry.removed = [t for t in temp_paths_for(p) if _unlink_if_unlocked(t)]
    except BaseException:
        release(entry)
        raise
    return entry


def release(entry: NameLock) -> None:
    """Give back one holding of a name's lock; the last one removes the lock file and unlocks it. Never raises."""
    with _held_mutex:
        entry.count -= 1
        if entry.count > 0:
            return
        _held.pop(_key(entry.path), None)
    try:
        _remove_lock_file(entry)
    except BaseException:
        _remove_lock_file(entry)  # a stop signal cut it short (only the first raises): the file must not stay
        raise
    finally:
        with contextlib.suppress(OSError):
            os.close(entry.fd)


def _remove_lock_file(entry: NameLock) -> None:
    with contextlib.suppress(OSError):
        if _same_inode(entry.lock, entry.fd):  # still ours under the name: removed while locked, then unlocked
            entry.lock.unlink()


def _take_lock(p: Path, what: str) -> int:
    """Open (creating it) and lock the name's lock file; return the descriptor that holds the lock."""
    lock = lock_path_for(p)
    if fcntl is None:
        return -1
    for _ in range(_TAKE_TRIES):
        fd = None
        try:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC, 0o666)
            mode = os.fstat(fd).st_mode
            if not stat.S_ISREG(mode):
                msg = f"{lock}: is {file_kind(mode)}, in the way of the {what}'s lock file; remove it or choose another path"
                raise OutputError(msg)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                raise OutputError(_busy(p, what)) from None
            except OSError as err:
                msg = (f"{lock}: cannot lock the {what}'s lock file ({err.strerror or err}); "
                       f"write to a filesystem that supports file locks")
                raise OutputError(msg) from err
            if _same_inode(lock, fd):
                return fd
            os.close(fd)  # a run that released it removed the file meanwhile: take the name's new one
            fd = None
        except OSError as err:
            if fd is not None:
                os.close(fd)
            if err.errno == errno.ELOOP:
                msg = f"{lock}: is a symbolic link, in the way of the {what}'s lock file; remove it or choose another path"
                raise OutputError(msg) from err
            raise  # the system's refusal (a read-only folder, a full disk): the writer names its file
        except BaseException:
            # A stop signal, or one of the refusals above: nothing of ours may stay. A lock file whose lock is free
            # belongs to nobody, whoever made it.
            if fd is not None:
                os.close(fd)
            _unlink_if_unlocked(lock)
            raise
    msg = f"{lock}: kept being replaced while pedlog tried to lock it; is another program writing there?"
    raise OutputError(msg)


class OutputLocks:
    """The locks on every output name of a run, held from entry until exit (hold_outputs())."""

    def __init__(self, outputs: Mapping[str, PathLike | None]) -> None:
        self._outputs = [(what, Path(p)) for what, p in outputs.items() if p is not None]
        self._entries: list[NameLock] = []

    @property
    def removed(self) -> list[Path]:
        """Return the stale temporary files (of killed runs) that taking these locks removed."""
        return [t for e in self._entries for t in e.removed]

    def __enter__(self) -> Self:
        try:
            for what, p in self._outputs:
                try:
                    self._entries.append(hold(p, what))
                except OSError as err:
                    msg = f"{p}: cannot write the {what} ({err.strerror or err}); check the folder or choose another path"
                    raise OutputError(msg) from err
        except BaseException:
            self.release()
            raise
        return self

    def release(self) -> None:
        """Give back every lock taken (the lock files go)."""
        while self._entries:
            release(self._entries.pop())

    def __exit__(self, *exc: object) -> None:
        self.release()


def hold_outputs(outputs: Mapping[str, PathLike | None]) -> OutputLocks:
    """Return a context that holds the lock on each output's name (None: not written) for its whole block.

    Use it right after check_outputs(), before any work: a second run on one of these names refuses in one line
    ("another pedlog run is writing X") and changes nothing.
    """
    return OutputLocks(outputs)


class TempFile:
    """The temporary file one output is written to: a name of this run's own, locked, until commit() or discard().

    take() takes the output name's lock (hold(); not with lock_name=False, for a child process whose parent holds it
    for it), then creates `.NAME.<pid>-<random>.pedlog-tmp` and locks it too, so that no other run takes it for stale.
    `stale` names a killed run's temporary file that taking the name's lock removed. commit() renames the file onto
    the name; discard() removes it; both give the name's lock back. Writers use `fd` (or reopen `temp` by name, as
    rerun's file sink does).
    """

    def __init__(self, path: PathLike, what: str, *, lock_name: bool = True) -> None:
        self.path = Path(path)
        self.temp = new_temp_path(self.path)
        self.what = what
        self.fd: int | None = None
        self.stale: Path | None = None
        self._lock_name = lock_name
        self._name: NameLock | None = None

    def take(self) -> int:
        """Lock the output's name, create and lock the temporary file; return its descriptor (OSError: the system refused)."""
        if self.fd is not None:
            return self.fd
        try:
            if self._lock_name and self._name is None:
                self._name = hold(self.path, self.what)
                self.stale = self._name.removed[0] if self._name.removed else None
            for _ in range(_TAKE_TRIES):
                if self._try_create():
                    assert self.fd is not None
                    return self.fd
                self.temp = new_temp_path(self.path)
        except BaseException:
            if self.fd is None:
                # A stop signal may raise just after the file was created and before its descriptor was kept: the
                # file is then unlocked (a lost descriptor holds no lock of its own) and is removed here.
                _unlink_if_unlocked(self.temp)
                self._give_back_name()
            raise
        self._give_back_name()
        msg = f"{self.temp}: kept being replaced while pedlog tried to create it; is another program writing there?"
        raise OutputError(msg)

    def _try_create(self) -> bool:
        """One attempt: True once self.fd is the new, locked file; False when the name was taken (try another)."""
        flags = os.O_RDWR | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC
        try:
            fd = os.open(self.temp, flags, 0o666)
        except FileExistsError:
            return False
        try:
            if fcntl is not None:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except BlockingIOError:
                    return False  # another process locked it at once (a sweep): it removes it
                except OSError as err:
                    msg = (f"{self.temp}: cannot lock the {self.what}'s temporary file ({err.strerror or err}); "
                           f"write to a filesystem that supports file locks")
                    raise OutputError(msg) from err
            if not _same_inode(self.temp, fd):
                return False  # replaced between the open and the lock: not ours any more
            self.fd = fd  # kept before returning: from here on discard() removes the file, whatever interrupts
            return True
        finally:
            if self.fd != fd:  # not kept (a refusal, a stop signal): nothing of this attempt stays
                with contextlib.suppress(OSError):
                    if _same_inode(self.temp, fd):
                        self.temp.unlink()
                os.close(fd)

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
            self._give_back_name()
            return
        with contextlib.suppress(OSError):  # best effort: the next run finds it unlocked and removes it
            if _same_inode(self.temp, self.fd):
                self.temp.unlink()
        self._release()

    def _release(self) -> None:
        fd, self.fd = self.fd, None
        if fd is not None:
            with contextlib.suppress(OSError):
                os.close(fd)  # closing the last descriptor releases the lock
        self._give_back_name()

    def _give_back_name(self) -> None:
        name, self._name = self._name, None
        if name is not None:
            release(name)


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
    "LOCK_SUFFIX", "TEMP_SUFFIX", "KeptOnCleanExit", "NameLock", "OutputLocks", "TempFile", "aux_paths_for",
    "check_input_path",
    "check_output_path", "check_outputs", "file_kind", "fsync_dir", "hold", "hold_outputs", "is_temp_of",
    "lock_path_for", "new_temp_path", "release", "remove_leftovers", "same_file", "temp_paths_for", "write_atomic",
]
