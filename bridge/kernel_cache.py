"""Where numba keeps mavatt's compiled kernels: a directory named by the sources they came from.

numba's on-disk cache (``cache=True``) keys each kernel by its own source file's time stamp and
size, not by the constants and compiled functions it takes from other modules (an open numba
limitation: numba/numba#8396). mavatt's kernels take many: aided_batch.py compiles in the
layout of estimator.aided's parameters and constants, fusion_batch.py estimator.fusion's, the
log scanners their codec's. A change to estimator/aided.py alone would leave the cached aided
kernel reading its parameters from the old slots — silently wrong attitudes, until that file
changed too. So, unless the user set ``NUMBA_CACHE_DIR``, the cache goes to
``$XDG_CACHE_HOME/mavatt/numba/<digest>`` (``~/.cache`` without it), the digest over every
source file of the estimator, bridge and calib packages: a change anywhere compiles everything
once, and nothing stale is ever loaded. Set here, in the process environment as well, before
any kernel is defined (bridge's package import does it, and the test suite's conftest), so that
worker processes use the same directory. Directories of older sources are left in place.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numba

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("estimator", "bridge", "calib")


def sources_digest(root: Path = ROOT) -> str:
    """16 hex digits of SHA-256 over the packages' .py files: their paths and contents, in order."""
    h = hashlib.sha256()
    for package in PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            h.update(path.relative_to(root).as_posix().encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()[:16]


def configure() -> str:
    """Point numba's cache at this source tree's directory (see the module's docstring), unless
    ``NUMBA_CACHE_DIR`` is set; returns the directory in use."""
    chosen = os.environ.get("NUMBA_CACHE_DIR")
    if not chosen:
        base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
        chosen = str(base / "mavatt" / "numba" / sources_digest())
        os.environ["NUMBA_CACHE_DIR"] = chosen
    numba.config.CACHE_DIR = chosen
    return chosen
