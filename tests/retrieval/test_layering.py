"""The store depends on retrieval (indexing), retrieval never on the store: no import cycle."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

import cloudvslam

PACKAGE = Path(cloudvslam.__file__).parent
MODULES = sorted(
    "cloudvslam."
    + ".".join(path.relative_to(PACKAGE).with_suffix("").parts).replace(".__init__", "")
    for folder in ("database", "retrieval")
    for path in (PACKAGE / folder).glob("*.py")
)


def imported_modules(path: Path) -> set[str]:
    """Every module a file imports, at any depth (function-level imports included)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
    return names


def test_retrieval_never_imports_the_database_package():
    for path in sorted((PACKAGE / "retrieval").glob("*.py")):
        offending = {
            name for name in imported_modules(path) if name.startswith("cloudvslam.database")
        }
        assert not offending, f"{path.name} imports {offending}"


@pytest.mark.parametrize("module", MODULES)
def test_each_module_imports_alone(module):
    completed = subprocess.run(
        [sys.executable, "-c", f"import {module}"], capture_output=True, text=True, timeout=120
    )
    assert completed.returncode == 0, completed.stderr
