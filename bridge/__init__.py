"""mavatt's bridge: everything between the estimator and the outside world.

Four wings, each a subpackage, and a few modules beside them:

* :mod:`bridge.logs` — bytes in, SI samples out: the MAVLink codec, tlogs, ArduPilot DataFlash,
  PX4 ULog, format sniffing, units, the IMU and GNSS messages, the time rules; and the log
  formats mavatt writes (tlog, MCAP).
* :mod:`bridge.replay` — the post-flight pipeline: the streamed replay, the comparison with
  the vehicle's own attitude and the truth, batches of logs (Dask), and the outputs (CSV,
  annotated tlog, MCAP, plots).
* :mod:`bridge.live` — ``mavatt serve``: links, routing between vehicle and ground stations,
  stream rates, the spin loop.
* :mod:`bridge.sim` — the simulated vehicle, written to a file or flown on a live link.

Beside them: :mod:`bridge.cli` (the ``mavatt`` command) and :mod:`bridge.calib_cmd` (``mavatt
calib``); and what several wings share, which imports no wing: :mod:`bridge.errors`,
:mod:`bridge.compile_notice` (saying so when the kernels compile), :mod:`bridge.kernel_cache`
(where they are cached: importing this package sets it, before any kernel is defined),
:mod:`bridge.calibfile` (calibration files) and :mod:`bridge.declination` (where the
declination comes from).

Layers, lowest first, each importing only from those below it: ``errors``, ``compile_notice``
and ``kernel_cache``; ``logs``, ``calibfile`` and ``declination``, independent of one another;
``live``; ``replay``, ``sim`` and ``calib_cmd``, independent of one another, and ``replay``
reaching into neither ``live`` nor ``sim``; ``cli``. :mod:`estimator` and :mod:`calib` import
nothing of bridge, and no package has an import circle. pyproject.toml's
``[tool.importlinter]`` states this as contracts, which the test suite checks.
"""

from bridge import kernel_cache as _kernel_cache

_kernel_cache.configure()
