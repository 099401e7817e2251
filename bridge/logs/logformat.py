"""Which kind of log a file is, judged by its content, never its extension.

* ``ulog``: PX4 ULog, the magic ``ULog`` 01 12 35 at offset 0.
* ``dataflash``: ArduPilot DataFlash, the first message is the FMT that describes FMT itself
  (``A3 95 80 80 59`` …: header, type 128, type 128, length 89).
* ``tlog``: a MAVLink telemetry log (:func:`bridge.logs.tlog.is_probably_tlog`: framed MAVLink with
  plausible 8-byte timestamps in the first 4 KB).
* ``empty`` (0 bytes) or ``unknown``.
"""

from __future__ import annotations

import os

from bridge.errors import InputError
from bridge.logs.tlog import is_probably_tlog

FORMATS = ("tlog", "dataflash", "ulog")
ULOG_MAGIC = b"ULog\x01\x12\x35"
DATAFLASH_START = b"\xa3\x95\x80\x80\x59"  # header A3 95, FMT (128) describing FMT (128), 89 bytes long


def is_ulog(head: bytes) -> bool:
    """True when ``head`` (the first bytes of a file) starts with ULog's magic."""
    return head[:7] == ULOG_MAGIC


def is_dataflash(head: bytes) -> bool:
    """True when ``head`` (the first bytes of a file) starts with DataFlash's FMT-of-FMT message."""
    return head[:5] == DATAFLASH_START


def sniff(path: str | os.PathLike[str]) -> str:
    """``"tlog"``, ``"dataflash"``, ``"ulog"``, ``"empty"`` or ``"unknown"`` (see module docstring)."""
    try:
        with open(path, "rb") as f:
            head = f.read(64)
    except OSError as exc:
        raise InputError(f"{os.fspath(path)}: cannot read ({exc.strerror or exc})") from exc
    if not head:
        return "empty"
    if is_ulog(head):
        return "ulog"
    if is_dataflash(head):
        return "dataflash"
    if is_probably_tlog(path):
        return "tlog"
    return "unknown"
