"""P1 arm_paper vs P2 arm_coarse, side by side in one run (issue 16): accuracy per second.

    python bench/bench_p2.py [--repeat 3] [--json out.json]

For each discretization: model setup, compile, one Newton iteration (force + tangent + CHOLMOD factorization +
solve), a converged equilibrium under gravity, a linearized time step (trapezoidal, factorized once) and a
nonlinear time step (modified Newton, the tangent refreshed as the simulator does) under a 100 kPa step on
cavity_1. arm_coarse runs with pressure_gain = 1 (the shipped 2.28 compensates P1 locking and faceting, see
docs/mesh_convergence.md); the errors against the converged answer come from that study.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

import softjax as sj  # noqa: E402,I001  (before jax: softjax's default for closed-over arrays)
import jax  # noqa: E402
import numpy as np  # noqa: E402

from bench_core import bench_arm  # noqa: E402
from softjax.dynamics import LinearSimulator, NonlinearSimulator  # noqa: E402
from softjax.schedule import PressureSchedule  # noqa: E402


def step_times(mesh: str, element: str, gain: float | None, n_linear: int = 100, n_nonlinear: int = 10) -> dict:
    import dataclasses

    robot = dataclasses.replace(sj.load_robot(ROOT / "meshes" / f"arm_{mesh}.toml"), element=element)
    if gain is not None:
        robot = dataclasses.replace(robot, actuators=tuple(dataclasses.replace(a, pressure_gain=gain)
                                                           for a in robot.actuators))
    model = sj.FEModel.from_robot(robot)
    grav = sj.solve_equilibrium(model)
    lin = sj.linearize(model, grav.u)
    dt = 0.01
    sched = PressureSchedule.from_dict([0.0, 0.005], {"cavity_1": [0.0, 100e3]}, robot.actuator_names)
    out = {}
    def linear_run(steps):
        t = time.perf_counter()
        LinearSimulator(lin, dt).run(sched, steps * dt, progress=False)
        return time.perf_counter() - t

    linear_run(2)  # warm-up
    t10, t110 = linear_run(10), linear_run(110)
    out["linear_setup_s"] = t10 - 10 * (t110 - t10) / 100  # the step matrix's factorization and set-up
    out["linear_step_s"] = (t110 - t10) / 100
    nsim = NonlinearSimulator(model, dt, reference_u=grav.u)
    nsim.run(sched, dt, progress=False)  # compile
    t = time.perf_counter()
    tr = nsim.run(sched, n_nonlinear * dt, progress=False)
    out["nonlinear_step_s"] = (time.perf_counter() - t) / n_nonlinear
    out["nonlinear_tip_after_m"] = float(np.linalg.norm(tr.markers[-1, model.tip_index] - tr.markers[0, model.tip_index]))
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    import scipy

    info = {"machine": f"{platform.node()} {platform.machine()} {os.cpu_count()} cores",
            "python": platform.python_version(), "jax": jax.__version__, "numpy": np.__version__,
            "scipy": scipy.__version__, "cholmod": sj.HAVE_CHOLMOD}
    cases = [("paper", "P1", None), ("coarse", "P2", 1.0)]
    results = []
    for mesh, el, gain in cases:
        r = bench_arm(mesh, a.repeat, element=el, pressure_gain=gain)
        r.update(step_times(mesh, el, gain))
        results.append(r)
        print(json.dumps(r), flush=True)
    print()
    keys = ["free_dofs", "nnz", "model_setup_s", "jit_compile_s", "first_equilibrium_s", "tangent_total_s",
            "factorization_s", "solve_s", "newton_iteration_s", "equilibrium_gravity_s", "linear_setup_s",
            "linear_step_s", "nonlinear_step_s"]
    print(f"{'':28s}" + "".join(f"{r['mesh'] + ' ' + r['element']:>16s}" for r in results))
    for k in keys:
        print(f"{k:28s}" + "".join(f"{r[k]:16.4g}" for r in results))
    if a.json:
        Path(a.json).write_text(json.dumps({"info": info, "results": results}, indent=1))


if __name__ == "__main__":
    main()
