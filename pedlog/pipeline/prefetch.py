"""Read and decode ahead on a background thread while the main thread runs the network.

The network (onnxruntime) and the JPEG decoder (OpenCV) both release the GIL, so a frame can be decoded while the
previous one is detected: the speed issue's "decoding the next frame while the network runs". Items keep their order;
at most `depth` of them wait in the queue, and (with `max_bytes`) at most that many bytes of them by `weigh`'s count
besides one, so memory stays bounded whatever the length of the log or the size of its frames. An exception on the
worker (a damaged file, say) is raised again on the consumer's thread, at the position in the stream where it happened.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from typing import Generic, TypeVar

T = TypeVar("T")
R = TypeVar("R")

_END = object()


class _Failure:
    def __init__(self, err: BaseException) -> None:
        self.err = err


class Prefetcher(Generic[T, R]):
    """Iterate `items` and apply `work` to each on a worker thread; yield (item, work(item)) in order.

    Use as a context manager: leaving it (normally, on an exception or on Ctrl-C) stops and joins the worker.
    `read_seconds` and `work_seconds` add up the worker's time producing items and working on them.
    """

    def __init__(
        self, items: Iterable[T], work: Callable[[T], R], depth: int = 4, *, max_bytes: int | None = None,
        weigh: Callable[[T, R], int] | None = None,
    ) -> None:
        if depth < 1:
            msg = f"depth must be >= 1 (got {depth})"
            raise ValueError(msg)
        self._items = items
        self._work = work
        self._max_bytes = max_bytes
        self._weigh = weigh
        self._held = 0  # bytes queued by weigh's count
        self._room = threading.Condition()
        self._queue: queue.Queue[object] = queue.Queue(maxsize=depth)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="pedlog-prefetch", daemon=True)
        self.read_seconds = 0.0
        self.work_seconds = 0.0

    def __enter__(self) -> Prefetcher[T, R]:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Stop the worker and wait for it (it notices within 0.1 s, or when its current item is done)."""
        self._stop.set()
        while True:  # unblock a worker waiting on a full queue
            try:
                self._queue.get_nowait()
            except queue.Empty:
                break
        if self._thread.is_alive():
            self._thread.join()

    def _put(self, obj: object) -> bool:
        while not self._stop.is_set():
            try:
                self._queue.put(obj, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def _wait_for_room(self, item: T, result: R) -> int | None:
        """Wait until the queue's bytes leave room for this item (or the queue is empty); return its weight, None if stopped."""
        if self._max_bytes is None or self._weigh is None:
            return 0
        w = int(self._weigh(item, result))
        with self._room:
            while self._held and self._held + w > self._max_bytes:
                if self._stop.is_set():
                    return None
                self._room.wait(timeout=0.1)
            self._held += w
        return w

    def _run(self) -> None:
        try:
            it = iter(self._items)
            while not self._stop.is_set():
                t0 = time.perf_counter()
                try:
                    item = next(it)
                except StopIteration:
                    break
                finally:
                    self.read_seconds += time.perf_counter() - t0
                t1 = time.perf_counter()
                result = self._work(item)
                self.work_seconds += time.perf_counter() - t1
                w = self._wait_for_room(item, result)
                if w is None or not self._put((item, result, w)):
                    return
        except BaseException as err:  # handed to the consumer, which raises it where it happened
            self._put(_Failure(err))
            return
        self._put(_END)

    def __iter__(self) -> Iterator[tuple[T, R]]:
        if self._thread.ident is None:
            msg = "use the Prefetcher in a with-statement: it starts its worker on entry"
            raise RuntimeError(msg)
        while True:
            obj = self._queue.get()
            if obj is _END:
                return
            if isinstance(obj, _Failure):
                raise obj.err
            item, result, w = obj  # type: ignore[misc]
            if w:
                with self._room:
                    self._held -= w
                    self._room.notify()
            yield item, result
