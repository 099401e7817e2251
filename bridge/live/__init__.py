"""The live service: ``mavatt serve``.

Owns the service itself (:mod:`.serve`), the links to the vehicle and the ground stations
(:mod:`.transports`), routing between them (:mod:`.router`), the IMU and GNSS stream rates it
asks for (:mod:`.stream_rates`) and the low-latency wait (:mod:`.spinloop`).

May import :mod:`estimator`, :mod:`calib`'s model, :mod:`bridge.logs` and bridge's shared
modules; nothing of the replay or sim wings.
"""
