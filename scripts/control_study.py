"""Table I and the circle for the single-point and the gain-scheduled controllers on one shipped mesh, without the
rest of ``softjax reproduce`` (no snapshots, no identification): for arm_paper, where a full reproduce takes hours.

    python scripts/control_study.py --mesh paper [--points 11] [--out docs/control_arm_paper.json]

The same settings as reproduce (:func:`softjax.pipeline.experiment_settings`): linearization at rest, the modal ROM
(5 lowest modes), the certified controller, the scheduled family of ``--points`` points, then to rest, to curled and
the circle (dynamic feedforward) on the nonlinear full-order plant for both. Writes the JSON after every run and
resumes from it."""

import argparse
import json
import time
from pathlib import Path

import numpy as np

import softjax as sj
from softjax import control as C
from softjax import experiments as X
from softjax.control.scheduled import scheduling_pressures, synthesize_scheduled
from softjax.pipeline import experiment_settings
from softjax.pipeline._config import shipped_robot_path, task_options
from softjax.rom import reduce_linearization


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mesh", default="paper")
    ap.add_argument("--points", type=int, default=11)
    ap.add_argument("--out", default=None)
    ap.add_argument("--controllers", default="single,scheduled", help="which to run: single, scheduled or both")
    ap.add_argument("--schedule-damping", default="plant", choices=("plant", "point"))
    a = ap.parse_args()
    out = Path(a.out or f"docs/control_arm_{a.mesh}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    res = json.loads(out.read_text()) if out.exists() else {"mesh": a.mesh, "points": a.points, "runs": {}}
    res["schedule_damping"] = a.schedule_damping
    S = experiment_settings(a.mesh)
    robot = sj.load_robot(shipped_robot_path(a.mesh))
    model = sj.FEModel.from_robot(robot)
    zmax = np.broadcast_to(np.asarray(robot.max_pressures, dtype=np.float64), (model.m,))
    t = time.perf_counter()
    eq = sj.solve_equilibrium(model)
    lin = sj.linearize(model, eq.u)
    _, V = sj.lowest_modes(lin.K, lin.M, 5)
    rom = reduce_linearization(lin, V, 10)
    single = C.synthesize(lin, rom, z_max=zmax, verbose=False)
    res["single_synthesis_s"] = time.perf_counter() - t
    t = time.perf_counter()
    Zs = scheduling_pressures(lin, a.points, z_max=zmax, curl_fraction=S["curl_fraction"], radius=S["circle_radius"],
                              center_offset=S["circle_center_offset"], n_path=S["schedule_path_points"], model=model,
                              u_rest=eq.u, return_states=True)
    Zs, starts = Zs
    res["points_s"] = time.perf_counter() - t
    t = time.perf_counter()
    sched, _ = synthesize_scheduled(model, Zs, z_max=zmax, u_rest=eq.u, verbose=True, damping=a.schedule_damping,
                                    starts=starts)
    res["scheduled_synthesis_s"] = time.perf_counter() - t
    res["scheduled_points"] = sched.point_info
    print(f"arm_{a.mesh}: {lin.n} free DOFs; single controller {res['single_synthesis_s']:.0f} s, points "
          f"{res['points_s']:.0f} s, family {res['scheduled_synthesis_s']:.0f} s", flush=True)
    open_loops = {}
    for label, ctrl in (("single", single), ("scheduled", sched)):
        if label not in a.controllers.split(","):
            continue
        for task in X.TASKS:
            key = f"{label}_{task}"
            if key in res["runs"]:
                continue
            kw = dict(task_options(S)[task])
            if task != "circle" and task in open_loops:
                kw["open_loop"] = open_loops[task]
            t = time.perf_counter()
            r = X.run_experiment(lin, ctrl, task, "nonlinear", model=model, material=robot.material, **kw)
            open_loops[task] = r.open_trajectory
            res["runs"][key] = {**r.metrics, "seconds": time.perf_counter() - t}
            m = r.metrics
            print(f"{key}: ITAE {m['improvement_percent']['itae']:.1f} %, settling "
                  f"{m['improvement_percent']['settling_time']}, max error {m['open_loop']['max_error_m'] * 1e3:.2f} "
                  f"-> {m['closed_loop']['max_error_m'] * 1e3:.2f} mm ({time.perf_counter() - t:.0f} s)", flush=True)
            out.write_text(json.dumps(res, indent=1, default=float))
    out.write_text(json.dumps(res, indent=1, default=float))
    print("wrote", out)


if __name__ == "__main__":
    main()
