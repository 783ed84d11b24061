"""Coarse levels, where a user starts: the limiter, the case's own limiter, and a study that
goes on past an under-resolved level (issue: coarse levels fail where a user starts).

The 3D case is a translating, growing ellipsoid at h_0 = 0.5: at level 0 one distance
Newton (eq. def_dhi) leaves |d G| <= 0.5 h, at level 1 every node converges.
"""

from __future__ import annotations

import json
import textwrap
import warnings

from mpi4py import MPI

import numpy as np
import pytest

from dolfinx_st.app import cli
from dolfinx_st.app.cases import load_case
from dolfinx_st.app.levels import failed_levels, resolve_limiter
from dolfinx_st.app.meshes import create_box_mesh
from dolfinx_st.app.solve import convection_diffusion_study
from dolfinx_st.app.studies import geometry_study
from dolfinx_st.geometry.distance import DistanceNewtonError
from dolfinx_st.geometry.mapping import SpaceTimeMapping
from dolfinx_st.geometry.slab import time_slabs

ELLIPSOID = textwrap.dedent(
    """
    import numpy as np
    GDIM = 3
    BOX = ((-1.0, -1.0, -1.0), (1.5, 1.0, 1.0))
    T_END = 0.5
    H0 = 0.5
    DT0 = 0.25

    def phi(x, t):
        a = 0.55 * (1.0 + 0.6 * t)
        b = 0.4 * (1.0 + 0.3 * t)
        return np.sqrt(((x[0] - 0.6 * t) / a) ** 2 + (x[1] / b) ** 2 + (x[2] / b) ** 2) - 1.0
    """
)


@pytest.fixture
def ellipsoid(tmp_path_factory):
    path = tmp_path_factory.mktemp(f"case{MPI.COMM_WORLD.rank}") / "ellipsoid3d.py"
    path.write_text(ELLIPSOID)
    return load_case(str(path))


def test_too_coarse_message_names_the_limiter(comm, ellipsoid) -> None:
    """The error of an under-resolved level names the CLI flag and the API argument."""
    mesh = create_box_mesh(comm, *ellipsoid.box, ellipsoid.h0)
    mapping = SpaceTimeMapping(mesh, 2, 2)
    with pytest.raises(DistanceNewtonError) as info:
        for slab in time_slabs(ellipsoid.t_end, 2, 2):
            mapping.update(ellipsoid.levelset, slab)
    assert "--limiter" in str(info.value) and "distance_limiter=" in str(info.value)


def test_study_goes_on_past_an_under_resolved_level(comm, ellipsoid) -> None:
    """Without a limiter level 0 is a failure record and level 1 is computed; with the
    limiter level 0 has clamped nodes and level 1, where no node needs it, is identical."""
    plain = geometry_study(ellipsoid, 2, [0, 1], comm=comm)
    assert failed_levels(plain) == [0]
    first, second = plain["levels"]
    assert "DistanceNewtonError" in first["failed"] and "geometry_error" not in first
    assert second["eoc"] is None and second["geometry_error"] < 0.05
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # the limiter's note
        limited = geometry_study(ellipsoid, 2, [0, 1], comm=comm, distance_limiter=0.5)
    assert failed_levels(limited) == [] and limited["distance_limiter"] == 0.5
    assert limited["levels"][0]["clamped_nodes"] >= 1
    assert limited["levels"][1]["clamped_nodes"] == 0
    for key in ("geometry_error", "mapping_error", "spacetime_volume", "final_area"):
        assert limited["levels"][1][key] == second[key]
    assert limited["levels"][1]["eoc"] > 2.0  # dist* 0.34 -> 0.015


@pytest.mark.skip_in_parallel
def test_cli_geometry_limiter_and_failure_record(tmp_path, ellipsoid) -> None:
    """``dolfinx-st geometry --limiter`` exists; without it the CLI keeps going, writes the
    failure record to the JSON and ends with status 1."""
    case_file = tmp_path / "ellipsoid3d.py"
    case_file.write_text(ELLIPSOID)
    common = ["geometry", "--case", str(case_file), "--k", "2", "--levels", "0", "1", "--quiet"]
    path = tmp_path / "plain.json"
    assert cli.main([*common, "--json", str(path)]) == 1
    rows = json.loads(path.read_text())["levels"]
    assert [r["level"] for r in rows] == [0, 1] and "failed" in rows[0]
    path = tmp_path / "limited.json"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        assert cli.main([*common, "--limiter", "0.5", "--json", str(path)]) == 0
    rows = json.loads(path.read_text())["levels"]
    assert rows[0]["clamped_nodes"] >= 1 and np.isfinite(rows[0]["geometry_error"])


def test_resolve_limiter() -> None:
    """None takes the case's own, 0 turns it off, a negative value is an error."""
    assert resolve_limiter(None, 0.5) == 0.5
    assert resolve_limiter(0.0, 0.5) is None
    assert resolve_limiter(0.3, None) == 0.3
    with pytest.raises(ValueError, match="alpha_0"):
        resolve_limiter(-1.0, None)


def test_case_file_limiter_is_validated(tmp_path) -> None:
    """A case file's LIMITER becomes the case's limiter; a bad one is a clear error."""
    path = tmp_path / f"limited{MPI.COMM_WORLD.rank}.py"
    path.write_text(ELLIPSOID + "\nLIMITER = 0.4\n")
    assert load_case(str(path)).distance_limiter == 0.4
    path.write_text(ELLIPSOID + "\nLIMITER = -1\n")
    with pytest.raises(ValueError, match="LIMITER"):
        load_case(str(path))


def test_circle_updown_runs_level_zero_with_its_own_limiter(comm) -> None:
    """circle_updown carries ngsxfem's threshold 0.5: level 0 runs with no argument, and
    with the limiter turned off (0) it is a failure record, not an exception."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        own = convection_diffusion_study("circle_updown", 2, [0], comm=comm)
        explicit = convection_diffusion_study(
            "circle_updown", 2, [0], comm=comm, distance_limiter=0.5
        )
        off = convection_diffusion_study("circle_updown", 2, [0], comm=comm, distance_limiter=0)
    assert own["distance_limiter"] == 0.5 and own["levels"][0]["clamped_nodes"] >= 1
    assert own["levels"][0]["e_T"] == explicit["levels"][0]["e_T"]
    assert off["distance_limiter"] is None and "DistanceNewtonError" in off["levels"][0]["failed"]
