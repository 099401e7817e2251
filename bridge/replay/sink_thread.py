"""Run a replay's outputs in a thread of their own, fed through a bounded queue.

Writing the outputs (formatting CSV rows, packing MAVLink frames, writing files) is a third
of a replay's work, and most of it runs in compiled code or in the kernel's ``write`` with
the GIL released. :class:`SinkThread` is one :class:`~bridge.replay.chunks.Sink` that hands
every call on to the real sinks, in order, from a background thread, so the estimator goes
on with the next chunk while the last one is written. At most ``depth`` calls wait in
between, so memory stays bounded.

Errors keep their meaning: an exception raised by a sink in the thread comes out of the next
call made on the :class:`SinkThread` (or its ``close``), and then nothing more reaches the
sinks but ``close(None)``, which removes what they wrote.
"""

from __future__ import annotations

import queue
import threading

from bridge.replay.chunks import EstimateChunk, ReferenceChunk, Sink, StreamInfo, close_all

_STOP = object()


class SinkThread:
    """The sinks ``sinks`` behind one queue and one thread (started by :meth:`start`).

    ``close(summary)`` waits for every queued call, then closes the sinks in the thread as
    :func:`bridge.replay.chunks.close_all` does (when one fails, the rest are closed with
    None and the first error is raised here). ``close(None)`` drops what is still queued and
    closes every sink with None once the worker has stopped.
    """

    def __init__(self, sinks: list[Sink], depth: int = 4) -> None:
        if depth < 1:
            raise ValueError("depth must be >= 1")
        self.sinks = sinks
        self._queue: queue.Queue = queue.Queue(maxsize=depth)
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self._drop = False  # set by close(None): the worker skips what is queued
        self._inner_closed = False

    def start(self, info: StreamInfo) -> None:
        self._thread = threading.Thread(target=self._work, name="mavatt-sinks", daemon=True)
        self._thread.start()
        self._put(("start", info))

    def estimates(self, chunk: EstimateChunk) -> None:
        self._put(("estimates", chunk))

    def references(self, name: str, chunk: ReferenceChunk) -> None:
        self._put(("references", name, chunk))

    def close(self, summary: dict | None) -> None:
        if self._thread is None:  # never started: the sinks are closed here
            if summary is None:
                for sink in self.sinks:
                    sink.close(None)
            else:
                close_all(self.sinks, summary)
            return
        if summary is None:
            self._drop = True
        else:
            self._queue.put(("close", summary))
        self._queue.put(_STOP)  # the worker always drains the queue, so this returns
        self._thread.join()
        self._thread = None
        if summary is not None and self._error is None:
            return
        if not self._inner_closed:
            for sink in self.sinks:
                sink.close(None)
        if summary is not None:
            raise self._error

    def _put(self, item: tuple) -> None:
        if self._error is not None:
            raise self._error
        self._queue.put(item)

    def _work(self) -> None:
        while True:
            item = self._queue.get()
            if item is _STOP:
                return
            if self._error is not None or self._drop:
                continue  # after a failure only the stop matters
            try:
                kind, *args = item
                if kind == "close":
                    self._inner_closed = True
                    close_all(self.sinks, args[0])
                else:
                    for sink in self.sinks:
                        getattr(sink, kind)(*args)
            except BaseException as exc:  # raised by the caller's next call, or by close
                self._error = exc
