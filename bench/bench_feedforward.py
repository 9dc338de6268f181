"""Feedforward benchmarks (issue 17): the circle task's pressure schedule, quasi-static (inverse statics at every
reference sample — the baseline) vs dynamic (bounded reduced inverse dynamics with the full-order static
correction, :mod:`softjax.control.feedforward`), for the single-point and the scheduled controllers of a
``softjax reproduce`` output, side by side in one run.

    python bench/bench_feedforward.py REPORT_DIR [--out results.json]

Also: the feedforward model's own tracking error for an exact solve of a reachable 1 Hz reference (round-off).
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


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("report", help="a softjax reproduce output directory (lin.npz, ctrl.npz, ctrl_scheduled.npz)")
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    warnings.filterwarnings("ignore")
    import numpy as np

    from softjax import experiments as X
    from softjax.control import load_controller
    from softjax.control.feedforward import inverse_dynamics
    from softjax.linearize import load_linearization
    from softjax.pipeline import experiment_settings

    rep = Path(a.report)
    lin = load_linearization(rep / "lin.npz")
    single, sched = load_controller(rep / "ctrl.npz"), load_controller(rep / "ctrl_scheduled.npz")
    S = experiment_settings("coarse")
    i = X._tip_index(lin)
    tip0 = np.asarray(lin.markers_q0).reshape(-1, 3)[i]
    d = X.curl_direction(lin, z_max=single.z_max)
    c = tip0 + S["circle_center_offset"] * np.array([d[0], d[1], 0.0])
    phi0, period = np.arctan2(-d[1], -d[0]), S["circle_period"]
    tg = np.arange(0.0, period * (S["circle_periods"] + 1) + 0.005, min(0.05, period / 40))
    s = np.clip(tg / period, 0, 1)
    s = s * s * (3 - 2 * s)
    ph = phi0 + 2 * np.pi * tg / period
    P = tip0[None] + s[:, None] * (c[None] + S["circle_radius"] * np.stack([np.cos(ph), np.sin(ph), 0 * tg], 1)
                                   - tip0[None])
    res = {"machine": f"{platform.node()} {os.cpu_count()} cores, {platform.processor() or platform.machine()}",
           "samples": len(tg), "free_dofs": lin.n, "scheduled_points": sched.n_points}
    G = lin.static_gain()
    t = time.perf_counter()
    for p in P:
        X.inverse_statics(lin, p, z_max=single.z_max, axes=(0, 1))
    res["single_quasi_static_s"] = time.perf_counter() - t
    t = time.perf_counter()
    single.dynamic_feedforward(tg, P, static_gain=G)
    res["single_dynamic_s"] = time.perf_counter() - t
    t = time.perf_counter()
    sched.quasi_static(P)
    res["scheduled_quasi_static_s"] = time.perf_counter() - t
    t = time.perf_counter()
    _, _, info = sched.dynamic_feedforward(tg, P)
    res["scheduled_dynamic_s"] = time.perf_counter() - t
    res["scheduled_dynamic_points_used"] = info["points_used"]
    # exact mode on a reachable fast reference (4 mm, 1 Hz): the model's own tracking error
    t1 = np.arange(0.0, 2.0 + 0.025, 0.05)
    s1 = np.clip(t1, 0, 1)
    s1 = s1 * s1 * (3 - 2 * s1)
    P1 = tip0[None, :2] + s1[:, None] * 0.004 * np.stack([np.cos(2 * np.pi * t1) - 1, np.sin(2 * np.pi * t1)], 1)
    t = time.perf_counter()
    _, inf1 = inverse_dynamics(single.rom, t1, P1, z_max=single.z_max, rows=[3 * i, 3 * i + 1], static_gain=G,
                               exact=True)
    res["exact_1hz_s"] = time.perf_counter() - t
    res["exact_1hz_model_error_m"] = inf1["max_error_m"]
    print(f"circle feedforward, {len(tg)} samples (arm, {lin.n} free DOFs): single point quasi-static "
          f"{res['single_quasi_static_s']:.2f} s, dynamic {res['single_dynamic_s']:.2f} s; scheduled "
          f"({sched.n_points} points, {info['points_used']} used) quasi-static {res['scheduled_quasi_static_s']:.2f} s, "
          f"dynamic {res['scheduled_dynamic_s']:.2f} s; exact solve of a 1 Hz reference {res['exact_1hz_s']:.2f} s, "
          f"model error {res['exact_1hz_model_error_m']:.1e} m ({inf1['mode']})")
    if a.out:
        Path(a.out).write_text(json.dumps(res, indent=1, default=float))


if __name__ == "__main__":
    main()
