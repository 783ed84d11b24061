"""The layers import downwards: the core (geometry, integration, discretisation) never
imports the application layer ``dolfinx_st.app`` (checked on the source, with ``ast``)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "dolfinx_st"
CORE = ("geometry", "integration", "discretisation")


def _imported_modules(path: Path) -> list[tuple[int, str]]:
    """``(line, module)`` of every import statement of a source file."""
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.append((node.lineno, node.module))
    return found


@pytest.mark.skip_in_parallel
@pytest.mark.parametrize("layer", CORE)
def test_core_does_not_import_the_app(layer) -> None:
    offenders = [
        f"{path.relative_to(PACKAGE)}:{line} imports {module}"
        for path in sorted((PACKAGE / layer).rglob("*.py"))
        for line, module in _imported_modules(path)
        if module == "dolfinx_st.app" or module.startswith("dolfinx_st.app.")
    ]
    assert not offenders, offenders


@pytest.mark.skip_in_parallel
def test_the_check_sees_an_app_import(tmp_path) -> None:
    """Negative control: a file that imports the app is found."""
    source = tmp_path / "bad.py"
    source.write_text("from dolfinx_st.app.meshes import create_box_mesh\nimport numpy\n")
    assert _imported_modules(source) == [(1, "dolfinx_st.app.meshes"), (2, "numpy")]
