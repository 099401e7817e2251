"""Where the compiled kernels are cached (bridge.kernel_cache): a directory per source tree, so
that a change to a module a kernel takes constants from never loads a stale kernel."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numba

from bridge import kernel_cache

ROOT = Path(__file__).resolve().parents[2]


def tree(tmp_path: Path, files: dict[str, str]) -> Path:
    for name, text in files.items():
        path = tmp_path / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return tmp_path


def test_the_digest_follows_every_source_file(tmp_path: Path) -> None:
    """Same sources, same digest; a changed constant in one module, a new module, a renamed one:
    each a new digest. Files outside the packages do not count."""
    files = {"estimator/aided.py": "X = 1\n", "estimator/aided_batch.py": "from estimator.aided import X\n",
             "bridge/cli.py": "", "calib/fit.py": ""}
    base = kernel_cache.sources_digest(tree(tmp_path / "a", files))
    assert kernel_cache.sources_digest(tree(tmp_path / "b", files)) == base
    assert kernel_cache.sources_digest(tree(tmp_path / "c", {**files, "estimator/aided.py": "X = 2\n"})) != base
    assert kernel_cache.sources_digest(tree(tmp_path / "d", {**files, "calib/new.py": ""})) != base
    renamed = {("calib/fit2.py" if k == "calib/fit.py" else k): v for k, v in files.items()}
    assert kernel_cache.sources_digest(tree(tmp_path / "e", renamed)) != base
    assert kernel_cache.sources_digest(tree(tmp_path / "f", {**files, "bench/x.py": "Y = 3\n"})) == base


def test_a_users_cache_directory_stands(monkeypatch, tmp_path: Path) -> None:
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "mine"))
    monkeypatch.setattr(numba.config, "CACHE_DIR", numba.config.CACHE_DIR)
    assert kernel_cache.configure() == str(tmp_path / "mine") == numba.config.CACHE_DIR


def test_a_fresh_process_caches_the_kernels_under_the_digest(tmp_path: Path) -> None:
    """Without NUMBA_CACHE_DIR: the aided kernel's cache lives in
    $XDG_CACHE_HOME/mavatt/numba/<digest of this tree>, and the environment says so to workers."""
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env.update(XDG_CACHE_HOME=str(tmp_path), PYTHONPATH=str(ROOT))
    code = ("import os, bridge; from estimator import aided_batch; "
            "print(aided_batch._kernel._cache._cache_path); print(os.environ['NUMBA_CACHE_DIR'])")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120,
                         check=True).stdout.split("\n")
    expected = tmp_path / "mavatt" / "numba" / kernel_cache.sources_digest()
    assert Path(out[0]).is_relative_to(expected) and out[1] == str(expected)
