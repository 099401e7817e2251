"""``replay --smooth``: the smoother's records on disk, its backward pass, and the smoothed epochs read back.

The smoother (:mod:`estimator.smoother`) needs the whole forward pass before it can say anything
about the first sample, and a long log's records do not fit in memory. So ``--smooth`` replays
the log twice, in bounded memory both times:

1. a forward pass without outputs, the aided filter recording each run's epochs and updates,
   appended to two files per run (:meth:`SmootherFiles.record`);
2. the backward pass (:meth:`SmootherFiles.smooth`), each run's files read from the end in
   blocks of ``BLOCK_EPOCHS`` epochs, its smoothed epochs written in place into a third file;
3. the ordinary replay again (the filter is deterministic: the same causal outputs, bit for
   bit), each run's samples taking their smoothed attitude from the smoothed epochs read
   forward (:class:`SmoothedRun`).

Everything lives in one temporary directory, removed when the replay ends, also on errors.
Disk: about 0.6 KB per epoch (50 epochs a second of flight: ~100 MB per flight hour).
"""

from __future__ import annotations

import os
import tempfile

import numpy as np
from numpy.typing import NDArray

from bridge.errors import MavattError
from estimator import smoother

BLOCK_EPOCHS = 16384  # epochs read (and smoothed) at a time by the backward pass
_F8 = 8


class _RunFiles:
    """One run's three files and how many rows each holds."""

    def __init__(self, directory: str, run: int) -> None:
        base = os.path.join(directory, f"run{run}")
        self.epochs_path, self.updates_path, self.smoothed_path = (f"{base}.{kind}" for kind in
                                                                   ("epochs", "updates", "smoothed"))
        self.epochs = self.updates = 0
        for path in (self.epochs_path, self.updates_path):
            open(path, "wb").close()


class SmootherFiles:
    """The smoother's temporary files for one replay: a context manager that removes them."""

    def __init__(self) -> None:
        try:
            self._dir = tempfile.TemporaryDirectory(prefix="mavatt-smooth-")
        except OSError as exc:
            raise MavattError(f"cannot make the smoother's temporary directory: {exc.strerror or exc}") from exc
        self._runs: list[_RunFiles] = []

    def __enter__(self) -> SmootherFiles:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._dir.cleanup()

    @property
    def epochs(self) -> int:
        """Epochs recorded, over every run."""
        return sum(r.epochs for r in self._runs)

    def record(self, run: int, epochs: NDArray[np.float64], updates: NDArray[np.float64]) -> None:
        """Append run ``run``'s next records (runs numbered from 0 in order)."""
        while len(self._runs) <= run:
            self._runs.append(_RunFiles(self._dir.name, len(self._runs)))
        files = self._runs[run]
        for path, rows in ((files.epochs_path, epochs), (files.updates_path, updates)):
            if rows.shape[0]:
                _write(path, np.ascontiguousarray(rows, np.float64), append=True)
        files.epochs += epochs.shape[0]
        files.updates += updates.shape[0]

    def smooth(self) -> None:
        """The backward pass over every run, last epoch first, in blocks."""
        for files in self._runs:
            _preallocate(files.smoothed_path, files.epochs * smoother.SMOOTHED_WIDTH * _F8)
            back = smoother.Backward()
            end, u_end = files.epochs, files.updates
            while end > 0:
                start = max(0, end - BLOCK_EPOCHS)
                epochs = _read(files.epochs_path, smoother.EPOCH_WIDTH, start, end)
                n_up = int(epochs[:, smoother.EP_N_UP].sum())
                updates = _read(files.updates_path, smoother.UPDATE_WIDTH, u_end - n_up, u_end)
                out = back.run(epochs, updates)
                _write_at(files.smoothed_path, out, start * smoother.SMOOTHED_WIDTH * _F8)
                end, u_end = start, u_end - n_up
            if u_end != 0:
                raise RuntimeError(f"smoother records of run {self._runs.index(files)} do not add up")

    def run(self, run: int) -> SmoothedRun:
        """Run ``run``'s smoothed epochs, to be read forward (none: a run the aided filter never reached)."""
        if run >= len(self._runs):
            return SmoothedRun(None, 0)
        files = self._runs[run]
        return SmoothedRun(files.smoothed_path, files.epochs)


class SmoothedRun:
    """A run's smoothed epochs read forward as its samples come (:meth:`samples`), a block at a time."""

    def __init__(self, path: str | None, rows: int) -> None:
        self._path = path
        self._rows = rows
        self._next = 0  # the next row of the file to read
        self._held = np.zeros((0, smoother.SMOOTHED_WIDTH))

    def samples(self, t_usec: NDArray[np.int64], q_nb: NDArray[np.float64], attitude_cov: NDArray[np.float64]
                ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The smoothed attitude (N, 4) and covariance (N, 6) of the run's next samples (see
        :func:`estimator.smoother.smoothed_samples`)."""
        if t_usec.size:
            last = float(t_usec[-1])
            # hold every epoch up to the last sample and the first one after it
            while self._next < self._rows and (not self._held.shape[0] or self._held[-1, smoother.SM_T] <= last):
                stop = min(self._rows, self._next + BLOCK_EPOCHS)
                block = _read(self._path, smoother.SMOOTHED_WIDTH, self._next, stop)
                self._held = np.concatenate([self._held, block]) if self._held.shape[0] else block
                self._next = stop
        q_s, cov_s, reached = smoother.smoothed_samples(t_usec, q_nb, attitude_cov, self._held)
        self._held = self._held[reached:]
        return q_s, cov_s


def _error(path: str, exc: OSError) -> MavattError:
    return MavattError(f"smoother's temporary file {path}: {exc.strerror or exc}")


def _write(path: str, rows: NDArray[np.float64], append: bool) -> None:
    try:
        with open(path, "ab" if append else "wb") as f:
            f.write(rows.tobytes())
    except OSError as exc:
        raise _error(path, exc) from exc


def _preallocate(path: str, size: int) -> None:
    try:
        with open(path, "wb") as f:
            f.truncate(size)
    except OSError as exc:
        raise _error(path, exc) from exc


def _write_at(path: str, rows: NDArray[np.float64], offset: int) -> None:
    try:
        with open(path, "r+b") as f:
            f.seek(offset)
            f.write(np.ascontiguousarray(rows).tobytes())
    except OSError as exc:
        raise _error(path, exc) from exc


def _read(path: str, width: int, start: int, stop: int) -> NDArray[np.float64]:
    """Rows [start, stop) of a file of float64 rows ``width`` wide."""
    n = stop - start
    try:
        with open(path, "rb") as f:
            f.seek(start * width * _F8)
            data = f.read(n * width * _F8)
    except OSError as exc:
        raise _error(path, exc) from exc
    if len(data) != n * width * _F8:
        raise _error(path, OSError(f"short read ({len(data)} of {n * width * _F8} bytes)"))
    return np.frombuffer(data, np.float64).reshape(n, width).copy()
