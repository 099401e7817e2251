"""The post-flight pipeline: ``mavatt replay``.

Owns the command (:mod:`.command`), one log into its sinks (:mod:`.pipeline`), streamed in
bounded memory (:mod:`.stream`, :mod:`.chunks`), the comparison with the vehicle's attitude and the truth
(:mod:`.compare`), batches of logs and Dask (:mod:`.batch`), and the sinks: CSV
(:mod:`.outputs`, :mod:`.csvfast`), annotated tlog, MCAP (:mod:`.mcap_out`, :mod:`.mcap_bulk`),
plots (:mod:`.plotting`), each ending its file alike (:mod:`bridge.logs.outfile`) and running in
a thread of its own (:mod:`.sink_thread`).

May import :mod:`estimator`, :mod:`bridge.logs` and bridge's shared modules; nothing of the
live or sim wings.
"""
