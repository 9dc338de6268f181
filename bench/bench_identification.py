"""Identification benchmarks (issue 6): a 5 s, 120 Hz fit of alpha, beta, E and the cost of one gradient.

    python bench/bench_identification.py [--mesh coarse|paper] [--skip-full]

The recording is the tests' synthetic session (three cavities, multi-step, 0.2 mm noise, 2 % gaps, rotated and
shifted mocap frame, 0.05 s clock offset, log at 50 Hz; simulated by the full-order trapezoidal model at 2 ms).
The fit starts from alpha, beta x 2.5 and E x 2 and estimates frame and offset itself (the CLI default).
Side by side, per evaluation of the loss's simulation at dt = 10 ms: the reduced model the fit uses (exact
discretization) and the full-order linearized trapezoidal rollout (the previous default), forward and
forward + adjoint (value_and_grad w.r.t. alpha, beta, E).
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
TRUTH = {"alpha": 0.6, "beta": 0.006, "young_modulus": 4.5e5}
START = {"alpha": 1.5, "beta": 0.015, "young_modulus": 9e5}


def _best(f, n=3):
    import jax

    jax.block_until_ready(f())
    ts = []
    for _ in range(n):
        t = time.perf_counter()
        jax.block_until_ready(f())
        ts.append(time.perf_counter() - t)
    return min(ts)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mesh", default="coarse", choices=["coarse", "paper"])
    ap.add_argument("--skip-full", action="store_true", help="skip the full-order per-evaluation baseline")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    import jax
    import jax.numpy as jnp
    import numpy as np

    import identification as idn
    import softjax as sj

    robot = sj.load_robot(ROOT / "meshes" / f"arm_{a.mesh}.toml")
    model = sj.FEModel.from_robot(robot)
    names = model.cavity_names
    t = np.array([0.0, 0.4, 1.6, 2.8, 4.0])
    sched = sj.PressureSchedule.from_dict(t, {names[0]: [30e3, 0, 0, 20e3, 0], names[5]: [0, 0, 25e3, 0, 0],
                                              names[10]: [0, 30e3, 0, 0, 30e3]}, names)
    print(f"arm_{a.mesh}: {model.n} free DOFs, {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} cores, jax {jax.__version__} on {jax.devices()[0].platform}", flush=True)
    t0 = time.perf_counter()
    rec, log = idn.synthesize_recording(model, sched, 5.0, frame_offset=(2, -1, 3, 5, -3, 10), time_offset=0.05,
                                        parameters=TRUTH, dt=2e-3)
    out = {"mesh": a.mesh, "n": model.n, "record_s": time.perf_counter() - t0}
    t0 = time.perf_counter()
    res = idn.fit_parameters(model, [idn.Recording(rec, log, "bench")], initial=START, progress=False, max_iter=80)
    out["fit_s"] = time.perf_counter() - t0
    out["fit"] = {"iterations": res.iterations, "converged": res.converged, "rounds": len(res.rounds),
                  "timings_s": res.timings, "reduction_check_m": res.reduction_check_m,
                  "errors_percent": {k: 100 * (res.values[k] / TRUTH[k] - 1) for k in TRUTH},
                  "error_over_sigma": {k: (res.values[k] - TRUTH[k]) / res.std[k] for k in TRUTH},
                  "zeta1_error_percent": 100 * (res.damping_ratio_mode1 / float(
                      sj.modal_damping_ratios([res.frequency_mode1_hz], TRUTH["alpha"], TRUTH["beta"])[0]) - 1)}
    print(f"fit alpha, beta, E + frame + offset: {out['fit_s']:.1f} s, {res.iterations} iterations, "
          f"{len(res.rounds)} basis rounds; errors " + ", ".join(
              f"{k} {v:+.2f} % ({out['fit']['error_over_sigma'][k]:+.2f} sigma)"
              for k, v in out["fit"]["errors_percent"].items()) + f"; zeta1 {out['fit']['zeta1_error_percent']:+.2f} %",
          flush=True)
    print("  phases: " + ", ".join(f"{k} {v:.1f} s" for k, v in res.timings.items()), flush=True)

    # ---- per evaluation: reduced (the fit's) vs full-order trapezoidal, forward and forward + adjoint
    dt = 0.01
    T = int(np.ceil((5.0 + 0.5) / dt))
    Z = jnp.asarray(log.sample(np.arange(T + 1) * dt))
    p = sj.RolloutParams(TRUTH["young_modulus"], robot.poisson_ratio, robot.density, TRUTH["alpha"], TRUTH["beta"])
    target = jnp.zeros((T + 1, len(model.marker_names), 3))
    sims = {"reduced (exact ZOH, 16 modes + static shapes)": sj.ReducedRollout(model, dt, reference=p)}
    if not a.skip_full:
        sims["full-order trapezoidal"] = sj.LinearRollout(model, dt)
    rows = {}
    for label, ro in sims.items():
        def loss(th, ro=ro):
            q = p._replace(young_modulus=p.young_modulus * jnp.exp(th[0]), alpha=p.alpha * jnp.exp(th[1]),
                           beta=p.beta * jnp.exp(th[2]))
            return jnp.sum((ro(q, Z) - target) ** 2)

        fwd = jax.jit(loss)
        vg = jax.jit(jax.value_and_grad(loss))
        th = jnp.zeros(3)
        # a new E each call (q0(E) is re-solved, warm-started, as in a fit) for both
        k = [0]

        def call(f):
            k[0] += 1
            return f(th + 1e-3 * k[0])

        tf = _best(lambda: call(fwd))
        tg = _best(lambda: call(vg))
        rows[label] = {"forward_s": tf, "gradient_s": tg, "ratio": tg / tf}
        print(f"  {label:48s} forward {tf * 1e3:8.1f} ms   forward+adjoint {tg * 1e3:8.1f} ms   "
              f"gradient/forward {tg / tf:.2f}x", flush=True)
    out["per_evaluation"] = rows
    if len(rows) == 2:
        (ka, ra), (kb, rb) = rows.items()
        print(f"  full-order / reduced per gradient: {rb['gradient_s'] / ra['gradient_s']:.1f}x")
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1, default=float))


if __name__ == "__main__":
    main()
