"""What several commands share: the robot and its model from the arguments, checked pressures and schedules, the
gravity equilibrium and its linearization."""

from __future__ import annotations

import numpy as np

from ..errors import SoftjaxError
from ._checks import parse_pressure
from ._output import warn

__all__ = ["guard_pressures", "load_model", "solve_at_pressures", "read_schedule", "robot_linearization"]


def guard_pressures(args, robot, sched, *, source: str, unit_hint: str, clip: bool = True):
    """Loud pressures at the CLI edge (``sched``: a PressureSchedule): a likely unit mistake warns, naming how to fix
    it; values above an actuator's max_pressure warn with the limit and are clipped to it
    (:meth:`PressureSchedule.clipped`, the same in equilibrium, simulate and record) unless ``clip=False``."""
    from ..schedule import pressure_limit_messages, pressure_unit_warning

    w = pressure_unit_warning(sched.values, robot.max_pressures)
    if w:
        warn(args, f"{source}: {w} {unit_hint}")
    over = pressure_limit_messages(sched.values, robot.actuator_names, robot.max_pressures)
    if over:
        warn(args, f"{source}: {'; '.join(over)}: " + ("clipped to max_pressure" if clip else "not clipped"))
    return sched.clipped(robot.max_pressures, warn=False) if clip else sched


def load_model(args):
    """``(robot, model, z, g)`` of ``args.robot`` with the --pressure values (checked, clipped) and gravity unless
    --no-gravity; the pressures are checked before the mesh is read."""
    from ..fem import FEModel
    from ..robot import load_robot

    robot = load_robot(args.robot)  # the TOML only: pressures are checked before the mesh is read
    z = robot.pressure_vector(dict(parse_pressure(p) for p in (args.pressure or [])))
    if np.any(z < 0):
        raise SoftjaxError("negative cavity pressures are not allowed (vacuum is not modelled)")
    if z.size:
        from ..schedule import PressureSchedule

        j = int(np.argmax(z))
        hint = f"A value without a unit is in Pa; write e.g. {robot.actuator_names[j]}={z[j]:g}kPa."
        z = guard_pressures(args, robot, PressureSchedule.constant(z, robot.actuator_names), source="--pressure",
                            unit_hint=hint).values[0]
    model = FEModel.from_robot(robot)
    g = (0.0, 0.0, 0.0) if args.no_gravity else robot.gravity
    return robot, model, z, np.asarray(g)


def solve_at_pressures(args):
    """:func:`load_model` and the static equilibrium there: ``(robot, model, z, g, result)``."""
    from ..equilibrium import solve_equilibrium

    robot, model, z, g = load_model(args)
    res = solve_equilibrium(model, None, z, g)
    return robot, model, z, g, res


def read_schedule(args, robot, **kw):
    """--schedule read in --pressure-units, unit-checked and clipped to max_pressure (with a one-line warning)."""
    from ..schedule import PressureSchedule

    sched = PressureSchedule.from_csv(args.schedule, robot.actuator_names, units=args.pressure_units, **kw)
    hint = (f"The schedule is read in {args.pressure_units}; pass --pressure-units kPa (or mbar, bar) "
            "if it is written in another unit.")
    return guard_pressures(args, robot, sched, source=str(args.schedule), unit_hint=hint)


def robot_linearization(path):
    """``(robot, model, lin)``: the robot TOML at ``path`` linearized at its gravity equilibrium (z = 0)."""
    from ..equilibrium import solve_equilibrium
    from ..fem import FEModel
    from ..linearize import linearize
    from ..robot import load_robot

    robot = load_robot(path)
    model = FEModel.from_robot(robot)
    eq = solve_equilibrium(model, None, np.zeros(model.m), np.asarray(robot.gravity))
    return robot, model, linearize(model, eq.u)
