"""softjax: differentiable soft-robot FEM in JAX (Katzschmann et al. 2019, re-implemented).

float64 is enabled on import (``jax_enable_x64``). OpenBLAS threads default to 1 (threaded
OpenBLAS was 100-1000x slower on small shared VMs); override with OPENBLAS_NUM_THREADS.
"""

import os as _os

_os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import jax as _jax  # noqa: E402

_jax.config.update("jax_enable_x64", True)
# softjax's host callbacks (Newton, CHOLMOD) call back into jitted JAX functions; with asynchronous CPU
# dispatch such nested calls can deadlock, so softjax runs CPU computations synchronously.
_jax.config.update("jax_cpu_enable_async_dispatch", False)

from .errors import (  # noqa: E402
    ConvergenceError,
    ElementInversionError,
    FactorizationError,
    MeshError,
    RobotConfigError,
    SoftjaxError,
)
from .robot import Actuator, Marker, Robot, load_robot  # noqa: E402
from .mesh import MeshTet, load_mesh, enclosed_volume, locate_points, oriented_cavity_surface  # noqa: E402
from .fem import FEModel, Material, lame, neo_hookean_density  # noqa: E402
from .linalg import HAVE_CHOLMOD, Factorization, SparseSolver, factorize  # noqa: E402
from .equilibrium import EquilibriumResult, equilibrium_function, solve_equilibrium  # noqa: E402
from .linearize import Linearization, linearize, load_linearization, marker_matrix, save_linearization  # noqa: E402
from .modes import lowest_modes, modal_damping_ratios  # noqa: E402
from .io import element_stress, write_vtu  # noqa: E402
from .schedule import PressureSchedule, ScheduleError  # noqa: E402
from .rollout import FactorRegistry, LinearRollout, NonlinearRollout, ReducedRollout, RolloutParams  # noqa: E402
from .dynamics import INTEGRATORS, LinearSimulator, NonlinearSimulator, Trajectory, integrator_amplification  # noqa: E402
from .pod import POD, pod, pod_from_file, streaming_svd  # noqa: E402
from .rom import DiscreteROM, ReducedModel, load_rom, output_compliance_basis, reduce_linearization, reduction_error  # noqa: E402

__version__ = "0.1.0"

__all__ = [
    "ConvergenceError", "ElementInversionError", "FactorizationError", "MeshError", "RobotConfigError",
    "SoftjaxError", "Actuator", "Marker", "Robot", "load_robot", "MeshTet", "load_mesh", "enclosed_volume",
    "locate_points", "oriented_cavity_surface", "FEModel", "Material", "lame", "neo_hookean_density",
    "HAVE_CHOLMOD", "Factorization", "SparseSolver", "factorize", "EquilibriumResult", "equilibrium_function",
    "solve_equilibrium", "Linearization", "linearize", "load_linearization", "marker_matrix",
    "save_linearization", "lowest_modes", "modal_damping_ratios", "element_stress", "write_vtu",
    "PressureSchedule", "ScheduleError", "INTEGRATORS", "LinearSimulator", "NonlinearSimulator", "Trajectory",
    "integrator_amplification", "FactorRegistry", "LinearRollout", "NonlinearRollout", "ReducedRollout", "RolloutParams",
    "POD", "pod", "pod_from_file", "streaming_svd", "DiscreteROM", "ReducedModel", "load_rom",
    "reduce_linearization", "reduction_error", "output_compliance_basis",
]
