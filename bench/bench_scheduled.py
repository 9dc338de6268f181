"""Gain-scheduled control benchmarks (issue 17).

    python bench/bench_scheduled.py [--mesh paper|coarse] [--points 11] [--out results.json]

Synthesis of the scheduled family (:func:`softjax.control.synthesize_scheduled`, the points ``softjax reproduce``
uses: rest, two on the way to the curled pose, the rest on the circle task) point by point: equilibrium,
linearization, 5 lowest modes, ROM, certified gain + observer, the frozen full-order rightmost eigenvalue. Then the
run-time cost of one controller update (observers + schedule weights + blended gain + saturation), the scheduled
controller beside the single-point controller of its rest point (baseline, same run), over 5000 samples of marker
positions along the rest-to-curled path. Goals: synthesis <= 5 min on arm_paper, one update <= 0.2 ms.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
import warnings
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]


def _update_time(ctrl, Y, reps: int = 3):
    """Median over ``reps`` of the mean time (s) of ctrl.control over the samples Y."""
    out = []
    for _ in range(reps):
        ctrl.reset(None, None)
        t = time.perf_counter()
        for k, y in enumerate(Y):
            ctrl.control(0.01 * k, y)
        out.append((time.perf_counter() - t) / len(Y))
    return sorted(out)[len(out) // 2]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--mesh", default="paper")
    ap.add_argument("--points", type=int, default=11)
    ap.add_argument("--out", default=None, help="JSON results")
    a = ap.parse_args()
    warnings.filterwarnings("ignore")
    import numpy as np

    import softjax as sj
    from softjax.control.scheduled import ScheduledController, scheduling_pressures, synthesize_scheduled
    from softjax.pipeline import experiment_settings

    S = experiment_settings(a.mesh)
    res = {"mesh": a.mesh, "points": a.points,
           "machine": f"{platform.node()} {os.cpu_count()} cores, {platform.processor() or platform.machine()}"}
    robot = sj.load_robot(ROOT / "meshes" / f"arm_{a.mesh}.toml")
    model = sj.FEModel.from_robot(robot)
    t = time.perf_counter()
    eq = sj.solve_equilibrium(model)
    lin = sj.linearize(model, eq.u)
    res["rest_linearization_s"] = time.perf_counter() - t
    res["free_dofs"] = lin.n
    t = time.perf_counter()
    Zs = scheduling_pressures(lin, a.points, z_max=robot.max_pressures, curl_fraction=S["curl_fraction"],
                              radius=S["circle_radius"], center_offset=S["circle_center_offset"],
                              n_path=S["schedule_path_points"], model=model, u_rest=eq.u, return_states=True)
    Zs, starts = Zs
    res["points_s"] = time.perf_counter() - t
    t = time.perf_counter()
    sc, _ = synthesize_scheduled(model, Zs, z_max=robot.max_pressures, u_rest=eq.u, starts=starts)
    res["synthesis_s"] = time.perf_counter() - t
    res["per_point"] = sc.point_info
    print(f"arm_{a.mesh} ({lin.n} free DOFs): {a.points} points chosen in {res['points_s']:.1f} s, family "
          f"synthesized in {res['synthesis_s']:.1f} s (" + ", ".join(f"{p['seconds']:.1f}" for p in sc.point_info)
          + " s per point)", flush=True)
    # update cost: marker samples moving from the rest tip to the curled point's tip
    y_rest = np.asarray(lin.markers_q0).reshape(-1, 3)
    y_far = np.asarray(sc.points[min(2, sc.n_points - 1)].y0).reshape(-1, 3)
    s = np.linspace(0, 1, 5000)[:, None, None]
    Y = y_rest[None] + s * (y_far - y_rest)[None]
    single = ScheduledController(points=[sc.points[0]], tips=sc.tips[:1], tip_row=sc.tip_row, gains=sc.gains[:1])
    res["update_single_point_controller_ms"] = 1e3 * _update_time(sc.points[0], Y)
    res["update_scheduled_one_point_ms"] = 1e3 * _update_time(single, Y)
    res["update_scheduled_ms"] = 1e3 * _update_time(sc, Y)
    print(f"one controller update: single-point Controller {res['update_single_point_controller_ms']:.4f} ms, "
          f"ScheduledController with 1 point {res['update_scheduled_one_point_ms']:.4f} ms, with {sc.n_points} points "
          f"{res['update_scheduled_ms']:.4f} ms (goal <= 0.2 ms)")
    if a.out:
        Path(a.out).write_text(json.dumps(res, indent=1, default=float))


if __name__ == "__main__":
    main()
