"""softjax: differentiable soft-robot FEM in JAX (Katzschmann et al. 2019, re-implemented).

The public API, by stage (``docs/architecture.md``): model (robot TOML, mesh, neo-Hookean FEM), statics
(equilibrium eq. 2, linearization eq. 9, modes), dynamics (one integrator family; simulators and differentiable
rollouts), reduction (snapshots eq. 13, POD eqs. 14-16, reduced model eq. 12), control (LMI synthesis with a
full-order certificate, eqs. 17-21; experiments and Table I metrics) and, lazily from the top-level
``identification`` package, the fit of E, alpha, beta from motion capture.

Global JAX settings: ``import softjax`` turns on float64 (``jax_enable_x64``: the FEM needs it) and, when JAX is
not imported yet, defaults ``JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS`` to true (JAX's announced future handling of
closed-over arrays: the mesh arrays are passed to each compiled program as arguments instead of being copied into
it; on P2 meshes this is GBs, see docs/mesh_convergence.md); nothing else. Set the variable to false before the import
to keep JAX's present default. Several CPU devices for sharded snapshot jobs are set up by an explicit
:func:`configure` call (or the environment). OpenBLAS threads default to 1 (threaded OpenBLAS was 100-1000x slower
on small shared VMs); override with OPENBLAS_NUM_THREADS before the import.
"""

import os as _os
import sys as _sys

_os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
if "jax" not in _sys.modules:  # read once, when JAX is imported
    _os.environ.setdefault("JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS", "true")

import jax as _jax  # noqa: E402

_jax.config.update("jax_enable_x64", True)

from . import control, experiments, linalg, snapshots  # noqa: E402
from ._config import configure  # noqa: E402
from .control import Controller, certify_gain, load_controller, synthesize  # noqa: E402
from .dynamics import LinearSimulator, NonlinearSimulator, Trajectory  # noqa: E402
from .equilibrium import EquilibriumResult, equilibrium_function, solve_equilibrium  # noqa: E402
from .errors import (  # noqa: E402
    ConvergenceError,
    ElementInversionError,
    FactorizationError,
    MeshError,
    RobotConfigError,
    SoftjaxError,
)
from .experiments import ExperimentResult, run_experiment, tracking_metrics  # noqa: E402
from .fem import FEModel, Material, lame, neo_hookean_density  # noqa: E402
from .integrators import INTEGRATORS, Newmark, integrator, integrator_amplification  # noqa: E402
from .io import element_stress, write_vtu  # noqa: E402
from .linalg import HAVE_CHOLMOD, Factorization, FactorRegistry, NoGilSolver, Solver, SparseSolver, factorize  # noqa: E402
from .linearize import Linearization, linearize, load_linearization, marker_matrix, save_linearization  # noqa: E402
from .mesh import (  # noqa: E402
    MeshTet, enclosed_volume, load_mesh, locate_points, oriented_cavity_surface, quadratic_mesh,
)
from .elements import P1, P2, TetElement  # noqa: E402
from .modes import lowest_modes, modal_damping_ratios  # noqa: E402
from .pod import POD, pod, pod_from_file, streaming_svd  # noqa: E402
from .robot import Actuator, Marker, Robot, load_robot  # noqa: E402
from .rollout import LinearRollout, NonlinearRollout, ReducedRollout, RolloutParams  # noqa: E402
from .rom import DiscreteROM, ReducedModel, load_rom, output_compliance_basis, reduce_linearization, reduction_error  # noqa: E402
from .schedule import PressureSchedule, ScheduleError, parse_pressure  # noqa: E402
from .snapshots import SnapshotFile, generate_snapshots, load_snapshots, schedule_set  # noqa: E402

__version__ = "0.1.0"

# the identification entry points, resolved on first use (the package imports softjax itself)
_IDENTIFICATION = ("fit_parameters", "FitResult", "design_experiment", "read_markers", "read_pressures",
                   "synthesize_recording")


def __getattr__(name):
    if name in _IDENTIFICATION:
        import identification

        return getattr(identification, name)
    raise AttributeError(f"module 'softjax' has no attribute {name!r}")


__all__ = [
    # configuration, errors
    "configure", "ConvergenceError", "ElementInversionError", "FactorizationError", "MeshError", "RobotConfigError",
    "SoftjaxError",
    # model
    "Actuator", "Marker", "Robot", "load_robot", "MeshTet", "load_mesh", "enclosed_volume", "locate_points",
    "oriented_cavity_surface", "quadratic_mesh", "TetElement", "P1", "P2", "FEModel", "Material", "lame", "neo_hookean_density", "element_stress", "write_vtu",
    # sparse linear algebra
    "HAVE_CHOLMOD", "Solver", "SparseSolver", "NoGilSolver", "Factorization", "FactorRegistry", "factorize",
    # statics
    "EquilibriumResult", "equilibrium_function", "solve_equilibrium", "Linearization", "linearize",
    "load_linearization", "marker_matrix", "save_linearization", "lowest_modes", "modal_damping_ratios",
    # dynamics
    "INTEGRATORS", "Newmark", "integrator", "integrator_amplification", "PressureSchedule", "ScheduleError",
    "parse_pressure", "LinearSimulator", "NonlinearSimulator", "Trajectory", "LinearRollout", "NonlinearRollout",
    "ReducedRollout", "RolloutParams",
    # reduction
    "schedule_set", "generate_snapshots", "load_snapshots", "SnapshotFile", "POD", "pod", "pod_from_file",
    "streaming_svd", "DiscreteROM", "ReducedModel", "load_rom", "reduce_linearization", "reduction_error",
    "output_compliance_basis",
    # control
    "synthesize", "certify_gain", "Controller", "load_controller", "run_experiment", "ExperimentResult",
    "tracking_metrics",
    # identification (lazy)
    *_IDENTIFICATION,
    # submodules
    "control", "experiments", "linalg", "snapshots",
]
