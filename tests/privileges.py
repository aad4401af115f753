"""Real permission refusals for tests that CI runs as root: a forked child that drops to uid 65534, else a faked one.

Root reads and writes whatever the file modes say, so a test of "permission denied" needs another user. The child is
forked rather than started afresh because a new interpreter may be out of the unprivileged user's reach (pyenv's under
a 0700 /root); the fork runs the code the parent already loaded. The child reports what it raised, and `unprivileged`
raises the same class with the same message in the parent, so the tests use `pytest.raises(..., match=...)` as usual.

`how()` says which refusal this machine gives:
- "nobody": running as root, a forked child can drop to uid/gid 65534 (the kernel refuses it);
- "self": not root, and the kernel refuses this user a file with mode 0 (the mode alone does it);
- "fake": neither (root that may not drop privileges, or a user the modes do not bind): `refuse` makes the opening
  calls raise the PermissionError the kernel would, for the paths the test names.
"""

from __future__ import annotations

import builtins
import contextlib
import errno
import functools
import importlib
import io
import json
import os
import shutil
import stat
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

NOBODY = 65534
_CHILD_FAILED = 70  # the child could not drop privileges or report back


def _run_in_child_as_nobody(func: Callable[[], object]) -> dict[str, str] | None:
    """Fork, drop to uid/gid 65534 in the child, call func there; return what it raised (None if nothing)."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: never returns into pytest, leaves by os._exit so no parent state is flushed twice
        status = _CHILD_FAILED
        try:
            os.close(r)
            os.setgroups([])
            os.setgid(NOBODY)
            os.setuid(NOBODY)
            if (os.getuid(), os.geteuid(), os.getgid(), os.getegid()) != (NOBODY,) * 4:
                os._exit(_CHILD_FAILED)
            try:
                func()
                report: dict[str, str] = {}
            except BaseException as err:  # reported to the parent, which raises it there
                report = {"module": type(err).__module__, "name": type(err).__qualname__, "message": str(err)}
            os.write(w, json.dumps(report).encode())
            status = 0
        finally:
            os._exit(status)
    os.close(w)
    with os.fdopen(r, "rb") as f:
        data = f.read()
    _, wait_status = os.waitpid(pid, 0)
    code = os.waitstatus_to_exitcode(wait_status)
    if code != 0 or not data:
        msg = f"the child running as uid {NOBODY} failed (exit status {code}) before it could report"
        raise AssertionError(msg)
    report = json.loads(data)
    return report or None


@functools.cache
def how() -> str:
    """Return how this machine refuses a test's process: "nobody", "self" or "fake" (see the module's docstring)."""
    if os.geteuid() == 0:
        try:
            got = _run_in_child_as_nobody(lambda: None)
        except (OSError, AssertionError):  # a container that forbids setuid: fall back to the fake refusal
            return "fake"
        return "nobody" if got is None else "fake"
    with tempfile.TemporaryDirectory() as d:
        probe = Path(d) / "probe"
        probe.write_bytes(b"x")
        probe.chmod(0)
        try:
            probe.read_bytes()
        except PermissionError:
            return "self"
        return "fake"


def unprivileged(func: Callable[[], object]) -> None:
    """Call func as an unprivileged user (a child as uid 65534 when root); raise here whatever it raised."""
    if how() != "nobody":
        func()
        return
    report = _run_in_child_as_nobody(func)
    if report is None:
        return
    cls = getattr(importlib.import_module(report["module"]), report["name"])
    raise cls(report["message"])


@contextlib.contextmanager
def shared_dir() -> Iterator[Path]:
    """Yield a fresh folder uid 65534 can reach and list but not write (pytest's tmp_path sits under a 0700 folder)."""
    root = Path(tempfile.mkdtemp(prefix="pedlog-perm-"))
    try:
        root.chmod(0o755)
        if how() == "nobody":
            blocked = [str(p) for p in (root, *root.parents) if not p.stat().st_mode & stat.S_IXOTH]
            assert not blocked, f"uid {NOBODY} cannot reach {root}: no search permission on {blocked}"
        yield root
    finally:
        shutil.rmtree(root)


def refuse(monkeypatch: pytest.MonkeyPatch, denied: Callable[[Path], bool]) -> None:
    """Make open / os.open raise PermissionError (EACCES), and os.access say no, for the paths `denied` names."""
    real_open, real_io_open, real_os_open, real_access = builtins.open, io.open, os.open, os.access

    def check(file: object) -> None:
        if isinstance(file, (str, os.PathLike)) and denied(Path(os.fsdecode(file)).absolute()):
            raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), os.fsdecode(file))

    def fake_open(file, *args, **kwargs):  # the signature of builtins.open
        check(file)
        return real_open(file, *args, **kwargs)

    def fake_io_open(file, *args, **kwargs):  # Path.open goes through io.open
        check(file)
        return real_io_open(file, *args, **kwargs)

    def fake_os_open(path, *args, **kwargs):
        check(path)
        return real_os_open(path, *args, **kwargs)

    def fake_access(path, mode, *args, **kwargs):  # the checks ask before anything is opened
        if mode & (os.R_OK | os.W_OK) and isinstance(path, (str, os.PathLike)) and denied(Path(os.fsdecode(path)).absolute()):
            return False
        return real_access(path, mode, *args, **kwargs)

    monkeypatch.setattr(builtins, "open", fake_open)
    monkeypatch.setattr(io, "open", fake_io_open)
    monkeypatch.setattr(os, "open", fake_os_open)
    monkeypatch.setattr(os, "access", fake_access)
