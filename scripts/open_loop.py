"""Open-loop arm experiments like the paper's Figs. 4-5, on the full-order nonlinear model.

  (a) release: start at the equilibrium under the "curled" pressures (one cavity per segment on the same
      side at max pressure), drop all pressures to 0 at t = 0, the arm swings back to hanging straight;
  (b) step: start hanging straight, step to the curled pressures at t = 0.

    python scripts/open_loop.py [--mesh coarse|paper] [--duration 5] [--dt 0.01] [--out report/open_loop]

Writes tip x, y, z plots (PNG), marker CSVs and a JSON summary (settling times, overshoot).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

import softjax as sj
from softjax.pipeline import shipped_robot_path


def settling_time(t, y, final, band=0.03):
    """3 % settling time: last time |y - final| exceeds band * |initial - final| (per the paper's Table I)."""
    err = np.linalg.norm(y - final, axis=1)
    thr = band * max(np.linalg.norm(y[0] - final), 1e-12)
    out = np.where(err > thr)[0]
    return float(t[out[-1] + 1]) if len(out) and out[-1] + 1 < len(t) else (0.0 if not len(out) else float("nan"))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--mesh", default="coarse")
    ap.add_argument("--duration", type=float, default=5.0)
    ap.add_argument("--dt", type=float, default=0.01)
    ap.add_argument("--integrator", default="trapezoidal")
    ap.add_argument("--out", default="report/open_loop")
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    robot = sj.load_robot(shipped_robot_path(a.mesh))
    model = sj.FEModel.from_robot(robot)
    names = robot.actuator_names
    curl = np.zeros(model.m)
    for c in ("cavity_1", "cavity_5", "cavity_9"):
        curl[names.index(c)] = robot.actuators[names.index(c)].max_pressure
    rest = sj.solve_equilibrium(model)
    curled = sj.solve_equilibrium(model, None, curl, u0=rest.u)
    sim = sj.NonlinearSimulator(model, a.dt, a.integrator, reference_u=rest.u)
    summary = {"mesh": a.mesh, "dt": a.dt, "integrator": a.integrator, "curl_pressures_pa": curl.tolist()}
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    for task, (z_sched, u_start, final) in {
        "release": (np.zeros(model.m), curled.u, rest.u),
        "step": (curl, rest.u, curled.u),
    }.items():
        sched = sj.PressureSchedule.constant(z_sched, names)
        t0 = time.perf_counter()
        tr = sim.run(sched, a.duration, u0=u_start, progress=True)
        secs = time.perf_counter() - t0
        tr.to_csv(out / f"{task}.csv")
        tip_final = np.asarray(model.marker_positions(final))[-1]
        tip = tr.tip
        ts = settling_time(tr.times, tip, tip_final)
        summary[task] = {
            "seconds": secs, "steps_per_s": (len(tr.times) - 1) / secs,
            "mean_newton_iterations": float(tr.newton_iterations[1:].mean()),
            "tip_start_mm": (tip[0] * 1e3).tolist(), "tip_final_target_mm": (tip_final * 1e3).tolist(),
            "max_excursion_mm": float(np.linalg.norm(tip - tip_final, axis=1).max() * 1e3),
            "settling_time_3pct_s": ts,
        }
        fig, ax = plt.subplots(figsize=(7, 3.6))
        for k, (c, col) in enumerate(zip("xyz", ["tab:red", "tab:blue", "gold"])):
            ax.plot(tr.times, (tip[:, k] - tip_final[k]) * 1e3, color=col, label=f"tip {c} − final")
        ax.set_xlabel("time (s)")
        ax.set_ylabel("tip position relative to final (mm)")
        title = ("release from the curled pose to rest" if task == "release" else "step from rest to the curled pose")
        ax.set_title(f"Open loop, {title} (arm_{a.mesh}, nonlinear FEM, {a.integrator} dt={a.dt:g} s)", fontsize=9)
        ax.axvline(ts, color="gray", ls=":", lw=1)
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(out / f"open_loop_{task}.png", dpi=130)
        plt.close(fig)
        print(task, json.dumps(summary[task]))
    (out / "open_loop.json").write_text(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
