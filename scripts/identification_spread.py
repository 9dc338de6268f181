"""Honest uncertainty check: repeat the identification on N noise realisations of one synthetic session and compare
the standard errors the fit reports with the spread of its estimates (issue: within 30 %).

    python scripts/identification_spread.py [--mesh coarse] [--n 20] [--duration 4] [--schedule design|steps]
                                            [--out docs/identification_spread_coarse.json]

The session: the schedule from ``identification.design_experiment`` (or plain steps), the shipped TOML's
parameters as the truth, 0.2 mm marker noise, 2 % gaps, mocap frame 2/-1/3 deg + 5/-3/10 mm, clock +0.05 s, the
linear full-order model at 2 ms (small motions: the fit's model is exact there up to its time discretization). Each
fit starts x2.5 / x2 off (alpha, beta / E) and estimates frame and offset. Results are appended to ``--out`` after
every fit: a rerun continues where it stopped.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--mesh", default="coarse", choices=["coarse", "paper"])
    ap.add_argument("--n", type=int, default=20)
    ap.add_argument("--duration", type=float, default=4.0)
    ap.add_argument("--schedule", default="design", choices=["design", "steps"])
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    import numpy as np

    import identification as idn
    import softjax as sj
    from identification.design import step_schedule

    out = Path(a.out or ROOT / "docs" / f"identification_spread_{a.mesh}_{a.schedule}.json")
    robot = sj.load_robot(ROOT / "meshes" / f"arm_{a.mesh}.toml")
    model = sj.FEModel.from_robot(robot)
    truth = {"alpha": robot.rayleigh_alpha, "beta": robot.rayleigh_beta, "young_modulus": robot.young_modulus}
    start = {"alpha": 2.5 * truth["alpha"], "beta": 2.5 * truth["beta"], "young_modulus": 2.0 * truth["young_modulus"]}
    if a.schedule == "design":
        d = idn.design_experiment(model, a.duration)
        sched, name, predicted = d.schedule, d.name, d.predicted
    else:
        sched = step_schedule(model, a.duration, amplitude=0.1 * float(np.min(robot.max_pressures)))
        name = "steps"
        predicted = idn.predicted_uncertainty(model, sched, a.duration)
    state = json.loads(out.read_text()) if out.exists() else {"runs": []}
    state.update(mesh=a.mesh, schedule=name, duration_s=a.duration, truth=truth, start=start, predicted=predicted)
    for seed in range(len(state["runs"]), a.n):
        t = time.perf_counter()
        rec, log = idn.synthesize_recording(model, sched, a.duration, frame_offset=(2, -1, 3, 5, -3, 10),
                                            time_offset=0.05, dt=2e-3, seed=seed)
        res = idn.fit_parameters(model, [idn.Recording(rec, log, f"seed {seed}")], initial=start, progress=False,
                                 max_iter=80)
        state["runs"].append({"seed": seed, "values": {k: res.values[k] for k in truth},
                              "std": {k: res.std[k] for k in truth}, "converged": res.converged,
                              "iterations": res.iterations, "seconds": time.perf_counter() - t})
        out.write_text(json.dumps(state, indent=1))
        print(f"seed {seed}: " + ", ".join(f"{k} {res.values[k]:.5g} +- {res.std[k]:.2g}" for k in truth)
              + f" ({time.perf_counter() - t:.0f} s)", flush=True)
    runs = state["runs"]
    rows = []
    for k in truth:
        v = np.array([r["values"][k] for r in runs])
        s = np.array([r["std"][k] for r in runs])
        spread = float(np.std(v, ddof=1))
        rows.append((k, float(np.mean(v)), spread, float(np.mean(s)), float(np.mean(s)) / spread,
                     float(np.mean(np.abs(v - truth[k]) <= 3 * s))))
    state["summary"] = [dict(zip(("parameter", "mean", "spread", "mean_reported_std", "ratio", "within_3sigma"), r))
                        for r in rows]
    out.write_text(json.dumps(state, indent=1))
    print(f"{len(runs)} fits, schedule {name}, {a.duration:g} s on arm_{a.mesh}; truth {truth}")
    print("| parameter | mean estimate | spread (std over fits) | mean reported std | ratio | within 3 std |")
    print("|---|---|---|---|---|---|")
    for k, m, sp, s, r, w in rows:
        print(f"| {k} | {m:.5g} | {sp:.3g} | {s:.3g} | {r:.2f} | {100 * w:.0f} % |")


if __name__ == "__main__":
    main()
