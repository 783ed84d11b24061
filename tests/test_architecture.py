"""The layers import downwards: the core (geometry, integration, discretisation) never
imports the application layer ``dolfinx_st.app`` (checked on the source, with ``ast``)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "dolfinx_st"
CORE = ("geometry", "integration", "discretisation")


def _imported_modules(path: Path) -> list[tuple[int, str]]:
    """``(line, module)`` of every import statement of a source file.

    The body of a module-level ``__getattr__`` is left out: it is the lazy re-export of a
    name that moved to the app (with a DeprecationWarning, for old scripts), which the core
    itself never calls.
    """
    tree = ast.parse(path.read_text())
    shims = [
        node
        for node in tree.body
        if isinstance(node, ast.FunctionDef) and node.name == "__getattr__"
    ]
    skipped = {id(n) for shim in shims for n in ast.walk(shim)}
    found = []
    for node in ast.walk(tree):
        if id(node) in skipped:
            continue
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
    source.write_text(
        "def __getattr__(name):\n    from dolfinx_st.app import cases\n\n"
        "def f():\n    from dolfinx_st.app import cli\n"
    )
    assert _imported_modules(source) == [(5, "dolfinx_st.app")]  # the shim is left out


# private names of other libraries that are their documented way in (dolfinx's C++ objects;
# os._exit, the documented exit without the interpreter's teardown: app.cli.end_process)
FOREIGN_PRIVATE = {"_cpp_object", "_Environ", "_exit"}


def _private_reads(path: Path) -> list[str]:
    """``line: what`` for every private attribute read off another object, and every private
    name imported from another module of the package (``self._x`` and dunders are fine;
    functions of the package's private modules such as ``_kernels`` are fine)."""
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Attribute):
            name = node.attr
            owner = node.value
            if not name.startswith("_") or name.startswith("__") or name in FOREIGN_PRIVATE:
                continue
            if isinstance(owner, ast.Name) and owner.id in ("self", "cls"):
                continue
            found.append(f"{node.lineno}: {ast.unparse(node)}")
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("dolfinx_st"):
            found += [
                f"{node.lineno}: from {node.module} import {a.name}"
                for a in node.names
                if a.name.startswith("_")
                and not a.name.startswith("__")
                # a private module of the package (``from dolfinx_st import _kernels``)
                and not (PACKAGE / f"{a.name}.py").exists()
            ]
    return found


@pytest.mark.skip_in_parallel
def test_no_private_reads_across_modules() -> None:
    offenders = [
        f"{path.relative_to(PACKAGE)}:{entry}"
        for path in sorted(PACKAGE.rglob("*.py"))
        for entry in _private_reads(path)
    ]
    assert not offenders, offenders


@pytest.mark.skip_in_parallel
def test_the_check_sees_a_private_read(tmp_path) -> None:
    """Negative control: reads of another object's private state are found, own ones not."""
    source = tmp_path / "bad.py"
    source.write_text(
        "from dolfinx_st.integration.forms import _CUT\n"
        "def f(st, self):\n"
        "    return st._state, self._own, st.__class__, st.x._cpp_object\n"
    )
    assert _private_reads(source) == [
        "1: from dolfinx_st.integration.forms import _CUT",
        "3: st._state",
    ]


@pytest.mark.skip_in_parallel
def test_no_module_over_600_lines() -> None:
    long = {
        str(path.relative_to(PACKAGE)): n
        for path in sorted(PACKAGE.rglob("*.py"))
        if (n := len(path.read_text().splitlines())) > 600
    }
    assert not long, long
