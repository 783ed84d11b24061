r"""dolfinx_st: higher-order unfitted space-time geometry for dolfinx.

Implements the parametric space-time mapping of Heimann & Lehrenfeld, *Geometry error
analysis of a parametric mapping for higher order unfitted space-time methods*.

=====================================  ==========================================
paper symbol                           where
=====================================  ==========================================
:math:`I_n`, :math:`\ell_i`, :math:`t_i`   :class:`TimeSlab`
:math:`\phi_h`, :math:`\phi^{lin}`         :class:`SpaceTimeLevelSet`
:math:`\mathcal{T}^\Gamma_{b1}`            :func:`classify_cells` (cut cells)
:math:`b` (FE / smooth)                    :class:`FEBlending`, :class:`SmoothBlending`
:math:`P_h^\Gamma`                         :func:`oswald_average`
:math:`d_{h,i}` (``def_dhi``)              :mod:`dolfinx_st.geometry.distance`
:math:`\Theta_h` (``eq:def:ThehG``)        :class:`SpaceTimeMapping`
:math:`\mathrm{dist}^*`, :math:`\Psi`      :func:`geometry_error`, :func:`mapping_errors`
=====================================  ==========================================
"""

# one BLAS / OpenMP / numba thread per rank under mpiexec unless the user set a thread
# variable: before anything below loads a BLAS (dolfinx_st._threads)
from dolfinx_st._threads import limit_threads_under_mpi, thread_pools  # isort: skip

limit_threads_under_mpi()

# mpi4py must be imported before dolfinx/petsc4py (it loads libmpi for the wheel stack);
# check_environment does so and names the install command if the stack is missing;
# check_jit_toolchain names the package of a missing C compiler or Python headers.
from dolfinx_st._version import __version__, check_environment, check_jit_toolchain  # isort: skip

check_environment()
check_jit_toolchain()

from dolfinx_st.app.cases import Case, available_cases, load_case
from dolfinx_st.app.meshes import create_box_mesh, mesh_size
from dolfinx_st.app.studies import geometry_study, projection_study
from dolfinx_st.discretisation.assembly import SpaceTimeLinearProblem
from dolfinx_st.discretisation.convection_diffusion import SpaceTimeConvectionDiffusion
from dolfinx_st.discretisation.ghost_penalty import PatchGhostPenalty
from dolfinx_st.discretisation.linearisation import derivative
from dolfinx_st.discretisation.nonlinear import SpaceTimeNonlinearProblem
from dolfinx_st.discretisation.projection import ProjectionResult, SpaceTimeL2Projection
from dolfinx_st.geometry.averaging import oswald_average
from dolfinx_st.geometry.blending import FEBlending, SmoothBlending, smooth_blending_function
from dolfinx_st.geometry.distance import DistanceNewtonError
from dolfinx_st.geometry.errors import eoc, geometry_error, ideal_distance, mapping_errors
from dolfinx_st.geometry.levelset import SpaceTimeLevelSet
from dolfinx_st.geometry.mapping import IdentityMapping, SlabGeometry, SpaceTimeMapping
from dolfinx_st.geometry.partition import rebalance_mesh
from dolfinx_st.geometry.reference_geometry import classify_cells, interface_pieces
from dolfinx_st.geometry.slab import TimeSlab, time_slabs
from dolfinx_st.geometry.space import BackgroundSpace
from dolfinx_st.integration.compiled import CompiledSpaceTimeForm, assemble_scalar
from dolfinx_st.integration.evaluation import domain_triangles
from dolfinx_st.integration.forms import Part, SpaceTimeForm, SpaceTimeMeasure
from dolfinx_st.integration.norms import SquaredNorm
from dolfinx_st.integration.space import SpaceTimeFunction, SpaceTimeFunctionSpace
from dolfinx_st.integration.transfer import SlabTransfer
from dolfinx_st.io import MovingDomainWriter

__all__ = [
    "BackgroundSpace",
    "Case",
    "CompiledSpaceTimeForm",
    "DistanceNewtonError",
    "FEBlending",
    "IdentityMapping",
    "MovingDomainWriter",
    "Part",
    "PatchGhostPenalty",
    "ProjectionResult",
    "SlabGeometry",
    "SlabTransfer",
    "SmoothBlending",
    "SpaceTimeConvectionDiffusion",
    "SpaceTimeForm",
    "SpaceTimeFunction",
    "SpaceTimeFunctionSpace",
    "SpaceTimeL2Projection",
    "SpaceTimeLevelSet",
    "SpaceTimeLinearProblem",
    "SpaceTimeMapping",
    "SpaceTimeMeasure",
    "SpaceTimeNonlinearProblem",
    "SquaredNorm",
    "TimeSlab",
    "__version__",
    "assemble_scalar",
    "available_cases",
    "check_environment",
    "check_jit_toolchain",
    "classify_cells",
    "create_box_mesh",
    "derivative",
    "domain_triangles",
    "eoc",
    "geometry_error",
    "geometry_study",
    "ideal_distance",
    "interface_pieces",
    "load_case",
    "mapping_errors",
    "mesh_size",
    "oswald_average",
    "projection_study",
    "rebalance_mesh",
    "smooth_blending_function",
    "thread_pools",
    "time_slabs",
]


def __getattr__(name: str) -> object:
    """The old names ``ConvectionDiffusionCase`` and ``load_dg_case``, with a warning.

    They are :class:`Case` and :func:`load_case` now (issue 21).
    """
    if name in ("ConvectionDiffusionCase", "load_dg_case"):
        from dolfinx_st.app.cases import moved_name

        return moved_name(__name__, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
