"""Names that moved or were merged (issue 21) stay importable from their old modules, with
a DeprecationWarning that names the new home."""

from __future__ import annotations

import importlib

import pytest

from dolfinx_st.app.cases import Case, available_cases, load_case

CD = "dolfinx_st.discretisation.convection_diffusion"
OLD_NAMES = [
    (CD, "ConvectionDiffusionCase", "Case"),
    (CD, "load_dg_case", "load_case"),
    (CD, "available_dg_cases", "available_cases"),
    ("dolfinx_st.app.cases", "ConvectionDiffusionCase", "Case"),
    ("dolfinx_st.app.cases", "load_dg_case", "load_case"),
    ("dolfinx_st", "ConvectionDiffusionCase", "Case"),
    ("dolfinx_st", "load_dg_case", "load_case"),
]


@pytest.mark.parametrize(("old", "name", "new"), OLD_NAMES)
def test_old_name_warns_and_names_the_new_home(old: str, name: str, new: str) -> None:
    module = importlib.import_module(old)
    with pytest.warns(DeprecationWarning, match=rf"{old}\.{name} .*dolfinx_st\.app\.cases\.{new}"):
        value = getattr(module, name)
    assert callable(value)


@pytest.mark.parametrize("name", ["StudyError", "collective", "make_blending", "run_level"])
def test_level_loop_names_stay_in_studies(name: str) -> None:
    from dolfinx_st.app import levels, studies

    with pytest.warns(DeprecationWarning, match=rf"moved to dolfinx_st\.app\.levels\.{name}"):
        assert getattr(studies, name) is getattr(levels, name)


def test_old_names_give_the_new_objects() -> None:
    with pytest.warns(DeprecationWarning):
        from dolfinx_st.discretisation.convection_diffusion import (
            ConvectionDiffusionCase,
            available_dg_cases,
            load_dg_case,
        )
    assert load_dg_case is load_case and available_dg_cases is available_cases
    # the old constructor's defaults h0 = 0.5, dt0 = 0.125 hold, and it makes a Case
    case = ConvectionDiffusionCase(
        name="c",
        gdim=2,
        box=((0, 0), (1, 1)),
        t_end=0.5,
        levelset=lambda x, t, m: x[0] - 0.5,
        velocity=lambda x, t, m: (m.zero(x), m.zero(x)),
        alpha=1.0,
        solution=lambda x, t, m: 1.0 + m.zero(x),
    )
    assert isinstance(case, Case) and (case.h0, case.dt0) == (0.5, 0.125)


def test_unknown_name_is_still_an_attribute_error() -> None:
    for old in (CD, "dolfinx_st.app.cases", "dolfinx_st.app.studies", "dolfinx_st"):
        with pytest.raises(AttributeError, match="no_such_name"):
            getattr(importlib.import_module(old), "no_such_name")
