"""Calibration of the shipped arm to the paper's regime (meshes/README.md, docs/calibration.md).

    python scripts/calibrate_arm.py response --mesh paper [--limit]   # single cavities at max_pressure, curled pose
    python scripts/calibrate_arm.py gain                              # arm_coarse's pressure_gain to match arm_paper
    python scripts/calibrate_arm.py damping --mesh coarse             # Rayleigh alpha, beta for the open-loop settling

Each stage prints a table and writes ``docs/calibration/<stage>_<mesh>.json``. Values are read from the shipped
TOMLs unless overridden (--young-modulus, --gain, --max-pressure); nothing here edits a TOML: the chosen numbers
are copied into meshes/arm_*.toml by hand, with their reasons in meshes/README.md.

Quantities (SI inside, printed with units): tip displacement from the rest equilibrium under gravity (m),
segment bend angle = rotation between the cross-sections at the segment's two ends (Kabsch fit of the outer-ring
nodes in 2 mm slabs at the segment boundaries), relative cavity volume change, largest principal stretch of any
element, smallest element volume ratio J.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "docs" / "calibration"
PAPER_SETTLING_S = {"to-rest": 6.53, "to-curled": 3.52}  # Table I, open loop (SOFA simulation)


def _load(mesh, young_modulus=None, gain=None, max_pressure=None, alpha=None, beta=None):
    import dataclasses

    import softjax as sj

    robot = sj.load_robot(ROOT / "meshes" / f"arm_{mesh}.toml")
    ch = {}
    if young_modulus is not None:
        ch["young_modulus"] = float(young_modulus)
    if alpha is not None:
        ch["rayleigh_alpha"] = float(alpha)
    if beta is not None:
        ch["rayleigh_beta"] = float(beta)
    if gain is not None or max_pressure is not None:
        ch["actuators"] = tuple(dataclasses.replace(
            a, pressure_gain=a.pressure_gain if gain is None else float(gain),
            max_pressure=a.max_pressure if max_pressure is None else float(max_pressure)) for a in robot.actuators)
    robot = robot.replace(**ch) if ch else robot
    return robot, sj.FEModel.from_robot(robot)


def state_summary(model, u, u_rest, cav):
    from softjax.kinematics import state_summary as summary

    s = summary(model, u, u_rest)
    s["cavity_volume_change"] = {c: s["cavity_volume_change"][c] for c in cav}
    return s


def response(args):
    """Single cavities (one per segment) at max_pressure, the curled pose, optionally the single-cavity limit."""
    import softjax as sj
    from softjax import experiments as X

    robot, model = _load(args.mesh, args.young_modulus, args.gain, args.max_pressure)
    t0 = time.perf_counter()
    rest = sj.solve_equilibrium(model)
    zmax = robot.max_pressures
    tip = model.marker_names.index("tip")
    sag = np.asarray(model.marker_positions(rest.u))[tip] - np.asarray(model.marker_rest)[tip]
    out = {"mesh": args.mesh, "young_modulus": robot.young_modulus, "poisson_ratio": robot.poisson_ratio,
           "density": robot.density, "max_pressure": float(zmax.max()),
           "pressure_gain": [a.pressure_gain for a in robot.actuators][0], "tip_sag_m": float(-sag[2]),
           "mass_kg": model.total_mass(robot.density), "singles": {}}
    print(f"arm_{args.mesh}: E {robot.young_modulus / 1e3:.0f} kPa, max_pressure {zmax.max() / 1e3:.0f} kPa, gain "
          f"{out['pressure_gain']:g}; tip sag under gravity {-sag[2] * 1e3:.2f} mm", flush=True)
    for c in args.cavities.split(","):
        z = np.zeros(model.m)
        z[model.cavity_names.index(c)] = zmax[model.cavity_names.index(c)]
        eq = sj.solve_equilibrium(model, None, z, u0=rest.u)
        s = state_summary(model, eq.u, rest.u, [c])
        s["iterations"] = eq.iterations
        out["singles"][c] = s
        print(f"  {c} at {z.max() / 1e3:.0f} kPa: tip {s['tip_distance_m'] * 1e3:.1f} mm, bends "
              + "/".join(f"{a:.1f}" for a in s["segment_bend_deg"]) + " deg (segments 1/2/3), volume "
              f"{s['cavity_volume_change'][c]:+.0%}, max stretch {s['max_principal_stretch']:.2f}, min J "
              f"{s['min_J']:.2f}, {eq.iterations} Newton its", flush=True)
    lin = sj.linearize(model, rest.u, np.zeros(model.m))
    zc = X.curled_pressures(lin, z_max=zmax, fraction=args.fraction)
    eq = sj.solve_equilibrium(model, None, zc, u0=rest.u)
    s = state_summary(model, eq.u, rest.u, [model.cavity_names[i] for i in np.nonzero(zc)[0]])
    s.update(pressures_pa=zc.tolist(), fraction=args.fraction, iterations=eq.iterations)
    out["curled"] = s
    print(f"  curled pose ({args.fraction:g} x max on " + ", ".join(model.cavity_names[i] for i in np.nonzero(zc)[0])
          + f"): tip {s['tip_distance_m'] * 1e3:.1f} mm, bends " + "/".join(f"{a:.1f}" for a in s["segment_bend_deg"])
          + f" deg, max volume change {s['max_volume_change']:+.0%}, max stretch {s['max_principal_stretch']:.2f}",
          flush=True)
    if args.limit:
        c = args.cavities.split(",")[0]
        i = model.cavity_names.index(c)
        u, p, last = rest.u, 0.0, None
        step = args.limit_step
        while step >= args.limit_step / 8:
            z = np.zeros(model.m)
            z[i] = p + step
            try:
                eq = sj.solve_equilibrium(model, None, z, u0=u, max_iter=30)
                u, p = eq.u, p + step
                last = state_summary(model, u, rest.u, [c])
                print(f"    {c} {p / 1e3:.1f} kPa: volume {last['cavity_volume_change'][c]:+.0%}, tip "
                      f"{last['tip_distance_m'] * 1e3:.1f} mm", flush=True)
            except sj.ConvergenceError as e:
                print(f"    {c} {(p + step) / 1e3:.1f} kPa: no equilibrium ({str(e)[:90]}...)", flush=True)
                step /= 2
        out["limit"] = {"cavity": c, "last_converged_pa": p, "first_failed_pa": p + 2 * step, "state": last}
        print(f"  limit of {c} alone: equilibrium up to {p / 1e3:.1f} kPa, none at {(p + 2 * step) / 1e3:.1f} kPa "
              f"({p / zmax[i]:.2f} x max_pressure)", flush=True)
    out["seconds"] = time.perf_counter() - t0
    _write(f"response_{args.mesh}", out)


def gain(args):
    """Single pressure_gain of arm_coarse matching arm_paper's single-cavity tip responses at max_pressure
    (least squares in log over one cavity per segment), by the secant method on the log ratio."""
    import softjax as sj

    ref = json.loads((OUT / "response_paper.json").read_text())
    cavs = list(ref["singles"])
    target = np.array([ref["singles"][c]["tip_distance_m"] for c in cavs])
    pmax = ref["max_pressure"]
    cache = {}

    def tips(k):
        robot, model = _load("coarse", args.young_modulus, k, pmax)
        rest = sj.solve_equilibrium(model)
        res = []
        for c in cavs:
            z = np.zeros(model.m)
            z[model.cavity_names.index(c)] = pmax
            eq = sj.solve_equilibrium(model, None, z, u0=rest.u)
            res.append(state_summary(model, eq.u, rest.u, [c]))
        cache[k] = res
        return np.array([r["tip_distance_m"] for r in res])

    def f(k):
        return float(np.mean(np.log(tips(k) / target)))

    k0, k1 = args.start, args.start * 1.1
    f0, f1 = f(k0), f(k1)
    for _ in range(8):
        print(f"  gain {k1:.4f}: mean log(coarse / paper) {f1:+.4f}", flush=True)
        if abs(f1) < 2e-3:
            break
        k0, k1, f0 = k1, float(np.exp(np.log(k1) - f1 * (np.log(k1) - np.log(k0)) / (f1 - f0))), f1
        f1 = f(k1)
    k = round(k1, 2)
    res = cache[k1]
    out = {"pressure_gain": k, "secant_value": k1, "max_pressure": pmax, "cavities": cavs,
           "paper_tip_m": target.tolist(), "coarse_tip_m": [r["tip_distance_m"] for r in res],
           "ratio": [r["tip_distance_m"] / t for r, t in zip(res, target)], "coarse_states": res}
    print(f"pressure_gain {k1:.4f} (rounded {k}): coarse / paper tip = "
          + ", ".join(f"{c} {q:.3f}" for c, q in zip(cavs, out["ratio"])), flush=True)
    _write("gain_coarse", out)


def _poses(robot, model, fraction):
    import softjax as sj
    from softjax import experiments as X

    rest = sj.solve_equilibrium(model)
    lin = sj.linearize(model, rest.u, np.zeros(model.m))
    zc = X.curled_pressures(lin, z_max=robot.max_pressures, fraction=fraction)
    curled = sj.solve_equilibrium(model, None, zc, u0=rest.u)
    return rest, curled, zc


def surrogate_settling(model, rest, curled, zc, alpha, beta, duration, dt):
    """Open-loop 3 % settling (s) of both steps on linear surrogates of the nonlinear plant: the linearization at
    the target pose, started from the other pose, with the plant's damping alpha M + beta K(rest)."""
    import dataclasses

    import softjax as sj
    from softjax import experiments as X
    from softjax.schedule import PressureSchedule

    res = {}
    lin_r = sj.linearize(model, rest.u, np.zeros(model.m), alpha=alpha, beta=beta)
    lin_c = sj.linearize(model, curled.u, zc, alpha=alpha, beta=beta)
    lin_c = dataclasses.replace(lin_c, D=(alpha * lin_c.M + beta * lin_r.K).tocsr())
    tip = model.marker_names.index("tip")
    for task, lin, u0 in (("to-rest", lin_r, curled.u), ("to-curled", lin_c, rest.u)):
        sim = sj.LinearSimulator(lin, dt)
        d0 = np.asarray(u0) - (np.asarray(lin.q0) - np.asarray(lin.rest)).reshape(-1)[lin.free_dofs]
        tr = sim.run(PressureSchedule.constant(np.asarray(lin.z0), model.cavity_names), duration, d0=d0)
        y = np.asarray(lin.markers_q0).reshape(-1, 3)[tip]
        m = X.tracking_metrics(tr.times, tr.markers[:, tip], np.repeat(y[None], len(tr.times), 0))
        res[task] = {"settling_time_s": m["settling_time_s"], "itae": m["itae"], "step_m": m["initial_error_m"]}
    return res


def nonlinear_settling(model, rest, curled, zc, alpha, beta, duration, dt):
    """Open-loop 3 % settling times (s) of the to-rest and to-curled steps on the nonlinear plant."""
    import softjax as sj
    from softjax import experiments as X
    from softjax.schedule import PressureSchedule

    sim = sj.NonlinearSimulator(model, dt, alpha=alpha, beta=beta, reference_u=rest.u)
    tip = model.marker_names.index("tip")
    res = {}
    for task, (u0, z_to, u_to) in {"to-rest": (curled.u, np.zeros(model.m), rest.u),
                                   "to-curled": (rest.u, zc, curled.u)}.items():
        tr = sim.run(PressureSchedule.constant(z_to, model.cavity_names), duration, u0=u0)
        y = np.asarray(model.marker_positions(u_to))[tip]
        m = X.tracking_metrics(tr.times, tr.markers[:, tip], np.repeat(y[None], len(tr.times), 0))
        res[task] = {"settling_time_s": m["settling_time_s"], "itae": m["itae"], "step_m": m["initial_error_m"],
                     "newton_per_step": float(np.mean(tr.newton_iterations[1:])),
                     "refactorizations": int(tr.refactorizations), "seconds": tr.seconds}
    return res


def damping(args):
    """Rayleigh (alpha, beta) giving the paper's open-loop 3 % settling times (Table I: 6.53 s to rest, 3.52 s to
    curled). Searched on linear surrogates (the linearization at each step's target pose, the nonlinear plant's
    damping alpha M + beta K(rest)): a grid over the stiffness share s = beta w1^2 / (alpha + beta w1^2) of the
    first mode's decay rate sigma = (alpha + beta w1^2) / 2 and over sigma, then a log-space least-squares pick;
    ``--verify`` runs the pick on the nonlinear plant."""
    import softjax as sj

    robot, model = _load(args.mesh, args.young_modulus, args.gain, args.max_pressure)
    rest, curled, zc = _poses(robot, model, args.fraction)
    lin = sj.linearize(model, rest.u, np.zeros(model.m))
    f, _ = sj.lowest_modes(lin.K, lin.M, 2)
    w1 = 2 * np.pi * float(f[0])
    print(f"arm_{args.mesh}: first frequency {f[0]:.3f} Hz", flush=True)
    trials = []

    def err(r):
        e = 0.0
        for k, t in PAPER_SETTLING_S.items():
            ts = r[k]["settling_time_s"]
            e += (np.log((ts if ts is not None else 2 * args.duration) / t)) ** 2
        return e

    best = None
    for share in [float(x) for x in args.shares.split(",")]:
        for sigma in [float(x) for x in args.sigmas.split(",")]:
            beta = 2 * sigma * share / w1**2
            alpha = 2 * sigma * (1 - share)
            settle = nonlinear_settling if args.plant == "nonlinear" else surrogate_settling
            r = settle(model, rest, curled, zc, alpha, beta, args.duration, args.dt)
            trials.append({"alpha": alpha, "beta": beta, "sigma": sigma, "share": share, args.plant: r})
            ts = {k: v["settling_time_s"] for k, v in r.items()}
            print(f"  share {share:.2f} sigma {sigma:.3f} 1/s (alpha {alpha:.4g} 1/s, beta {beta:.4g} s): "
                  f"to rest {ts['to-rest']} s, to curled {ts['to-curled']} s", flush=True)
            if best is None or err(r) < best[0]:
                best = (err(r), alpha, beta, sigma, share, r)
    _, alpha, beta, sigma, share, r = best
    out = {"alpha": alpha, "beta": beta, "sigma": sigma, "share": share, "w1": w1, args.plant: r,
           "plant": args.plant, "curl_fraction": args.fraction, "trials": trials, "paper": PAPER_SETTLING_S, "duration_s": args.duration,
           "dt_s": args.dt}
    print(f"pick: alpha {alpha:.4g} 1/s, beta {beta:.4g} s; {args.plant} settling " + ", ".join(
        f"{k} {v['settling_time_s']} s (paper {PAPER_SETTLING_S[k]} s)" for k, v in r.items()), flush=True)
    if args.verify:
        nl = nonlinear_settling(model, rest, curled, zc, alpha, beta, args.duration, args.dt)
        out["nonlinear"] = nl
        print("nonlinear plant: " + ", ".join(f"{k} {v['settling_time_s']} s" for k, v in nl.items()), flush=True)
    _write(f"damping_{args.mesh}" + ("_nonlinear" if args.plant == "nonlinear" else ""), out)


def _write(name, obj):
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / f"{name}.json").write_text(json.dumps(obj, indent=1, default=float))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="stage", required=True)
    for name in ("response", "gain", "damping"):
        s = sub.add_parser(name)
        s.add_argument("--mesh", default="paper" if name != "gain" else "coarse", choices=("coarse", "paper"))
        s.add_argument("--young-modulus", type=float, default=None, help="Pa (default: the TOML's)")
        s.add_argument("--gain", type=float, default=None, help="pressure_gain (default: the TOML's)")
        s.add_argument("--max-pressure", type=float, default=None, help="Pa (default: the TOML's)")
        s.add_argument("--fraction", type=float, default=1.0, help="curled pose: fraction of max_pressure")
    sub.choices["response"].add_argument("--cavities", default="cavity_1,cavity_5,cavity_9")
    sub.choices["response"].add_argument("--limit", action="store_true", help="also bracket the single-cavity limit")
    sub.choices["response"].add_argument("--limit-step", type=float, default=20e3, help="Pa")
    sub.choices["gain"].add_argument("--start", type=float, default=2.2)
    d = sub.choices["damping"]
    d.add_argument("--sigmas", default="0.3,0.4,0.5,0.6,0.7,0.85,1.0", help="first-mode decay rates (1/s) to try")
    d.add_argument("--shares", default="0.1,0.3,0.5,0.7,0.9", help="stiffness shares of the first mode's damping")
    d.add_argument("--verify", action="store_true", help="run the pick on the nonlinear plant")
    d.add_argument("--plant", default="surrogate", choices=("surrogate", "nonlinear"),
                   help="search on the linear surrogates (fast) or on the nonlinear plant itself")
    d.add_argument("--duration", type=float, default=10.0)
    d.add_argument("--dt", type=float, default=0.01)
    args = p.parse_args(argv)
    {"response": response, "gain": gain, "damping": damping}[args.stage](args)


if __name__ == "__main__":
    main()
