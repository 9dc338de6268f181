"""What every stage of a reproduce run shares: the output directory, the shipped arm and its model, the settings and
the stage cache."""

from __future__ import annotations

import dataclasses
import hashlib
import time
from pathlib import Path
from typing import Any

import numpy as np

from ._cache import StageCache, source_hash
from ._config import experiment_settings, hidden_parameters, shipped_robot_path
from ..fem import FEModel
from ..robot import load_robot

__all__ = ["ReproduceRun", "start_run"]


@dataclasses.dataclass
class ReproduceRun:
    """One reproduce run on ``meshes/arm_<mesh>.toml`` writing to ``out``."""

    mesh: str
    out: Path
    vtu: bool  # also write VTU series of the closed-loop runs
    robot: Any  # softjax.robot.Robot
    model: Any  # softjax.fem.FEModel
    material: Any  # softjax.fem.Material of the robot TOML
    zmax: np.ndarray  # max_pressure per cavity (Pa)
    settings: dict  # experiment_settings(mesh): part of the stage keys
    hidden: dict  # the identification demo's hidden parameters
    cache: StageCache
    t_start: float  # time.perf_counter() at the start


def start_run(mesh: str, out: Path, vtu: bool) -> ReproduceRun:
    """Load the shipped arm, open the stage cache (keyed by the robot TOML, the mesh and the source) and print the
    model's size."""

    t_start = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    toml = shipped_robot_path(mesh)
    robot = load_robot(toml)
    h = hashlib.sha256(toml.read_bytes() + Path(robot.mesh_file).read_bytes()).hexdigest()[:16]
    cache = StageCache(out / ".cache", f"{h}-{source_hash()}")
    model = FEModel.from_robot(robot)
    run = ReproduceRun(mesh=mesh, out=out, vtu=vtu, robot=robot, model=model, material=robot.material,
                       zmax=robot.max_pressures, settings=experiment_settings(mesh), hidden=hidden_parameters(robot),
                       cache=cache, t_start=t_start)
    print(f"arm_{mesh}: {model.mesh.n_nodes} nodes, {model.mesh.n_tets} tets, {model.n} free DOFs, {model.m} "
          f"cavities, mass {model.total_mass(robot.density) * 1e3:.1f} g", flush=True)
    return run
