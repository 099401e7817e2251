"""estimator/ and calib/ are pure computation: no I/O, asyncio, sockets or MAVLink."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
FORBIDDEN = {"asyncio", "socket", "pymavlink", "serial", "selectors", "mcap", "bridge", "tomllib", "csv"}


@pytest.mark.parametrize("package", ["estimator", "calib"])
def test_no_io_imports(package):
    for path in (ROOT / package).glob("*.py"):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module]
            for name in names:
                assert name.split(".")[0] not in FORBIDDEN, f"{path.name} imports {name}"
            if isinstance(node, ast.Call) and getattr(node.func, "id", None) in ("open", "print"):
                raise AssertionError(f"{path.name} calls {node.func.id}()")
