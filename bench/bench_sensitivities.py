"""Derivatives of the nonlinear simulation in (alpha, beta, E) (issue 18): the tangent-linear sensitivities of
:meth:`softjax.NonlinearSimulator.run` vs forward differences (the corrected fit's previous method), side by side.

    python bench/bench_sensitivities.py [--mesh coarse|paper] [--duration 1.0]

On the shipped arm under the large-motion designed schedule (80 % of max_pressure, resonant sines at the first
two modes; ``identification.design.design_experiment``), trapezoidal at 1/480 s (the corrected fit's default
dt / 4 at 120 Hz), for ``--duration`` s: the plain run, the run with the three sensitivities, and three forward
differences (step 3e-3 in log p, the default tolerances). Accuracy: rms of each column's error against central
differences (step 1e-4) of runs converged to rtol 1e-10, relative to the column's rms.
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
NAMES = ("alpha", "beta", "young_modulus")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mesh", default="coarse", choices=["coarse", "paper"])
    ap.add_argument("--duration", type=float, default=1.0)
    ap.add_argument("--rtol", type=float, default=None, help="sensitivity_rtol (default: the simulator's)")
    ap.add_argument("--json", default=None, help="write the results here")
    args = ap.parse_args()
    import numpy as np

    import softjax as sj
    from identification.design import design_experiment

    robot = sj.load_robot(ROOT / "meshes" / f"arm_{args.mesh}.toml")
    model = sj.FEModel.from_robot(robot)
    sched = design_experiment(model, 5.0, amplitude_fraction=0.8, valve_bandwidth_hz=15.0).schedule
    p0 = {"alpha": robot.rayleigh_alpha, "beta": robot.rayleigh_beta, "young_modulus": robot.young_modulus}
    dt = 1 / 480

    def run(p, sens=None, **kw):
        mat = sj.Material(p["young_modulus"], robot.poisson_ratio, robot.density)
        nl = sj.NonlinearSimulator(model, dt, material=mat, alpha=p["alpha"], beta=p["beta"], **kw)
        if args.rtol:
            nl.sensitivity_rtol = args.rtol
        t = time.perf_counter()
        tr = nl.run(sched, args.duration, sensitivities=sens)
        return tr, time.perf_counter() - t

    run(p0, NAMES)  # compile the sensitivity products
    plain, t_plain = run(p0)
    sens_rtol = args.rtol or sj.NonlinearSimulator.SENSITIVITY_RTOL
    sens, t_sens = run(p0, NAMES)
    fd, t_fd = [], 0.0
    for k in NAMES:
        tr, t = run(dict(p0, **{k: p0[k] * np.exp(3e-3)}))
        fd.append((tr.markers - plain.markers) / 3e-3)
        t_fd += t
    err_s, err_f = {}, {}
    for j, k in enumerate(NAMES):
        up = run(dict(p0, **{k: p0[k] * np.exp(1e-4)}), rtol=1e-10, utol=0)[0].markers
        dn = run(dict(p0, **{k: p0[k] * np.exp(-1e-4)}), rtol=1e-10, utol=0)[0].markers
        ref = (up - dn) / 2e-4
        rms = float(np.sqrt(np.mean(ref ** 2)))
        err_s[k] = float(np.sqrt(np.mean((sens.marker_sensitivities[..., j] - ref) ** 2))) / rms
        err_f[k] = float(np.sqrt(np.mean((fd[j] - ref) ** 2))) / rms
    out = {"machine": f"{platform.node()} {os.cpu_count()} cores", "mesh": args.mesh, "dofs": model.n,
           "sensitivity_rtol": sens_rtol,
           "duration_s": args.duration, "steps": len(plain.times) - 1, "plain_s": t_plain,
           "sensitivities_s": t_sens, "forward_differences_s": t_fd,
           "newton_iterations_per_step": float(plain.newton_iterations[1:].mean()),
           "sensitivity_iterations_per_step": float(sens.sensitivity_iterations[1:].mean()),
           "relative_rms_error_sensitivities": err_s, "relative_rms_error_forward_differences": err_f}
    print(f"arm_{args.mesh} ({model.n} DOFs), {args.duration:g} s at dt = {dt * 1e3:.3f} ms ({out['steps']} steps), "
          f"sensitivity_rtol {sens_rtol:g}")
    print(f"  plain run                      {t_plain:7.1f} s ({out['newton_iterations_per_step']:.2f} Newton "
          "iterations per step)")
    print(f"  run with the 3 sensitivities   {t_sens:7.1f} s ({out['sensitivity_iterations_per_step']:.2f} CG "
          f"iterations per step): plain + {t_sens - t_plain:.1f} s")
    print(f"  3 forward-difference runs      {t_fd:7.1f} s")
    for k in NAMES:
        print(f"  {k:14s} relative rms error: sensitivities {err_s[k]:.1e}, forward differences {err_f[k]:.1e}")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
