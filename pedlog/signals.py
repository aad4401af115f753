"""The stop signals (SIGINT, SIGTERM, SIGHUP) as one exception, so that each of them unwinds like Ctrl-C.

`timeout`, containers and service managers stop a process with SIGTERM, and a closed terminal sends SIGHUP; Python's
default for both is to die where it stands, leaving a full-size temporary output behind. install() makes each of them
raise Interrupted, a KeyboardInterrupt, in the main thread: every output in a `with` block
(pedlog.paths.KeptOnCleanExit) then discards its temporary file on the way out, and the CLI turns the exception into one
line and the exit status 128 + the signal's number (SIGINT 130, SIGHUP 129, SIGTERM 143), which is also what a shell
reports for a process killed by that signal.

Only the first signal raises. Later ones, while the first unwinds, are noted and otherwise ignored, so that a second
Ctrl-C cannot cut the removal of the temporary files short (SIGKILL still stops the process at once, and the next run
removes what it left). The first signal is remembered (received()) because its exception does not always arrive as
itself: an interrupt inside a C extension's initialisation comes out as that extension's ImportError (onnxruntime's
"initialization failed"), and pedlog's own code may wrap that again.

A base module (the standard library only), so that the CLI can install the handlers before anything heavy is imported,
and batch's worker processes can use them too.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from types import FrameType
from typing import Any, NoReturn

# SIGINT first: once SIGHUP and SIGTERM are caught, so is SIGINT (a test reads the caught set from /proc).
STOP_SIGNALS: tuple[signal.Signals, ...] = tuple(
    s for s in (signal.SIGINT, getattr(signal, "SIGHUP", None), signal.SIGTERM) if s is not None
)

Handler = Callable[[int, FrameType | None], Any]


class Interrupted(KeyboardInterrupt):
    """A stop signal arrived; `exit_code` is 128 + its number, as a shell reports a process that signal killed."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum

    @property
    def exit_code(self) -> int:
        """Return the exit status for this signal."""
        return exit_code(self.signum)

    def __str__(self) -> str:
        return f"interrupted by {signal_name(self.signum)}"


class _State:
    """What the handler must know; module-level because a signal handler can reach nothing else.

    A plain class, not a dataclass: dataclasses imports inspect, a tenth of a second before the handlers are in place.
    """

    def __init__(self) -> None:
        self.received: int | None = None  # the first stop signal since install()
        self.raised = False  # Interrupted was raised for it (later signals are then only noted)
        self.held = 0  # depth of held() blocks: signals inside are noted and raised when the outermost ends
        self.redelivered = 0  # how often an Interrupted lost in a finaliser was sent again
        self.previous_hook: Callable[[Any], object] | None = None  # sys.unraisablehook before install()


_state = _State()


def signal_name(signum: int) -> str:
    """Return a signal's name ("SIGTERM"), or "signal N" for a number without one."""
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


def exit_code(signum: int) -> int:
    """Return the exit status of a process stopped by this signal: 128 + its number."""
    return 128 + int(signum)


def received() -> int | None:
    """Return the first stop signal received since install(), or None."""
    return _state.received


def note(signum: int) -> bool:
    """Record a stop signal; return True if it is the first since install()."""
    if _state.received is None:
        _state.received = int(signum)
        return True
    return False


def stop(signum: int, _frame: FrameType | None = None) -> None:
    """Handle a stop signal (install()'s default): raise Interrupted for the first one, unless inside held()."""
    note(signum)
    if _state.held or _state.raised:
        return
    _state.raised = True
    raise Interrupted(_state.received or signum)


def install(handler: Handler | None = None) -> None:
    """Make every stop signal call `handler` (default: stop()) and forget any signal received before.

    Only the main thread can set signal handlers; called from another thread, this does nothing.
    """
    if threading.current_thread() is not threading.main_thread():
        return
    _state.received, _state.raised, _state.held, _state.redelivered = None, False, 0, 0
    for s in STOP_SIGNALS:
        signal.signal(s, handler or stop)
    if sys.unraisablehook is not _unraisable:
        _state.previous_hook = sys.unraisablehook
        sys.unraisablehook = _unraisable


def _unraisable(info: Any) -> None:
    """Send a stop signal again whose Interrupted a finaliser (a __del__, an atexit callback) swallowed.

    The handler runs wherever the main thread is, a __del__ included, and an exception there is only printed: the run
    would go on with its stop signal spent. So the handler is re-armed and the signal sent again, a moment later from
    a timer thread (from here, the handler would run inside this hook and be lost the same way); a few times at
    most, so that a process that ends in finalisers cannot loop.
    """
    if not isinstance(info.exc_value, Interrupted):
        (_state.previous_hook or sys.__unraisablehook__)(info)
        return
    _state.raised = False
    if _state.redelivered < 3 and os.name == "posix" and not sys.is_finalizing():
        _state.redelivered += 1
        # os.kill, not raise_signal: the process, not this timer thread (which may have the signals blocked), gets it.
        timer = threading.Timer(0.05, os.kill, (os.getpid(), info.exc_value.signum))
        timer.daemon = True
        with contextlib.suppress(RuntimeError):  # no new threads at interpreter shutdown: the process is ending
            timer.start()


@contextlib.contextmanager
def held(*, release: bool = True) -> Iterator[None]:
    """Hold the stop signals for the block (main thread): the first one that arrives is raised when the block ends.

    With release=False it is only noted (received() tells): for work that a stop would only cut short, such as the
    report of a run whose outputs are complete.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _state.held += 1
    try:
        yield
    finally:
        _state.held -= 1
        if release and not _state.held and _state.received is not None and not _state.raised:
            _state.raised = True
            raise Interrupted(_state.received)


@contextlib.contextmanager
def blocked() -> Iterator[None]:
    """Block the stop signals in this thread for the block; child processes started inside start with them blocked.

    A child inherits the mask across exec, so a signal sent to it before its handlers are installed waits, pending,
    instead of killing it or printing a KeyboardInterrupt traceback; the child calls unblock() once install() is done.
    Signals sent to this process meanwhile are delivered to a thread that does not block them (or when the block
    ends). Where the platform has no signal masks, nothing is blocked.
    """
    if not hasattr(signal, "pthread_sigmask"):
        yield
        return
    before = signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, before)


def unblock() -> None:
    """Unblock the stop signals in this thread (a child started inside blocked(), once its handlers are installed)."""
    if hasattr(signal, "pthread_sigmask"):
        signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)


def exit_at_once(status: int) -> NoReturn:
    """Flush stdout and stderr, then end the process with `status` without the interpreter's finalisation.

    For a process whose work is settled (every output written or removed): the finalisers it skips are the
    interpreter's and the libraries' own (pedlog.cli.entry after a stop signal, the rerun process after its .rrd).
    """
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(OSError, ValueError):  # a closed pipe or stream: nothing more to say there
            stream.flush()
    os._exit(status)
