"""Stopping pedlog with SIGTERM, SIGHUP or SIGINT, at any moment: one line, 128 + the signal, nothing left behind.

`timeout`, containers and service managers stop a process with SIGTERM, a closed terminal sends SIGHUP, Ctrl-C SIGINT.
Each test starts the real command (`python -m pedlog`), waits for a condition that places the signal at a known stage
(pedlog's handlers installed, numpy or onnxruntime being imported, the temporary output open, the batch's workers
starting), sends it, and checks the exit status, the single line on stderr, the absence of any traceback, and that the
output folder holds neither an output nor a temporary file. Conditions are read from /proc (Linux).

Before pedlog's first line runs, Python's own start-up is under Python's defaults (SIGTERM and SIGHUP end the process
at once, with nothing yet written; SIGINT can print Python's own KeyboardInterrupt): "started" here means pedlog's
handlers are in place, read from the set of signals the process catches.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from logmakers import write_gradient_log
from pedlog import signals
from pedlog.paths import lock_path_for, temp_paths_for
from pedlog.types import CameraModel, Transform

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads the process's state from /proc")

W, H, N = 320, 240, 300
CAM = CameraModel(W, H, 260.0, 260.0, 159.5, 119.5, "plumb_bob", (0.0,) * 5, "cam_optical")
TF = Transform("base_footprint", "cam_optical", (1.0, 0.0, 1.5), (-0.5, 0.5, -0.5, 0.5))
DEADLINE_S = 300.0  # how long a condition may take before the test fails (a loaded machine is slow, never this slow)


@pytest.fixture(autouse=True)
def _signals_left_as_found() -> Iterator[None]:
    """Give later tests this process's signal state as it was: some tests here take signals in-process, and a stop
    noted in pedlog.signals made the next in-process batch report its logs 'interrupted' (test_batch.py, run after
    this file)."""
    handlers = {s: signal.getsignal(s) for s in signals.STOP_SIGNALS}
    hook = sys.unraisablehook
    yield
    st = signals._state
    st.received, st.raised, st.held, st.redelivered, st.previous_hook = None, False, 0, 0, None
    for s, h in handlers.items():
        signal.signal(s, h)
    sys.unraisablehook = hook


def write_long_log(path: Path) -> Path:
    """Write 300 JPEG frames of 320x240: seconds of work at the least, so a signal always finds the run going on."""
    return write_gradient_log(path, N, CAM, TF, step=7)


@pytest.fixture(scope="module")
def long_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One long log for every `pedlog run` test."""
    return write_long_log(tmp_path_factory.mktemp("signals") / "long.mcap")


@pytest.fixture(scope="module")
def two_logs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder of two long logs, for `pedlog batch`."""
    folder = tmp_path_factory.mktemp("signals_batch")
    for name in ("a", "b"):
        write_long_log(folder / f"{name}.mcap")
    return folder


def sha(path: Path) -> str:
    """Return a file's sha256."""
    return hashlib.sha256(path.read_bytes()).hexdigest()


_started: list[subprocess.Popen[str]] = []


def pedlog(*argv: str | Path) -> subprocess.Popen[str]:
    """Start `python -m pedlog ARGV` in a session of its own (so a signal to its group reaches no test process)."""
    p = subprocess.Popen(
        [sys.executable, "-m", "pedlog", *map(str, argv)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
    )
    _started.append(p)
    return p


@pytest.fixture(autouse=True)
def _no_process_outlives_its_test() -> Iterator[None]:
    """Kill what a failing test leaves running: the process's group holds it and its batch workers."""
    yield
    while _started:
        p = _started.pop()
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(p.pid, signal.SIGKILL)
        p.communicate()


def wait_for(p: subprocess.Popen[str], condition: Callable[[], bool], what: str) -> None:
    """Poll `condition` until it holds; fail if the process ends first (with its stderr) or after DEADLINE_S."""
    deadline = time.monotonic() + DEADLINE_S
    while not condition():
        if p.poll() is not None:
            pytest.fail(f"pedlog ended (exit {p.returncode}) before {what}: {p.communicate()[1]}")
        if time.monotonic() > deadline:
            p.kill()
            pytest.fail(f"pedlog did not reach {what} within {DEADLINE_S:.0f} s")
        time.sleep(0.002)


def _proc(pid: int, name: str) -> str:
    try:
        return Path(f"/proc/{pid}/{name}").read_text()
    except OSError:  # not yet there, or already gone
        return ""


def handlers_installed(pid: int) -> bool:
    """Say whether the process catches SIGTERM and SIGHUP, which Python leaves at their defaults: pedlog's handlers."""
    for line in _proc(pid, "status").splitlines():
        if line.startswith("SigCgt:"):
            caught = int(line.split()[1], 16)
            return all(caught >> (s - 1) & 1 for s in (signal.SIGTERM, signal.SIGHUP))
    return False


def mapped(pid: int, library: str) -> bool:
    """Say whether a shared library whose path contains `library` is loaded into the process (its import has begun)."""
    return library in _proc(pid, "maps")


def has_children(pid: int) -> bool:
    """Say whether the process has started a child process."""
    return bool(_proc(pid, f"task/{pid}/children").strip())


def stop(p: subprocess.Popen[str], sig: signal.Signals, *, group: bool = False) -> tuple[int, str]:
    """Send the signal (to the process, or to its whole group as a terminal's Ctrl-C does); return exit code, stderr."""
    if group:
        os.killpg(p.pid, sig)
    else:
        p.send_signal(sig)
    _, err = p.communicate(timeout=DEADLINE_S)
    return p.returncode, err


def assert_stopped(code: int, err: str, sig: signal.Signals, out_dir: Path, line: str | None = None) -> None:
    """Check the exit status (128 + the signal), the one line and no traceback, and that out_dir is empty."""
    assert "Traceback" not in err, err
    assert code == 128 + sig, err
    expected = line or f"pedlog: interrupted by {sig.name}; no output written"
    assert err.splitlines() == [expected]
    assert sorted(p.name for p in out_dir.iterdir()) == []  # no output, and no temporary file beside it


RUN_SIGNALS = [signal.SIGTERM, signal.SIGHUP, signal.SIGINT]


@pytest.mark.parametrize("sig", RUN_SIGNALS, ids=lambda s: s.name)
def test_a_stop_signal_as_the_output_opens_removes_it(long_log: Path, tmp_path: Path, sig: signal.Signals) -> None:
    """The signal comes as the temporary output appears (while it is being opened): it is removed, the input kept."""
    digest = sha(long_log)
    out = tmp_path / "out.mcap"
    p = pedlog("run", long_log, "-o", out, "--quiet")
    wait_for(p, lambda: bool(temp_paths_for(out)), "the temporary output")
    assert_stopped(*stop(p, sig), sig, tmp_path)
    assert sha(long_log) == digest


@pytest.mark.parametrize("sig", RUN_SIGNALS, ids=lambda s: s.name)
def test_a_stop_signal_as_the_lock_is_taken_removes_the_lock_file(long_log: Path, tmp_path: Path, sig: signal.Signals) -> None:
    """The signal comes as the output's lock file appears (before any work): the lock file goes too, nothing is left."""
    out = tmp_path / "out.mcap"
    p = pedlog("run", long_log, "-o", out, "--quiet")
    wait_for(p, lock_path_for(out).exists, "the output's lock file")
    assert_stopped(*stop(p, sig), sig, tmp_path)


def test_sigterm_after_frames_were_written_removes_the_temporary_output(long_log: Path, tmp_path: Path) -> None:
    """SIGTERM once the run reports progress: the progress lines, then exactly the one line; nothing left."""
    out = tmp_path / "out.mcap"
    p = pedlog("run", long_log, "-o", out)
    assert p.stderr is not None
    first = p.stderr.readline()  # "50/300 frames (17%), ...", written after the 50th frame (or "" if pedlog ended)
    assert first.startswith(f"50/{N} frames (17%), "), first + p.communicate()[1]
    assert temp_paths_for(out) and lock_path_for(out).exists()
    code, rest = stop(p, signal.SIGTERM)
    later = re.compile(rf"\d+/{N} frames \(")  # later progress lines may come first
    lines = [line for line in rest.splitlines() if not later.match(line)]
    assert_stopped(code, "\n".join(lines), signal.SIGTERM, tmp_path)


def test_sigterm_with_a_recording_removes_both_temporary_files(long_log: Path, tmp_path: Path) -> None:
    """SIGTERM while the rerun child process writes its .rrd: the log's and the recording's temporary files go."""
    out, rrd = tmp_path / "out.mcap", tmp_path / "out.rrd"
    p = pedlog("run", long_log, "-o", out, "--rerun-save", rrd, "--quiet")
    wait_for(p, lambda: bool(temp_paths_for(out) and temp_paths_for(rrd)), "both temporary files")
    assert_stopped(*stop(p, signal.SIGTERM), signal.SIGTERM, tmp_path)


def _after(seconds: float) -> Callable[[int], bool]:
    """Return a condition that holds `seconds` after pedlog's handlers were first seen installed."""
    seen: list[float] = []

    def condition(pid: int) -> bool:
        if not seen:
            if not handlers_installed(pid):
                return False
            seen.append(time.monotonic())
        return time.monotonic() - seen[0] >= seconds

    return condition


def moment(name: str) -> Callable[[int], bool]:
    """Return the condition on the process that marks a moment of start-up (see START_CASES)."""
    if name == "handlers":
        return handlers_installed
    if name.startswith("handlers+"):
        return _after(float(name.removeprefix("handlers+").removesuffix("s")))
    library = {"numpy": "_multiarray_umath", "onnxruntime": "onnxruntime_pybind11_state"}[name]
    return lambda pid: mapped(pid, library)


# Moments of start-up: right after pedlog installs its handlers (the parser, the subcommand's imports), a little later,
# and while numpy's and onnxruntime's C extensions load (an interrupt inside onnxruntime's came out as
# "ImportError: initialization failed" with a traceback, exit 1).
START_CASES = [
    *((s, m) for s in RUN_SIGNALS for m in ("handlers", "onnxruntime")),
    (signal.SIGINT, "numpy"),
    (signal.SIGTERM, "numpy"),
    (signal.SIGTERM, "handlers+0.05s"),
    (signal.SIGINT, "handlers+0.3s"),
]


@pytest.mark.parametrize(("sig", "when"), START_CASES, ids=lambda v: getattr(v, "name", v))
def test_a_stop_signal_at_start_up_gives_the_one_line(long_log: Path, tmp_path: Path, sig: signal.Signals, when: str) -> None:
    """A signal during start-up, before any output: the same single line and exit status, never a traceback."""
    condition = moment(when)
    p = pedlog("run", long_log, "-o", tmp_path / "out.mcap", "--quiet")
    wait_for(p, lambda: condition(p.pid), f"the start-up moment {when!r}")
    assert_stopped(*stop(p, sig), sig, tmp_path)


BATCH_LINE = (
    "pedlog: interrupted; the logs reported done above have complete outputs, the others none: "
    "run the same command again to do the rest"
)


def batch(logs: Path, out_dir: Path) -> subprocess.Popen[str]:
    """Start `pedlog batch` over the two logs, both at once."""
    return pedlog("batch", logs, "-o", out_dir, "--jobs", "2", "--quiet")


def temp_outputs(out_dir: Path) -> Callable[[], bool]:
    """Return a condition: some worker is writing its output (a temporary file is in out_dir)."""
    return lambda: out_dir.is_dir() and any(p.name.endswith(".pedlog-tmp") for p in out_dir.iterdir())


def test_batch_sigterm_to_the_parent_alone_stops_the_workers(two_logs: Path, tmp_path: Path) -> None:
    """SIGTERM to the batch process only (a container's stop): it passes the signal on, and waits for the clean-up."""
    out_dir = tmp_path / "out"
    p = batch(two_logs, out_dir)
    wait_for(p, temp_outputs(out_dir), "a worker's temporary output")
    assert_stopped(*stop(p, signal.SIGTERM), signal.SIGTERM, out_dir, BATCH_LINE)


def test_batch_ctrl_c_mid_run_stops_every_process(two_logs: Path, tmp_path: Path) -> None:
    """Ctrl-C reaches the whole process group, workers included: 130, no temporary file."""
    out_dir = tmp_path / "out"
    p = batch(two_logs, out_dir)
    wait_for(p, temp_outputs(out_dir), "a worker's temporary output")
    assert_stopped(*stop(p, signal.SIGINT, group=True), signal.SIGINT, out_dir, BATCH_LINE)


def _alive(pid: int) -> bool:
    """Say whether a process exists and is not a zombie (an orphan's zombie may wait for a reaper that never comes)."""
    state = next((ln.split()[1] for ln in _proc(pid, "status").splitlines() if ln.startswith("State:")), "")
    return state not in ("", "Z", "X")


def test_batch_killed_outright_takes_its_workers_and_their_outputs_with_it(two_logs: Path, tmp_path: Path) -> None:
    """SIGKILL to the batch (kill -9, the OOM killer) leaves no worker going on with its log, and no file behind."""
    out_dir = tmp_path / "out"
    p = batch(two_logs, out_dir)
    # Both workers inside their logs: a worker still being spawned when its parent dies fails in multiprocessing's own
    # start-up (a traceback of Python's, before any of pedlog's code runs), which is not what this test is about.
    both = lambda: out_dir.is_dir() and sum(q.name.endswith(".pedlog-tmp") for q in out_dir.iterdir()) >= 2  # noqa: E731
    wait_for(p, both, "both workers' temporary outputs")
    # Children of every thread of the batch (a pool may start its workers from a thread other than the main one).
    workers = [int(c) for t in Path(f"/proc/{p.pid}/task").iterdir() for c in _proc(p.pid, f"task/{t.name}/children").split()]
    assert workers
    p.kill()
    # The workers hold the parent's stderr pipe: it ends when the last of them has.
    _, err = p.communicate(timeout=DEADLINE_S)
    deadline = time.monotonic() + DEADLINE_S
    while any(_alive(w) for w in workers) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(_alive(w) for w in workers)
    assert "Traceback" not in err, err
    # Each worker was stopped inside its log and removed its temporary output; none finished a log unseen.
    assert sorted(q.name for q in out_dir.iterdir()) == []


# A worker whose first stop signal came while its batch still looked alive (PR_SET_PDEATHSIG fires when the thread that
# started it dies; the batch's other threads live on a moment), and whose second comes, with the batch gone, while the
# first unwinds: the clean-up must finish. It exited on the second, leaving the temporary and lock files (CI, 1 in 5).
_WORKER_TWICE = """
import os, signal
from pedlog import signals
from pedlog.batch import worker
signals.install(worker._worker_signal)
worker._state.busy = True
worker._state.parent = os.getppid()
try:
    signal.raise_signal(signal.SIGTERM)
    for _ in range(10_000): pass
except KeyboardInterrupt:
    worker._state.parent = -1  # the batch is gone now
    signal.raise_signal(signal.SIGTERM)
    for _ in range(10_000): pass
    print("cleaned up")
"""


def test_a_second_signal_while_a_worker_of_a_killed_batch_cleans_up_lets_it_finish() -> None:
    done = subprocess.run([sys.executable, "-c", _WORKER_TWICE], check=False, capture_output=True, text=True,
                          timeout=DEADLINE_S)
    assert done.stdout.strip() == "cleaned up", (done.returncode, done.stderr)


# A worker idle when the only SIGTERM of a killed batch arrives, while getppid still names the dying batch: the
# signal is noted, then the batch is gone and nothing else comes. The worker must not wait on for a task.
_WORKER_IDLE_THEN_ORPHANED = """
import os, signal, time
from pedlog import signals
from pedlog.batch import worker
signals.install(worker._worker_signal)
worker._state.parent = os.getppid()
signal.raise_signal(signal.SIGTERM)
for _ in range(10_000): pass
print("noted", flush=True)
worker._state.parent = -1  # the batch is gone now
time.sleep(30)
print("still here", flush=True)
"""


def test_an_idle_worker_signalled_as_its_batch_dies_leaves_when_the_batch_is_gone() -> None:
    # Without the watch the worker sleeps its 30 s out and says "still here" (exit 0).
    done = subprocess.run([sys.executable, "-c", _WORKER_IDLE_THEN_ORPHANED], check=False, capture_output=True,
                          text=True, timeout=DEADLINE_S)
    assert (done.returncode, done.stdout) == (128 + signal.SIGTERM, "noted\n"), done.stderr


# The process after a stop signal: pedlog's one line is out, and a finaliser left for the interpreter's exit stands for
# a C extension's half-built globals (onnxruntime's, when the signal cut its import short), whose destruction at
# exit aborted the process with std::terminate (status -6 instead of 128 + the signal, about 1 run in 15 when the
# signal came as the output opened). entry() leaves without them.
_EXIT_AFTER_A_SIGNAL = """
import atexit, os, signal, sys
from pedlog import cli, signals
atexit.register(lambda: os.write(1, b"finaliser ran"))
def main():
    signals.note(signal.SIGTERM)
    sys.stderr = open(2, "w", closefd=False, buffering=1 << 16)  # fully buffered: the line is out only if entry flushes
    print("pedlog: interrupted by SIGTERM; no output written", file=sys.stderr)
    return signals.exit_code(signal.SIGTERM)
cli.main = main
cli.entry()
"""


def test_after_a_stop_signal_the_process_leaves_without_the_finalisers_and_with_its_line() -> None:
    done = subprocess.run([sys.executable, "-c", _EXIT_AFTER_A_SIGNAL], check=False, capture_output=True, text=True,
                          timeout=DEADLINE_S)
    assert done.returncode == 128 + signal.SIGTERM, done.stderr
    assert "finaliser ran" not in done.stdout
    assert done.stderr.endswith("pedlog: interrupted by SIGTERM; no output written\n")


def test_without_a_signal_the_process_exits_normally() -> None:
    code = "import atexit, os\nfrom pedlog import cli\natexit.register(lambda: os.write(1, b'finaliser ran'))\n"
    code += "cli.main = lambda: 3\ncli.entry()\n"
    done = subprocess.run([sys.executable, "-c", code], check=False, capture_output=True, text=True, timeout=DEADLINE_S)
    assert (done.returncode, done.stdout) == (3, "finaliser ran"), done.stderr


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=lambda s: s.name)
def test_batch_signal_while_the_workers_start(two_logs: Path, tmp_path: Path, sig: signal.Signals) -> None:
    """A signal to the group as the first worker process starts (before its handlers): no traceback from any process."""
    out_dir = tmp_path / "out"
    p = batch(two_logs, out_dir)
    wait_for(p, lambda: has_children(p.pid), "a worker process")
    assert_stopped(*stop(p, sig, group=True), sig, out_dir, BATCH_LINE)


# -- pedlog.signals itself, in this process --------------------------------------------------------------------------


@pytest.fixture
def installed() -> Iterator[None]:
    """Install pedlog's stop-signal handlers for one test; put pytest's back afterwards."""
    before = {s: signal.getsignal(s) for s in signals.STOP_SIGNALS}
    hook = sys.unraisablehook
    signals.install()
    yield
    for s, handler in before.items():
        signal.signal(s, handler)
    sys.unraisablehook = hook


def _bytecodes(seconds: float = 0.0) -> None:
    """Run Python code (for `seconds` at the least): a pending signal's handler runs between two of its bytecodes."""
    deadline = time.monotonic() + seconds
    for _ in range(10_000):
        pass
    while time.monotonic() < deadline:
        pass


def _signal_and_run(sig: signal.Signals) -> None:
    signal.raise_signal(sig)
    _bytecodes()


@pytest.mark.usefixtures("installed")
def test_only_the_first_signal_raises() -> None:
    """The first stop signal raises Interrupted; one during the clean-up that follows is noted, not raised."""
    with pytest.raises(signals.Interrupted) as caught:
        _signal_and_run(signal.SIGHUP)
    assert caught.value.signum == signal.SIGHUP and caught.value.exit_code == 129
    assert isinstance(caught.value, KeyboardInterrupt)  # every `except KeyboardInterrupt` clean-up applies
    _signal_and_run(signal.SIGTERM)  # as if sent again while the outputs are being removed: no exception
    assert signals.received() == signal.SIGHUP


def _held_block(**held: bool) -> bool:
    with signals.held(**held):
        _signal_and_run(signal.SIGTERM)  # no exception inside the block
        reached = True
    return reached


@pytest.mark.usefixtures("installed")
def test_held_signals_are_raised_when_the_block_ends() -> None:
    with pytest.raises(signals.Interrupted, match="interrupted by SIGTERM"):
        _held_block()


@pytest.mark.usefixtures("installed")
def test_held_without_release_only_notes_the_signal() -> None:
    assert _held_block(release=False)
    _bytecodes()
    assert signals.received() == signal.SIGTERM


class _Finalised:
    """An object whose __del__ is where the signal's handler runs (an exception there is only printed, normally)."""

    def __del__(self) -> None:
        _signal_and_run(signal.SIGTERM)


def _finalise_and_run() -> None:
    _Finalised()  # freed at once: its __del__ runs here and loses the Interrupted raised in it
    _bytecodes(seconds=10.0)  # the signal comes again from a timer thread, in well under a second


@pytest.mark.usefixtures("installed")
def test_an_interrupt_swallowed_by_a_finaliser_is_raised_again(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(signals.Interrupted):
        _finalise_and_run()
    assert "Interrupted" not in capsys.readouterr().err  # not printed as an ignored exception either


def test_children_started_inside_blocked_start_with_the_signals_blocked() -> None:
    """A child started in blocked() has the stop signals blocked (pending until it unblocks them); this thread after."""
    code = "print(next(l for l in open('/proc/self/status') if l.startswith('SigBlk:')).split()[1])"
    with signals.blocked():
        inside = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    outside = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    for s in signals.STOP_SIGNALS:
        assert int(inside, 16) >> (s - 1) & 1
        assert not int(outside, 16) >> (s - 1) & 1
