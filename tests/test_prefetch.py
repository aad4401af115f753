"""pedlog.pipeline.prefetch: order, bounded look-ahead, errors raised where they happened, clean stop."""

from __future__ import annotations

import queue
import threading
import types

import pytest

from pedlog.pipeline import prefetch
from pedlog.pipeline.prefetch import Prefetcher

WORKER_NAME = "pedlog-prefetch"
WAIT_S = 30.0  # generous: only a hang reaches it, and a hang fails the test instead of passing it


def _new_workers(before: set[threading.Thread]) -> list[threading.Thread]:
    """Return the prefetch worker threads started since `before` was taken."""
    return [t for t in threading.enumerate() if t.name == WORKER_NAME and t not in before]


def _workers() -> set[threading.Thread]:
    return {t for t in threading.enumerate() if t.name == WORKER_NAME}


class _Clock:
    """A perf_counter that moves only when the test says: the timers then add up to known amounts, exactly."""

    def __init__(self) -> None:
        self.now = 0.0

    def perf_counter(self) -> float:
        return self.now


def test_items_come_in_order_with_their_results() -> None:
    with Prefetcher(range(100), lambda i: i * i, depth=3) as pre:
        got = list(pre)
    assert got == [(i, i * i) for i in range(100)]


def test_timers_add_up_reading_and_working_apart(monkeypatch: pytest.MonkeyPatch) -> None:
    clock = _Clock()
    monkeypatch.setattr(prefetch, "time", types.SimpleNamespace(perf_counter=clock.perf_counter))

    def items():
        for i in range(10):
            clock.now += 2.0  # producing each item takes 2 s
            yield i

    def work(i: int) -> int:
        clock.now += 3.0  # working on it, 3 s
        return -i

    with Prefetcher(items(), work, depth=2) as pre:
        got = list(pre)
    assert got == [(i, -i) for i in range(10)]
    assert (pre.read_seconds, pre.work_seconds) == (20.0, 30.0)


class _WatchedQueue(queue.Queue):
    """A queue.Queue that notes each item a put finds no room for: the worker has then run as far ahead as it may."""

    def __init__(self, maxsize: int = 0) -> None:
        super().__init__(maxsize)
        self.no_room_for: list[int] = []  # the index of each item a put found the queue full for
        self.noted = threading.Condition()

    def put(self, item: object, block: bool = True, timeout: float | None = None) -> None:
        if self.full():
            with self.noted:
                self.no_room_for.append(item[0] if isinstance(item, tuple) else -1)
                self.noted.notify_all()
        super().put(item, block, timeout)

    def wait_no_room_for(self, index: int) -> int:
        """Wait until a put finds no room for item `index` or a later one; return the latest such item."""
        with self.noted:
            assert self.noted.wait_for(lambda: max(self.no_room_for, default=-1) >= index, WAIT_S), (
                f"the worker never found the queue full while holding item {index}"
            )
            return max(self.no_room_for)


def test_look_ahead_is_bounded_by_depth(monkeypatch: pytest.MonkeyPatch) -> None:
    made: list[_WatchedQueue] = []

    def make_queue(maxsize: int = 0) -> _WatchedQueue:
        made.append(_WatchedQueue(maxsize))
        return made[-1]

    monkeypatch.setattr(prefetch, "queue", types.SimpleNamespace(Queue=make_queue, Empty=queue.Empty, Full=queue.Full))
    produced: list[int] = []

    def items():
        for i in range(50):
            produced.append(i)
            yield i

    depth = 2
    with Prefetcher(items(), lambda i: i, depth=depth) as pre:
        (q,) = made
        it = iter(pre)
        for taken in range(1, 4):
            assert next(it) == (taken - 1, taken - 1)
            # `taken` handed out, `depth` queued, and item taken + depth read and waiting for room; nothing more.
            # No sleep: the queue says when the worker found no room, and for which item.
            assert q.wait_no_room_for(taken + depth) == taken + depth
            assert len(produced) == taken + depth + 1


def test_a_worker_error_is_raised_on_the_consumer_after_the_items_before_it() -> None:
    def work(i: int) -> int:
        if i == 5:
            raise ValueError("bad item 5")
        return i

    seen = []

    def consume() -> None:
        with Prefetcher(range(10), work) as pre:
            seen.extend(item for item, _ in pre)

    with pytest.raises(ValueError, match="bad item 5"):
        consume()
    assert seen == [0, 1, 2, 3, 4]


def _endless():
    i = 0
    while True:
        yield i
        i += 1


def test_leaving_early_stops_the_worker() -> None:
    before = _workers()
    with Prefetcher(_endless(), lambda i: i, depth=2) as pre:
        (worker,) = _new_workers(before)  # this Prefetcher's own thread, whatever else runs in the process
        assert worker.is_alive()
        for item, _ in pre:
            if item == 3:
                break
    assert not worker.is_alive()  # leaving the with-statement joined it


def test_an_exception_in_the_consumer_stops_the_worker() -> None:
    before = _workers()

    def consume() -> None:
        with Prefetcher(_endless(), lambda i: i, depth=2) as pre:
            (worker,) = _new_workers(before)
            found.append(worker)
            for item, _ in pre:
                if item == 3:
                    raise KeyboardInterrupt

    found: list[threading.Thread] = []
    with pytest.raises(KeyboardInterrupt):
        consume()
    (worker,) = found
    assert not worker.is_alive()


def test_must_be_entered() -> None:
    with pytest.raises(RuntimeError, match="with-statement"):
        list(Prefetcher(range(3), lambda i: i))
    with pytest.raises(ValueError, match="depth"):
        Prefetcher(range(3), lambda i: i, depth=0)
