"""Tables, plots and the progress bar of dolfinx_st.app.report."""

from __future__ import annotations

import io
import sys

import pytest

from dolfinx_st.app import cli, report
from dolfinx_st.app.report import ProgressBar


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def _projection_info() -> dict:
    levels = [
        {
            "level": i,
            "h": 0.9 / 2**i,
            "err_T": 0.1 / 8**i,
            "err_Q": 0.05 / 8**i,
            "eoc_Q": None if i == 0 else 3.0,
            "ndofs": 100 * 4**i,
            "penalty_affine_points": 0,
            "seconds": {"mapping": 0.5, "solve": 0.25, "total": 1.0},
        }
        for i in range(3)
    ]
    return {
        "case": "kite",
        "k": 2,
        "blending": "fe",
        "gamma": 0.05,
        "quadrature_degree": 6,
        "levels": levels,
    }


def test_tables_are_header_rows_and_stages() -> None:
    """The whole table is the streamed pieces put together (so a resumed study prints the
    same table); the cli names are the report's functions."""
    info = _projection_info()
    whole = report.format_projection_table(info)
    pieces = [report.projection_header(info)]
    pieces += [report.projection_row(info, r) for r in info["levels"]]
    pieces.append(report.stage_seconds(info))
    assert whole == "\n".join(pieces)
    row = report.projection_row(info, info["levels"][1])
    assert row.split() == ["2", "1", "1.25e-02", "6.25e-03", "(3.0)", "400", "0", "1.00"]
    assert "i=2: 0.500 0.250" in whole
    assert cli.format_projection_table is report.format_projection_table
    assert cli.format_geometry_table is report.format_geometry_table
    assert cli.plot_projection is report.plot_projection


def test_progress_bar_draws_on_terminals_only(monkeypatch) -> None:
    terminal = _Terminal()
    monkeypatch.setattr(sys, "stdout", _Terminal())
    bar = ProgressBar(4, "level 1", stream=terminal, width=8)
    assert bar.active
    bar.update()
    bar.update(2)
    assert bar.line().startswith("level 1 [######..] 3/4 slabs")
    bar.update(5)
    assert bar.count == 4  # never beyond the total
    bar.close()
    assert terminal.getvalue().endswith("\r\x1b[2K")
    assert "\rlevel 1 [##......] 1/4 slabs" in terminal.getvalue()

    pipe = io.StringIO()
    with ProgressBar(4, "level 1", stream=pipe) as quiet:
        quiet.update()
    assert pipe.getvalue() == "" and not quiet.active
    off = _Terminal()
    ProgressBar(4, "x", stream=off, enabled=False).update()
    assert off.getvalue() == ""


def test_progress_bar_rank_zero_only(monkeypatch) -> None:
    class Rank1:
        rank = 1

    monkeypatch.setattr(sys, "stdout", _Terminal())
    terminal = _Terminal()
    ProgressBar(2, "x", comm=Rank1(), stream=terminal).update()  # type: ignore[arg-type]
    assert terminal.getvalue() == ""


def test_plot_projection(tmp_path) -> None:
    pytest.importorskip("matplotlib")
    path = tmp_path / "p.png"
    report.plot_projection(_projection_info(), str(path))
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_solve_row_reports_the_fallbacks_it_used() -> None:
    """A DG level that needed the penalty's affine pull-back or the limiter says so."""
    row = {
        "level": 1,
        "h": 0.25,
        "n_slabs": 2,
        "ndofs": 1012,
        "e_T": 1.4e-2,
        "eoc_T": None,
        "e_max": 1.4e-2,
        "eoc_max": None,
        "e_H1": 0.14,
        "eoc_H1": None,
        "mass_T": 0.1,
        "mass_drift": 0.01,
        "wall": 0.5,
        "penalty_affine_points": 0,
        "clamped_nodes": 0,
        "transfer_failures": 0,
    }
    assert "fallbacks" not in report.solve_row(row)
    text = report.solve_row({**row, "penalty_affine_points": 1192, "clamped_nodes": 2})
    assert text.endswith("[fallbacks: penalty affine points 1192, clamped nodes 2]")
