"""The reduction and control commands: reduce (POD and the ROM), synthesize (controller + observer) and
experiment (closed vs open loop)."""

from __future__ import annotations

import time

import numpy as np

from ..errors import SoftjaxError
from ._checks import parse_floats
from ._common import robot_linearization
from ._output import print_json

__all__ = ["cmd_reduce", "cmd_synthesize", "cmd_experiment"]


def cmd_reduce(args):
    from ..pod import pod_from_file
    from ..rom import reduce_linearization

    if (args.rank is None) == (args.tolerance is None):
        raise SoftjaxError("give exactly one of --rank R (reduced state dimension, even) or --tolerance TOL")
    if args.rank is not None and (args.rank < 2 or args.rank % 2):
        raise SoftjaxError(f"--rank {args.rank}: the reduced state x_r = (v_r, d_r) has an even dimension "
                           "(the paper's r = 10 uses 5 POD vectors)")
    t0 = time.perf_counter()
    robot, model, lin = robot_linearization(args.robot)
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
        print_json(info)
    else:
        print(f"wrote {args.out}: r = {rom.r} ({k} POD vectors of {p.n_snapshots} {p.quantity} snapshots), "
              f"energy captured {100 * rom.energy_fraction:.2f} %, sum of sigma {100 * info['sigma_fraction']:.1f} %, "
              f"stable={info['stable']}")
    return 0


def cmd_synthesize(args):
    from ..control import synthesize
    from ..rom import load_rom, reduce_linearization

    t0 = time.perf_counter()
    rom = load_rom(args.rom)  # a bad file fails before the equilibrium is solved
    robot, model, lin = robot_linearization(args.robot)
    if rom.basis.shape[0] != lin.n:
        raise SoftjaxError(f"{args.rom}: ROM basis has {rom.basis.shape[0]} DOFs, {args.robot} has {lin.n}")
    if list(rom.actuator_names) and list(rom.actuator_names) != list(lin.actuator_names):
        raise SoftjaxError(f"{args.rom}: ROM actuators {rom.actuator_names} differ from the robot's")
    # the ROM file gives the basis T; the reduced model (eq. 12) is rebuilt on ROBOT.toml's own linearization, so
    # an identified robot (softjax identify --out) gets a controller for its identified model
    options = dict(rate_fraction=args.rate_fraction, position_scale=args.position_scale,
                   input_weight=args.input_weight, noise=args.noise)
    if args.schedule_points is not None or args.schedule_pressures is not None:
        return _synthesize_scheduled(args, robot, model, lin, rom, options, t0)
    rom = reduce_linearization(lin, rom.basis, rom.r)
    ctrl = synthesize(lin, rom, dt=args.dt, z_max=robot.max_pressures, verbose=not args.json, **options)
    ctrl.save(args.out)
    info = {k: (float(v) if isinstance(v, (float, np.floating)) else v) for k, v in ctrl.info.items()}
    info.update(out=str(args.out), r=ctrl.r, m=int(ctrl.L.shape[0]), seconds=time.perf_counter() - t0)
    if args.json:
        print_json(info)
    else:
        print(f"wrote {args.out}: L {ctrl.L.shape[0]} x {ctrl.r}, certified full-order decay rate "
              f"{info['certified_rate']:.4f} 1/s (open-loop bound {info['open_loop_rate']:.4f}), observer pole "
              f"radius {info['observer_rho']:.3f}; synthesis {info['seconds_total']:.1f} s")
    return 0


def _schedule_pressures_csv(path, names):
    import csv

    try:
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
    except OSError as e:
        raise SoftjaxError(f"{path}: cannot read the scheduling points ({e.strerror})") from None
    if len(rows) < 2:
        raise SoftjaxError(f"{path}: no scheduling points (a header of actuator names, then one row per point)")
    head = [h.strip() for h in rows[0]]
    missing = [n for n in names if n not in head]
    if missing:
        raise SoftjaxError(f"{path}: columns missing for actuators {', '.join(missing)}")
    try:
        return np.array([[float(r[head.index(n)]) for n in names] for r in rows[1:] if r])
    except (ValueError, IndexError):
        raise SoftjaxError(f"{path}: a scheduling point is not a row of numbers (Pa)") from None


def _synthesize_scheduled(args, robot, model, lin, rom, options, t0):
    """``synthesize --schedule-points N`` / ``--schedule-pressures CSV``: the scheduled family on the ROM's basis."""
    from ..control.scheduled import scheduling_pressures, synthesize_scheduled

    starts = None
    if args.schedule_pressures is not None:
        Zs = _schedule_pressures_csv(args.schedule_pressures, list(lin.actuator_names))
    else:
        Zs, starts = scheduling_pressures(lin, args.schedule_points, z_max=robot.max_pressures,
                                          curl_fraction=args.curl_fraction, radius=args.radius,
                                          center_offset=args.center_offset, model=model, return_states=True)
    sc, _ = synthesize_scheduled(model, Zs, dt=args.dt, z_max=robot.max_pressures, basis=rom.basis, r=rom.r,
                                 verbose=not args.json, damping=args.schedule_damping, starts=starts, **options)
    sc.save(args.out)
    info = {"out": str(args.out), "schedule_points": sc.n_points, "points": sc.point_info,
            "m": int(sc.L.shape[0]), "seconds": time.perf_counter() - t0}
    if args.json:
        print_json(info)
    else:
        print(f"wrote {args.out}: {sc.n_points} scheduling points, each certified (full-order rightmost eigenvalues "
              + ", ".join(f"{p['full_order_rightmost']:.3f}" for p in sc.point_info) + f" 1/s); "
              f"synthesis {info['seconds']:.1f} s")
    return 0


def cmd_experiment(args):
    from ..control import load_controller
    from ..experiments import plot_experiment, run_experiment

    target = parse_floats(args.target, 3, "--target") if args.target else None
    ctrl = load_controller(args.controller)
    robot, model, lin = robot_linearization(args.robot)
    if ctrl.L.shape[0] != lin.H.shape[0] or ctrl.rom is None or ctrl.rom.basis.shape[0] != lin.n:
        raise SoftjaxError(f"{args.controller}: controller does not match {args.robot} "
                           f"({ctrl.L.shape[0]} inputs; robot has {lin.H.shape[0]} cavities, {lin.n} DOFs)")
    res = run_experiment(lin, ctrl, args.task, args.plant, model=model, material=robot.material, dt=args.dt,
                         duration=args.duration, target=target, radius=args.radius,
                         center_offset=args.center_offset, period=args.period, noise=args.noise,
                         valve_time_constant=args.valve_time_constant, progress=not args.json,
                         feedforward=args.feedforward,
                         plant_mismatch={"E": args.plant_young_factor, "damping": args.plant_damping_factor})
    if args.plot:
        plot_experiment(res, args.plot)
    if args.json:
        print_json(res.to_json())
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
