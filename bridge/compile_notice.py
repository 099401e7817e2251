"""Saying so when the compiled kernels compile.

mavatt's loops are numba kernels cached on disk (``cache=True``, in the directory
:mod:`bridge.kernel_cache` chooses). On a machine's first run, and after a source changed,
they compile — about 10–20 s for a replay, during which nothing else would show — and every
later run loads them in well under a second. :func:`compile_notice` reports the first
compilation as it begins and, at the end, how long compiling took; runs that only load cached
kernels say nothing.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator

from numba.core import event

STARTING = ("compiling mavatt's kernels for this machine (once: later runs load them from the cache, "
            "in well under a second)...")
FINISHED = "compiled {n} kernels in {seconds:.1f} s; cached for later runs"


class CompileWatch(event.Listener):
    """Listens to ``numba:compile`` events and times the outermost compilations."""

    def __init__(self, say: Callable[[str], None]) -> None:
        self.say = say
        self.compiled = 0  # outermost compilations (a kernel with the kernels it calls counts once)
        self.seconds = 0.0
        self._depth = 0
        self._began = 0.0

    def on_start(self, ev: event.Event) -> None:
        if self._depth == 0:
            if self.compiled == 0:
                self.say(STARTING)
            self._began = time.perf_counter()
        self._depth += 1

    def on_end(self, ev: event.Event) -> None:
        self._depth -= 1
        if self._depth == 0:
            self.compiled += 1
            self.seconds += time.perf_counter() - self._began


@contextlib.contextmanager
def compile_notice(say: Callable[[str], None]) -> Iterator[CompileWatch]:
    """Within the block, report the first kernel compilation through ``say`` as it begins, and
    on leaving the block how many compiled and in how long (nothing when none did)."""
    watch = CompileWatch(say)
    try:
        with event.install_listener("numba:compile", watch):
            yield watch
    finally:
        if watch.compiled:
            say(FINISHED.format(n=watch.compiled, seconds=watch.seconds))


def is_notice(line: str) -> bool:
    """Whether a line of stderr is one of this notice's (after any ``mavatt: `` prefix)."""
    text = line.removeprefix("mavatt: ")
    return text == STARTING or (text.startswith("compiled ") and text.endswith(FINISHED.rsplit(";", 1)[1]))
