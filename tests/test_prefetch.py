"""pedlog.pipeline.prefetch: order, bounded look-ahead, errors raised where they happened, clean stop."""

from __future__ import annotations

import threading
import time

import pytest

from pedlog.pipeline.prefetch import Prefetcher


def test_items_come_in_order_with_their_results() -> None:
    with Prefetcher(range(100), lambda i: i * i, depth=3) as pre:
        got = list(pre)
    assert got == [(i, i * i) for i in range(100)]
    assert pre.read_seconds >= 0 and pre.work_seconds >= 0


def test_look_ahead_is_bounded_by_depth() -> None:
    produced: list[int] = []

    def items():
        for i in range(50):
            produced.append(i)
            yield i

    with Prefetcher(items(), lambda i: i, depth=2) as pre:
        it = iter(pre)
        assert next(it) == (0, 0)
        time.sleep(0.3)  # give the worker every chance to run ahead
        # one handed out, two queued, one in the worker's hand waiting for room
        assert len(produced) <= 4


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


def test_leaving_early_stops_the_worker() -> None:
    def endless():
        i = 0
        while True:
            yield i
            i += 1

    before = threading.active_count()
    with Prefetcher(endless(), lambda i: i, depth=2) as pre:
        for item, _ in pre:
            if item == 3:
                break
    assert threading.active_count() == before


def test_must_be_entered() -> None:
    with pytest.raises(RuntimeError, match="with-statement"):
        list(Prefetcher(range(3), lambda i: i))
    with pytest.raises(ValueError, match="depth"):
        Prefetcher(range(3), lambda i: i, depth=0)
