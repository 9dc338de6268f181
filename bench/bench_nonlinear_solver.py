"""The nonlinear simulator's step solver: Anderson-accelerated modified Newton with the relative refresh rule
(opt-in, ``anderson_memory=3``) vs plain modified Newton with the fixed rule (a refresh after any step needing >= 6
iterations; the default), alternating in one process (this VM's speed drifts 1.5-2x within minutes).

    python bench/bench_nonlinear_solver.py [--mesh coarse] [--repeat 2] [--schedule CSV] [--out FILE.json]

The runs are those of the large-motion fit (issue 18) on the schedule ``design_experiment`` proposes for the arm
(80 % of max_pressure, 15 Hz valves, 5 s; ``--schedule`` a saved CSV instead): the fit's start (E, alpha x2,
beta /2) at its coarse step 10 ms; the truth at the fine step 2.5 ms; the E grid's softest value (E/3 of the start,
the largest motion) over its 1.5 s at 10 ms. Per run: seconds, Newton iterations, refactorizations, and the largest
marker difference between the two solvers (both converge each step to the same relative residual, 1e-5).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--mesh", default="coarse")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--schedule", default=None, help="a pressure schedule CSV (default: design_experiment's, 5 s)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    import numpy as np

    import softjax as sj

    robot = sj.load_robot(ROOT / "meshes" / f"arm_{args.mesh}.toml")
    model = sj.FEModel.from_robot(robot)
    if args.schedule:
        sched = sj.PressureSchedule.from_csv(args.schedule, model.cavity_names)
    else:
        from identification.design import design_experiment

        sched = design_experiment(model, 5.0, amplitude_fraction=0.8, valve_bandwidth_hz=15.0).schedule
    E, a, b = robot.young_modulus, robot.rayleigh_alpha, robot.rayleigh_beta
    cases = [("fit start (E, alpha x2, beta /2), 10 ms, 5 s", 0.01, 5.0, 2 * E, 2 * a, b / 2),
             ("truth, 2.5 ms, 5 s", 0.0025, 5.0, E, a, b),
             ("E grid's softest value (E/3 of the start), 10 ms, 1.5 s", 0.01, 1.5, 2 * E / 3, 2 * a, b / 2)]
    solvers = {"plain modified Newton, fixed refresh rule": dict(anderson_memory=0, excess=0),
               "Anderson (memory 3), relative refresh rule": dict(anderson_memory=3, excess=None)}
    out = {"machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores", "mesh": args.mesh,
           "free_dofs": model.n, "cases": []}
    for name, h, dur, EE, aa, bb in cases:
        mat = sj.Material(EE, robot.poisson_ratio, robot.density)
        res = {s: {"seconds": [], "newton_iterations": None, "refactorizations": None} for s in solvers}
        markers = {}
        for rep in range(args.repeat):
            for s, kw in solvers.items():
                nl = sj.NonlinearSimulator(model, h, material=mat, alpha=aa, beta=bb,
                                           anderson_memory=kw["anderson_memory"])
                if kw["excess"] is not None:
                    nl._refac_excess = kw["excess"]
                if rep == 0 and not markers:
                    nl.run(sched, 2 * h)  # compile
                t = time.perf_counter()
                tr = nl.run(sched, dur)
                res[s]["seconds"].append(round(time.perf_counter() - t, 2))
                res[s]["newton_iterations"] = int(tr.newton_iterations[1:].sum())
                res[s]["refactorizations"] = int(tr.refactorizations)
                res[s]["substep_retries"] = int(tr.substep_retries)
                markers[s] = tr.markers
                print(f"{name} | {s}: {res[s]['seconds'][-1]:.1f} s, {res[s]['newton_iterations']} iterations, "
                      f"{res[s]['refactorizations']} refactorizations", flush=True)
        m0, m1 = markers.values()
        case = {"case": name, "dt_s": h, "duration_s": dur, "solvers": res,
                "max_marker_difference_m": float(np.abs(m0 - m1).max()),
                "largest_marker_motion_m": float(np.abs(m1 - m1[0]).max())}
        s0, s1 = (float(np.median(res[s]["seconds"])) for s in solvers)
        case["speedup_median"] = round(s0 / s1, 3)
        print(f"{name}: speed-up {case['speedup_median']:.2f}x (medians), markers differ by "
              f"{case['max_marker_difference_m'] * 1e3:.4f} mm of {case['largest_marker_motion_m'] * 1e3:.1f} mm motion",
              flush=True)
        out["cases"].append(case)
    if args.out:
        Path(args.out).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
