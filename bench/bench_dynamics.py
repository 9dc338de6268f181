"""Dynamics benchmarks (issue 3): step rates of the full-order models, gradient cost, backward memory.

    python bench/bench_dynamics.py [--mesh paper] [--steps 200] [--grad-steps 500] [--only-rates | --only-gradient]

Baseline for the nonlinear step rate: the paper's SOFA run, 1.5 frames/s on an Intel i7 for 11,810 nodes
(Remark 1; SOFA is not installed here, so that number is quoted, not re-measured).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]

sys.path.insert(0, str(ROOT / "bench"))
from _common import vm_hwm_mb as _vm_hwm_mb  # noqa: E402


def _arm(mesh):
    import softjax as sj

    robot = sj.load_robot(ROOT / "meshes" / f"arm_{mesh}.toml")
    model = sj.FEModel.from_robot(robot)
    return sj, robot, model


def step_rates(mesh, steps):
    import numpy as np

    sj, robot, model = _arm(mesh)
    eq = sj.solve_equilibrium(model)
    lin = sj.linearize(model, eq.u)
    sched = sj.PressureSchedule.from_dict([0.0, 0.05], {"cavity_1": [0.0, 40e3], "cavity_6": [0.0, 30e3]},
                                          robot.actuator_names)
    out = {"mesh": mesh, "free_dofs": model.n, "dt": 0.01}
    for integ in ("trapezoidal", "backward-euler"):
        sim = sj.LinearSimulator(lin, 0.01, integ)
        # baseline: the generic step (two SpMVs D vs, K ds + one solve) vs the Rayleigh one-SpMV step
        # three timed runs each, alternating, the median reported (the VM's timings scatter by +-10 %)
        r_fast, r_gen = [], []
        sim.run(sched, 0.1)
        for _ in range(3):
            sim._rayleigh = False
            tr0 = sim.run(sched, steps * 0.01)
            r_gen.append(steps / tr0.seconds)
            sim._rayleigh = None
            tr = sim.run(sched, steps * 0.01)
            r_fast.append(steps / tr.seconds)
        out[f"linear_{integ}_steps_per_s"] = float(np.median(r_fast))
        out[f"linear_{integ}_steps_per_s_runs"] = [round(r, 1) for r in r_fast]
        out[f"linear_{integ}_generic_steps_per_s"] = float(np.median(r_gen))
        out[f"linear_{integ}_max_marker_diff_m"] = float(np.abs(tr.markers - tr0.markers).max())
    n = max(20, steps // 2)
    for integ in ("trapezoidal", "backward-euler"):
        # reference: tight tolerance (rtol 1e-9, no displacement-correction test), same integrator
        ref = sj.NonlinearSimulator(model, 0.01, integ, reference_u=eq.u, rtol=1e-9, utol=0.0)
        tref = ref.run(sched, n * 0.01, u0=eq.u)
        sim = sj.NonlinearSimulator(model, 0.01, integ, reference_u=eq.u)
        sim.run(sched, 0.02, u0=eq.u)
        tr = sim.run(sched, n * 0.01, u0=eq.u)
        out[f"nonlinear_{integ}_steps_per_s"] = n / tr.seconds
        out[f"nonlinear_{integ}_newton_iterations"] = float(tr.newton_iterations[1:].mean())
        out[f"nonlinear_{integ}_refactorizations"] = tr.refactorizations
        out[f"nonlinear_{integ}_tight_steps_per_s"] = n / tref.seconds
        out[f"nonlinear_{integ}_tight_newton_iterations"] = float(tref.newton_iterations[1:].mean())
        out[f"nonlinear_{integ}_max_marker_err_vs_tight_m"] = float(np.abs(tr.markers - tref.markers).max())
    out["tip_excursion_m"] = float(np.abs(tref.markers[:, -1] - tref.markers[0, -1]).max())
    return out


def gradient_cost(mesh, steps, mode, adjoint="stored"):
    """Run in a subprocess: forward only or forward + gradient; report time and peak RSS."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    sj, robot, model = _arm(mesh)
    ro = sj.LinearRollout(model, 1 / 120, checkpoint=25, adjoint=adjoint)
    p = ro.default_params()
    sched = sj.PressureSchedule.from_dict([0.0, 1.0, 2.5], {"cavity_1": [30e3, 0.0, 20e3], "cavity_7": [0, 20e3, 0]},
                                          robot.actuator_names)
    Z = jnp.asarray(sched.sample(np.arange(steps + 1) / 120))
    target = ro(p, Z) + 1e-3

    def loss(q):
        return jnp.sum((ro(q, Z) - target) ** 2)

    fn = jax.jit(loss) if mode == "forward" else jax.jit(jax.value_and_grad(loss))
    rss0 = _vm_hwm_mb()
    jax.block_until_ready(fn(p))
    ts = []
    for _ in range(3):
        t = time.perf_counter()
        jax.block_until_ready(fn(p))
        ts.append(time.perf_counter() - t)
    rss1 = _vm_hwm_mb()
    return {"mode": mode, "adjoint": adjoint, "steps": steps, "seconds": sorted(ts)[1], "peak_rss_mb": rss1,
            "rss_before_mb": rss0}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--mesh", default="paper")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--grad-steps", type=int, default=500)
    ap.add_argument("--grad-mesh", default=None, help="mesh for the gradient benchmark (default: --mesh)")
    ap.add_argument("--only-gradient", action="store_true", help="skip the step rates")
    ap.add_argument("--only-rates", action="store_true", help="skip the gradient cost")
    ap.add_argument("--_sub", nargs=4, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a._sub:
        print(json.dumps(gradient_cost(a._sub[0], int(a._sub[1]), a._sub[2], a._sub[3])))
        return
    import jax
    import softjax as sj

    info = {"machine": f"{platform.node()} {platform.machine()} {os.cpu_count()} cores", "jax": jax.__version__,
            "cholmod": sj.HAVE_CHOLMOD, "python": platform.python_version()}
    rates = {} if a.only_gradient else step_rates(a.mesh, a.steps)
    gm = a.grad_mesh or a.mesh
    grads = {}
    # each in its own process (peak RSS per mode); the two adjoints side by side: the stored-acceleration reverse
    # sweep (default) and JAX autodiff of the checkpointed scan (chunks of 25 steps recomputed)
    for mode, adj in () if a.only_rates else (("forward", "stored"), ("gradient", "stored"),
                                              ("gradient", "checkpointed")):
        r = subprocess.run([sys.executable, __file__, "--_sub", gm, str(a.grad_steps), mode, adj],
                           capture_output=True, text=True, check=True)
        grads[mode if mode == "forward" else f"gradient_{adj}"] = json.loads(r.stdout.strip().splitlines()[-1])
    result = {"info": info, "rates": rates}
    if grads:
        grads["gradient"] = grads["gradient_stored"]
        result.update(gradient=grads,
                      gradient_over_forward=grads["gradient"]["seconds"] / grads["forward"]["seconds"],
                      checkpointed_gradient_over_forward=grads["gradient_checkpointed"]["seconds"]
                      / grads["forward"]["seconds"])
    print(json.dumps(result, indent=1))
    print()
    if rates:
        print(f"arm_{a.mesh} ({rates['free_dofs']} DOFs), dt = 10 ms:")
        for k, v in rates.items():
            if k.endswith("_per_s"):
                print(f"  {k:48s} {v:8.1f}")
            elif k.endswith("_m"):
                print(f"  {k:48s} {v:8.2e}")
        print(f"  SOFA nonlinear (paper, i7, quoted)          1.5 fps -> "
              f"{rates['nonlinear_trapezoidal_steps_per_s'] / 1.5:.1f}x")
    if not grads:
        return
    gf = grads["forward"]
    print(f"gradient on arm_{gm}, {a.grad_steps} steps at 120 Hz: forward {gf['seconds']:.2f} s, "
          f"peak RSS {gf['peak_rss_mb']:.0f} MB")
    for adj in ("stored", "checkpointed"):
        gg = grads[f"gradient_{adj}"]
        print(f"  forward+gradient, {adj:12s} adjoint: {gg['seconds']:.2f} s "
              f"({gg['seconds'] / gf['seconds']:.2f}x forward), peak RSS {gg['peak_rss_mb']:.0f} MB")


if __name__ == "__main__":
    main()
