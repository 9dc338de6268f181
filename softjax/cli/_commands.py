"""The model commands: equilibrium, linearize, modes, simulate, snapshots, and mesh and reproduce."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from ..errors import SoftjaxError
from ._common import read_schedule, solve_at_pressures
from ._output import print_json

__all__ = ["cmd_equilibrium", "cmd_linearize", "cmd_modes", "cmd_simulate", "cmd_snapshots", "cmd_mesh",
           "cmd_reproduce"]


def cmd_equilibrium(args):
    from ..io import write_vtu

    robot, model, z, g, res = solve_at_pressures(args)
    markers = np.asarray(model.marker_positions(res.u))
    vols = np.asarray(model.cavity_volumes(res.u))
    out = {
        "converged": bool(res.converged),
        "iterations": int(res.iterations),
        "residual": float(res.residual),
        "markers": {n: markers[i].tolist() for i, n in enumerate(model.marker_names)},
        "cavity_volumes": {n: float(vols[i]) for i, n in enumerate(model.cavity_names)},
    }
    if args.out:
        write_vtu(args.out, model, res.u, robot.material)
    if args.json:
        print_json(out)
    else:
        print(f"converged={out['converged']} iterations={out['iterations']} residual={out['residual']:.3g} "
              f"({res.seconds:.2f} s)")
        for n, p in out["markers"].items():
            r = model.marker_rest[model.marker_names.index(n)]
            moved = np.linalg.norm(np.subtract(p, r)) * 1e3
            print(f"  {n:6s} ({p[0]:+.5f}, {p[1]:+.5f}, {p[2]:+.5f}) m   moved {moved:.2f} mm")
        if args.out:
            print(f"wrote {args.out}")
    return 0


def cmd_linearize(args):
    from ..linearize import linearize

    robot, model, z, g, res = solve_at_pressures(args)
    lin = linearize(model, res.u, z)
    lin.save(args.out)
    print(f"wrote {args.out}: n={lin.n} free DOFs, m={lin.H.shape[0]} inputs, p={lin.C.shape[0]} outputs",
          file=sys.stderr)
    return 0


def cmd_modes(args):
    from ..linearize import linearize
    from ..modes import lowest_modes

    robot, model, z, g, res = solve_at_pressures(args)
    lin = linearize(model, res.u, z)
    f, _ = lowest_modes(lin.K, lin.M, args.n)
    if args.json:
        print_json({"frequencies_hz": [float(x) for x in f]})
    else:
        for i, x in enumerate(f):
            print(f"mode {i + 1:2d}: {x:10.4f} Hz")
    return 0


def cmd_simulate(args):
    from ..dynamics import LinearSimulator, NonlinearSimulator
    from ..equilibrium import solve_equilibrium
    from ..fem import FEModel
    from ..linearize import linearize
    from ..robot import load_robot

    robot = load_robot(args.robot)
    sched = read_schedule(args, robot, interpolation=args.interpolation)
    model = FEModel.from_robot(robot)
    g = np.zeros(3) if args.no_gravity else np.asarray(robot.gravity)
    ref = solve_equilibrium(model, None, np.zeros(model.m), g)
    stride = args.vtu_stride if args.vtu else None
    if args.model == "linear":
        lin = linearize(model, ref.u, np.zeros(model.m))
        sim = LinearSimulator(lin, args.dt, args.integrator)
        tr = sim.run(sched, args.duration, initial=args.initial, stride=stride, progress=not args.quiet)
    else:
        sim = NonlinearSimulator(model, args.dt, args.integrator, gravity=g, reference_u=ref.u)
        tr = sim.run(sched, args.duration, initial=args.initial, stride=stride, progress=not args.quiet)
    tr.to_csv(args.out)
    if args.vtu:
        from ..io import write_vtu_series

        write_vtu_series(args.vtu, model, tr, robot.material)
    steps = len(tr.times) - 1
    print(f"wrote {args.out}: {steps} steps of {args.dt:g} s, {args.model} model, {args.integrator}, "
          f"{tr.seconds:.2f} s ({steps / max(tr.seconds, 1e-9):.1f} steps/s)", file=sys.stderr)
    return 0


def cmd_snapshots(args):
    from .. import snapshots as sn
    from .._config import configure

    configure()  # the CPU devices asked for in XLA_FLAGS, with a worker pool they cannot deadlock in

    if args.coordinator or args.num_processes:
        if not (args.coordinator and args.num_processes and args.process_id is not None):
            raise SoftjaxError("multi-host runs need --coordinator HOST:PORT, --num-processes P and --process-id K")
        import jax

        try:
            jax.distributed.initialize(coordinator_address=args.coordinator, num_processes=args.num_processes,
                                       process_id=args.process_id)
        except Exception as exc:  # unreachable coordinator, bad id, backend already started
            raise SoftjaxError(f"jax.distributed.initialize failed: {str(exc).splitlines()[0] if str(exc) else exc!r}")
    spec = args.combinations.strip()
    if not (spec in ("all", "single", "shaking") or spec.isdigit() or spec.startswith("random:")):
        raise SoftjaxError(f"--combinations must be all, single, shaking, a number N or random:N, got {spec!r}")
    t0 = time.perf_counter()
    path = sn.generate_snapshots(
        args.robot, spec, amplitude=sn.parse_pressure_value(args.amplitude), duration=args.duration, dt=args.dt,
        out=args.out, quantities=args.quantity, stride=args.stride, model=args.model, batch_size=args.batch,
        integrator=args.integrator, progress=not args.quiet, seed=args.seed, overwrite=args.overwrite)
    with sn.SnapshotFile(path) as f:
        qs, n, cols, done = f.quantities, f.f[f.quantities[0]].shape[0], f.f[f.quantities[0]].shape[1], f.done
        devices = f.attrs.get("devices")
    where = f" on {devices} device(s)" if devices and args.model == "linear" else ""
    print(f"wrote {path}: {', '.join(qs)} snapshots (n={n}) x {cols} columns, {int(done.sum())}/{done.size} "
          f"schedules done, {args.model} model{where} ({time.perf_counter() - t0:.1f} s)", file=sys.stderr)
    return 0


def cmd_mesh(args):
    from .. import meshing

    out = Path(args.out)
    summary = meshing.generate_arm_mesh(out, preset=args.preset, size=args.size)
    toml = out.with_suffix(".toml")
    meshing.write_robot_toml(toml, out.name, preset=args.preset)
    print(json.dumps({k: v for k, v in summary.items()}, default=float, indent=1))
    print(f"wrote {out} and {toml}", file=sys.stderr)
    return 0


def cmd_reproduce(args):
    from ..pipeline import reproduce

    reproduce(mesh=args.mesh, out=Path(args.out), vtu=args.vtu)
    return 0
