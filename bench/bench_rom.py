"""Model-order reduction benchmarks (issue 4): streamed POD time / peak memory, ROM step rates.

    python bench/bench_rom.py [--mesh paper] [--random 24]

POD: snapshots of the linear full-order model (12 single-cavity steps + N random piecewise-constant schedules,
1 s at dt = 10 ms, acceleration) on the mesh, then ``pod_from_file`` in a subprocess (peak RSS of that process),
on half and on all of the columns (time should scale linearly). ROM (r = 10, the paper's size): one trajectory of
10^5 steps (jitted lax.scan vs the numpy loop baseline) and a batch of 10^3 trajectories x 10^4 steps: vmap of the
single-trajectory scan (baseline) vs ``DiscreteROM.jax_batch_simulator`` (batch-major / time-major, f64 / f32).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]

sys.path.insert(0, str(ROOT / "bench"))
from _common import vm_hwm_mb as _vm_hwm_mb  # noqa: E402


def pod_sub(path, max_cols):
    import numpy as np

    import softjax as sj
    from softjax.pod import pod
    from softjax.snapshots import SnapshotFile

    rss0 = _vm_hwm_mb()
    t = time.perf_counter()
    if max_cols:
        with SnapshotFile(path) as f:
            ds = f.dataset("acceleration")
            p = pod((ds[:, i : min(i + 512, max_cols)] for i in range(0, max_cols, 512)), max_rank=150)
    else:
        p = sj.pod_from_file(path, max_rank=150, block=512)
    sec = time.perf_counter() - t
    rss1 = _vm_hwm_mb()
    return {"columns": p.n_snapshots, "seconds": sec, "peak_rss_mb": rss1, "rss_before_mb": rss0,
            "rows": int(p.basis.shape[0]), "energy_5": p.energy_fraction(5)}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--mesh", default="paper")
    ap.add_argument("--random", type=int, default=24)
    ap.add_argument("--out", default="/tmp/softjax_bench_rom")
    ap.add_argument("--_pod", nargs=2, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a._pod:
        print(json.dumps(pod_sub(a._pod[0], int(a._pod[1]))))
        return
    import jax
    import jax.numpy as jnp
    import numpy as np

    import softjax as sj
    from softjax.snapshots import generate_snapshots, schedule_set

    info = {"machine": f"{platform.node()} {platform.machine()} {os.cpu_count()} cores", "jax": jax.__version__}
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    robot = sj.load_robot(ROOT / "meshes" / f"arm_{a.mesh}.toml")
    model = sj.FEModel.from_robot(robot)
    names = model.cavity_names
    scheds = schedule_set("single", names, amplitude=30e3, dt=0.01) + schedule_set(
        f"random:{a.random}", names, amplitude=30e3, dt=0.01, duration=1.0, seed=1)
    path = out / f"snaps_{a.mesh}.h5"
    t = time.perf_counter()
    generate_snapshots(model, scheds, duration=1.0, dt=0.01, out=path, progress=False, overwrite=True)
    t_snap = time.perf_counter() - t
    res = {"info": info, "snapshots_seconds": t_snap, "pod": []}
    with sj.snapshots.SnapshotFile(path) as f:
        ncols = f.dataset("acceleration").shape[1]
    for cols in (ncols // 2, 0):
        r = subprocess.run([sys.executable, __file__, "--_pod", str(path), str(cols)], capture_output=True,
                           text=True, check=True)
        res["pod"].append(json.loads(r.stdout.strip().splitlines()[-1]))

    # ROM step rates, r = 10
    eq = sj.solve_equilibrium(model)
    lin = sj.linearize(model, eq.u)
    p = sj.pod_from_file(path, max_rank=20)
    rom = sj.reduce_linearization(lin, p.basis, 10, pod=p).discretize(0.01)
    T = 100_000
    rng = np.random.default_rng(0)
    U = np.repeat(rng.uniform(0, 30e3, (T // 100 + 1, 12)), 100, axis=0)[: T + 1]
    t = time.perf_counter()
    Yn = rom.simulate(U)
    t_np = time.perf_counter() - t
    f = rom.jax_simulator()
    Uj, x0 = jnp.asarray(U), jnp.zeros(10)
    jax.block_until_ready(f(Uj, x0))
    ts = []
    for _ in range(5):
        t = time.perf_counter()
        Y = jax.block_until_ready(f(Uj, x0))
        ts.append(time.perf_counter() - t)
    t_jax = sorted(ts)[2]
    diff = float(np.abs(np.asarray(Y) - Yn).max())
    Bt, Tb = 1000, 10_000
    Ub = jnp.asarray(rng.uniform(0, 30e3, (Bt, Tb + 1, 12)))
    fb = jax.jit(jax.vmap(f, in_axes=(0, None)))
    jax.block_until_ready(fb(Ub, x0))
    ts = []
    for _ in range(3):
        t = time.perf_counter()
        jax.block_until_ready(fb(Ub, x0))
        ts.append(time.perf_counter() - t)
    t_b = sorted(ts)[1]
    Yv = np.asarray(fb(Ub, x0))
    # the batch simulator ((r, B) state, folded next-input term): batch-major and time-major layouts, f64 and f32
    batch = {}
    Ut = jnp.transpose(Ub, (1, 2, 0))
    for label, kw, arg in (("batch-major f64", {}, Ub), ("time-major f64", {"time_major": True}, Ut),
                           ("time-major f32", {"time_major": True, "dtype": jnp.float32}, Ut.astype(jnp.float32))):
        g = rom.jax_batch_simulator(**kw)
        Yb = jax.block_until_ready(g(arg, x0))
        ts = []
        for _ in range(3):
            t = time.perf_counter()
            jax.block_until_ready(g(arg, x0))
            ts.append(time.perf_counter() - t)
        Yb = np.asarray(Yb, dtype=np.float64)
        if kw.get("time_major"):
            Yb = np.transpose(Yb, (2, 0, 1))
        exc = float(np.abs(Yv - Yv[:, :1]).max())
        batch[label] = {"trajectory_steps_per_s": Bt * Tb / sorted(ts)[1],
                        "max_diff_vs_vmap_m": float(np.abs(Yb - Yv).max()), "excursion_m": exc}
    res["rom"] = {"r": 10, "steps": T, "numpy_loop_steps_per_s": T / t_np, "jax_scan_steps_per_s": T / t_jax,
                  "max_diff_m": diff, "batch": Bt, "batch_steps": Tb,
                  "batch_trajectory_steps_per_s": Bt * Tb / t_b, "batch_simulator": batch}
    print(json.dumps(res, indent=1))
    print()
    for q in res["pod"]:
        print(f"POD arm_{a.mesh}: {q['columns']} x {q['rows']} snapshots streamed in {q['seconds']:.1f} s, "
              f"peak RSS {q['peak_rss_mb']:.0f} MB (before {q['rss_before_mb']:.0f} MB)")
    r = res["rom"]
    print(f"ROM r=10, one trajectory: jax scan {r['jax_scan_steps_per_s']:.3g} steps/s vs numpy loop "
          f"{r['numpy_loop_steps_per_s']:.3g} steps/s ({r['jax_scan_steps_per_s'] / r['numpy_loop_steps_per_s']:.0f}x)")
    print(f"ROM r=10, vmap batch {Bt} x {Tb}: {r['batch_trajectory_steps_per_s']:.3g} trajectory-steps/s (baseline)")
    for label, b in r["batch_simulator"].items():
        print(f"ROM r=10, jax_batch_simulator {label:16s}: {b['trajectory_steps_per_s']:.3g} trajectory-steps/s "
              f"({b['trajectory_steps_per_s'] / r['batch_trajectory_steps_per_s']:.2f}x), max diff vs vmap "
              f"{b['max_diff_vs_vmap_m']:.2g} m of an excursion {b['excursion_m']:.2g} m")


if __name__ == "__main__":
    main()
