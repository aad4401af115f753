"""Run the rerun sink (pedlog.review.viz.RerunSink) in a child process that the pipeline feeds through a pipe.

Why a process: in the pipeline's own process, rerun-sdk's import (about 0.45 s, and pandas at the first string column
when pyarrow finds it installed) and its work per frame (arrow batches, about 1 ms a frame, under the GIL that the
network's glue needs) cost 13-22% of a 200-frame log's run (BENCHMARKS.md, sessions 3 and 4). In a child the import
overlaps the pipeline's start-up, and the work per frame runs on whatever CPU the pipeline leaves idle.

The protocol is framed messages over the child's stdin (parent -> child) and a private copy of its stdout (child ->
parent; the child's own stdout goes to stderr so that nothing printed can corrupt it): a JSON header, then the raw
bytes of the arrays and the image it lists. No pickle: pedlog never deserialises code-bearing formats, even from its
own child. The child starts in its own
session and so never sees the terminal's Ctrl-C: the parent alone decides whether the recording is kept (close) or
discarded (abort). A parent that dies closes the pipe, and the child then discards the recording too.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import queue
import struct
import subprocess
import sys
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import IO

try:
    import fcntl
except ImportError:  # not POSIX
    fcntl = None

import numpy as np

from pedlog import errors, signals
from pedlog.errors import OutputError, PedlogError, UsageError
from pedlog.io.limits import RERUN_QUEUE_BYTES
from pedlog.paths import KeptOnCleanExit, NameLock, check_output_path, hold, release
from pedlog.types import Detections, Frame

PIPE_BYTES = 1 << 20
QUEUE_FRAMES = 32  # frames in flight to the child before log_frame waits (bounds the parent's memory)
START_TIMEOUT_S = 60.0  # waiting for the child's sinks (a spawned viewer, a web server) to be up
_STOP = object()  # tells the writer thread to close the pipe


_HEADER = struct.Struct(">I")  # length of the JSON header that starts every message
_DET_ARRAYS = tuple(f.name for f in dataclasses.fields(Detections) if f.name != "extra")  # what the sink reads


def _array(arr: np.ndarray, buffers: list[bytes]) -> dict[str, object]:
    arr = np.ascontiguousarray(arr)
    buffers.append(arr.tobytes())
    return {"dtype": arr.dtype.str, "shape": list(arr.shape)}


def encode(kind: str, body: dict[str, object] | None = None, frame: Frame | None = None,
           dets: Detections | None = None) -> bytes:
    """Return one message: kind, a JSON body, and optionally a frame (its image only when not compressed) and
    detections (their arrays, not their extras)."""
    buffers: list[bytes] = []
    head: dict[str, object] = {"kind": kind, "body": body or {}}
    if frame is not None:
        head["frame"] = {
            "topic": frame.topic, "log_time": int(frame.log_time), "publish_time": int(frame.publish_time),
            "header_stamp": None if frame.header_stamp is None else int(frame.header_stamp),
            "frame_id": frame.frame_id, "encoding": frame.encoding, "index": int(frame.index),
            # The sink passes JPEG / PNG bytes through and looks at the pixels only when there are none.
            "image": None if frame.compressed is not None else _array(frame.image, buffers),
            "compressed": None if frame.compressed is None else len(frame.compressed),
            "size": [int(frame.image.shape[0]), int(frame.image.shape[1])],  # an encoded frame's picture size
        }
        if frame.compressed is not None:
            buffers.append(bytes(frame.compressed))
    if dets is not None:
        head["dets"] = {
            name: _array(getattr(dets, name), buffers) for name in _DET_ARRAYS if getattr(dets, name) is not None
        }
    head["buffers"] = [len(b) for b in buffers]
    raw = json.dumps(head).encode()
    return b"".join([_HEADER.pack(len(raw)), raw, *buffers])


def _read_exact(stream: IO[bytes], n: int) -> bytes:
    data = stream.read(n)
    if data is None or len(data) != n:
        raise EOFError
    return data


def decode(stream: IO[bytes]) -> tuple[str, dict[str, object], Frame | None, Detections | None]:
    """Read one message written by encode(); raise EOFError at the end of the stream (or inside a message)."""
    (size,) = _HEADER.unpack(_read_exact(stream, _HEADER.size))
    head = json.loads(_read_exact(stream, size))
    buffers = iter([_read_exact(stream, n) for n in head["buffers"]])

    def array(spec: dict[str, object]) -> np.ndarray:
        return np.frombuffer(next(buffers), dtype=np.dtype(spec["dtype"])).reshape(spec["shape"])

    frame = dets = None
    if "frame" in head:
        f = head["frame"]
        # Without its pixels, an encoded frame's image is an empty array of its size (H, W, 0): no bytes, the size.
        size = f.get("size") or [0, 0]
        image = array(f["image"]) if f["image"] is not None else np.empty((*size, 0), np.uint8)
        compressed = next(buffers) if f["compressed"] is not None else None
        frame = Frame(f["topic"], image, f["log_time"], f["publish_time"], f["header_stamp"], f["frame_id"],
                      f["encoding"], compressed, f["index"])
    if "dets" in head:
        dets = Detections(**{name: array(spec).copy() for name, spec in head["dets"].items()})
    return head["kind"], head["body"], frame, dets


def check_options(options: dict[str, object]) -> None:
    """Raise the errors RerunSink would for these options, before a process is started for them."""
    thin = options.get("thin", 1)
    if not isinstance(thin, int) or thin < 1:
        msg = f"thin must be a whole number >= 1 (log every Nth image), got {thin}"
        raise UsageError(msg)
    if not any(options.get(k) for k in ("save", "spawn", "connect", "serve_web")):
        msg = "the rerun output needs a destination: save to an .rrd file, spawn a viewer, connect or serve_web"
        raise UsageError(msg)
    horizon = options.get("ttc_horizon_s", 10.0)
    if not (isinstance(horizon, int | float) and not isinstance(horizon, bool) and 0 < horizon < float("inf")):
        msg = f"ttc_horizon_s must be a positive number of seconds, got {horizon!r}"
        raise UsageError(msg)
    if options.get("save") is not None:
        check_output_path(Path(options["save"]), force=True, what="rerun recording")  # type: ignore[arg-type]


def _widen_pipe(pipe: IO[bytes] | None) -> None:
    """Give the pipe to the child 1 MiB of buffer where Linux allows (64 kB by default, less than one JPEG frame)."""
    setpipe = getattr(fcntl, "F_SETPIPE_SZ", None) if fcntl is not None else None
    if pipe is None or setpipe is None:
        return
    with contextlib.suppress(OSError):  # over /proc/sys/fs/pipe-max-size: the default buffer works, with more hand-offs
        fcntl.fcntl(pipe.fileno(), setpipe, PIPE_BYTES)


def _spawn() -> subprocess.Popen[bytes]:
    """Start the child (`python -m pedlog.review.viz_process`) in its own session, with pipes for both ways."""
    return subprocess.Popen(
        [sys.executable, "-m", "pedlog.review.viz_process"],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        start_new_session=os.name == "posix",
    )


# The child prestart() started before the pipeline's own imports, waiting for RerunProcess to take it (none or one).
_SPARE: list[subprocess.Popen[bytes]] = []


def prestart() -> None:
    """Start the rerun child now, for the run's RerunProcess to take later: its import of rerun (about 0.6 s of CPU)
    then runs beside the parent's own start-up, while a core is idle, not beside the detector's first frames.

    The child only imports and waits for its "open" message: it touches no file before RerunProcess has checked and
    locked the .rrd's name. Not taken (the run fails first, or the process ends), it sees its input end and exits
    without a word. Failing to start it is left to RerunProcess to report.
    """
    if not _SPARE:
        with contextlib.suppress(OSError):
            _SPARE.append(_spawn())


def _take_spare() -> subprocess.Popen[bytes] | None:
    """Return the child prestart() started, if it is still there to take (once)."""
    spare = _SPARE.pop() if _SPARE else None
    if spare is not None and spare.poll() is not None:
        return None  # it died (the interpreter could not start, say): RerunProcess starts its own
    return spare


class RerunProcess(KeptOnCleanExit):
    """RerunSink's interface (log_frame, close, abort, web_url) with the sink itself running in a child process.

    `options` are RerunSink's keyword arguments. log_frame queues the frame and returns (it waits only when
    QUEUE_FRAMES frames are in flight); an error in the child surfaces as its PedlogError at the next call.
    close() waits until the child has written everything and renamed the .rrd into place.
    """

    def __init__(self, **options: object) -> None:
        check_options(options)
        # The .rrd's name is locked here, in the parent, for as long as the child may write (a lock the child took
        # itself would outlive a killed parent); the child's own temporary file is locked by the child.
        save = options.get("save")
        self._name: NameLock | None = None
        if save is not None:
            try:
                self._name = hold(Path(str(save)), "rerun recording")
            except OSError as err:
                msg = f"{save}: cannot write the rerun recording ({err.strerror or err}); check the folder"
                raise OutputError(msg) from err
        try:
            self._start(options)
        except BaseException:
            self._release_name()
            raise

    def _release_name(self) -> None:
        name, self._name = self._name, None
        if name is not None:
            release(name)

    def _start(self, options: dict[str, object]) -> None:
        spare = _take_spare()
        try:
            self._proc = spare if spare is not None else _spawn()
        except OSError as err:
            msg = f"cannot start the rerun output process ({err.strerror or err}); try --rerun-in-process"
            raise OutputError(msg) from err
        _widen_pipe(self._proc.stdin)
        self._queue: queue.Queue[object] = queue.Queue(maxsize=QUEUE_FRAMES)
        # And at most RERUN_QUEUE_BYTES of their pixels (besides one frame): 32 raw 4K frames would be 800 MB.
        self._queued_bytes = 0
        self._room = threading.Condition()
        self._error: PedlogError | None = None
        self._ready = threading.Event()
        self._web_url: str | None = None
        self._child_closed = False
        self._finished = False
        self._writer = threading.Thread(target=self._write, name="pedlog-rerun-writer", daemon=True)
        self._reader = threading.Thread(target=self._read, name="pedlog-rerun-reader", daemon=True)
        self._writer.start()
        self._reader.start()
        self._queue.put(("open", {k: str(v) if isinstance(v, Path) else v for k, v in options.items()}, 0))

    # -- the two threads: pickling and writing frames, reading the child's replies --------------------------------

    def _write(self) -> None:
        pipe = self._proc.stdin
        assert pipe is not None
        broken = False
        while True:
            msg = self._queue.get()
            if msg is _STOP:
                break
            try:
                if broken:
                    continue  # keep draining, so that a log_frame waiting on a full queue is released
                try:
                    pipe.write(encode(*msg[:-1]))  # type: ignore[index]
                    pipe.flush()
                except (BrokenPipeError, OSError):
                    broken = True  # the child is gone; its reply or its exit code says why
            finally:
                self._release_bytes(msg[-1])  # type: ignore[index]
        with contextlib.suppress(OSError):  # a broken pipe cannot be flushed on close; the child is gone anyway
            pipe.close()

    def _release_bytes(self, n: int) -> None:
        if n:
            with self._room:
                self._queued_bytes -= n
                self._room.notify_all()

    def _read(self) -> None:
        out = self._proc.stdout
        assert out is not None
        with out:  # this thread is the pipe's only reader: it closes it when the child's replies end
            while True:
                try:
                    kind, body, _, _ = decode(out)
                except (EOFError, OSError, ValueError):
                    break
                if kind == "ready":
                    self._web_url = body.get("web_url")  # type: ignore[assignment]
                    self._ready.set()
                elif kind == "error":
                    cls = getattr(errors, str(body.get("type")), OutputError)
                    if not (isinstance(cls, type) and issubclass(cls, PedlogError)):
                        cls = OutputError
                    self._error = cls(str(body.get("message")))
                elif kind == "closed":
                    self._child_closed = True
        self._ready.set()  # the child is gone: nobody waits for it any longer

    # -- RerunSink's interface ------------------------------------------------------------------------------------

    def _check(self) -> None:
        if self._error is not None:
            raise self._error
        code = self._proc.poll()
        if code is not None:
            self._reader.join(timeout=5.0)  # its last reply may still be on the way
            if self._error is not None:
                raise self._error
            msg = f"the rerun output process stopped (exit code {code}); see its message above, or leave out the rerun options"
            raise OutputError(msg)

    @property
    def web_url(self) -> str | None:
        """Where the web viewer can be opened (serve_web); waits until the child's sinks are up."""
        if not self._ready.wait(START_TIMEOUT_S):
            msg = f"the rerun output process did not start within {START_TIMEOUT_S:.0f} s"
            raise OutputError(msg)
        self._check()
        return self._web_url

    def log_frame(self, frame: Frame, dets: Detections, time_ns: int, events: Sequence[dict] = ()) -> None:
        """Queue one processed frame and its events (pedlog.Event dicts) for the child (see RerunSink.log_frame)."""
        if self._finished:
            msg = "the rerun output is closed"
            raise OutputError(msg)
        self._check()
        n = frame.image.nbytes if frame.compressed is None else len(frame.compressed)  # what encode() sends of it
        with self._room:
            while self._queued_bytes and self._queued_bytes + n > RERUN_QUEUE_BYTES:
                self._room.wait(timeout=1.0)
                self._check()  # a child that died: the writer drains the queue, and this says why
            self._queued_bytes += n
        self._queue.put(("frame", {"time_ns": int(time_ns), "events": list(events)}, frame, dets, n))

    def close(self) -> None:
        """Send what is queued, wait until the child has written the recording, and raise what went wrong in it."""
        if self._finished:
            return
        self._finished = True
        self._queue.put(("close", None, 0))
        self._queue.put(_STOP)
        self._writer.join()
        code = self._proc.wait()
        self._reader.join()
        self._release_name()  # the child is gone: its .rrd is renamed into place, or removed
        if self._error is not None:
            raise self._error
        if code != 0 or not self._child_closed:
            msg = f"the rerun output process stopped (exit code {code}) before the recording was complete"
            raise OutputError(msg)

    def abort(self) -> None:
        """Stop the child without keeping the recording (its partial .rrd is removed)."""
        if self._finished:
            if self._proc.poll() is not None:  # a close() that was cut short: the child is gone all the same
                self._release_name()
            return
        self._finished = True
        self._queue.put(("abort", None, 0))
        self._queue.put(_STOP)
        self._writer.join(timeout=10.0)
        try:
            self._proc.wait(timeout=10.0)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()
        self._reader.join(timeout=5.0)
        self._release_name()


# -- the child ------------------------------------------------------------------------------------------------------


def _serve(inp: IO[bytes], replies: IO[bytes]) -> int:
    """Run one RerunSink from the messages on `inp`; return the exit code."""
    from pedlog.review.viz import RerunSink  # the import this process exists to take off the pipeline's

    def reply(kind: str, **body: object) -> None:
        try:
            replies.write(encode(kind, body))
            replies.flush()
        except OSError:
            pass  # the parent is gone; reading its next message says so (end of input), and the recording goes

    def failed(err: BaseException) -> int:
        if isinstance(err, PedlogError):
            reply("error", type=type(err).__name__, message=str(err))
        else:  # a bug, not the user's mistake: still one line, with what it was
            reply("error", type="OutputError", message=f"the rerun output failed: {type(err).__name__}: {err}")
        return 1

    def receive() -> tuple[str, dict[str, object], Frame | None, Detections | None]:
        try:
            return decode(inp)
        except (EOFError, ValueError):
            return "abort", {}, None, None  # the parent is gone without closing (or died mid-message)

    kind, body, _, _ = receive()
    if kind != "open":
        return 0  # the parent stopped before it asked for anything
    try:
        options = dict(body)
        if options.get("save") is not None:
            options["save"] = Path(str(options["save"]))
        # The parent (RerunProcess) holds the .rrd's name lock for as long as this process lives.
        sink = RerunSink(**options, lock_name=False)  # type: ignore[arg-type]
    except Exception as err:  # everything: reported to the parent, which raises it
        return failed(err)
    try:
        reply("ready", web_url=sink.web_url)
        while True:
            kind, body, frame, dets = receive()
            if kind == "frame" and frame is not None and dets is not None:
                sink.log_frame(frame, dets, int(body["time_ns"]), body.get("events") or ())  # type: ignore[arg-type]
            elif kind == "close":
                sink.close()
                reply("closed")
                if not (options.get("spawn") or options.get("connect") or options.get("serve_web")):
                    _leave_settled()
                return 0
            else:
                sink.abort()
                return 0
    except BaseException as err:
        sink.abort()  # whatever stopped us, no partial recording stays behind
        if isinstance(err, Exception):
            return failed(err)
        raise


def _leave_settled() -> None:
    """End this process at once: the .rrd is complete, fsynced and renamed, and the parent has been told.

    The interpreter's finalisation collects rerun's and pyarrow's objects and runs rerun's exit hooks: 0.2-0.3 s on
    two busy cores (BENCHMARKS.md, session 13), all on the run's critical path, since RerunProcess.close() waits
    for this process to exit. Only for a recording saved to a file: a live viewer's connection is left to rerun's
    own shutdown, which flushes what is still in flight.
    """
    signals.exit_at_once(0)


class _WithoutPandas:
    """An import finder that reports pandas as not installed, in the rerun process only.

    pyarrow imports pandas (where it is installed) at the first arrow array made from a Python list, only to ask
    whether that list is a pandas object; nothing in this process ever is. That import was about a third of the
    process's start-up CPU (0.3-0.35 s; BENCHMARKS.md, session 5). pyarrow treats a failed import as no pandas.
    """

    @staticmethod
    def find_spec(name: str, path: object = None, target: object = None) -> None:
        if name == "pandas" or name.startswith("pandas."):
            msg = "pandas is not used by pedlog's rerun process"
            raise ModuleNotFoundError(msg, name=name)


def main() -> int:
    """Entry point of the child (`python -m pedlog.review.viz_process`), started by RerunProcess."""
    sys.meta_path.insert(0, _WithoutPandas)
    replies = os.fdopen(os.dup(sys.stdout.fileno()), "wb")
    os.dup2(sys.stderr.fileno(), sys.stdout.fileno())  # anything printed goes to stderr, never into the replies
    try:
        return _serve(sys.stdin.buffer, replies)
    finally:
        with contextlib.suppress(OSError):  # the parent closed its end first: nothing is left to tell it
            replies.close()


if __name__ == "__main__":
    sys.exit(main())
