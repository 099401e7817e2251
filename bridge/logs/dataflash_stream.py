"""An ArduPilot DataFlash log read stretch by stretch, so that a log of any size replays in the
memory of a short one.

:class:`~bridge.logs.dataflash.DataFlashReader` indexes the log one stretch (``chunk_bytes``) at a
time and each stretch's messages are decoded by :func:`bridge.logs.dataflash.decode` into one
:class:`~bridge.logs.contents.DecodedChunk`; the mapped pages behind the stretch being decoded are
then given back to the OS. What needs the whole log in :func:`bridge.logs.dataflash.scan` is decided
on its first part (``decide_bytes``, all of a shorter log, which therefore reads exactly as
``scan`` reads it): the parameters (system id, COMPASS_DEC), which message is the vehicle's
attitude (ATT, else XKQ) and the XKQ core (when the first part has neither ATT nor XKQ, on
the first stretch that has one).

The magnetometer is held as in ``scan`` — each IMU sample gets the latest MAG sample at or
before its time — among the MAG samples of the earlier stretches (only their latest counts
while time goes forward), of its own stretch and of the next one, so a MAG message logged a
little after IMU messages of later time is still found. On a log whose time only goes
forward that is exactly ``scan``'s answer (a test holds it to it for many stretch sizes).

GNSS fixes (:func:`bridge.logs.dataflash.gnss_fixes`): each GPS message's GPA follows it within
:data:`~bridge.logs.dataflash.GPA_WITHIN` messages, so it is looked for in the GPS's stretch and the
next one, and every stretch but the last holds at least that many messages (a stretch shorter
than ``chunk_bytes`` would otherwise be too few messages). The fixes are then ``scan``'s.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from dataclasses import replace

import numpy as np

from bridge.errors import InputError
from bridge.logs import dataflash
from bridge.logs.contents import DecodedChunk
from bridge.logs.dataflash import Choices, DataFlashReader, Window
from bridge.logs.tlog import TlogStats


class DataFlashStream:
    """A DataFlash log as :class:`~bridge.logs.contents.DecodedChunk` objects: :attr:`first_chunk`
    (the first part's), then :meth:`chunks` for the rest. :attr:`prefix` is the
    :class:`~bridge.logs.contents.LogContents` of the first part, :attr:`choices` what was decided on
    it; :attr:`stats` fills as the log is read and is complete after the last chunk."""

    def __init__(self, path: str | os.PathLike[str], progress: Callable[[int], None] | None,
                 decide_bytes: int, chunk_bytes: int) -> None:

        self._chunk = DecodedChunk
        self.reader = r = DataFlashReader(path, progress=progress, index_all=False)
        self.stats = TlogStats()
        self._chunk_bytes = max(1, chunk_bytes)
        self._mag_before = (np.zeros(0, np.int64), np.zeros((0, 3)))
        self._closed = False
        try:
            r.index_to(decide_bytes)
            while r.stats.messages == 0 and not r.done:
                r.index_to(r.pos + self._chunk_bytes)
            if r.stats.messages == 0:
                raise InputError(f"{r.path}: not a DataFlash log (no intact message found)")
            first = r.take()
            self.choices: Choices = dataflash.choose(r, first)
            self._pending = self._next_window()
            self.first_chunk, streams, references, fixes = self._decode(first, self._pending, log_ignored=True)
            self.prefix = dataflash.contents(r, first, self.choices, streams, references, fixes)
        except BaseException:
            r.close()
            raise
        if self._pending is None:
            self._finish()

    def chunks(self) -> Iterator:
        """The chunks after :attr:`first_chunk`, in log order."""
        try:
            while self._pending is not None:
                window = self._pending
                self._pending = self._next_window()
                chunk, _, _, _ = self._decode(window, self._pending)
                self.reader.release(self._pending.start if self._pending is not None else window.start)
                yield chunk
        finally:
            self._finish()

    def _next_window(self) -> Window | None:
        r = self.reader
        if r.done:
            return None
        start = r.stats.messages
        r.index_to(r.pos + self._chunk_bytes)
        while not r.done and r.stats.messages - start < dataflash.GPA_WITHIN:
            r.index_to(r.pos + self._chunk_bytes)
        dataflash.tlog_stats(r.stats, self.stats)
        return r.take()

    def _decode(self, window: Window, lookahead: Window | None, log_ignored: bool = False):
        r = self.reader
        c = self.choices
        if c.vehicle_kind is None or c.xkq_core is None:
            seen = dataflash.choose(r, window, warn=False)
            self.choices = replace(c, vehicle_kind=c.vehicle_kind or seen.vehicle_kind,
                                   xkq_core=c.xkq_core if c.xkq_core is not None else seen.xkq_core)
        mag_t, mag_g = dataflash.mag_samples(r, window)
        ahead_t, ahead_g = (dataflash.mag_samples(r, lookahead) if lookahead is not None
                            else (np.zeros(0, np.int64), np.zeros((0, 3))))
        before_t, before_g = self._mag_before
        streams, references = dataflash.decode(r, window, self.choices, np.concatenate([before_t, mag_t, ahead_t]),
                                               np.concatenate([before_g, mag_g, ahead_g]), log_ignored)
        # What later stretches need of this one's MAG: the sample a hold would pick last (the latest
        # time, the last logged of equal times).
        held_t, held_g = np.concatenate([before_t, mag_t]), np.concatenate([before_g, mag_g])
        if held_t.size:
            k = held_t.size - 1 - int(np.argmax(held_t[::-1]))
            self._mag_before = (held_t[k:k + 1], held_g[k:k + 1])
        fixes = dataflash.gnss_fixes(r, window, lookahead)
        gnss = {self.choices.sysid: fixes} if len(fixes) else {}
        dataflash.tlog_stats(r.stats, self.stats)
        return self._chunk(streams, references, r.pos, gnss), streams, references, fixes

    def _finish(self) -> None:
        """Close the reader (once): after the last chunk, with the stats complete and the damage
        reported; or when the chunks are abandoned."""
        if self._closed:
            return
        self._closed = True
        if self.reader.done:
            dataflash.tlog_stats(self.reader.stats, self.stats)
            dataflash.warn_damage(self.reader)
        self.reader.close()
