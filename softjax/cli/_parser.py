"""The argparse definitions of every sub-command (``softjax <command> --help``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from ._commands import (cmd_equilibrium, cmd_linearize, cmd_mesh, cmd_modes, cmd_reproduce, cmd_simulate,
                        cmd_snapshots)
from ._commands_control import cmd_experiment, cmd_reduce, cmd_synthesize
from ._commands_identification import cmd_design_experiment, cmd_identify, cmd_record

__all__ = ["build_parser"]

#: docs/formats.md of the repository checkout (named in the epilog)
_FORMATS_MD = Path(__file__).resolve().parents[2] / "docs" / "formats.md"


def _robot_args(sp):
    """The robot TOML, --pressure and --no-gravity of the commands at a static equilibrium."""
    sp.add_argument("robot", help="robot TOML")
    sp.add_argument("--pressure", action="append", metavar="NAME=PA",
                    help="cavity pressure in Pa (or with unit: 30kPa, 300mbar); repeatable")
    sp.add_argument("--no-gravity", action="store_true")
    sp.add_argument("--debug", action="store_true", help=argparse.SUPPRESS)


def _add_static_commands(sub) -> None:
    """equilibrium, linearize, modes: at the static equilibrium."""
    s = sub.add_parser("equilibrium", help="static equilibrium q0 (JSON with --json, docs/formats.md section 4)")
    _robot_args(s)
    s.add_argument("--json", action="store_true")
    s.add_argument("--out", help="write the deformed arm as VTU")
    s.set_defaults(func=cmd_equilibrium)

    s = sub.add_parser("linearize", help="export M, K, D, H, C at q0 (.mat or .npz)")
    _robot_args(s)
    s.add_argument("--out", required=True)
    s.set_defaults(func=cmd_linearize)

    s = sub.add_parser("modes", help="lowest natural frequencies at q0")
    _robot_args(s)
    s.add_argument("-n", type=int, default=6)
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_modes)


def _add_dynamics_commands(sub) -> None:
    """simulate, snapshots: time integration."""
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


def _add_reduction_and_control_commands(sub) -> None:
    """reduce, synthesize, experiment."""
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
    s.add_argument("--schedule-points", type=int, default=None, metavar="N",
                   help="gain-scheduled controller of N points (rest, the way to the curled pose, the circle task's "
                   "path), each certified; blended on the measured tip position (docs/formats.md)")
    s.add_argument("--schedule-pressures", default=None, metavar="CSV",
                   help="scheduling points as a CSV of pressures, header = actuator names, one row per point (Pa)")
    s.add_argument("--curl-fraction", type=float, default=1.0,
                   help="with --schedule-points: the curled pose at this fraction of max_pressure")
    s.add_argument("--radius", type=float, default=None, help="with --schedule-points: the circle's radius, m")
    s.add_argument("--center-offset", type=float, default=None,
                   help="with --schedule-points: the circle centre's distance from the rest tip, m")
    s.add_argument("--schedule-damping", default="plant", choices=["point", "plant"],
                   help="scheduled points' damping: the nonlinear plant's constant D with its creep vectors in each "
                        "ROM (plant, default) or Rayleigh on each point's stiffness (point)")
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
    s.add_argument("--feedforward", default="quasi-static", choices=["quasi-static", "dynamic", "iterated"],
                   help="circle feedforward: inverse statics per sample, the controller ROM's bounded inverse "
                        "dynamics with the full-order static correction, or that one iterated on the full-order "
                        "model (iterative learning on the model: a few simulations more)")
    s.add_argument("--plant-young-factor", type=float, default=1.0,
                   help="nonlinear plant's Young's modulus / the controller model's (model mismatch)")
    s.add_argument("--plant-damping-factor", type=float, default=1.0,
                   help="nonlinear plant's Rayleigh alpha and beta / the controller model's (model mismatch)")
    s.add_argument("--plot", default=None, help="write a figure (PNG)")
    s.add_argument("--json", action="store_true")
    s.add_argument("--debug", action="store_true", help=argparse.SUPPRESS)
    s.set_defaults(func=cmd_experiment)


def _add_identification_commands(sub) -> None:
    """record, identify, design-experiment."""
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
    s.add_argument("--model", default="reduced", choices=["reduced", "corrected", "linear", "nonlinear"],
                   help="reduced: linearized model on lowest modes + static shapes, exact discretization (default; "
                        "small motions); corrected: reduced + the full-order nonlinear model's first-order defect, "
                        "re-simulated at each trust-region step (large motions: the nonlinear model's estimate); linear: full-order linearized model; nonlinear: "
                        "full-order eq. 1 differentiated directly (small/moderate motions)")
    s.add_argument("--n-modes", type=int, default=16,
                   help="modes in the reduced basis (with --model reduced|corrected)")
    s.add_argument("--nonlinear-dt", type=float, default=None,
                   help="step of the nonlinear simulations of --model corrected, s (default dt / 4)")
    s.add_argument("--jacobian-update", default="broyden", choices=["sensitivities", "broyden"],
                   help="--model corrected: the nonlinear derivative by secant (Broyden) updates from plain "
                        "simulations, recomputed by sensitivities at the start, after mispredicted steps, before "
                        "steps to a bound and once near the end (default); or by sensitivities at every accepted "
                        "step (docs/large_motion_identification.md)")
    s.add_argument("--max-rounds", type=int, default=None,
                   help="basis (and correction) rounds at most (default 4; 15 trust-region steps with --model corrected)")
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
    s.add_argument("--max-correlation", type=float, default=0.9,
                   help="prefer designs whose predicted |correlation| of every pair stays below this (default 0.9: "
                        "a margin below the 0.95 of 'not identifiable' for the nonlinear model on large motions)")
    s.add_argument("--json", action="store_true")
    s.add_argument("--debug", action="store_true", help=argparse.SUPPRESS)
    s.set_defaults(func=cmd_design_experiment)


def _add_mesh_and_reproduce_commands(sub) -> None:
    """mesh arm, reproduce."""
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


def build_parser() -> argparse.ArgumentParser:
    """The ``softjax`` parser with every sub-command (each sets ``func``, its ``cmd_*`` function)."""
    p = argparse.ArgumentParser(
        prog="softjax", description="softjax: differentiable FEM of pneumatic soft robots (SI units inside).",
        epilog="File formats (robot TOML, schedules, recordings, exports, JSON and metrics keys): docs/formats.md "
               f"in the repository ({_FORMATS_MD}). Pressures are "
               "in Pa unless a unit is written (30kPa) or --pressure-units is given.")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    sub = p.add_subparsers(dest="command", required=True)
    _add_static_commands(sub)
    _add_dynamics_commands(sub)
    _add_reduction_and_control_commands(sub)
    _add_identification_commands(sub)
    _add_mesh_and_reproduce_commands(sub)
    return p
