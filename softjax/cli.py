"""Command-line interface: ``softjax <command> ...``; file formats, units and JSON keys in docs/formats.md.

Errors: exit status 2 and a one-line message on stderr (no traceback unless --debug).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
from pathlib import Path

import numpy as np



class _StdoutToStderr:
    """While a --json command runs, everything written to stdout (Python or C libraries, fd 1) goes to stderr;
    :func:`_print_json` writes the one JSON object to the real stdout (contract section 4)."""

    out = None  # file object on the real stdout while active

    def __enter__(self):
        import os

        sys.stdout.flush()
        self._py = sys.stdout
        try:
            real = self._py.fileno() == 1
        except (AttributeError, OSError, ValueError):  # replaced stdout (pytest capture, notebooks)
            real = False
        self._saved = os.dup(1)
        os.dup2(2, 1)
        sys.stdout = sys.stderr
        _StdoutToStderr.out = os.fdopen(os.dup(self._saved), "w") if real else self._py
        self._own = real
        return self

    def __exit__(self, *exc):
        import os

        sys.stdout.flush()
        sys.stderr.flush()
        if self._own:
            _StdoutToStderr.out.close()
        _StdoutToStderr.out = None
        os.dup2(self._saved, 1)
        os.close(self._saved)
        sys.stdout = self._py
        return False


def _print_json(obj) -> None:
    """The --json result: the only line on stdout."""
    stream = _StdoutToStderr.out or sys.stdout
    stream.write(json.dumps(obj) + "\n")
    stream.flush()


def parse_pressure(text: str) -> tuple[str, float]:
    """'cavity_1=30000' (Pa) or with an explicit unit: 'cavity_1=30kPa', '300mbar', '30000Pa'."""
    from .errors import SoftjaxError
    from .schedule import parse_pressure as _parse

    if "=" not in text:
        raise SoftjaxError(f"--pressure expects NAME=VALUE (Pa), got {text!r}")
    name, value = text.split("=", 1)
    return name.strip(), _parse(value, what=f"--pressure {name.strip()}")


def _warn(args, text: str) -> None:
    print(f"softjax {args.command}: warning: {text}", file=sys.stderr)


def _guard_pressures(args, robot, sched, *, source: str, unit_hint: str, clip: bool = True):
    """Loud pressures at the CLI edge (``sched``: a PressureSchedule): a likely unit mistake warns, naming how to fix
    it; values above an actuator's max_pressure warn with the limit and are clipped to it
    (:meth:`PressureSchedule.clipped`, the same in equilibrium, simulate and record) unless ``clip=False``."""
    from .schedule import pressure_limit_messages, pressure_unit_warning

    w = pressure_unit_warning(sched.values, robot.max_pressures)
    if w:
        _warn(args, f"{source}: {w} {unit_hint}")
    over = pressure_limit_messages(sched.values, robot.actuator_names, robot.max_pressures)
    if over:
        _warn(args, f"{source}: {'; '.join(over)}: " + ("clipped to max_pressure" if clip else "not clipped"))
    return sched.clipped(robot.max_pressures, warn=False) if clip else sched


def _load(args):
    from .errors import SoftjaxError
    from .fem import FEModel
    from .robot import load_robot

    robot = load_robot(args.robot)  # the TOML only: pressures are checked before the mesh is read
    z = robot.pressure_vector(dict(parse_pressure(p) for p in (args.pressure or [])))
    if np.any(z < 0):
        raise SoftjaxError("negative cavity pressures are not allowed (vacuum is not modelled)")
    if z.size:
        from .schedule import PressureSchedule

        j = int(np.argmax(z))
        hint = f"A value without a unit is in Pa; write e.g. {robot.actuator_names[j]}={z[j]:g}kPa."
        z = _guard_pressures(args, robot, PressureSchedule.constant(z, robot.actuator_names), source="--pressure",
                             unit_hint=hint).values[0]
    model = FEModel.from_robot(robot)
    g = (0.0, 0.0, 0.0) if args.no_gravity else robot.gravity
    return robot, model, z, np.asarray(g)


def _solve(args):
    from .equilibrium import solve_equilibrium

    robot, model, z, g = _load(args)
    res = solve_equilibrium(model, None, z, g)
    return robot, model, z, g, res


def cmd_equilibrium(args):
    from .fem import Material
    from .io import write_vtu

    robot, model, z, g, res = _solve(args)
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
        write_vtu(args.out, model, res.u, Material(robot.young_modulus, robot.poisson_ratio, robot.density))
    if args.json:
        _print_json(out)
    else:
        print(f"converged={out['converged']} iterations={out['iterations']} residual={out['residual']:.3g} "
              f"({res.seconds:.2f} s)")
        for n, p in out["markers"].items():
            r = model.marker_rest[model.marker_names.index(n)]
            print(f"  {n:6s} ({p[0]:+.5f}, {p[1]:+.5f}, {p[2]:+.5f}) m   moved {np.linalg.norm(np.subtract(p, r))*1e3:.2f} mm")
        if args.out:
            print(f"wrote {args.out}")
    return 0


def cmd_linearize(args):
    from .linearize import linearize

    robot, model, z, g, res = _solve(args)
    lin = linearize(model, res.u, z)
    lin.save(args.out)
    print(f"wrote {args.out}: n={lin.n} free DOFs, m={lin.H.shape[0]} inputs, p={lin.C.shape[0]} outputs",
          file=sys.stderr)
    return 0


def cmd_modes(args):
    from .linearize import linearize
    from .modes import lowest_modes

    robot, model, z, g, res = _solve(args)
    lin = linearize(model, res.u, z)
    f, _ = lowest_modes(lin.K, lin.M, args.n)
    if args.json:
        _print_json({"frequencies_hz": [float(x) for x in f]})
    else:
        for i, x in enumerate(f):
            print(f"mode {i + 1:2d}: {x:10.4f} Hz")
    return 0


def cmd_simulate(args):
    from .dynamics import LinearSimulator, NonlinearSimulator
    from .equilibrium import solve_equilibrium
    from .fem import FEModel
    from .linearize import linearize
    from .robot import load_robot

    robot = load_robot(args.robot)
    sched = _schedule(args, robot, interpolation=args.interpolation)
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
        from .io import write_vtu_series

        write_vtu_series(args.vtu, model, tr, sim_material(robot))
    steps = len(tr.times) - 1
    print(f"wrote {args.out}: {steps} steps of {args.dt:g} s, {args.model} model, {args.integrator}, "
          f"{tr.seconds:.2f} s ({steps / max(tr.seconds, 1e-9):.1f} steps/s)", file=sys.stderr)
    return 0


def _schedule(args, robot, **kw):
    """--schedule read in --pressure-units, unit-checked and clipped to max_pressure (with a one-line warning)."""
    from .schedule import PressureSchedule

    sched = PressureSchedule.from_csv(args.schedule, robot.actuator_names, units=args.pressure_units, **kw)
    hint = (f"The schedule is read in {args.pressure_units}; pass --pressure-units kPa (or mbar, bar) "
            "if it is written in another unit.")
    return _guard_pressures(args, robot, sched, source=str(args.schedule), unit_hint=hint)


def sim_material(robot):
    from .fem import Material

    return Material(robot.young_modulus, robot.poisson_ratio, robot.density)


def cmd_mesh(args):
    from . import meshing

    out = Path(args.out)
    summary = meshing.generate_arm_mesh(out, preset=args.preset, size=args.size)
    toml = out.with_suffix(".toml")
    meshing.write_robot_toml(toml, out.name, preset=args.preset)
    print(json.dumps({k: v for k, v in summary.items()}, default=float, indent=1))
    print(f"wrote {out} and {toml}", file=sys.stderr)
    return 0


def cmd_reproduce(args):
    from .pipeline import reproduce

    reproduce(mesh=args.mesh, out=Path(args.out), vtu=args.vtu)
    return 0


def cmd_snapshots(args):
    from . import snapshots as sn  # before JAX starts its backend (CPU worker pool, see softjax.snapshots)
    from .errors import SoftjaxError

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


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="softjax", description="softjax: differentiable FEM of pneumatic soft robots (SI units inside).",
        epilog="File formats (robot TOML, schedules, recordings, exports, JSON and metrics keys): docs/formats.md "
               f"in the repository ({Path(__file__).resolve().parents[1] / 'docs' / 'formats.md'}). Pressures are "
               "in Pa unless a unit is written (30kPa) or --pressure-units is given.")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    sub = p.add_subparsers(dest="command", required=True)

    def robot_args(sp):
        sp.add_argument("robot", help="robot TOML")
        sp.add_argument("--pressure", action="append", metavar="NAME=PA",
                        help="cavity pressure in Pa (or with unit: 30kPa, 300mbar); repeatable")
        sp.add_argument("--no-gravity", action="store_true")
        sp.add_argument("--debug", action="store_true", help=argparse.SUPPRESS)

    s = sub.add_parser("equilibrium", help="static equilibrium q0 (JSON with --json, docs/formats.md section 4)")
    robot_args(s)
    s.add_argument("--json", action="store_true")
    s.add_argument("--out", help="write the deformed arm as VTU")
    s.set_defaults(func=cmd_equilibrium)

    s = sub.add_parser("linearize", help="export M, K, D, H, C at q0 (.mat or .npz)")
    robot_args(s)
    s.add_argument("--out", required=True)
    s.set_defaults(func=cmd_linearize)

    s = sub.add_parser("modes", help="lowest natural frequencies at q0")
    robot_args(s)
    s.add_argument("-n", type=int, default=6)
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_modes)

    s = sub.add_parser("simulate", help="time integration under a pressure schedule (marker CSV, VTU series)")
    s.add_argument("robot", help="robot TOML")
    s.add_argument("--schedule", required=True, help="CSV time_s,<actuator>,... (Pa unless --pressure-units)")
    s.add_argument("--pressure-units", default="Pa", choices=["Pa", "kPa", "mbar", "bar"])
    s.add_argument("--interpolation", default="zoh", choices=["zoh", "linear"])
    s.add_argument("--duration", type=float, required=True, help="s")
    s.add_argument("--dt", type=float, required=True, help="time step in s")
    s.add_argument("--integrator", default="trapezoidal", choices=["trapezoidal", "backward-euler"])
    s.add_argument("--model", default="nonlinear", choices=["nonlinear", "linear"])
    s.add_argument("--initial", default="equilibrium", choices=["equilibrium", "rest"])
    s.add_argument("--no-gravity", action="store_true")
    s.add_argument("--out", required=True, help="marker positions CSV (m)")
    s.add_argument("--vtu", default=None, help="directory for a VTU time series (+ .pvd for ParaView)")
    s.add_argument("--vtu-stride", type=int, default=5, help="write every k-th step")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.add_argument("--debug", action="store_true", help=argparse.SUPPRESS)
    s.set_defaults(func=cmd_simulate)

    s = sub.add_parser("snapshots", help="batch snapshots of the full-order model for POD (HDF5, resumable)")
    s.add_argument("robot", help="robot TOML")
    s.add_argument("--combinations", required=True, metavar="all|single|shaking|N",
                   help="schedule set: all on/off combinations, each actuator alone, shaking triangles, "
                        "N random combinations (or random:N piecewise-constant schedules)")
    s.add_argument("--amplitude", required=True, metavar="PA", help="pressure in Pa (or with unit: 30kPa)")
    s.add_argument("--duration", type=float, required=True, help="s")
    s.add_argument("--dt", type=float, required=True, help="time step in s")
    s.add_argument("--model", default="linear", choices=["linear", "nonlinear"])
    s.add_argument("--quantity", default="acceleration", help="comma-separated: acceleration,velocity,displacement")
    s.add_argument("--stride", type=int, default=1, help="keep every K-th step")
    s.add_argument("--batch", type=int, default=None, help="schedules per jitted call (multiple of the devices)")
    s.add_argument("--integrator", default="trapezoidal", choices=["trapezoidal", "backward-euler"])
    s.add_argument("--seed", type=int, default=0, help="seed of the random sets")
    s.add_argument("--overwrite", action="store_true", help="replace an existing file of a different job")
    s.add_argument("--out", required=True, help="HDF5 file (per process: NAME.p{k}.h5)")
    s.add_argument("--coordinator", default=None, help="multi-host: jax.distributed coordinator HOST:PORT")
    s.add_argument("--num-processes", type=int, default=None, help="multi-host: number of processes")
    s.add_argument("--process-id", type=int, default=None, help="multi-host: this process's index")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.add_argument("--debug", action="store_true", help=argparse.SUPPRESS)
    s.set_defaults(func=cmd_snapshots)

    s = sub.add_parser("reduce", help="POD of a snapshot file and the reduced linear model of eq. 12 (.npz/.mat)")
    s.add_argument("snapshots", help="HDF5 snapshot file (softjax snapshots)")
    s.add_argument("robot", help="robot TOML (the linearization point: gravity equilibrium, z = 0)")
    s.add_argument("--rank", type=int, default=None, help="reduced state dimension r (even; r/2 POD vectors)")
    s.add_argument("--tolerance", type=float, default=None,
                   help="smallest basis with 1 - captured energy <= TOL (sum of sigma^2)")
    s.add_argument("--quantity", default="acceleration", choices=["acceleration", "velocity", "displacement"])
    s.add_argument("--inner-product", default="euclidean", choices=["euclidean", "mass"])
    s.add_argument("--projection", default="galerkin", choices=["galerkin", "orthogonal"])
    s.add_argument("--max-rank", type=int, default=200, help="POD vectors kept by the streaming SVD")
    s.add_argument("--singular-values", default=None, help="also write the singular values (text)")
    s.add_argument("--json", action="store_true")
    s.add_argument("--out", required=True, help="ROM file (.npz or .mat)")
    s.add_argument("--debug", action="store_true", help=argparse.SUPPRESS)
    s.set_defaults(func=cmd_reduce)

    s = sub.add_parser("synthesize", help="certified reduced feedback + observer from a ROM (LMIs, eqs. 17-20)")
    s.add_argument("robot", help="robot TOML (the linearization point: gravity equilibrium, z = 0)")
    s.add_argument("--rom", required=True, help="ROM file from softjax reduce: its basis T, projected (Galerkin) "
                   "on ROBOT.toml's linearization")
    s.add_argument("--out", required=True, help="controller file (.npz)")
    s.add_argument("--dt", type=float, default=0.01, help="control period in s (default 0.01 = 100 Hz)")
    s.add_argument("--rate-fraction", type=float, default=0.5,
                   help="certified full-order decay rate as a fraction of the open-loop energy bound")
    s.add_argument("--input-weight", type=float, default=100.0, help="LQR weight on (pressure / max_pressure)^2")
    s.add_argument("--position-scale", type=float, default=None,
                   help="LQR marker position scale in m (default: a quarter of one cavity's static tip reach)")
    s.add_argument("--noise", type=float, default=1e-4, help="marker noise level for the observer, m")
    s.add_argument("--json", action="store_true")
    s.add_argument("--debug", action="store_true", help=argparse.SUPPRESS)
    s.set_defaults(func=cmd_synthesize)

    s = sub.add_parser("experiment", help="closed- vs open-loop experiment on the full-order plant (Table I)")
    s.add_argument("robot", help="robot TOML")
    s.add_argument("--controller", required=True, help="controller file from softjax synthesize")
    s.add_argument("--task", required=True, choices=["to-rest", "to-curled", "circle"])
    s.add_argument("--plant", default="linear", choices=["linear", "nonlinear"])
    s.add_argument("--duration", type=float, default=None, help="s (default 8 for poses, 3 periods for circle)")
    s.add_argument("--dt", type=float, default=None, help="plant time step in s (default: control period)")
    s.add_argument("--target", default=None, help="curled tip target x,y,z in m, reached by inverse statics "
                   "(default: the curled pose, the six cavities of two neighbouring columns at max_pressure)")
    s.add_argument("--radius", type=float, default=None, help="circle radius in m (default: a quarter of the "
                   "curled pose's reach)")
    s.add_argument("--center-offset", type=float, default=None,
                   help="distance (m) of the circle's centre from the rest tip, towards the curled side "
                        "(default: 1.25 x radius)")
    s.add_argument("--valve-time-constant", type=float, default=0.0,
                   help="first-order lag (s) of the applied pressures behind the commanded ones (0: ideal valves)")
    s.add_argument("--period", type=float, default=4.0, help="circle period in s")
    s.add_argument("--noise", type=float, default=0.0, help="marker noise (std, m) seen by the controller")
    s.add_argument("--plot", default=None, help="write a figure (PNG)")
    s.add_argument("--json", action="store_true")
    s.add_argument("--debug", action="store_true", help=argparse.SUPPRESS)
    s.set_defaults(func=cmd_experiment)

    s = sub.add_parser("record", help="synthetic motion-capture recording (C3D or CSV in mm) + pressure log")
    s.add_argument("robot", help="robot TOML")
    s.add_argument("--schedule", required=True, help="CSV time_s,<actuator>,...")
    s.add_argument("--pressure-units", default="Pa", choices=["Pa", "kPa", "mbar", "bar"])
    s.add_argument("--duration", type=float, required=True, help="s")
    s.add_argument("--out", required=True, help="marker file (.c3d or .csv)")
    s.add_argument("--pressures-out", default=None, help="pressure log CSV (default: <out>_pressures.csv)")
    s.add_argument("--rate", type=float, default=120.0, help="marker rate, Hz")
    s.add_argument("--log-rate", type=float, default=50.0, help="pressure log rate, Hz")
    s.add_argument("--noise-mm", type=float, default=0.2)
    s.add_argument("--dropout", type=float, default=0.02, help="fraction of frames missing per marker")
    s.add_argument("--frame-offset", default="0,0,0,0,0,0", help="rx,ry,rz (deg, rotation vector),tx,ty,tz (mm)")
    s.add_argument("--time-offset", type=float, default=0.0, help="pressure clock - marker clock, s")
    s.add_argument("--dt", type=float, default=1e-3, help="simulation step, s")
    s.add_argument("--integrator", default="trapezoidal", choices=["trapezoidal", "backward-euler"])
    s.add_argument("--model", default="linear", choices=["linear", "nonlinear"])
    s.add_argument("--set", action="append", metavar="NAME=VALUE", help="true alpha / beta / young_modulus")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--debug", action="store_true", help=argparse.SUPPRESS)
    s.set_defaults(func=cmd_record)

    s = sub.add_parser("identify", help="fit alpha, beta, E to marker recordings (fit damping from logs)")
    s.add_argument("robot", help="robot TOML")
    s.add_argument("--markers", action="append", required=True, help="C3D or CSV marker file (repeatable)")
    s.add_argument("--pressures", action="append", required=True, help="pressure log CSV (one per --markers)")
    s.add_argument("--marker-units", default="mm", choices=["mm", "m"], help="CSV marker units")
    s.add_argument("--pressure-units", default="Pa", choices=["Pa", "kPa", "mbar", "bar"])
    s.add_argument("--fit", default="alpha,beta,young_modulus")
    s.add_argument("--initial", action="append", metavar="NAME=VALUE",
                   help="starting value (default: the robot TOML's), e.g. alpha=1.5; repeatable")
    s.add_argument("--dt", type=float, default=0.01, help="simulation step of the fit, s")
    s.add_argument("--model", default="reduced", choices=["reduced", "linear", "nonlinear"],
                   help="reduced: linearized model on lowest modes + static shapes, exact discretization (default); "
                        "linear: full-order linearized model; nonlinear: full-order eq. 1")
    s.add_argument("--n-modes", type=int, default=16, help="modes in the reduced basis (with --model reduced)")
    s.add_argument("--frame", default="auto", choices=["auto", "fit", "fixed"],
                   help="mocap frame: auto/fit = closed-form rigid transform per recording; fixed = identity")
    s.add_argument("--time-offset", default="auto", help="'auto' or seconds (pressure clock - marker clock)")
    s.add_argument("--fit-time-offset", action="store_true", default=None,
                   help="refine the offset in the fit (default with --time-offset auto)")
    s.add_argument("--optimizer", default="lbfgs", choices=["lbfgs", "adam"])
    s.add_argument("--max-iter", type=int, default=60)
    s.add_argument("--checkpoint", default=None, help="optimizer checkpoint file (a rerun resumes)")
    s.add_argument("--json", action="store_true")
    s.add_argument("--plot", default=None, help="PNG of measured vs simulated tip x, y, z and residuals")
    s.add_argument("--out", default=None, help="identified robot TOML")
    s.add_argument("--quiet", action="store_true")
    s.add_argument("--debug", action="store_true", help=argparse.SUPPRESS)
    s.set_defaults(func=cmd_identify)

    s = sub.add_parser("design-experiment", help="propose a pressure schedule that makes E, alpha, beta identifiable "
                                                 "(predicted Cramér-Rao sigma)")
    s.add_argument("robot", help="robot TOML")
    s.add_argument("--duration", type=float, required=True, help="recording length, s")
    s.add_argument("--out", required=True, help="schedule CSV (time_s,<actuator>,... in Pa)")
    s.add_argument("--valve-bandwidth", type=float, default=15.0, help="highest frequency the valves follow, Hz")
    s.add_argument("--amplitude-fraction", type=float, default=0.1,
                   help="peak pressure as a fraction of the smallest max_pressure (small motions: the fit's model "
                        "is the linearization about rest)")
    s.add_argument("--fit", default="alpha,beta,young_modulus")
    s.add_argument("--noise-mm", type=float, default=0.2, help="marker noise per coordinate, mm")
    s.add_argument("--rate", type=float, default=120.0, help="marker rate, Hz")
    s.add_argument("--json", action="store_true")
    s.add_argument("--debug", action="store_true", help=argparse.SUPPRESS)
    s.set_defaults(func=cmd_design_experiment)

    s = sub.add_parser("mesh", help="generate meshes (needs gmsh: pip install 'softjax[mesh]')")
    msub = s.add_subparsers(dest="what", required=True)
    a = msub.add_parser("arm", help="the 3-segment, 12-cavity ribbed arm")
    a.add_argument("--preset", choices=["coarse", "paper"], default="coarse")
    a.add_argument("--size", type=float, default=None, help="override the characteristic length (m)")
    a.add_argument("--out", required=True, help="output .msh (a robot TOML is written beside it)")
    a.add_argument("--debug", action="store_true", help=argparse.SUPPRESS)
    a.set_defaults(func=cmd_mesh)

    s = sub.add_parser("reproduce", help="the paper pipeline on the shipped arm, writing a report")
    s.add_argument("--mesh", choices=["coarse", "paper"], default="coarse")
    s.add_argument("--out", default="report")
    s.add_argument("--vtu", action="store_true",
                   help="also write VTU series of the closed-loop runs (DIR/vtu/<task>/series.pvd; ~60 MB on arm_coarse)")
    s.add_argument("--debug", action="store_true", help=argparse.SUPPRESS)
    s.set_defaults(func=cmd_reproduce)
    return p


def cmd_reduce(args):
    from .equilibrium import solve_equilibrium
    from .errors import SoftjaxError
    from .fem import FEModel
    from .linearize import linearize
    from .pod import pod_from_file
    from .robot import load_robot
    from .rom import reduce_linearization

    if (args.rank is None) == (args.tolerance is None):
        raise SoftjaxError("give exactly one of --rank R (reduced state dimension, even) or --tolerance TOL")
    if args.rank is not None and (args.rank < 2 or args.rank % 2):
        raise SoftjaxError(f"--rank {args.rank}: the reduced state x_r = (v_r, d_r) has an even dimension "
                           "(the paper's r = 10 uses 5 POD vectors)")
    t0 = time.perf_counter()
    robot = load_robot(args.robot)
    model = FEModel.from_robot(robot)
    eq = solve_equilibrium(model, None, np.zeros(model.m), np.asarray(robot.gravity))
    lin = linearize(model, eq.u)
    max_rank = max(args.max_rank, (args.rank or 0) // 2)
    p = pod_from_file(args.snapshots, args.quantity, max_rank=max_rank, inner_product=args.inner_product,
                      M=lin.M if args.inner_product == "mass" else None)
    if p.basis.shape[0] != lin.n:
        raise SoftjaxError(f"{args.snapshots}: snapshots have {p.basis.shape[0]} DOFs, the robot {lin.n}")
    k = args.rank // 2 if args.rank is not None else p.rank_for(args.tolerance)
    rom = reduce_linearization(lin, p.basis, 2 * k, projection=args.projection, pod=p)
    rom.save(args.out)
    info = {"r": rom.r, "pod_vectors": k, "energy_fraction": rom.energy_fraction,
            "sigma_fraction": p.sigma_fraction(k), "n_snapshots": p.n_snapshots, "quantity": p.quantity,
            "inner_product": p.inner_product, "projection": rom.projection, "stable": rom.is_stable(),
            "slowest_pole": float(np.max(rom.eigenvalues().real)), "seconds": time.perf_counter() - t0,
            "out": str(args.out)}
    if args.singular_values:
        np.savetxt(args.singular_values, p.singular_values, header="singular values of S (eq. 14)")
    if args.json:
        _print_json(info)
    else:
        print(f"wrote {args.out}: r = {rom.r} ({k} POD vectors of {p.n_snapshots} {p.quantity} snapshots), "
              f"energy captured {100 * rom.energy_fraction:.2f} %, sum of sigma {100 * info['sigma_fraction']:.1f} %, "
              f"stable={info['stable']}")
    return 0


def _robot_linearization(path):
    from .equilibrium import solve_equilibrium
    from .fem import FEModel
    from .linearize import linearize
    from .robot import load_robot

    robot = load_robot(path)
    model = FEModel.from_robot(robot)
    eq = solve_equilibrium(model, None, np.zeros(model.m), np.asarray(robot.gravity))
    return robot, model, linearize(model, eq.u)


def cmd_synthesize(args):
    from .control import synthesize
    from .errors import SoftjaxError
    from .rom import load_rom

    t0 = time.perf_counter()
    rom = load_rom(args.rom)  # a bad file fails before the equilibrium is solved
    robot, model, lin = _robot_linearization(args.robot)
    if rom.basis.shape[0] != lin.n:
        raise SoftjaxError(f"{args.rom}: ROM basis has {rom.basis.shape[0]} DOFs, {args.robot} has {lin.n}")
    if list(rom.actuator_names) and list(rom.actuator_names) != list(lin.actuator_names):
        raise SoftjaxError(f"{args.rom}: ROM actuators {rom.actuator_names} differ from the robot's")
    # the ROM file gives the basis T; the reduced model (eq. 12) is rebuilt on ROBOT.toml's own linearization, so
    # an identified robot (softjax identify --out) gets a controller for its identified model
    from .rom import reduce_linearization

    rom = reduce_linearization(lin, rom.basis, rom.r)
    ctrl = synthesize(lin, rom, dt=args.dt, rate_fraction=args.rate_fraction, z_max=robot.max_pressures,
                      position_scale=args.position_scale, input_weight=args.input_weight, noise=args.noise,
                      verbose=not args.json)
    ctrl.save(args.out)
    info = {k: (float(v) if isinstance(v, (float, np.floating)) else v) for k, v in ctrl.info.items()}
    info.update(out=str(args.out), r=ctrl.r, m=int(ctrl.L.shape[0]), seconds=time.perf_counter() - t0)
    if args.json:
        _print_json(info)
    else:
        print(f"wrote {args.out}: L {ctrl.L.shape[0]} x {ctrl.r}, certified full-order decay rate "
              f"{info['certified_rate']:.4f} 1/s (open-loop bound {info['open_loop_rate']:.4f}), observer pole "
              f"radius {info['observer_rho']:.3f}; synthesis {info['seconds_total']:.1f} s")
    return 0


def cmd_experiment(args):
    from .control import load_controller
    from .errors import SoftjaxError
    from .experiments import plot_experiment, run_experiment
    from .fem import Material

    target = _floats(args.target, 3, "--target") if args.target else None
    ctrl = load_controller(args.controller)
    robot, model, lin = _robot_linearization(args.robot)
    if ctrl.L.shape[0] != lin.H.shape[0] or ctrl.rom is None or ctrl.rom.basis.shape[0] != lin.n:
        raise SoftjaxError(f"{args.controller}: controller does not match {args.robot} "
                           f"({ctrl.L.shape[0]} inputs; robot has {lin.H.shape[0]} cavities, {lin.n} DOFs)")
    res = run_experiment(lin, ctrl, args.task, args.plant, model=model,
                         material=Material(robot.young_modulus, robot.poisson_ratio, robot.density),
                         dt=args.dt, duration=args.duration, target=target, radius=args.radius,
                         center_offset=args.center_offset, period=args.period, noise=args.noise,
                         valve_time_constant=args.valve_time_constant, progress=not args.json)
    if args.plot:
        plot_experiment(res, args.plot)
    if args.json:
        _print_json(res.to_json())
    else:
        m = res.metrics
        for name in ("open_loop", "closed_loop"):
            r = m[name]
            ts = "never" if r["settling_time_s"] is None else f"{r['settling_time_s']:.2f} s"
            print(f"{name:12s} ITAE {r['itae'] * 1e3:9.4f} mm s^2   3% settling {ts:>8s}   max error "
                  f"{r['max_error_m'] * 1e3:.3f} mm")
        imp = m["improvement_percent"]
        print("improvement  ITAE " + ("n/a" if imp["itae"] is None else f"{imp['itae']:.1f} %") + ", settling "
              + ("n/a" if imp["settling_time"] is None else f"{imp['settling_time']:.1f} %"))
    return 0


def _floats(text, n, what):
    from .errors import SoftjaxError

    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        raise SoftjaxError(f"{what}: expected {n} comma-separated numbers, got {text!r}") from None
    if len(v) != n:
        raise SoftjaxError(f"{what}: expected {n} comma-separated numbers, got {len(v)}")
    return v


def cmd_record(args):
    import identification as idn

    from .fem import FEModel
    from .robot import load_robot

    from .errors import SoftjaxError

    par = {}
    for item in args.set or []:
        k, _, v = item.partition("=")
        if k not in idn.PARAMETERS:
            raise SoftjaxError(f"--set {item}: unknown parameter {k!r} ({', '.join(idn.PARAMETERS)})")
        try:
            par[k] = float(v)
        except ValueError:
            raise SoftjaxError(f"--set {item}: not a number") from None
    frame_offset = _floats(args.frame_offset, 6, "--frame-offset")
    robot = load_robot(args.robot)
    sched = _schedule(args, robot)
    model = FEModel.from_robot(robot)
    rec, log = idn.synthesize_recording(
        model, sched, args.duration, rate=args.rate, pressure_rate=args.log_rate, noise_mm=args.noise_mm,
        dropout=args.dropout, frame_offset=frame_offset,
        time_offset=args.time_offset, dt=args.dt, integrator=args.integrator, simulator=args.model,
        parameters=par, seed=args.seed)
    out = Path(args.out)
    if out.suffix.lower() == ".c3d":
        rec.write_c3d(out, units="mm")
    else:
        rec.write_csv(out, units="mm")
    plog = Path(args.pressures_out) if args.pressures_out else out.with_name(out.stem + "_pressures.csv")
    idn.write_pressures_csv(plog, log.times, log.values, robot.actuator_names, units="kPa")
    print(f"wrote {out} (markers, mm, {args.rate:g} Hz) and {plog} (pressures, kPa, {args.log_rate:g} Hz)",
          file=sys.stderr)
    return 0


def cmd_identify(args):
    import identification as idn

    from .errors import SoftjaxError
    from .fem import FEModel
    from .robot import load_robot

    if len(args.markers) != len(args.pressures):
        raise SoftjaxError(f"give one --pressures per --markers ({len(args.markers)} vs {len(args.pressures)})")
    try:
        offset = "auto" if args.time_offset == "auto" else float(args.time_offset)
    except ValueError:
        raise SoftjaxError(f"--time-offset must be 'auto' or seconds, got {args.time_offset!r}") from None
    unknown = [f for f in args.fit.split(",") if f.strip() not in idn.PARAMETERS]
    if unknown:
        raise SoftjaxError(f"--fit {args.fit}: unknown parameter(s) {unknown} ({', '.join(idn.PARAMETERS)})")
    robot = load_robot(args.robot)
    recs = []
    for mk, pr in zip(args.markers, args.pressures):  # recordings are read and checked before the mesh
        m = idn.read_markers(mk, units=args.marker_units)
        p = idn.read_pressures(pr, robot.actuator_names, units=args.pressure_units)
        _guard_pressures(args, robot, p, source=str(pr), clip=False,  # a measured log is not altered
                         unit_hint=f"The log is read in {args.pressure_units}; pass --pressure-units.")
        recs.append(idn.Recording(m, p, Path(mk).name))
    initial = {}
    for item in args.initial or []:
        k, _, v = item.partition("=")
        if k not in idn.PARAMETERS:
            raise SoftjaxError(f"--initial {item}: unknown parameter {k!r} ({', '.join(idn.PARAMETERS)})")
        try:
            initial[k] = float(v)
        except ValueError:
            raise SoftjaxError(f"--initial {item}: not a number") from None
    model = FEModel.from_robot(robot)
    res = idn.fit_parameters(model, recs, fit=args.fit, initial=initial, dt=args.dt, simulator=args.model,
                             n_modes=args.n_modes, frame=args.frame, time_offset=offset,
                             fit_time_offset=args.fit_time_offset, optimizer=args.optimizer, max_iter=args.max_iter,
                             checkpoint=args.checkpoint, progress=not args.quiet and not args.json)
    if args.out:
        idn.write_identified_toml(args.robot, {k: res.values[k] for k in res.names}, args.out,
                                  note=", ".join(Path(m).name for m in args.markers))
    if args.plot:
        idn.plot_fit(res, args.plot, names=[r.name for r in recs])
    if args.json:
        _print_json(res.to_json())
    else:
        for k in res.names:
            print(f"{k:14s} = {res.values[k]:.6g} +- {res.std[k]:.2g}  (from {res.initial[k]:.4g})")
        if res.not_identifiable:
            print(f"not separately identifiable (|correlation| > 0.95): {', '.join(res.not_identifiable)}")
        if res.damping_ratio_mode1 is not None:
            print(f"mode 1: {res.frequency_mode1_hz:.3f} Hz, damping ratio {res.damping_ratio_mode1:.4f}")
        print(f"RMSE {res.rmse_m * 1e3:.3f} mm, max {res.max_error_m * 1e3:.3f} mm, {res.iterations} iterations, "
              f"converged={res.converged}, time offsets {[round(t, 4) for t in res.time_offsets]} s "
              f"({res.offset_method}), {res.seconds:.1f} s")
    return 0


# argument checks that run before any file is read or model built (option name, condition)
_POSITIVE = {"duration": "--duration", "valve_bandwidth": "--valve-bandwidth", "dt": "--dt", "n": "-n", "vtu_stride": "--vtu-stride", "stride": "--stride",
             "batch": "--batch", "rate": "--rate", "log_rate": "--log-rate", "period": "--period",
             "max_iter": "--max-iter", "n_modes": "--n-modes", "max_rank": "--max-rank", "input_weight": "--input-weight",
             "position_scale": "--position-scale", "radius": "--radius", "size": "--size"}
_NONNEGATIVE = {"noise": "--noise", "noise_mm": "--noise-mm", "valve_time_constant": "--valve-time-constant",
                "center_offset": "--center-offset"}
_INPUT_FILES = {"robot": "robot TOML", "schedule": "schedule", "controller": "controller file", "rom": "ROM file",
                "snapshots": "snapshot file", "markers": "marker file", "pressures": "pressure log"}


def check_arguments(args) -> None:
    """Fail fast (before loading a mesh or solving anything): numbers out of range, input files that do not exist."""
    import math

    from .errors import SoftjaxError

    for key, opt in _POSITIVE.items():
        v = getattr(args, key, None)
        if v is not None and not (math.isfinite(v) and v > 0):
            raise SoftjaxError(f"{opt} must be > 0, got {v:g}")
    for key, opt in _NONNEGATIVE.items():
        v = getattr(args, key, None)
        if v is not None and not (math.isfinite(v) and v >= 0):
            raise SoftjaxError(f"{opt} must be >= 0, got {v:g}")
    if getattr(args, "dropout", None) is not None and not 0 <= args.dropout < 1:
        raise SoftjaxError(f"--dropout is a fraction of frames in [0, 1), got {args.dropout:g}")
    if getattr(args, "rate_fraction", None) is not None and not 0 < args.rate_fraction < 1:
        raise SoftjaxError(f"--rate-fraction must be in (0, 1), got {args.rate_fraction:g}")
    if args.command == "simulate" and args.dt > args.duration:
        raise SoftjaxError(f"--dt {args.dt:g} s is longer than --duration {args.duration:g} s")
    for key, what in _INPUT_FILES.items():
        v = getattr(args, key, None)
        for path in (v if isinstance(v, list) else [v] if v else []):
            if not Path(path).is_file():
                raise SoftjaxError(f"{what} not found: {path}")
    for item in getattr(args, "pressure", None) or []:
        parse_pressure(item)


def cmd_design_experiment(args):
    from identification.design import PARAMETERS, design_experiment  # noqa: I001

    from .errors import SoftjaxError
    from .fem import FEModel
    from .robot import load_robot

    fit = [f.strip() for f in args.fit.split(",")]
    if [f for f in fit if f not in PARAMETERS]:
        raise SoftjaxError(f"--fit {args.fit}: choose from {', '.join(PARAMETERS)}")
    if not 0 < args.amplitude_fraction <= 1:
        raise SoftjaxError(f"--amplitude-fraction must be in (0, 1], got {args.amplitude_fraction:g}")
    model = FEModel.from_robot(load_robot(args.robot))
    d = design_experiment(model, args.duration, valve_bandwidth_hz=args.valve_bandwidth,
                          amplitude_fraction=args.amplitude_fraction, fit=fit, noise_m=args.noise_mm * 1e-3,
                          rate=args.rate, progress=not args.json)
    d.schedule.to_csv(args.out)
    if args.json:
        _print_json(d.to_json())
    else:
        def line(label, p):
            return (f"{label:28s} " + "  ".join(f"sigma({k}) {100 * v:6.3g} %" for k, v in p["std"].items())
                    + "   " + "  ".join(f"corr({k}) {v:+.3f}" for k, v in p["correlation"].items()))
        print(line(f"proposed: {d.name}", d.predicted))
        print(line("plain steps, same length", d.baseline))
        if d.predicted["not_identifiable"]:
            print(f"still not separately identifiable (|corr| > 0.95): {', '.join(d.predicted['not_identifiable'])}")
    print(f"wrote {args.out} ({d.name}, {args.duration:g} s, pressures in Pa)", file=sys.stderr)
    return 0


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from .errors import SoftjaxError

    try:
        check_arguments(args)
        if getattr(args, "json", False):
            with _StdoutToStderr():
                return int(args.func(args) or 0)
        return int(args.func(args) or 0)
    except SoftjaxError as exc:
        if args.debug:
            raise
        print(f"softjax {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except (OSError, KeyboardInterrupt) as exc:
        if args.debug:
            raise
        print(f"softjax {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
