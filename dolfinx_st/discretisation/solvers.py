r"""Slab solvers: the presets, the choice between them, and the one KSP of the slabs.

A slab system of :math:`V_h^n = P^{k_s} \otimes P^{k_t}` has one block of size
:math:`n_t = k_t + 1` per pair of spatial dofs: :math:`A_{ij} \in \mathbb{R}^{n_t \times n_t}`
(rows and columns numbered node-major, ``i * n_t + a``). Where the domain and the
coefficients do not change within the slab, :math:`A_{ij} = S_{ij} T` for one time matrix
:math:`T` (the projection: the time mass matrix; on undeformed cells the whole matrix is of
this form). :class:`KroneckerPreconditioner` fits the nearest Kronecker product
:math:`A \approx S \otimes T` in the Frobenius norm (Van Loan & Pitsianis: alternating least
squares over the blocks) and applies

.. math::
    P^{-1} = S^{-1} \otimes T^{-1}: \qquad Y = S^{-1}\, X\, T^{-\mathsf T},
    \quad X \in \mathbb{R}^{n_x \times n_t},

with one sparse factorisation of the spatial :math:`S` (MUMPS; :math:`n_x = n / n_t`
unknowns, so a 3D factorisation costs about :math:`n_t^2` times less than that of
:math:`A`) and :math:`n_t` solves with it per application. Its Krylov iteration counts,
measured by ``benchmarks/slab_solvers.py``: 14–20 for the projection at every level (kite,
sphere3d): the projection's iterative solve. On the DG slabs it took 40–70 where the domain
moves slowly and 300–420 where it crosses more than a cell per slab (circle_updown's first
and last slabs at speed 2): one :math:`T` cannot follow nodes that are inside for part of
the slab only. The DG slabs' iterative solve is therefore GMRES with
:class:`~dolfinx_st.discretisation.time_points.TimePointGaussSeidel` (block Gauss–Seidel
over the Gauss points in time, one spatial solve per time point: a GAMG V-cycle in 3D at
:math:`k_s \le 2`, MUMPS LU otherwise;
:func:`~dolfinx_st.discretisation.time_points.time_point_options`).

The presets, all of the library's here: :func:`direct_options` (MUMPS LU or Cholesky, on
:func:`mumps_options`), :func:`iterative_options` (GMRES with
:class:`~dolfinx_st.discretisation.time_points.TimePointGaussSeidel`, whose spatial solves
:func:`~dolfinx_st.discretisation.time_points.time_point_options` sets, or CG with
:class:`KroneckerPreconditioner`), :func:`newton_options` (SNES), :func:`asm_options`,
:func:`jacobi_cg_options` and :func:`gmres_asm_ilu_options`; :func:`choose_solver` resolves
``"auto"`` by the measured crossover (:data:`ITERATIVE_MIN_UNKNOWNS`), :func:`matrix_type_for`
the matrix type of a preset, and :class:`SlabKSP` is the one KSP of a problem's slabs.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any, Literal

from mpi4py import MPI
from petsc4py import PETSc

import numpy as np

from dolfinx_st.discretisation.kronecker import KroneckerPreconditioner, nearest_kronecker
from dolfinx_st.discretisation.time_points import (
    TIME_POINT_SOLVERS,
    resolve_time_point_solver,
    time_point_options,
)

__all__ = [
    "ITERATIVE_MIN_UNKNOWNS",
    "MUMPS_ORDERINGS",
    "TIME_POINT_SOLVERS",
    "KroneckerPreconditioner",
    "MatrixType",
    "SlabKSP",
    "SolverChoice",
    "asm_options",
    "choose_solver",
    "direct_options",
    "gmres_asm_ilu_options",
    "iterative_options",
    "jacobi_cg_options",
    "matrix_type_for",
    "mumps_options",
    "nearest_kronecker",
    "newton_options",
    "release_quietly",
    "remove_options",
    "set_options",
    "solver_petsc_options",
    "time_point_options",
]

SolverChoice = Literal["direct", "iterative", "auto"]

MatrixType = Literal["auto", "aij", "baij", "sbaij"]
"""PETSc types of a slab matrix (``"auto"``: :func:`matrix_type_for`)."""

MUMPS_ORDERINGS = {"amd": 0, "amf": 2, "scotch": 3, "pord": 4, "metis": 5, "qamd": 6}
"""MUMPS's fill-reducing orderings, ``ICNTL(7)``."""


def mumps_options(symmetric: bool) -> dict[str, Any]:
    """``petsc_options`` of one MUMPS factorisation (LU, or Cholesky where ``symmetric``).

    MUMPS's own defaults otherwise; the slab solves add their settings
    (:func:`direct_options`), the Newton steps take it as it is (:func:`newton_options`).
    """
    return {
        "ksp_type": "preonly",
        "pc_type": "cholesky" if symmetric else "lu",
        "pc_factor_mat_solver_type": "mumps",
    }


def direct_options(symmetric: bool, gdim: int, ordering: str = "auto") -> dict[str, Any]:
    """``petsc_options`` of the direct slab solve: MUMPS LU, or Cholesky where ``symmetric``.

    The one MUMPS preset of the library (the DG slabs and the projection):

    - ``ICNTL(7)``: ``ordering``; ``"auto"`` is QAMD in 2D and METIS in 3D (measured
      fastest on both systems);
    - ``ICNTL(14) = 100``: twice the workspace MUMPS estimates (its estimate was short,
      ``INFOG(1) = -9``, for sphere3d k = 3 on 2 ranks);
    - ``ICNTL(8) = 0``: no scaling; mass + penalty systems are well scaled, and the scaling
      took about a third of the solve of a DG slab when it was measured.

    Args:
        symmetric: Cholesky (SBAIJ) instead of LU.
        gdim: Space dimension (for the ordering).
        ordering: A key of :data:`MUMPS_ORDERINGS` or ``"auto"``.

    Returns:
        The options.
    """
    if ordering == "auto":
        ordering = "qamd" if gdim == 2 else "metis"
    if ordering not in MUMPS_ORDERINGS:
        raise ValueError(
            f"mumps_ordering must be 'auto' or one of {sorted(MUMPS_ORDERINGS)}, got {ordering!r}"
        )
    return {
        **mumps_options(symmetric),
        "mat_mumps_icntl_7": MUMPS_ORDERINGS[ordering],
        "mat_mumps_icntl_14": 100,
        "mat_mumps_icntl_8": 0,
    }


ITERATIVE_MIN_UNKNOWNS: dict[int, float] = {2: float("inf"), 3: 10_000}
r"""Unknowns per slab from which ``"auto"`` takes the iterative solver, per dimension.

The crossover measured by ``benchmarks/slab_solvers.py`` (the table in the README's "Slab
solvers"), for both systems: in 3D the iterative solve overtakes MUMPS between sphere3d
k = 2 levels 1 and 2 (DG with LU at the time points, serially: 2 871 unknowns per slab even,
17 403 1.3x as fast; with GAMG there, on 2 ranks: 2 871 2.3x slower, 17 403 1.07x as fast,
110 904-111 036 4.8-5.1x as fast per slab; the projection: 3 648 slower, 20 274 twice as
fast); in 2D MUMPS won at every level measured (up to 59 415 unknowns), so 2D stays direct."""


def iterative_options(
    symmetric: bool, rtol: float | None = None, gdim: int = 2, time_point_solver: str = "auto"
) -> dict[str, Any]:
    r"""``petsc_options`` of the iterative slab solve.

    Args:
        symmetric: CG with :class:`KroneckerPreconditioner` (symmetric positive definite
            :math:`A`, the projection's mass + penalty), or GMRES(200) with
            :class:`~dolfinx_st.discretisation.time_points.TimePointGaussSeidel` (the DG
            slabs: block Gauss-Seidel over the Gauss points in time).
        rtol: Relative tolerance of the true residual (None: 1e-11 for CG, 1e-12 for GMRES:
            e_T of the direct solve to 1e-8 or better on the rows of
            ``benchmarks/slab_solvers.py``; 1e-11 left circle_updown level 5 1.3e-8 off).
        gdim: Space dimension: picks the spatial solves of the time points.
        time_point_solver: Those solves (GMRES only), see :func:`time_point_options`:
            ``"auto"`` (MUMPS LU in 2D, GAMG in 3D: :math:`k_s` is not known here, so
            taken as at most 2; :class:`SlabKSP` resolves it by :math:`k_s`), ``"lu"`` or
            ``"amg"``.

    Returns:
        The options (``pc_type python`` with one of the two preconditioners).
    """
    resolve_time_point_solver(time_point_solver, gdim)  # validates the name, also for CG
    if rtol is None:
        rtol = 1e-11 if symmetric else 1e-12
    # the true residual decides convergence (GMRES preconditioned from the right, CG on
    # the unpreconditioned norm): a preconditioned residual of 1e-10 left the DG kite
    # k = 3 solution 1.7e-3 away from the direct one
    side = (
        {"ksp_norm_type": "unpreconditioned"}
        if symmetric
        else {
            "ksp_gmres_restart": 200,
            "ksp_pc_side": "right",
        }
    )
    preconditioner = (
        "dolfinx_st.discretisation.kronecker.KroneckerPreconditioner"
        if symmetric
        else "dolfinx_st.discretisation.time_points.TimePointGaussSeidel"
    )
    factors = {} if symmetric else time_point_options(time_point_solver, gdim)
    return {
        "ksp_type": "cg" if symmetric else "gmres",
        **side,
        "ksp_rtol": rtol,
        "ksp_atol": 0.0,
        "ksp_max_it": 2000,
        "ksp_initial_guess_nonzero": False,
        "pc_type": "python",
        "pc_python_type": preconditioner,
        **factors,
    }


def newton_options() -> dict[str, Any]:
    """``petsc_options`` of the nonlinear slab solve: SNES Newton, each step by MUMPS LU.

    ``newtonls`` with the ``bt`` line search to a relative residual of 1e-10 (at most 25
    steps); the steps by :func:`mumps_options`.
    """
    return {
        "snes_type": "newtonls",
        "snes_linesearch_type": "bt",
        "snes_rtol": 1e-10,
        "snes_atol": 1e-14,
        "snes_max_it": 25,
        **mumps_options(False),
    }


def asm_options(rtol: float, mumps_ordering: int) -> dict[str, Any]:
    """CG with additive Schwarz (overlap 1) and a MUMPS Cholesky per rank.

    ``mumps_ordering`` is that Cholesky's ``ICNTL(7)``, ``rtol`` the relative tolerance
    (the projection's ``"asm"``).
    """
    return {
        "ksp_type": "cg",
        "ksp_rtol": rtol,
        "ksp_atol": 0.0,
        "ksp_max_it": 1000,
        "pc_type": "asm",
        "pc_asm_overlap": 1,
        "pc_asm_type": "basic",
        "sub_ksp_type": "preonly",
        "sub_pc_type": "cholesky",
        "sub_pc_factor_mat_solver_type": "mumps",
        "sub_mat_mumps_icntl_7": mumps_ordering,
    }


def jacobi_cg_options(rtol: float) -> dict[str, Any]:
    """CG with Jacobi to the relative tolerance ``rtol`` (the projection's ``"cg"``)."""
    return {
        "ksp_type": "cg",
        "ksp_rtol": rtol,
        "ksp_atol": 0.0,
        "ksp_max_it": 10000,
        "pc_type": "jacobi",
    }


def gmres_asm_ilu_options() -> dict[str, Any]:
    """GMRES with additive Schwarz (overlap 2) and ILU(2) per rank, to 1e-12 relative.

    The DG slabs on any number of ranks (``dolfinx-st solve --iterative``).
    """
    return {
        "ksp_type": "gmres",
        "ksp_rtol": 1e-12,
        "ksp_max_it": 2000,
        "pc_type": "asm",
        "pc_asm_overlap": 2,
        "sub_pc_type": "ilu",
        "sub_pc_factor_levels": 2,
    }


def matrix_type_for(matrix_type: str, options: dict[str, Any]) -> str:
    """Resolve ``"auto"``: block types where MUMPS factorises, AIJ otherwise.

    Args:
        matrix_type: ``"auto"``, ``"aij"``, ``"baij"`` or ``"sbaij"``.
        options: The KSP's ``petsc_options``.

    Returns:
        ``"sbaij"`` for MUMPS Cholesky, ``"baij"`` for MUMPS LU, ``"aij"`` otherwise (what
        every preconditioner takes); a type other than ``"auto"`` as it is.
    """
    if matrix_type not in ("auto", "aij", "baij", "sbaij"):
        raise ValueError(
            f"matrix_type must be 'auto', 'aij', 'baij' or 'sbaij', got {matrix_type!r}"
        )
    if matrix_type != "auto":
        return matrix_type
    direct = options.get("ksp_type") == "preonly"
    mumps = options.get("pc_factor_mat_solver_type") == "mumps"
    if direct and mumps and options.get("pc_type") == "cholesky":
        return "sbaij"
    if direct and mumps and options.get("pc_type") == "lu":
        return "baij"
    return "aij"


def set_options(prefix: str, options: dict[str, Any]) -> None:
    """Put ``options`` into PETSc's options database under ``prefix``."""
    opts = PETSc.Options()
    for key, value in options.items():
        opts[f"{prefix}{key}"] = value


def remove_options(prefix: str, options: dict[str, Any]) -> None:
    """Remove the keys of ``options`` under ``prefix`` from PETSc's options database."""
    opts = PETSc.Options()
    for key in options:
        opts.delValue(f"{prefix}{key}")


def release_quietly(*steps: Callable[[], None]) -> None:
    """Run clean-up steps, stopping silently at the first failure (for ``__del__``)."""
    try:
        for step in steps:
            step()
    except Exception:
        pass


def choose_solver(
    solver: SolverChoice, num_unknowns: int, gdim: int
) -> Literal["direct", "iterative"]:
    """Resolve ``"auto"`` by the measured crossover :data:`ITERATIVE_MIN_UNKNOWNS`.

    Args:
        solver: ``"direct"``, ``"iterative"`` or ``"auto"``.
        num_unknowns: Unknowns of the slab system (all ranks).
        gdim: Space dimension.

    Returns:
        ``"direct"`` or ``"iterative"``.
    """
    if solver not in ("direct", "iterative", "auto"):
        raise ValueError(f"solver must be 'direct', 'iterative' or 'auto', got {solver!r}")
    if solver != "auto":
        return solver
    return "iterative" if num_unknowns >= ITERATIVE_MIN_UNKNOWNS.get(gdim, np.inf) else "direct"


def solver_petsc_options(
    solver: Literal["direct", "iterative"],
    symmetric: bool,
    gdim: int,
    rtol: float | None = None,
    time_point_solver: str = "auto",
) -> dict[str, Any]:
    """The preset of a resolved choice: :func:`direct_options` or :func:`iterative_options`."""
    if solver == "direct":
        return direct_options(symmetric, gdim)
    return iterative_options(symmetric, rtol, gdim, time_point_solver)


class SlabKSP:
    r"""The one PETSc KSP of a problem's slabs, with its options under a prefix.

    Args:
        comm: Communicator of the slab matrices.
        prefix: The options prefix.
        petsc_options: The user's options; they override ``solver`` (``None``: the preset).
        solver: ``"direct"``, ``"iterative"`` or ``"auto"`` (per slab,
            :func:`choose_solver`).
        symmetric: The matrices are symmetric positive definite (Cholesky, CG).
        gdim: Space dimension (the ordering and the crossover).
        time_point_solver: The spatial solves of the DG preconditioner's time points,
            :func:`~dolfinx_st.discretisation.time_points.time_point_options` (``"auto"``:
            GAMG in 3D at :math:`k_s \le 2`, MUMPS LU otherwise).
        space_degree: :math:`k_s` (resolves ``"auto"``; None: taken as at most 2).

    Attributes:
        choice: ``solver``, or ``"petsc_options"`` where those were given.
        options: The options under the prefix now.
        used: The solver of the last slab (``"direct"``, ``"iterative"`` or
            ``"petsc_options"``).
        iterations: Krylov iterations of the last slab.
        iterative_fallbacks: Slabs whose iterative solve failed and that MUMPS solved.
        ksp: The PETSc KSP (reset for each slab, its options kept).
        time_point_solver: ``"lu"`` or ``"amg"``, ``"auto"`` resolved.
    """

    def __init__(
        self,
        comm: MPI.Comm,
        prefix: str,
        petsc_options: dict[str, Any] | None,
        solver: SolverChoice,
        symmetric: bool,
        gdim: int,
        time_point_solver: str = "auto",
        space_degree: int | None = None,
    ):
        """Put the options under ``prefix`` and create the KSP."""
        choose_solver(solver, 0, 2)  # validates the name
        self.time_point_solver = resolve_time_point_solver(time_point_solver, gdim, space_degree)
        self.prefix = prefix
        # petsc_options override everything; otherwise the preset of the choice, resolved
        # per slab for "auto" (the matrix type is that of the direct preset)
        self.choice: SolverChoice | Literal["petsc_options"] = (
            "petsc_options" if petsc_options else solver
        )
        self.symmetric = bool(symmetric)
        self.gdim = gdim
        preset = "iterative" if solver == "iterative" else "direct"
        self.options: dict[str, Any] = dict(
            petsc_options
            or solver_petsc_options(preset, self.symmetric, gdim, None, self.time_point_solver)
        )
        self.used: str = "petsc_options" if petsc_options else str(solver)
        self.iterations = 0
        self.iterative_fallbacks = 0
        set_options(prefix, self.options)
        self.ksp = PETSc.KSP().create(comm)
        self.ksp.setOptionsPrefix(prefix)
        self.ksp.setFromOptions()

    def use_preset(self, choice: str) -> None:
        """Put the preset of ``choice`` (``"direct"`` / ``"iterative"``) under the prefix."""
        if choice == self.used:
            return
        remove_options(self.prefix, self.options)
        self.options = solver_petsc_options(
            choice,  # type: ignore[arg-type]
            self.symmetric,
            self.gdim,
            time_point_solver=self.time_point_solver,
        )
        set_options(self.prefix, self.options)
        self.used = choice

    def _solve(self, A: PETSc.Mat, b: PETSc.Vec, x: PETSc.Vec, guess: bool = False) -> int:
        # a new operator of new (local) sizes each slab: reset the one KSP, keep its options
        self.ksp.reset()
        self.ksp.setOptionsPrefix(self.prefix)
        self.ksp.setFromOptions()
        if self.used == "iterative":  # x's values start the Krylov solve (or are zeroed)
            self.ksp.setInitialGuessNonzero(guess)
        self.ksp.setOperators(A)
        self.ksp.solve(b, x)
        return int(self.ksp.getConvergedReason())

    def solve(
        self,
        A: PETSc.Mat,
        b: PETSc.Vec,
        x: PETSc.Vec,
        stacklevel: int = 2,
        initial_guess: bool = False,
    ) -> None:
        """Solve ``A x = b`` with the slab's solver; MUMPS where the iterative one fails.

        ``stacklevel`` of the fallback's warning counts from the caller (2: its caller).
        ``initial_guess``: the iterative presets start from ``x``'s values (else from 0).

        Raises:
            RuntimeError: The solve failed (with MUMPS's INFOG where it says why).
        """
        if self.choice in ("auto", "iterative"):
            self.use_preset(choose_solver(self.choice, A.getSize()[0], self.gdim))  # type: ignore[arg-type]
        reason = self._solve(A, b, x, initial_guess)
        self.iterations = int(self.ksp.getIterationNumber())
        if reason < 0 and self.used == "iterative":
            # the direct solve gives the same solution (to the Krylov tolerance): no silent
            # change of results, but the slab is counted and the user is told
            self.iterative_fallbacks += 1
            warnings.warn(
                f"the iterative slab solve did not converge (KSP reason {reason} after "
                f"{self.iterations} iterations, {A.getSize()[0]} unknowns); this slab was "
                "solved by MUMPS instead (solver='direct' avoids the retry)",
                UserWarning,
                stacklevel=stacklevel + 1,
            )
            self.use_preset("direct")
            reason = self._solve(A, b, x)
        if reason < 0:
            detail = ""
            try:  # MUMPS says why a factorisation failed (e.g. -9: workspace too small)
                factor = self.ksp.getPC().getFactorMatrix()
                detail = (
                    f"; MUMPS INFOG(1) = {factor.getMumpsInfog(1)}, "
                    f"INFOG(2) = {factor.getMumpsInfog(2)} (-9: raise mat_mumps_icntl_14)"
                )
            except Exception:
                pass
            raise RuntimeError(
                f"space-time solve failed (KSP converged reason {reason}{detail}); check "
                f"petsc_options (prefix {self.prefix!r})"
            )

    def remove_options(self) -> None:
        """Remove the options from PETSc's database."""
        remove_options(self.prefix, self.options)

    def destroy(self) -> None:
        """Destroy the KSP and remove the options."""
        self.ksp.destroy()
        self.remove_options()
