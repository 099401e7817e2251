"""The outputs' thread: every call reaches the sinks in order, errors come back to the caller,
a failed replay's outputs are closed with None, and at most ``depth`` calls wait."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from bridge.replay.chunks import EstimateChunk, ReferenceChunk, StreamInfo
from bridge.replay.sink_thread import SinkThread

INFO = StreamInfo("in.tlog", "tlog", 1, "raw_imu", True)


def estimate_chunk(n: int, first: int = 0) -> EstimateChunk:
    t = np.arange(first, first + n, dtype=np.int64)
    three = np.zeros((n, 3))
    return EstimateChunk(t, t, np.tile([1.0, 0, 0, 0], (n, 1)), three, three, three, three, three, three,
                         np.ones(n, bool))


def reference_chunk(n: int) -> ReferenceChunk:
    return ReferenceChunk("ATTITUDE", np.arange(n), np.arange(n), np.tile([1.0, 0, 0, 0], (n, 1)))


class Recorder:
    def __init__(self, fail_on: str | None = None, gate: threading.Event | None = None) -> None:
        self.calls: list[tuple] = []
        self.fail_on = fail_on
        self.gate = gate
        self.thread_names: set[str] = set()

    def _record(self, *call) -> None:
        self.thread_names.add(threading.current_thread().name)
        if self.gate is not None:
            assert self.gate.wait(timeout=10.0)
        self.calls.append(call)
        if call[0] == self.fail_on:
            raise OSError(28, "No space left on device")

    def start(self, info):
        self._record("start", info)

    def estimates(self, chunk):
        self._record("estimates", int(chunk.t_usec[0]))

    def references(self, name, chunk):
        self._record("references", name)

    def close(self, summary):
        self.calls.append(("close", summary))
        if summary is not None and self.fail_on == "close":
            raise OSError(28, "No space left on device")


def no_sink_thread_left() -> bool:
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:
        if not any(t.name == "mavatt-sinks" for t in threading.enumerate()):
            return True
        time.sleep(0.01)
    return False


def test_every_call_reaches_every_sink_in_order_from_another_thread() -> None:
    sinks = [Recorder(), Recorder()]
    out = SinkThread(sinks, depth=2)
    out.start(INFO)
    for k in range(20):
        out.estimates(estimate_chunk(3, first=10 * k))
        out.references("vehicle", reference_chunk(2))
    out.close({"ok": 1})
    expected = [("start", INFO)]
    for k in range(20):
        expected += [("estimates", 10 * k), ("references", "vehicle")]
    for sink in sinks:
        assert sink.calls == expected + [("close", {"ok": 1})]
        assert sink.thread_names == {"mavatt-sinks"}
    assert no_sink_thread_left()


def test_a_sinks_error_comes_back_and_every_sink_is_closed_with_none() -> None:
    failing, other = Recorder(fail_on="estimates"), Recorder()
    out = SinkThread([failing, other], depth=1)
    out.start(INFO)
    with pytest.raises(OSError, match="No space left"):
        for k in range(1000):  # the error surfaces at one of the next calls
            out.estimates(estimate_chunk(1, first=k))
            time.sleep(0.001)
    out.close(None)  # what replay_into does on failure
    assert failing.calls[-1] == ("close", None) and other.calls[-1] == ("close", None)
    assert [c for c in failing.calls if c[0] == "estimates"] == [("estimates", 0)]  # nothing after the failure
    assert [c for c in other.calls if c[0] == "estimates"] == []
    assert no_sink_thread_left()


def test_an_error_found_only_at_close_is_raised_by_close() -> None:
    failing, other = Recorder(fail_on="references"), Recorder()
    out = SinkThread([failing, other])
    out.start(INFO)
    out.references("truth", reference_chunk(1))
    with pytest.raises(OSError):
        out.close({"ok": 1})
    assert failing.calls[-1] == ("close", None) and other.calls[-1] == ("close", None)
    assert no_sink_thread_left()


def test_a_failing_close_closes_the_rest_with_none() -> None:
    first, second = Recorder(fail_on="close"), Recorder()
    out = SinkThread([first, second])
    out.start(INFO)
    with pytest.raises(OSError):
        out.close({"ok": 1})
    assert first.calls[-1] == ("close", {"ok": 1}) and second.calls[-1] == ("close", None)
    assert no_sink_thread_left()


def test_close_none_drops_what_waits_and_stops_the_thread() -> None:
    gate = threading.Event()
    sink = Recorder(gate=gate)
    out = SinkThread([sink], depth=3)
    out.start(INFO)  # the worker blocks on the gate inside start
    for k in range(3):
        out.estimates(estimate_chunk(1, first=k))
    closer = threading.Thread(target=out.close, args=(None,))
    closer.start()
    time.sleep(0.05)
    gate.set()
    closer.join(timeout=10.0)
    assert not closer.is_alive()
    assert sink.calls[0] == ("start", INFO) and sink.calls[-1] == ("close", None)
    assert len(sink.calls) < 5  # the queued estimates were dropped (at most the one in hand ran)
    assert no_sink_thread_left()


def test_at_most_depth_calls_wait_for_a_slow_sink() -> None:
    gate = threading.Event()
    out = SinkThread([Recorder(gate=gate)], depth=2)
    out.start(INFO)
    issued = []

    def produce() -> None:
        for k in range(50):
            out.estimates(estimate_chunk(1, first=k))
            issued.append(k)

    producer = threading.Thread(target=produce, daemon=True)
    producer.start()
    time.sleep(0.3)
    assert len(issued) <= 3  # start in hand, two queued, one blocked put at most
    gate.set()
    producer.join(timeout=10.0)
    assert len(issued) == 50
    out.close({"ok": 1})
    assert no_sink_thread_left()


def test_sinks_never_started_are_closed_directly() -> None:
    sink = Recorder()
    SinkThread([sink]).close(None)
    assert sink.calls == [("close", None)]
    with pytest.raises(ValueError):
        SinkThread([sink], depth=0)
