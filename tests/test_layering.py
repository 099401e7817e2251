"""The code's layering is a checked contract (pyproject.toml ``[tool.importlinter]``), and no
module reaches into another's private names."""

from __future__ import annotations

import ast
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("bridge", "estimator", "calib")
SOURCES = (*PACKAGES, "tests", "bench")
LINT_IMPORTS = Path(sys.executable).with_name("lint-imports")


def lint_imports(root: Path) -> subprocess.CompletedProcess:
    if not LINT_IMPORTS.exists():
        pytest.fail(f"{LINT_IMPORTS} missing: install mavatt[test]")
    return subprocess.run([str(LINT_IMPORTS), "--no-cache"], cwd=root, capture_output=True, text=True,
                          timeout=120, env={"PATH": "/usr/bin:/bin", "PYTHONPATH": str(root)})


def test_the_import_contracts_hold() -> None:
    run = lint_imports(ROOT)
    assert run.returncode == 0, run.stdout + run.stderr


def test_a_log_reader_importing_the_pipeline_breaks_the_contract(tmp_path: Path) -> None:
    for name in PACKAGES:
        shutil.copytree(ROOT / name, tmp_path / name, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path)
    with open(tmp_path / "bridge" / "logs" / "tlog.py", "a") as f:
        f.write("\n\ndef _late():\n    from bridge.replay import outputs\n\n    return outputs\n")
    run = lint_imports(tmp_path)
    assert run.returncode != 0
    assert "bridge.logs.tlog -> bridge.replay.outputs" in run.stdout


def _our_modules() -> set[str]:
    names = set()
    for pkg in SOURCES:
        for path in (ROOT / pkg).rglob("*.py"):
            parts = path.relative_to(ROOT).with_suffix("").parts
            names.add(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    return names


def _private(name: str) -> bool:
    return name.startswith("_") and not name.startswith("__")


def private_uses(source: str, where: str, ours: set[str]) -> list[str]:
    """``from OURS import _name`` and ``module._name`` for a module of ours bound by an import, in
    the code ``source`` of the file ``where``."""
    tree = ast.parse(source, where)
    modules: dict[str, str] = {}  # local name → module of ours it is bound to
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module in ours:
            for alias in node.names:
                if _private(alias.name):
                    found.append(f"{where}:{node.lineno}: from {node.module} import {alias.name}")
                elif f"{node.module}.{alias.name}" in ours:
                    modules[alias.asname or alias.name] = f"{node.module}.{alias.name}"
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name in ours:
                    modules[alias.asname or alias.name.split(".")[0]] = alias.name
    for node in ast.walk(tree):
        if (isinstance(node, ast.Attribute) and _private(node.attr) and isinstance(node.value, ast.Name)
                and node.value.id in modules):
            found.append(f"{where}:{node.lineno}: {modules[node.value.id]}.{node.attr}")
    return found


def test_no_module_uses_another_modules_private_names() -> None:
    ours = _our_modules()
    found = [use for pkg in SOURCES for path in sorted((ROOT / pkg).rglob("*.py"))
             for use in private_uses(path.read_text(), str(path.relative_to(ROOT)), ours)]
    assert not found, "private names used from another module:\n" + "\n".join(found)


def test_the_private_name_check_sees_both_forms() -> None:
    probe = ("from bridge.logs import codec\nfrom bridge.logs.codec import _v20\nimport numpy as np\n\n"
             "x = codec._v10, np._NoValue\n")
    found = private_uses(probe, "probe.py", _our_modules())
    assert [f.split(": ", 1)[1] for f in found] == ["from bridge.logs.codec import _v20", "bridge.logs.codec._v10"]
