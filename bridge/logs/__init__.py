"""Log formats and messages: bytes in, SI samples out (and the formats mavatt writes).

Owns the MAVLink codec (:mod:`.codec`, :mod:`.fastscan`), telemetry logs (:mod:`.tlog`),
ArduPilot DataFlash (:mod:`.dataflash`, :mod:`.dataflash_stream`), PX4 ULog (:mod:`.ulog`),
telling them apart (:mod:`.logformat`) and reading any of them whole or streamed
(:mod:`.logscan`, :mod:`.prefetch`) into what every reader produces (:mod:`.contents`); the
IMU and GNSS messages and their units (:mod:`.imu_messages`, :mod:`.gnss_messages`,
:mod:`.units`); the time rules that decide which sample is used (:mod:`.timeline`,
:mod:`.timeline_batch`); the MCAP channels and their schemas (:mod:`.mcap_writer`), the
message mavatt sends (:mod:`.attitude_message`) and how every output file ends (:mod:`.outfile`).

May import :mod:`estimator`, :mod:`calib`'s model and :mod:`bridge.errors`; nothing of the
other wings.
"""
