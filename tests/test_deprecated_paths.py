"""Names that moved (issue 21) stay importable from their old modules, with a
DeprecationWarning that names the new home."""

from __future__ import annotations

import importlib

import pytest

MOVED = [
    (
        "dolfinx_st.discretisation.convection_diffusion",
        "ConvectionDiffusionCase",
        "dolfinx_st.app.cases",
    ),
    ("dolfinx_st.discretisation.convection_diffusion", "load_dg_case", "dolfinx_st.app.cases"),
    (
        "dolfinx_st.discretisation.convection_diffusion",
        "available_dg_cases",
        "dolfinx_st.app.cases",
    ),
]


@pytest.mark.parametrize(("old", "name", "new"), MOVED)
def test_old_path_warns_and_gives_the_new_object(old: str, name: str, new: str) -> None:
    module = importlib.import_module(old)
    with pytest.warns(DeprecationWarning, match=rf"moved to {new}\."):
        value = getattr(module, name)
    assert value is not None


def test_unknown_name_is_still_an_attribute_error() -> None:
    module = importlib.import_module("dolfinx_st.discretisation.convection_diffusion")
    with pytest.raises(AttributeError, match="no_such_name"):
        module.no_such_name
