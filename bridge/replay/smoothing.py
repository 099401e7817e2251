"""``replay --smooth``: the smoothers' records on disk, their backward passes, and what they give read back.

A smoother needs the whole forward pass before it can say anything about the first sample, and
a long log's records do not fit in memory. So ``--smooth`` replays the log twice, in bounded
memory both times:

1. a forward pass without outputs, recording each run (:meth:`SmootherFiles.record`, per piece of
   samples, and :meth:`SmootherFiles.end_run`) into files of its own:

   * aided mode (:mod:`estimator.smoother`): the filter's epochs and updates;
   * fused mode (:mod:`estimator.fusion_smoother`): the samples themselves (time, gyro, specific
     force, field), the filter's attitude and bias at each, and in memory its final state, reversed;

2. the backward pass (:meth:`SmootherFiles.smooth`), each run's files read from the end in
   blocks (``BLOCK_EPOCHS`` epochs, ``BLOCK_SAMPLES`` samples), what it gives written in place
   into one more file: the smoothed epochs (aided) or the backward filter's attitude per sample
   (fused);
3. the ordinary replay again (the filters are deterministic: the same causal outputs, bit for
   bit), each run's samples taking their smoothed attitude from that file read forward
   (:meth:`SmootherFiles.run`). Fused mode does not run its filter a second time: the attitude
   and bias it recorded are given to the estimator instead (``update_batch(fused=…)``).

Everything lives in one temporary directory, removed when the replay ends, also on errors.
Disk: aided, about 0.7 KB per epoch (50 epochs a second: ~130 MB per flight hour); fused,
132 bytes per sample.
"""

from __future__ import annotations

import os
import tempfile

import numpy as np
from numpy.typing import NDArray

from bridge.errors import InputError, MavattError
from estimator import fusion_smoother, smoother
from estimator.fusion_batch import FusionState

BLOCK_EPOCHS = 16384  # epochs read (and smoothed) at a time by the backward pass
BLOCK_SAMPLES = 65536  # fused mode: samples read (and filtered backwards) at a time
_F8 = 8
# Fused mode's record of a sample for the backward filter: time (µs), gyro, specific force, field.
# The readings as float32: their rounding (10⁻⁷ of the value) is far below any sensor's noise and
# moved the smoothed attitude of a 1 M-sample flight by less than 10⁻⁶°. The forward outputs the
# second pass is given stay float64, so its causal outputs are a plain replay's bit for bit.
_SAMPLE = np.dtype([("t", "<f8"), ("gyro", "<f4", 3), ("accel", "<f4", 3), ("mag", "<f4", 3)])
_FORWARD_WIDTH = 7  # and of the forward filter's output there: attitude (4), gyro bias (3)


class _RunFiles:
    """One run's files and how many rows each holds (aided: epochs and updates; fused: samples and
    the forward filter's outputs, the backward filter's state at the run's end and its last attitude)."""

    def __init__(self, directory: str, run: int) -> None:
        base = os.path.join(directory, f"run{run}")
        self.epochs_path, self.updates_path, self.forward_path, self.smoothed_path = (
            f"{base}.{kind}" for kind in ("epochs", "updates", "forward", "smoothed"))
        self.epochs = self.updates = self.forward = 0
        for path in (self.epochs_path, self.updates_path, self.forward_path):
            open(path, "wb").close()
        self.backward: FusionState | None = None
        self.last_q: NDArray[np.float64] | None = None
        self.last_t_usec: int | None = None  # the run's last sample the recording pass saw


class SmootherFiles:
    """The smoothers' temporary files for one replay in ``mode`` ("aided" or "fused"), removed by
    :meth:`close`. ``max_dt_s``: the estimator's longest step (fused mode)."""

    def __init__(self, mode: str = "aided", max_dt_s: float = 0.1) -> None:
        if mode not in ("aided", "fused"):
            raise ValueError(f"no smoother for mode {mode!r}")
        self.mode = mode
        self.max_dt_s = max_dt_s
        try:
            self._dir = tempfile.TemporaryDirectory(prefix="mavatt-smooth-")
        except OSError as exc:
            raise MavattError(f"cannot make the smoother's temporary directory: {exc.strerror or exc}") from exc
        self._runs: list[_RunFiles] = []

    def close(self) -> None:
        self._dir.cleanup()

    @property
    def epochs(self) -> int:
        """Rows recorded over every run: epochs (aided), samples (fused)."""
        return sum(r.epochs for r in self._runs)

    def _files(self, run: int) -> _RunFiles:
        while len(self._runs) <= run:
            self._runs.append(_RunFiles(self._dir.name, len(self._runs)))
        return self._runs[run]

    def record(self, run: int, estimator, t_usec: NDArray[np.int64], gyro: NDArray[np.float64],
               accel: NDArray[np.float64], mag: NDArray[np.float64], q_nb: NDArray[np.float64],
               bias_rad_s: NDArray[np.float64]) -> None:
        """Run ``run``'s next samples (runs numbered from 0 in order), just estimated by ``estimator``
        (an :class:`estimator.attitude.AttitudeEstimator`): its outputs ``q_nb`` and ``bias_rad_s``
        (N, 3) per sample."""
        files = self._files(run)
        if t_usec.size:
            files.last_t_usec = int(t_usec[-1])
        if self.mode == "aided":
            self._append(files, *estimator.take_smoother_records())
            return
        if t_usec.size:
            rec = np.empty(t_usec.size, _SAMPLE)
            rec["t"], rec["gyro"], rec["accel"], rec["mag"] = t_usec, gyro, accel, mag
            _append_rows(files.epochs_path, rec)
            _append_rows(files.forward_path, np.column_stack([q_nb, bias_rad_s]))
            files.epochs += t_usec.size
            files.forward += t_usec.size
            files.last_q = q_nb[-1].copy()

    def end_run(self, run: int, estimator) -> None:
        """Run ``run`` has ended."""
        files = self._files(run)
        if self.mode == "aided":
            self._append(files, *estimator.take_smoother_records(final=True))
            return
        state = estimator.fused_state
        files.backward = state.time_reversed() if state is not None else None

    def _append(self, files: _RunFiles, epochs: NDArray[np.float64], updates: NDArray[np.float64]) -> None:
        for path, rows in ((files.epochs_path, epochs), (files.updates_path, updates)):
            if rows.shape[0]:
                _append_rows(path, np.ascontiguousarray(rows, np.float64))
        files.epochs += epochs.shape[0]
        files.updates += updates.shape[0]

    def smooth(self) -> None:
        """The backward pass over every run, from its end, in blocks."""
        if self.mode == "fused":
            for files in self._runs:
                self._fused_backward(files)
            return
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

    def _fused_backward(self, files: _RunFiles) -> None:
        """The fused filter backwards over one run's samples (estimator.fusion_smoother), its
        attitude per sample written in place (the last sample's: the forward one)."""
        n = files.epochs
        if files.backward is None or n == 0:
            files.epochs = 0  # the run ended inside the alignment window: nothing to smooth
            return
        _preallocate(files.smoothed_path, n * 4 * _F8)
        _write_at(files.smoothed_path, files.last_q.reshape(1, 4), (n - 1) * 4 * _F8)
        end = n
        while end > 1:
            start = max(1, end - BLOCK_SAMPLES)
            rec = _read(files.epochs_path, _SAMPLE, start - 1, end)  # samples start−1 … end−1
            gyro, accel, mag = (rec[name].astype(np.float64) for name in ("gyro", "accel", "mag"))
            dt = np.minimum(np.diff(rec["t"]) * 1e-6, self.max_dt_s)
            q = fusion_smoother.run_backward(files.backward, gyro[1:], accel[:-1], mag[:-1], dt)
            _write_at(files.smoothed_path, q, (start - 1) * 4 * _F8)
            end = start

    def run(self, run: int) -> SmoothedRun | SmoothedFusedRun:
        """Run ``run``'s smoothed attitude, to be read forward. Every run the second pass meets was
        recorded by the first: one more is an InputError (the log grew, by a reboot)."""
        if run >= len(self._runs):
            raise grown_log_error()
        files = self._runs[run]
        if self.mode == "fused":
            return SmoothedFusedRun(files.smoothed_path, files.epochs, files.forward_path, files.forward)
        return SmoothedRun(files.smoothed_path, files.epochs, files.last_t_usec)


def grown_log_error() -> InputError:
    """A run of the second pass has samples the first did not see."""
    return InputError("the log grew between --smooth's two passes (is it still being written?); "
                      "replay it again once it is complete")


class SmoothedRun:
    """A run's smoothed epochs read forward as its samples come (:meth:`samples`), a block at a time.
    ``last_t_usec``: the run's last sample in the recording pass; a later one is an InputError,
    as the smoother knows nothing of it."""

    def __init__(self, path: str, rows: int, last_t_usec: int | None) -> None:
        self._path = path
        self._rows = rows
        self._last_t_usec = last_t_usec
        self._next = 0  # the next row of the file to read
        self._held = np.zeros((0, smoother.SMOOTHED_WIDTH))

    def samples(self, t_usec: NDArray[np.int64], q_nb: NDArray[np.float64], attitude_cov: NDArray[np.float64]
                ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The smoothed attitude (N, 4) and covariance (N, 6) of the run's next samples (see
        :func:`estimator.smoother.smoothed_samples`)."""
        if t_usec.size:
            if self._last_t_usec is not None and int(t_usec[-1]) > self._last_t_usec:
                raise grown_log_error()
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


class SmoothedFusedRun:
    """Fused mode: a run's backward attitude read forward, a block at a time, blended with the
    forward one (:func:`estimator.fusion_smoother.blend`) as the run's samples come; and, before
    that, the forward filter's recorded outputs for them (:meth:`forward`)."""

    def __init__(self, path: str, rows: int, forward_path: str, forward_rows: int) -> None:
        self._path = path
        self._rows = rows
        self._next = 0
        self._forward_path = forward_path
        self._forward_rows = forward_rows
        self._forward_next = 0

    def forward(self, n: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The forward filter's attitude (n, 4) and bias (n, 3) for the run's next n samples as the
        recording pass gave them. InputError when the run has more samples than it recorded: the
        log grew between the passes (a log still being written), and the filter cannot take over
        from outputs it did not compute."""
        if self._forward_next + n > self._forward_rows:
            raise grown_log_error()
        rows = _read(self._forward_path, _FORWARD_WIDTH, self._forward_next, self._forward_next + n)
        self._forward_next += n
        return np.ascontiguousarray(rows[:, :4]), np.ascontiguousarray(rows[:, 4:])

    def samples(self, t_usec: NDArray[np.int64], q_nb: NDArray[np.float64], attitude_cov: NDArray[np.float64]
                ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The smoothed attitude (N, 4) of the run's next samples, and NaN for its covariance (N, 6):
        the fused filter has none."""
        n = t_usec.size
        nan = np.full((n, 6), np.nan)
        if self._next + n > self._rows:  # a run the backward filter did not cover
            return q_nb.copy(), nan
        q_back = _read(self._path, 4, self._next, self._next + n)
        self._next += n
        return fusion_smoother.blend(q_nb, q_back), nan


def _error(path: str, exc: OSError) -> MavattError:
    return MavattError(f"smoother's temporary file {path}: {exc.strerror or exc}")


def _append_rows(path: str, rows: NDArray[np.float64]) -> None:
    try:
        with open(path, "ab") as f:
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


def _read(path: str, row: int | np.dtype, start: int, stop: int) -> NDArray:
    """Rows [start, stop) of a file of rows ``row``: that many float64, or a record type."""
    row = np.dtype((np.float64, row)) if isinstance(row, int) else row
    n, size = stop - start, row.itemsize
    try:
        with open(path, "rb") as f:
            f.seek(start * size)
            data = f.read(n * size)
    except OSError as exc:
        raise _error(path, exc) from exc
    if len(data) != n * size:
        raise _error(path, OSError(f"short read ({len(data)} of {n * size} bytes)"))
    return np.frombuffer(data, row).copy()
