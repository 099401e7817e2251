"""The background-thread iterator: same items in order, errors surface, bounded look-ahead."""

from __future__ import annotations

import threading
import time

import pytest

from bridge.logs.prefetch import prefetch


def test_same_items_in_order() -> None:
    assert list(prefetch(iter(range(1000)), depth=3)) == list(range(1000))
    assert list(prefetch(iter([]))) == []


def test_producer_error_comes_out_of_the_consumer_after_the_good_items() -> None:
    def items():
        yield 1
        yield 2
        raise OSError("disk gone")

    got = []
    with pytest.raises(OSError, match="disk gone"):
        for x in prefetch(items()):
            got.append(x)
    assert got == [1, 2]


def test_look_ahead_is_bounded_and_an_early_stop_ends_the_thread() -> None:
    produced = []

    def items():
        for k in range(10_000):
            produced.append(k)
            yield k

    it = prefetch(items(), depth=2)
    assert next(it) == 0
    time.sleep(0.2)
    assert len(produced) <= 4  # the one taken, two queued, one waiting to be put
    it.close()
    deadline = time.monotonic() + 5
    while any(t.name == "mavatt-prefetch" for t in threading.enumerate()) and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not any(t.name == "mavatt-prefetch" for t in threading.enumerate())
    assert len(produced) <= 5


def test_depth_must_be_positive() -> None:
    with pytest.raises(ValueError):
        list(prefetch(iter([1]), depth=0))
