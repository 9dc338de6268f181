"""Nonlinear full-order step rate in the paper's regime: the open-loop step to the curled pose (the experiments'
hardest nonlinear run), side by side with the previous small-motion setting in the same process.

    python bench/bench_regime.py [--mesh paper] [--steps 100]

"curling": the shipped TOML (Dragon Skin 30, 200 kPa), the curled pose's pressures (6 cavities at
max_pressure) stepped at t = 0 from the rest equilibrium. "previous": the shipped arm before the calibration
(E = 450 kPa, rho = 1070, alpha = 0.6, beta = 0.006, no pressure gain) with the old benchmark step (cavity_1 40 kPa
+ cavity_6 30 kPa, a 4-12 mm tip motion). Reports steps/s, Newton iterations and refactorizations per step.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]


def run(mesh, steps, setting):
    import numpy as np

    import softjax as sj
    from softjax import experiments as X

    robot = sj.load_robot(ROOT / "meshes" / f"arm_{mesh}.toml")
    if setting == "previous":
        robot = robot.replace(young_modulus=4.5e5, density=1070.0, rayleigh_alpha=0.6, rayleigh_beta=0.006,
                              actuators=tuple(dataclasses.replace(a, pressure_gain=1.0, max_pressure=40e3)
                                              for a in robot.actuators))
    model = sj.FEModel.from_robot(robot)
    rest = sj.solve_equilibrium(model)
    if setting == "previous":
        z = np.zeros(model.m)
        z[0], z[5] = 40e3, 30e3
    else:
        lin = sj.linearize(model, rest.u, np.zeros(model.m))
        z = X.curled_pressures(lin, z_max=robot.max_pressures, fraction=1.0)
    sim = sj.NonlinearSimulator(model, 0.01, reference_u=rest.u)
    t = time.perf_counter()
    tr = sim.run(sj.PressureSchedule.constant(z, model.cavity_names), steps * 0.01, u0=rest.u)
    sec = time.perf_counter() - t
    tip = model.marker_names.index("tip")
    return {"setting": setting, "steps_per_s": steps / sec, "seconds": sec,
            "newton_per_step": float(np.mean(tr.newton_iterations[1:])),
            "newton_max": int(np.max(tr.newton_iterations)),
            "refactorizations_per_step": tr.refactorizations / steps, "substep_retries": int(tr.substep_retries),
            "tip_motion_m": float(np.linalg.norm(tr.markers[-1, tip] - tr.markers[0, tip])),
            "max_pressure_pa": float(z.max())}


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--mesh", default="paper", choices=("coarse", "paper"))
    p.add_argument("--steps", type=int, default=800)
    p.add_argument("--out", default=None, help="JSON file")
    a = p.parse_args()
    res = {"mesh": a.mesh, "steps": a.steps, "machine": platform.processor() or platform.machine(),
           "cpus": os.cpu_count(), "runs": [run(a.mesh, a.steps, s) for s in ("curling", "previous")]}
    for r in res["runs"]:
        print(f"{r['setting']:9s} {r['steps_per_s']:6.2f} steps/s   Newton {r['newton_per_step']:.2f}/step (max "
              f"{r['newton_max']})   refactorizations {r['refactorizations_per_step']:.2f}/step   substep retries "
              f"{r['substep_retries']}   tip moved {r['tip_motion_m'] * 1e3:.1f} mm in {a.steps * 0.01:g} s",
              flush=True)
    if a.out:
        Path(a.out).write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
