"""An asyncio event loop that polls its sockets for a while before it sleeps.

A process that waits in ``epoll_wait`` lets its core go idle; when the next datagram comes,
the kernel must wake the core and the process first. On bare metal that costs microseconds;
on a virtual machine whose idle vCPUs halt at once (the host then has to schedule them again)
it costs hundreds of microseconds, sometimes milliseconds — more than everything ``serve`` does
with an IMU sample. :class:`SpinningSelector` keeps polling (``epoll_wait`` with a zero timeout)
for up to ``spin_s`` after the last event before it blocks, so at a steady IMU rate the core
never idles and a datagram is seen as soon as it is queued; when the link falls silent the
loop blocks as usual. The price is CPU: at rates whose period is shorter than ``spin_s``, one
core is kept busy.
"""

from __future__ import annotations

import asyncio
import selectors
import time
from collections.abc import Coroutine
from typing import Any, TypeVar

T = TypeVar("T")


class SpinningSelector(selectors.DefaultSelector):  # type: ignore[misc, valid-type]
    """The default selector, polling for up to ``spin_s`` (since the last event) before blocking."""

    def __init__(self, spin_s: float) -> None:
        super().__init__()
        if spin_s < 0:
            raise ValueError("spin_s must be >= 0")
        self.spin_s = spin_s
        self._last_event = time.monotonic()

    def select(self, timeout: float | None = None):
        start = time.monotonic()
        deadline = None if timeout is None else start + timeout
        spin_until = self._last_event + self.spin_s
        while True:
            events = super().select(0)
            now = time.monotonic()
            if events:
                self._last_event = now
                return events
            if deadline is not None and now >= deadline:
                return events
            if now >= spin_until:
                break
        remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
        events = super().select(remaining)
        if events:
            self._last_event = time.monotonic()
        return events


def run(main: Coroutine[Any, Any, T], spin_s: float = 0.0) -> T:
    """``asyncio.run(main)``, on a :class:`SpinningSelector` loop when ``spin_s`` > 0."""
    if spin_s <= 0:
        return asyncio.run(main)
    with asyncio.Runner(loop_factory=lambda: asyncio.SelectorEventLoop(SpinningSelector(spin_s))) as runner:
        return runner.run(main)
