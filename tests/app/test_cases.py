"""Tests for dolfinx_st.app.cases: built-in level sets, gradients, levels and case files."""

from __future__ import annotations

import textwrap
from pathlib import Path

from mpi4py import MPI

import numpy as np
import pytest

from dolfinx_st.app.cases import Case, available_cases, load_case


def _random_points(case: Case, n: int, seed: int) -> np.ndarray:
    """Points of shape (3, n) in the case box (z = 0 in 2D)."""
    rng = np.random.default_rng(seed)
    lower, upper = (np.asarray(c) for c in case.box)
    x = np.zeros((3, n))
    x[: case.gdim] = lower[:, None] + (upper - lower)[:, None] * rng.random((case.gdim, n))
    return x


def test_available_cases() -> None:
    assert available_cases() == ["circle_updown", "kite", "sphere3d"]
    for name in available_cases():
        assert load_case(name).name == name


@pytest.mark.parametrize("name", ["kite", "sphere3d"])
def test_gradient_matches_central_differences(name: str) -> None:
    case = load_case(name)
    assert case.levelset_gradient is not None
    x = _random_points(case, 200, seed=7)
    eps = 1e-6
    for t in (0.0, 0.2, case.t_end):
        grad = case.levelset_gradient(x, t)
        assert grad.shape == (case.gdim, x.shape[1])
        phi = case.levelset(x, t)
        assert phi.shape == (x.shape[1],)
        for j in range(case.gdim):
            dx = np.zeros((3, 1))
            dx[j] = eps
            fd = (case.levelset(x + dx, t) - case.levelset(x - dx, t)) / (2 * eps)
            np.testing.assert_allclose(grad[j], fd, rtol=0, atol=1e-6)


def test_gradient_at_center_is_finite() -> None:
    case = load_case("kite")
    assert case.levelset_gradient is not None
    # At t = 0.5 the centre of the kite at y = 0 is x = rho = 0.5, where r = 0.
    g = case.levelset_gradient(np.array([[0.5], [0.0], [0.0]]), 0.5)
    assert np.all(np.isfinite(g))


def test_kite_at_time_zero_is_unit_circle() -> None:
    case = load_case("kite")
    theta = np.linspace(0.0, 2 * np.pi, 17)
    for radius in (0.3, 1.0, 1.5):
        x = np.vstack((radius * np.cos(theta), radius * np.sin(theta), np.zeros_like(theta)))
        np.testing.assert_allclose(case.levelset(x, 0.0), radius - 1.0, atol=1e-14)


def test_kite_moves_with_rho() -> None:
    # phi(x, t) = 0 at x = rho(t, y) + sqrt(1 - y^2), with rho = (1 - y^2) t.
    case = load_case("kite")
    y = np.linspace(-0.9, 0.9, 11)
    t = 0.37
    x = np.vstack(((1 - y**2) * t + np.sqrt(1 - y**2), y, np.zeros_like(y)))
    np.testing.assert_allclose(case.levelset(x, t), 0.0, atol=1e-14)


def test_sphere3d_at_time_zero_is_sphere() -> None:
    case = load_case("sphere3d")
    rng = np.random.default_rng(3)
    d = rng.normal(size=(3, 20))
    d /= np.linalg.norm(d, axis=0)
    np.testing.assert_allclose(case.levelset(0.7 * d, 0.0), 0.0, atol=1e-14)
    # u vanishes at t = 0; at t = 1/2 the centre is x = rho = 0.25 (y = z = 0), where
    # u = cos(0) = 1, and u = cos(pi) = -1 at r = 0.7.
    assert case.solution is not None
    np.testing.assert_allclose(case.solution(0.35 * d, 0.0), 0.0, atol=1e-14)
    x = np.array([[0.25, 0.95], [0.0, 0.0], [0.0, 0.0]])
    np.testing.assert_allclose(case.solution(x, 0.5), [1.0, -1.0], atol=1e-14)


def test_kite_solution() -> None:
    case = load_case("kite")
    assert case.solution is not None
    # At t = 1/2 and y = 0 the centre is x = rho = 1/2: u = cos(0) = 1 there and
    # u = cos(pi) = -1 at r = 1; u = 0 at t = 0.
    x = np.array([[0.5, 1.5], [0.0, 0.0], [0.0, 0.0]])
    np.testing.assert_allclose(case.solution(x, 0.5), [1.0, -1.0], atol=1e-14)
    np.testing.assert_allclose(case.solution(x, 0.0), [0.0, 0.0], atol=1e-14)


def test_kite_levels() -> None:
    case = load_case("kite")
    assert case.box == ((-1.6, -1.6), (2.1, 1.6))
    assert case.t_end == 0.5
    for level in range(5):
        assert case.mesh_size(level) == 0.9 * 2.0**-level
        assert case.time_step(level) == 0.5 * 2.0 ** -(level + 2)
        assert case.num_slabs(level) == 4 * 2**level
    with pytest.raises(ValueError, match="level"):
        case.mesh_size(-1)
    with pytest.raises(TypeError, match="level"):
        case.time_step(1.0)  # type: ignore[arg-type]


def _odd_case() -> Case:
    """T_END = 0.5 is not a multiple of DT0 = 0.3."""
    return Case(
        name="odd",
        gdim=2,
        box=((0.0, 0.0), (1.0, 1.0)),
        t_end=0.5,
        levelset=lambda x, t: x[0],
        h0=0.1,
        dt0=0.3,
    )


def test_num_slabs_not_integer() -> None:
    case = _odd_case()
    with pytest.raises(ValueError, match="not an integer"):
        case.num_slabs(0)


def test_case_validation() -> None:
    with pytest.raises(ValueError, match="gdim"):
        Case(name="a", gdim=4, box=((0, 0), (1, 1)), t_end=1.0, levelset=abs, h0=1, dt0=1)
    with pytest.raises(ValueError, match="shape"):
        Case(name="a", gdim=3, box=((0, 0), (1, 1)), t_end=1.0, levelset=abs, h0=1, dt0=1)
    with pytest.raises(ValueError, match="t_end"):
        Case(name="a", gdim=2, box=((0, 0), (1, 1)), t_end=0.0, levelset=abs, h0=1, dt0=1)


def _write(tmp_path: Path, stem: str, body: str) -> Path:
    path = tmp_path / f"{stem}_rank{MPI.COMM_WORLD.rank}.py"
    path.write_text(textwrap.dedent(body))
    return path


def test_load_case_file(tmp_path: Path) -> None:
    path = _write(
        tmp_path,
        "disc",
        """
        import numpy as np

        GDIM = 2
        BOX = ((-1.0, -2.0), (1.0, 2.0))
        T_END = 1.0

        def phi(x, t):
            return np.sqrt((x[0] - t) ** 2 + x[1] ** 2) - 0.5

        def u(x, t):
            return x[0] * t
        """,
    )
    case = load_case(str(path))
    assert case.name == path.stem
    assert case.gdim == 2
    assert case.box == ((-1.0, -2.0), (1.0, 2.0))
    assert case.h0 == 0.25 * 2.0  # a quarter of the shortest edge
    assert case.dt0 == 0.25
    assert case.num_slabs(1) == 8
    assert case.levelset_gradient is None
    assert case.solution is not None
    x = np.array([[0.5], [0.0], [0.0]])
    np.testing.assert_allclose(case.levelset(x, 0.0), [0.0], atol=1e-15)
    np.testing.assert_allclose(case.solution(x, 2.0), [1.0])
    # A pathlib.Path works as well.
    assert load_case(path).box == case.box


def test_load_case_file_with_options(tmp_path: Path) -> None:
    path = _write(
        tmp_path,
        "ball",
        """
        import numpy as np

        GDIM = 3
        BOX = ((-1, -1, -1), (1, 1, 1))
        T_END = 0.3
        H0 = 0.4
        DT0 = 0.1

        def phi(x, t):
            return np.linalg.norm(x, axis=0) - 0.5

        def grad_phi(x, t):
            return x / np.linalg.norm(x, axis=0)
        """,
    )
    case = load_case(str(path))
    assert (case.gdim, case.h0, case.dt0, case.num_slabs(0)) == (3, 0.4, 0.1, 3)
    assert case.levelset_gradient is not None


def test_load_case_missing_phi(tmp_path: Path) -> None:
    path = _write(tmp_path, "nophi", "GDIM = 2\nBOX = ((0, 0), (1, 1))\nT_END = 1.0\n")
    with pytest.raises(ValueError, match="phi") as info:
        load_case(str(path))
    assert str(path) in str(info.value)


def test_load_case_missing_several(tmp_path: Path) -> None:
    path = _write(tmp_path, "empty", "X = 1\n")
    with pytest.raises(ValueError, match="GDIM, BOX, T_END, phi"):
        load_case(str(path))


@pytest.mark.parametrize(
    ("body", "match"),
    [
        ("GDIM = 4\nBOX = ((0, 0), (1, 1))\nT_END = 1.0\nphi = abs\n", "GDIM"),
        ("GDIM = 3\nBOX = ((0, 0), (1, 1))\nT_END = 1.0\nphi = abs\n", "shape"),
        ("GDIM = 2\nBOX = ((0, 1), (1, 1))\nT_END = 1.0\nphi = abs\n", "upper > lower"),
        ("GDIM = 2\nBOX = ((0, 0), (1, 1))\nT_END = -1.0\nphi = abs\n", "T_END"),
        ("GDIM = 2\nBOX = ((0, 0), (1, 1))\nT_END = 1.0\nphi = 3\n", "phi"),
    ],
)
def test_load_case_invalid_values(tmp_path: Path, body: str, match: str) -> None:
    path = _write(tmp_path, "bad", body)
    with pytest.raises(ValueError, match=match):
        load_case(str(path))


def test_load_case_unknown() -> None:
    with pytest.raises(ValueError, match="kite, sphere3d"):
        load_case("no_such_case")


def test_load_case_not_python(tmp_path: Path) -> None:
    path = tmp_path / f"case_rank{MPI.COMM_WORLD.rank}.txt"
    path.write_text("GDIM = 2\n")
    with pytest.raises(ValueError, match=r"\.py"):
        load_case(str(path))


def test_load_convection_diffusion_case_file(tmp_path: Path) -> None:
    """A case file of the former DG loader (phi(x, t, m), w, ALPHA, u) loads with its
    defaults H0 = 0.5, DT0 = 0.125; its functions give numpy values both ways."""
    from dolfinx_st.discretisation.convection_diffusion import NUMPY

    path = _write(
        tmp_path,
        "updown",
        """
        GDIM = 2
        BOX = ((-0.6, -1.0), (0.6, 1.0))
        T_END = 0.5
        ALPHA = 1.0

        def phi(x, t, m):
            return m.sqrt(x[0] ** 2 + x[1] ** 2) - 0.5

        def w(x, t, m):
            return (m.zero(x), m.zero(x))

        def u(x, t, m):
            return m.cos(m.pi * x[0]) * m.sin(m.pi * t)
        """,
    )
    case = load_case(str(path))
    assert (case.h0, case.dt0, case.alpha, case.num_slabs(0, exact=False)) == (0.5, 0.125, 1.0, 4)
    x = np.array([[0.5], [0.0], [0.0]])
    np.testing.assert_allclose(case.levelset(x, 0.0), [0.0], atol=1e-15)
    np.testing.assert_allclose(case.levelset(x, 0.0, NUMPY), [0.0], atol=1e-15)
    np.testing.assert_allclose(case.phi(x, 0.0), [0.0], atol=1e-15)
    assert case.velocity is not None and case.solution is not None


def test_numpy_only_function_refuses_the_ufl_namespace() -> None:
    from dolfinx_st.discretisation.convection_diffusion import UFL

    case = load_case("kite")
    assert case.levelset_gradient is not None
    with pytest.raises(TypeError, match=r"grad_phi\(x, t\) is given for numpy only"):
        case.levelset_gradient(np.zeros((3, 1)), 0.0, UFL)


def test_num_slabs_not_exact() -> None:
    """exact=False: the fewest slabs of length <= dt_i (the convection-diffusion rule)."""
    case = _odd_case()
    assert case.num_slabs(0, exact=False) == 2
    assert case.num_slabs(1, exact=False) == 4
