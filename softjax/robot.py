"""Robot description: the TOML file of ``docs/formats.md`` section 1 (SI units)."""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path

import numpy as np

from .errors import RobotConfigError

__all__ = ["Actuator", "Marker", "Robot", "load_robot", "tip_marker"]

_UNITS = {"m": 1.0, "mm": 1e-3}


@dataclasses.dataclass(frozen=True)
class Actuator:
    """One pressurised cavity; ``surface`` is the physical group of its closed triangle surface."""

    name: str
    surface: str
    max_pressure: float  # Pa
    pressure_gain: float = 1.0  # load = pressure_gain * z * dV/dq (mesh-surrogate calibration; 1 = faithful geometry)


@dataclasses.dataclass(frozen=True)
class Marker:
    """An output point; ``position`` is its rest position in m (model frame)."""

    name: str
    position: tuple[float, float, float]


@dataclasses.dataclass(frozen=True)
class Robot:
    """Parsed, validated robot TOML. All values SI (m, kg, s, Pa)."""

    path: Path | None
    mesh_file: Path
    mesh_units: str
    young_modulus: float
    poisson_ratio: float
    density: float
    mass: str  # "consistent" | "lumped"
    rayleigh_alpha: float
    rayleigh_beta: float
    gravity: tuple[float, float, float]
    fixed: str | None
    actuators: tuple[Actuator, ...]
    markers: tuple[Marker, ...]
    material_model: str = "neo-hookean"
    element: str = "P1"  # "P1" (4-node) or "P2" (10-node tetrahedra), [mesh] element

    @property
    def mesh_scale(self) -> float:
        """Factor converting mesh file coordinates to metres."""
        return _UNITS[self.mesh_units]

    @property
    def material(self):
        """The robot's :class:`~softjax.fem.Material` (E in Pa, nu, rho in kg/m^3)."""
        from .fem import Material  # here: fem.py imports this module

        return Material(self.young_modulus, self.poisson_ratio, self.density)

    @property
    def tip_marker(self) -> str:
        """The marker the tasks track: the one named "tip", else the last one."""
        return tip_marker(self.marker_names)

    @property
    def actuator_names(self) -> list[str]:
        return [a.name for a in self.actuators]

    @property
    def marker_names(self) -> list[str]:
        return [m.name for m in self.markers]

    @property
    def max_pressures(self) -> np.ndarray:
        return np.array([a.max_pressure for a in self.actuators], dtype=np.float64)

    def pressure_vector(self, pressures: dict[str, float] | None) -> np.ndarray:
        """Map ``{actuator name: Pa}`` to the input vector z (actuator order); unknown names are errors."""
        z = np.zeros(len(self.actuators))
        if not pressures:
            return z
        index = {a.name: i for i, a in enumerate(self.actuators)}
        for name, value in pressures.items():
            if name not in index:
                raise RobotConfigError(
                    f"unknown actuator {name!r}; the robot has {', '.join(index) or 'no actuators'}"
                )
            value = float(value)
            if not math.isfinite(value):
                raise RobotConfigError(f"pressure for {name!r} is not finite: {value}")
            z[index[name]] = value
        return z

    def replace(self, **changes) -> "Robot":
        return dataclasses.replace(self, **changes)


def tip_marker(names) -> str:
    """The tracked marker among ``names``: "tip" if present, else the last one."""
    names = list(names)
    if not names:
        raise RobotConfigError("the robot has no markers (a [[marker]] table, e.g. one named 'tip', is needed)")
    return "tip" if "tip" in names else names[-1]


def _get(table: dict, key: str, where: str, kind, default=dataclasses.MISSING):
    if key not in table:
        if default is dataclasses.MISSING:
            raise RobotConfigError(f"{where}: missing required field {key!r}")
        return default
    value = table[key]
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise RobotConfigError(f"{where}.{key} must be a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise RobotConfigError(f"{where}.{key} must be finite, got {value!r}")
        return value
    if kind is str and not isinstance(value, str):
        raise RobotConfigError(f"{where}.{key} must be a string, got {value!r}")
    return value


def _vec3(value, where: str) -> tuple[float, float, float]:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise RobotConfigError(f"{where} must be 3 numbers, got {value!r}") from None
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise RobotConfigError(f"{where} must be 3 finite numbers, got {value!r}")
    return tuple(float(x) for x in arr)


def load_robot(path: str | Path) -> Robot:
    """Read and validate a robot TOML (contract section 1). Errors name the file and field."""
    path = Path(path)
    if not path.is_file():
        raise RobotConfigError(f"robot file not found: {path}")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise RobotConfigError(f"{path}: not valid TOML ({exc})") from None
    return robot_from_dict(data, path)


def robot_from_dict(data: dict, path: Path | None = None) -> Robot:
    where = str(path) if path else "robot"
    base = path.parent if path else Path(".")
    mesh = data.get("mesh")
    if not isinstance(mesh, dict):
        raise RobotConfigError(f"{where}: missing [mesh] table")
    mesh_file = base / _get(mesh, "file", f"{where} [mesh]", str)
    units = _get(mesh, "units", f"{where} [mesh]", str, "m")
    if units not in _UNITS:
        raise RobotConfigError(f"{where} [mesh].units must be 'm' or 'mm', got {units!r}")
    element = _get(mesh, "element", f"{where} [mesh]", str, "P1")
    if element not in ("P1", "P2"):
        raise RobotConfigError(f"{where} [mesh].element must be 'P1' or 'P2', got {element!r}")

    mat = data.get("material")
    if not isinstance(mat, dict):
        raise RobotConfigError(f"{where}: missing [material] table")
    w = f"{where} [material]"
    model = _get(mat, "model", w, str, "neo-hookean")
    if model != "neo-hookean":
        raise RobotConfigError(f"{w}.model {model!r} is not supported (only 'neo-hookean')")
    E = _get(mat, "young_modulus", w, float)
    nu = _get(mat, "poisson_ratio", w, float)
    rho = _get(mat, "density", w, float)
    mass = _get(mat, "mass", w, str, "consistent")
    if E <= 0:
        raise RobotConfigError(f"{w}.young_modulus must be > 0 Pa, got {E}")
    if E < 1e3 or E > 1e10:
        raise RobotConfigError(
            f"{w}.young_modulus = {E} Pa is implausible for a soft robot (expected 1e3..1e10 Pa; "
            "is it given in MPa or kPa? softjax uses Pa)"
        )
    if not (-1.0 < nu < 0.5):
        raise RobotConfigError(f"{w}.poisson_ratio must be in (-1, 0.5), got {nu}")
    if rho <= 0:
        raise RobotConfigError(f"{w}.density must be > 0 kg/m^3, got {rho}")
    if rho < 1.0 or rho > 1e5:
        raise RobotConfigError(f"{w}.density = {rho} is implausible (expected kg/m^3, e.g. 1070)")
    if mass not in ("consistent", "lumped"):
        raise RobotConfigError(f"{w}.mass must be 'consistent' or 'lumped', got {mass!r}")

    damp = data.get("damping", {})
    alpha = _get(damp, "rayleigh_alpha", f"{where} [damping]", float, 0.0)
    beta = _get(damp, "rayleigh_beta", f"{where} [damping]", float, 0.0)
    if alpha < 0 or beta < 0:
        raise RobotConfigError(f"{where} [damping]: alpha and beta must be >= 0, got {alpha}, {beta}")

    grav = data.get("gravity", {})
    gravity = _vec3(grav.get("vector", [0.0, 0.0, -9.81]), f"{where} [gravity].vector")

    bnd = data.get("boundary", {})
    fixed = bnd.get("fixed")
    if fixed is not None and not isinstance(fixed, str):
        raise RobotConfigError(f"{where} [boundary].fixed must be a group name, got {fixed!r}")

    actuators = []
    for i, act in enumerate(data.get("actuator", [])):
        w = f"{where} [[actuator]] #{i + 1}"
        name = _get(act, "name", w, str)
        surface = _get(act, "surface", w, str, name)
        pmax = _get(act, "max_pressure", w, float)
        if pmax <= 0:
            raise RobotConfigError(f"{w} ({name}).max_pressure must be > 0 Pa, got {pmax}")
        if pmax > 1e7:
            raise RobotConfigError(f"{w} ({name}).max_pressure = {pmax} Pa is implausible (Pa expected)")
        gain = _get(act, "pressure_gain", w, float, 1.0)
        if not (0.0 < gain < 100.0):
            raise RobotConfigError(f"{w} ({name}).pressure_gain must be in (0, 100), got {gain}")
        actuators.append(Actuator(name, surface, pmax, gain))
    names = [a.name for a in actuators]
    if len(set(names)) != len(names):
        raise RobotConfigError(f"{where}: duplicate actuator names {names}")

    markers = []
    for i, mk in enumerate(data.get("marker", [])):
        w = f"{where} [[marker]] #{i + 1}"
        name = _get(mk, "name", w, str)
        if "position" not in mk:
            raise RobotConfigError(f"{w} ({name}): missing required field 'position'")
        markers.append(Marker(name, _vec3(mk["position"], f"{w} ({name}).position")))
    mnames = [m.name for m in markers]
    if len(set(mnames)) != len(mnames):
        raise RobotConfigError(f"{where}: duplicate marker names {mnames}")

    return Robot(
        path=path,
        mesh_file=mesh_file,
        mesh_units=units,
        young_modulus=E,
        poisson_ratio=nu,
        density=rho,
        mass=mass,
        rayleigh_alpha=alpha,
        rayleigh_beta=beta,
        gravity=gravity,
        fixed=fixed,
        actuators=tuple(actuators),
        markers=tuple(markers),
        material_model=model,
        element=element,
    )
