"""Names that moved between modules stay importable from their old paths, with a warning."""

from __future__ import annotations

import importlib

import pytest

MOVED = [
    ("dolfinx_st.discretisation.assembly", "PatchGhostPenalty", "discretisation.ghost_penalty"),
    ("dolfinx_st.discretisation.assembly", "band_facets", "discretisation.ghost_penalty"),
    (
        "dolfinx_st.discretisation.ghost_penalty",
        "patch_penalty_matrices",
        "discretisation.patch_matrices",
    ),
    (
        "dolfinx_st.discretisation.ghost_penalty",
        "PatchNewtonError",
        "discretisation.penalty_report",
    ),
    ("dolfinx_st.discretisation.ghost_penalty", "_continued_pull_back", "_inverse_map"),
    ("dolfinx_st.discretisation.ghost_penalty", "_det_small", "_inverse_map"),
    ("dolfinx_st.discretisation.nonlinear", "derivative", "discretisation.linearisation"),
]


@pytest.mark.parametrize(("old", "name", "home"), MOVED)
def test_old_path_warns_and_gives_the_same_object(old, name, home) -> None:
    module = importlib.import_module(old)
    with pytest.warns(DeprecationWarning, match=home):
        value = getattr(module, name)
    target = importlib.import_module(f"dolfinx_st.{home}")
    # the private helpers became public names of the private module _inverse_map
    new_name = name.lstrip("_") if home == "_inverse_map" else name
    assert value is getattr(target, new_name)


def test_an_unknown_name_still_raises() -> None:
    module = importlib.import_module("dolfinx_st.discretisation.assembly")
    with pytest.raises(AttributeError):
        getattr(module, "no_such_name")


def test_the_package_top_level_is_unchanged() -> None:
    import dolfinx_st
    from dolfinx_st.discretisation.ghost_penalty import PatchGhostPenalty
    from dolfinx_st.discretisation.linearisation import derivative

    assert dolfinx_st.PatchGhostPenalty is PatchGhostPenalty
    assert dolfinx_st.derivative is derivative
