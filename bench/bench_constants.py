"""The mesh arrays as compiled constants vs as arguments of the compiled programs, side by side (issue 16).

    python bench/bench_constants.py [--meshes coarse:P1,coarse:P2] [--repeat 2] [--json out.json]

JAX 0.10 copies every array a jitted function closes over (the mesh's element DOFs, shape gradients, the
sparse pattern's scatter indices) into the compiled program as a constant, once per program; with
``JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS=true`` (JAX's announced future default, which ``import softjax`` sets when
JAX is not imported yet) they are passed to it as arguments instead. Each case runs in a fresh process, the two
settings alternating, ``--repeat`` times: model setup, the first call (compile) and the time per call of the
energy and force and of the tangent values, the first (compiles the Newton program) and a warm equilibrium under
gravity, 0.1 s of nonlinear dynamics at 2.5 ms after a 100 kPa step on cavity_1, and the process's peak RSS.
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

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

from _common import vm_hwm_mb  # noqa: E402


def child(mesh: str, element: str) -> dict:
    import dataclasses

    import jax
    import numpy as np

    import softjax as sj
    from softjax.dynamics import NonlinearSimulator
    from softjax.schedule import PressureSchedule

    out = {"hoisted": bool(jax.config.jax_use_simplified_jaxpr_constants)}
    robot = dataclasses.replace(sj.load_robot(ROOT / "meshes" / f"arm_{mesh}.toml"), element=element)
    t = time.perf_counter()
    model = sj.FEModel.from_robot(robot)
    out["setup_s"] = time.perf_counter() - t
    mat, z, g = robot.material, np.zeros(model.m), np.array([0.0, 0.0, -9.81])
    u = model.zero()

    def timed(f, n):
        t = time.perf_counter()
        jax.block_until_ready(f())
        first = time.perf_counter() - t
        t = time.perf_counter()
        for _ in range(n):
            jax.block_until_ready(f())
        return first, (time.perf_counter() - t) / n

    out["force_first_s"], out["force_s"] = timed(lambda: model.energy_and_residual(u, mat, z, g), 20)
    out["tangent_first_s"], out["tangent_s"] = timed(lambda: model.tangent_values(u, mat, z), 5)
    t = time.perf_counter()
    sj.solve_equilibrium(model)
    out["equilibrium_first_s"] = time.perf_counter() - t
    t = time.perf_counter()
    grav = sj.solve_equilibrium(model)
    out["equilibrium_s"] = time.perf_counter() - t
    dt = 2.5e-3
    sched = PressureSchedule.from_dict([0.0, 0.005], {"cavity_1": [0.0, 100e3]}, robot.actuator_names)
    nsim = NonlinearSimulator(model, dt, reference_u=grav.u)
    t = time.perf_counter()
    nsim.run(sched, 2 * dt, progress=False)
    out["dynamics_first_s"] = time.perf_counter() - t
    t = time.perf_counter()
    tr = nsim.run(sched, 0.1, progress=False)
    out["dynamics_0.1s_s"] = time.perf_counter() - t
    out["tip_mm"] = float(1e3 * np.linalg.norm(np.asarray(tr.markers)[-1] - np.asarray(tr.markers)[0]))
    out["peak_rss_gb"] = vm_hwm_mb() / 1e3
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--meshes", default="coarse:P1,coarse:P2")
    p.add_argument("--repeat", type=int, default=2)
    p.add_argument("--json")
    p.add_argument("--child", help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.child:
        mesh, element = a.child.split(":")
        print(json.dumps(child(mesh, element)))
        return
    rows = []
    for case in a.meshes.split(","):
        for r in range(a.repeat):
            for hoist in ("false", "true"):
                env = dict(os.environ, OPENBLAS_NUM_THREADS="1", JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS=hoist)
                t = time.perf_counter()
                res = subprocess.run([sys.executable, __file__, "--child", case], env=env, capture_output=True,
                                     text=True, check=True)
                row = {"case": case, "repeat": r, **json.loads(res.stdout.strip().splitlines()[-1]),
                       "process_s": time.perf_counter() - t, "utc": time.strftime("%H:%M:%S", time.gmtime())}
                rows.append(row)
                print(json.dumps(row), flush=True)
    keys = [k for k in rows[0] if k.endswith("_s") or k.endswith("_gb") or k == "tip_mm"]
    print(f"\n{platform.node()} {platform.processor() or platform.machine()}, {os.cpu_count()} cores; "
          "median of the repeats, constants embedded / passed as arguments")
    for case in dict.fromkeys(r["case"] for r in rows):
        print(f"\n{case}")
        for k in keys:
            old = sorted(r[k] for r in rows if r["case"] == case and not r["hoisted"])
            new = sorted(r[k] for r in rows if r["case"] == case and r["hoisted"])
            print(f"  {k:22s} {old[len(old) // 2]:10.4g} {new[len(new) // 2]:10.4g}")
    if a.json:
        Path(a.json).write_text(json.dumps({"machine": platform.node(), "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
