"""The simulated vehicle: ``mavatt sim``.

Owns the model (:mod:`.simulation`: motion, IMU errors, the GNSS receiver, the earth's field;
pure numpy), the command that writes it to a tlog (:mod:`.command`) and the vehicle flown on a
live link (:mod:`.live`).

May import :mod:`estimator`, :mod:`bridge.logs`, :mod:`bridge.live`'s links and bridge's shared
modules.
"""
