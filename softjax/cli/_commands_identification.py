"""The identification commands: record (a synthetic mocap session), identify (fit to recordings) and
design-experiment (a schedule that makes the parameters identifiable)."""

from __future__ import annotations

import sys
from pathlib import Path

from ..errors import SoftjaxError
from ._checks import parse_floats
from ._common import guard_pressures, read_schedule
from ._output import print_json

__all__ = ["cmd_record", "cmd_identify", "cmd_design_experiment"]


def _parameter_values(items, option, parameters) -> dict:
    """The NAME=VALUE items of ``option`` (--set, --initial) as ``{name: float}``, names among ``parameters``."""
    values = {}
    for item in items or []:
        k, _, v = item.partition("=")
        if k not in parameters:
            raise SoftjaxError(f"{option} {item}: unknown parameter {k!r} ({', '.join(parameters)})")
        try:
            values[k] = float(v)
        except ValueError:
            raise SoftjaxError(f"{option} {item}: not a number") from None
    return values


def cmd_record(args):
    import identification as idn

    from ..fem import FEModel
    from ..robot import load_robot

    par = _parameter_values(args.set, "--set", idn.PARAMETERS)
    frame_offset = parse_floats(args.frame_offset, 6, "--frame-offset")
    robot = load_robot(args.robot)
    sched = read_schedule(args, robot)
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

    from ..fem import FEModel
    from ..robot import load_robot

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
        guard_pressures(args, robot, p, source=str(pr), clip=False,  # a measured log is not altered
                        unit_hint=f"The log is read in {args.pressure_units}; pass --pressure-units.")
        recs.append(idn.Recording(m, p, Path(mk).name))
    initial = _parameter_values(args.initial, "--initial", idn.PARAMETERS)
    model = FEModel.from_robot(robot)
    res = idn.fit_parameters(model, recs, fit=args.fit, initial=initial, dt=args.dt, simulator=args.model,
                             n_modes=args.n_modes, nonlinear_dt=args.nonlinear_dt, max_rounds=args.max_rounds,
                             jacobian_update=args.jacobian_update,
                             frame=args.frame, time_offset=offset,
                             fit_time_offset=args.fit_time_offset, optimizer=args.optimizer, max_iter=args.max_iter,
                             checkpoint=args.checkpoint, progress=not args.quiet and not args.json)
    if args.out:
        idn.write_identified_toml(args.robot, {k: res.values[k] for k in res.names}, args.out,
                                  note=", ".join(Path(m).name for m in args.markers))
    if args.plot:
        idn.plot_fit(res, args.plot, names=[r.name for r in recs])
    if args.json:
        print_json(res.to_json())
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


def cmd_design_experiment(args):
    from identification.design import PARAMETERS, design_experiment  # noqa: I001

    from ..fem import FEModel
    from ..robot import load_robot

    fit = [f.strip() for f in args.fit.split(",")]
    if [f for f in fit if f not in PARAMETERS]:
        raise SoftjaxError(f"--fit {args.fit}: choose from {', '.join(PARAMETERS)}")
    if not 0 < args.amplitude_fraction <= 1:
        raise SoftjaxError(f"--amplitude-fraction must be in (0, 1], got {args.amplitude_fraction:g}")
    model = FEModel.from_robot(load_robot(args.robot))
    d = design_experiment(model, args.duration, valve_bandwidth_hz=args.valve_bandwidth,
                          amplitude_fraction=args.amplitude_fraction, fit=fit, noise_m=args.noise_mm * 1e-3,
                          rate=args.rate, progress=not args.json, max_correlation=args.max_correlation)
    d.schedule.to_csv(args.out)
    if args.json:
        print_json(d.to_json())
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
