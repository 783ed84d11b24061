"""Packaging: one version, the dolfinx stack check and its install hint, the licence."""

from __future__ import annotations

import importlib
import importlib.metadata
import pathlib
import tomllib
import types

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

import dolfinx_st
from dolfinx_st import _version

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_one_version_source() -> None:
    assert dolfinx_st.__version__ == _version.__version__
    assert importlib.metadata.version("dolfinx_st") == _version.__version__
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert "version" not in project["project"] and "version" in project["project"]["dynamic"]
    attr = project["tool"]["setuptools"]["dynamic"]["version"]["attr"]
    assert attr == "dolfinx_st._version.__version__"


def test_dependencies_resolve_from_wheels_and_wheel_extra() -> None:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    names = {d.split(">")[0].split("<")[0].split("=")[0] for d in project["dependencies"]}
    # fenics-dolfinx and petsc4py have no wheels pip can use here: never a hard dependency
    assert not names & {"fenics-dolfinx", "dolfinx", "petsc4py", "dolfinx-solver-real"}
    assert any(
        d.startswith("dolfinx-solver-real") for d in project["optional-dependencies"]["wheel"]
    )
    assert "numba" not in project["optional-dependencies"]


@pytest.mark.parametrize(
    ("release", "ok"),
    [
        ("0.11.0", True),
        ("0.11.0.post0", True),
        ("0.11.3.dev0", True),
        ("0.10.0", False),
        ("0.12.0", False),
        ("1.0.0", False),
        ("garbage", False),
    ],
)
def test_dolfinx_version_range(release: str, ok: bool) -> None:
    def fake_import(name: str) -> types.ModuleType:
        module = types.ModuleType(name)
        module.__version__ = release  # type: ignore[attr-defined]
        return module

    if ok:
        assert _version.check_environment(fake_import) == release
    else:
        with pytest.raises(ImportError, match="pip install dolfinx-solver-real") as info:
            _version.check_environment(fake_import)
        assert f"found dolfinx {release}" in str(info.value)
        assert "conda-forge fenics-dolfinx=0.11" in str(info.value)


@pytest.mark.parametrize("missing", ["mpi4py.MPI", "petsc4py", "dolfinx"])
def test_missing_module_names_install_command(missing: str) -> None:
    def fake_import(name: str) -> types.ModuleType:
        if name == missing:
            raise ModuleNotFoundError(f"No module named {name!r}")
        return importlib.import_module(name)

    with pytest.raises(ImportError, match="pip install dolfinx-solver-real") as info:
        _version.check_environment(fake_import)
    assert f"cannot import {missing.split('.')[0]}" in str(info.value)


def test_real_stack_passes() -> None:
    assert _version.check_environment().startswith("0.11")


def test_licence_is_mit() -> None:
    text = (ROOT / "LICENSE").read_text()
    assert text.startswith("MIT License") and "dolfinx_st developers" in text


def test_dockerignore_keeps_venv_and_git_out() -> None:
    entries = set((ROOT / ".dockerignore").read_text().split())
    assert {".venv", ".git", "results", ".bench", "*.bp", "out_*"} <= entries


def _toolchain(tmp_path: pathlib.Path, headers: tuple[str, ...]) -> dict[str, str | None]:
    for header in headers:
        (tmp_path / header).write_text("/* stand-in */\n")
    return {"CC": "x86_64-linux-gnu-gcc -pthread", "include": str(tmp_path), "platinclude": None}


def test_jit_toolchain_missing_compiler_names_gcc(tmp_path: pathlib.Path) -> None:
    config = _toolchain(tmp_path, ("Python.h", "pyconfig.h"))
    with pytest.raises(ImportError, match="apt-get install gcc") as info:
        _version.check_jit_toolchain(lambda name: None, {}, config)
    assert "'x86_64-linux-gnu-gcc'" in str(info.value) and "\n" not in str(info.value)


@pytest.mark.parametrize("present", [(), ("Python.h",), ("pyconfig.h",)])
def test_jit_toolchain_missing_headers_names_python3_dev(
    tmp_path: pathlib.Path, present: tuple[str, ...]
) -> None:
    config = _toolchain(tmp_path, present)
    with pytest.raises(ImportError, match="apt-get install python3-dev") as info:
        _version.check_jit_toolchain(lambda name: f"/usr/bin/{name}", {}, config)
    assert "\n" not in str(info.value)


def test_jit_toolchain_honours_cc_and_skip(tmp_path: pathlib.Path) -> None:
    config = _toolchain(tmp_path, ("Python.h", "pyconfig.h"))
    found = {"clang": "/usr/bin/clang"}
    _version.check_jit_toolchain(found.get, {"CC": "clang"}, config)
    with pytest.raises(ImportError, match="'x86_64-linux-gnu-gcc'"):
        _version.check_jit_toolchain(found.get, {}, config)
    _version.check_jit_toolchain(found.get, {"DOLFINX_ST_SKIP_TOOLCHAIN_CHECK": "1"}, config)


def test_real_toolchain_passes() -> None:
    _version.check_jit_toolchain()


def _floors(requirements: list[str]) -> dict[str, Version]:
    floors = {}
    for text in requirements:
        req = Requirement(text)
        for spec in req.specifier:
            if spec.operator == ">=":
                floors[canonicalize_name(req.name)] = Version(spec.version)
    return floors


def test_floors_not_below_what_the_dolfinx_wheel_needs() -> None:
    # a floor below the wheel stack's own lower bound is never installable with it, so
    # `make test-floors` could not test it
    try:
        needs = _floors(importlib.metadata.requires("dolfinx-solver-real") or [])
    except importlib.metadata.PackageNotFoundError:
        pytest.skip("dolfinx-solver-real is not installed (conda or system dolfinx)")
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    ours = _floors(project["dependencies"])
    shared = set(ours) & set(needs)
    assert {"numpy", "fenics-ufl", "fenics-basix"} <= shared
    assert all(ours[name] >= needs[name] for name in shared), (ours, needs)


def test_docker_wheel_route_runs_mpi_without_ptrace() -> None:
    text = (ROOT / "docker" / "Dockerfile").read_text()
    final_stage = text.rsplit("\nFROM ", 1)[1]
    assert "MPIR_CVAR_CH4_CMA_ENABLE=0" in final_stage
    assert "ARG BASE=dolfinx_st-base:trixie" in text and "--no-index" in text
    # the wheelhouse is in the build context, and only in a stage of its own
    assert not {"docker", "docker/wheelhouse"} & set((ROOT / ".dockerignore").read_text().split())
    assert "docker/wheelhouse" not in final_stage
