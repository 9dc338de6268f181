"""Identification from large-motion recordings (issue 18): bias of the fit linearized at rest vs the corrected
(nonlinear, unbiased) fit, and the standard errors against the spread over noise realisations.

    python scripts/large_motion_identification.py study --mesh coarse --out docs/large_motion
    python scripts/large_motion_identification.py spread --n 20 --out docs/large_motion

``study``: on the shipped arm (truth = its TOML's alpha, beta, E, hidden from the fit; start x2 / ÷2 / x2), the
designed schedule for large motions (``design_experiment`` at ``--amplitude-fraction`` of max_pressure) and a plain
step schedule of the same length, each recorded by the full-order nonlinear model at ``--truth-dt`` (0.2 mm noise,
2 % gaps, rotated/shifted mocap frame, 0.05 s clock offset, 120 Hz), fitted with the reduced model (linearized at
rest, the default) and with ``simulator="corrected"``. Writes one JSON per recording and fit (a rerun skips what
exists) and ``study_<mesh>.md`` (the bias table).

``spread``: the soft hollow cube of the tests (tests/conftest.py: 297 DOFs, inflated ~2x past its linear range),
``--n`` noise realisations of one large-motion recording, each fitted with the corrected model from the same
start; the reported sigma (the nonlinear model's Fisher) against the standard deviation of the estimates. Writes ``spread_cube.json``
(appended after each fit: a rerun resumes).
"""

from __future__ import annotations

import argparse
import json
import pickle
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RATE, NOISE_MM = 120.0, 0.2
FRAME, CLOCK = (2.0, -1.0, 3.0, 5.0, -3.0, 10.0), 0.05


def _truth(robot):
    return {"alpha": robot.rayleigh_alpha, "beta": robot.rayleigh_beta, "young_modulus": robot.young_modulus}


def _row(name, res, truth):
    j = res if isinstance(res, dict) else res.to_json()
    cells = [name, f"{j['seconds']:.0f}", f"{j['rmse_m'] * 1e3:.3f}"]
    for k in ("young_modulus", "alpha", "beta"):
        err = j[k] / truth[k] - 1
        cells.append(f"{100 * err:+.2f} % ({(j[k] - truth[k]) / j['std'][k]:+.1f}σ)")
    cells.append(f"{j['correlation'].get('alpha,beta', float('nan')):+.3f}")
    z = j.get("damping_ratio_mode1")
    cells.append("n/a" if z is None else f"{z:.4f}")
    cells.append(str(len(j["basis_rounds"])))
    cells.append(", ".join(j["at_bounds"]) or "—")
    return "| " + " | ".join(cells) + " |"


def study(args):
    import softjax as sj
    import identification as idn
    from identification.design import design_experiment, step_schedule

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    robot = sj.load_robot(ROOT / "meshes" / f"arm_{args.mesh}.toml")
    model = sj.FEModel.from_robot(robot)
    truth = _truth(robot)
    start = {"alpha": truth["alpha"] * 2, "beta": truth["beta"] / 2, "young_modulus": truth["young_modulus"] * 2}
    tag = f"{args.mesh}"
    des_path = out / f"design_{tag}.json"
    t = time.perf_counter()
    des = design_experiment(model, args.duration, amplitude_fraction=args.amplitude_fraction,
                            valve_bandwidth_hz=args.valve_bandwidth)
    design_s = time.perf_counter() - t
    des_path.write_text(json.dumps(dict(des.to_json(), seconds=design_s), indent=1, default=float))
    print(f"design {design_s:.1f} s: {des.name}", flush=True)
    amp = args.amplitude_fraction * float(np.min(robot.max_pressures))
    schedules = {"designed": des.schedule, "steps": step_schedule(model, args.duration, amplitude=amp)}
    rows = []
    for sname in args.schedules.split(","):
        rec_path = out / f"recording_{tag}_{sname}.pkl"
        if rec_path.exists():
            rec, log, meta = pickle.loads(rec_path.read_bytes())
        else:
            t = time.perf_counter()
            rec, log = idn.synthesize_recording(model, schedules[sname], args.duration, rate=RATE, noise_mm=NOISE_MM,
                                                frame_offset=FRAME, time_offset=CLOCK, dt=args.truth_dt,
                                                simulator="nonlinear", seed=1)
            P = rec.positions
            meta = {"seconds": time.perf_counter() - t, "truth_dt": args.truth_dt,
                    "max_marker_excursion_m": float(np.nanmax(np.linalg.norm(P - P[:1], axis=2))),
                    "schedule": sname}
            rec_path.write_bytes(pickle.dumps((rec, log, meta)))
        print(f"recording {sname}: largest marker excursion {meta['max_marker_excursion_m'] * 1e3:.1f} mm "
              f"(made in {meta['seconds']:.0f} s)", flush=True)
        for simulator in args.simulators.split(","):
            fit_path = out / f"fit_{tag}_{sname}_{simulator}.json"
            if fit_path.exists():
                j = json.loads(fit_path.read_text())
            else:
                res = idn.fit_parameters(model, [idn.Recording(rec, log, sname)], initial=start, simulator=simulator,
                                         nonlinear_dt=args.nonlinear_dt, progress=False, max_iter=200)
                j = res.to_json()
                fit_path.write_text(json.dumps(j, indent=1, default=float))
            rows.append(_row(f"{sname}, {simulator}", j, truth))
            print(rows[-1], flush=True)
    f1, zeta_true = _mode1(model, truth)
    head = ("| recording, model | fit s | rms residual mm | E error (/σ) | α error (/σ) | β error (/σ) | corr α,β "
            "| ζ₁ fitted | rounds | at bounds |\n|---|---|---|---|---|---|---|---|---|---|")
    text = (f"arm_{args.mesh}, truth α = {truth['alpha']:g} 1/s, β = {truth['beta']:g} s, E = {truth['young_modulus']:g}"
            f" Pa (ζ₁ = {zeta_true:.4f}, f₁ = {f1:.3f} Hz at rest); start ×2 / ÷2 / ×2; {args.duration:g} s at "
            f"{RATE:g} Hz, {NOISE_MM} mm noise, truth by the nonlinear model at {args.truth_dt * 1e3:g} ms\n\n"
            + head + "\n" + "\n".join(rows) + "\n")
    (out / f"study_{tag}.md").write_text(text)
    print(text)


def _mode1(model, phys):
    import softjax as sj

    mat = sj.Material(phys["young_modulus"], model.robot.poisson_ratio, model.robot.density)
    eq = sj.solve_equilibrium(model, mat)
    lin = sj.linearize(model, eq.u, None, mat, alpha=phys["alpha"], beta=phys["beta"])
    f, _ = sj.lowest_modes(lin.K, lin.M, 1)
    return float(f[0]), float(sj.modal_damping_ratios(f, phys["alpha"], phys["beta"])[0])


def spread(args):
    import tempfile

    sys.path.insert(0, str(ROOT / "tests"))
    import softjax as sj
    import identification as idn
    import test_identification_large as T  # the cube robot, its schedule and the fit settings of the tests
    from conftest import write_cube_robot

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "spread_cube.json"
    done = json.loads(path.read_text()) if path.exists() else {"fits": []}
    cube = sj.FEModel.from_robot(sj.load_robot(write_cube_robot(tempfile.mkdtemp(), "P1", T.EXTRA,
                                                                young_modulus=1e4, max_pressure=2e3)))
    truth = _truth(cube.robot)
    for seed in range(len(done["fits"]), args.n):
        rec, log = T._recording(cube, 1.8e3, seed=seed)
        t = time.perf_counter()
        res = idn.fit_parameters(cube, [idn.Recording(rec, log, f"seed {seed}")], simulator="corrected",
                                 initial=T.START, dt=T.DT, nonlinear_dt=T.NL_DT, progress=False, max_iter=200)
        done["fits"].append({"seed": seed, "values": res.values, "std": res.std, "converged": res.converged,
                             "rounds": len(res.rounds), "seconds": time.perf_counter() - t,
                             "std_fisher_reduced": res.std_details.get("std_fisher_reduced"),
                             "nonlinear_simulations": res.timings.get("nonlinear simulations (count)")})
        path.write_text(json.dumps(done, indent=1, default=float))
        print(seed, {k: round(res.values[k] / truth[k] - 1, 5) for k in truth}, f"{time.perf_counter() - t:.0f} s",
              flush=True)
    # every fit (a fit flagged not converged by a line search without decrease in its last round, which the code
    # before 2026-12-22 counted as a failure, is included: its estimate is that round's optimum)
    fits = done["fits"]
    summary = {"truth": truth, "n": len(fits), "converged": sum(bool(f["converged"]) for f in fits)}
    for k in truth:
        est = np.array([f["values"][k] for f in fits])
        sig = np.array([f["std"][k] for f in fits])
        summary[k] = {"mean_error_rel": float(est.mean() / truth[k] - 1), "spread": float(est.std(ddof=1)),
                      "reported_sigma_mean": float(sig.mean()), "ratio_sigma_to_spread": float(sig.mean() / est.std(ddof=1)),
                      "mean_error_over_sigma_of_mean": float((est.mean() - truth[k]) / (est.std(ddof=1) / np.sqrt(len(est)))),
                      "within_3_sigma": int(np.sum(np.abs(est - truth[k]) <= 3 * sig))}
    done["summary"] = summary
    path.write_text(json.dumps(done, indent=1, default=float))
    print(json.dumps(summary, indent=1))


def main():
    import logging

    logging.basicConfig(format="%(asctime)s %(message)s", level=logging.WARNING)
    logging.getLogger("identification.optimize").setLevel(logging.INFO)  # the corrected fit's trust-region steps
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("study")
    s.add_argument("--mesh", default="coarse", choices=["coarse", "paper"])
    s.add_argument("--duration", type=float, default=5.0)
    s.add_argument("--amplitude-fraction", type=float, default=0.8)
    s.add_argument("--valve-bandwidth", type=float, default=15.0)
    s.add_argument("--truth-dt", type=float, default=1e-3)
    s.add_argument("--nonlinear-dt", type=float, default=None)
    s.add_argument("--schedules", default="designed,steps")
    s.add_argument("--simulators", default="reduced,corrected")
    s.add_argument("--out", default="docs/large_motion")
    s.set_defaults(func=study)
    s = sub.add_parser("spread")
    s.add_argument("--n", type=int, default=20)
    s.add_argument("--out", default="docs/large_motion")
    s.set_defaults(func=spread)
    args = ap.parse_args()
    args.func(args)


if __name__ == "__main__":
    main()
