"""Snapshot throughput (issue 3): linear model on arm_coarse, 1 vs 2 forced host devices, same batch.

    python bench/bench_snapshots.py [--schedules 96] [--batch 16] [--duration 0.5] [--dt 0.01] [--devices 1,2]
                                    [--mode fast|generic|plain|all] [--repeat 1] [--ceiling]

Each configuration runs in its own subprocess (``XLA_FLAGS=--xla_force_host_platform_device_count=D``) through
``softjax.snapshots.generate_snapshots`` (HDF5 writes included). Throughput is measured in steady state: from the
flush of the first batch (which includes compilation) to the end. ``fast`` is the default snapshot path (fixed
linearization, the batched Rayleigh step: one mass product + one multi-RHS GIL-free CHOLMOD solve per step),
``generic`` the same with ``vmap`` of the generic step (two block SpMVs D v, K d per step;
``generate_snapshots(step="generic")``), ``plain`` is ``LinearRollout.states`` as it is (the linearization recomputed in
every call, scikit-sparse solves). The load average before each run is printed:
another busy process on a 2-core machine caps any multi-device speed-up. ``--ceiling`` also runs two independent
one-device processes of the default path at once (aggregate throughput over their common steady window: what
the machine gives two-way parallel work of this kind, without a shared interpreter or XLA runtime) and a
two-process single-threaded dgemm check.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def worker(args):
    sys.path.insert(0, str(ROOT))
    import jax

    import softjax as sj
    import softjax.snapshots as sn

    sj.configure()  # before JAX starts: the forced devices of XLA_FLAGS with a worker pool they cannot deadlock in

    stamps, wall = [], []

    class H(logging.Handler):
        def emit(self, record):
            if "flushed" in record.getMessage():
                stamps.append(time.perf_counter())
                wall.append(time.time())

    logging.getLogger("softjax.snapshots").addHandler(H())
    logging.getLogger("softjax.snapshots").setLevel(logging.INFO)
    robot = sj.load_robot(ROOT / "meshes" / "arm_coarse.toml")
    model = sj.FEModel.from_robot(robot)
    scheds = sn.schedule_set(args.schedules, robot.actuator_names, amplitude=30e3, dt=args.dt, seed=0)
    steps = int(round(args.duration / args.dt))
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for rep in range(args.repeat):
            stamps.clear()
            wall.clear()
            t0 = time.perf_counter()
            sn.generate_snapshots(model, scheds, duration=args.duration, dt=args.dt, out=Path(tmp) / f"s{rep}.h5",
                                  quantities=args.quantity, stride=args.stride, batch_size=args.batch,
                                  progress=False, fast=args.mode != "plain",
                                  step="generic" if args.mode == "generic" else "rayleigh")
            total = time.perf_counter() - t0
            n_steady = len(scheds) - args.batch
            dt_steady = stamps[-1] - stamps[0]
            results.append(dict(
                total_s=total, first_batch_s=stamps[0] - t0, steady_s=dt_steady,
                snapshots_per_s=n_steady * (steps // args.stride) / dt_steady,
                schedule_steps_per_s=n_steady * steps / dt_steady, flush_times=list(wall)))
    best = max(results, key=lambda r: r["schedule_steps_per_s"])
    best.update(devices=len(jax.local_devices()), nogil=sj.linalg.NoGilSolver.available(), mode=args.mode,
                pool=os.environ.get("PJRT_NPROC", ""))
    print("RESULT " + json.dumps(best), flush=True)


def _worker_command(devices, args, mode, repeat=None):
    """(environment, command) of a worker subprocess with ``devices`` forced host devices."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    flags = [f for f in env.get("XLA_FLAGS", "").split() if "force_host_platform_device_count" not in f]
    env["XLA_FLAGS"] = " ".join(flags + [f"--xla_force_host_platform_device_count={devices}"])
    env.pop("PJRT_NPROC", None)
    cmd = [sys.executable, __file__, "--_worker", "--schedules", str(args.schedules), "--batch", str(args.batch),
           "--duration", str(args.duration), "--dt", str(args.dt), "--stride", str(args.stride),
           "--quantity", args.quantity, "--mode", mode, "--repeat", str(args.repeat if repeat is None else repeat)]
    return env, cmd


def run(devices, args, mode):
    env, cmd = _worker_command(devices, args, mode)
    load = os.getloadavg()[0]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True)
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")]
    if r.returncode or not lines:
        raise SystemExit(f"worker with {devices} device(s) failed:\n{r.stderr[-3000:]}")
    res = json.loads(lines[-1][7:])
    res["load_before"] = load
    return res


def _dgemm_loop(_=None):
    import numpy as np

    a = np.random.default_rng(0).random((256, 256))
    t = time.perf_counter()
    for _ in range(1500):
        a @ a
    return time.perf_counter() - t


def machine_two_way():
    """Throughput of 2 concurrent processes of a fixed single-threaded dgemm loop over 1 process alone: what the
    machine itself gives two-way parallel, compute-bound work (2.0 on two free physical cores)."""
    import multiprocessing as mp

    os.environ["OPENBLAS_NUM_THREADS"] = "1"  # inherited by the spawned workers (threaded OpenBLAS: ~0.06x here)
    ctx = mp.get_context("spawn")
    with ctx.Pool(1) as pool:
        t1 = pool.map(_dgemm_loop, [0])[0]
    with ctx.Pool(2) as pool:
        t2 = max(pool.map(_dgemm_loop, [0, 1]))
    return 2 * t1 / t2


def ceiling(args):
    """Two independent one-device processes at once: the machine's own limit for two-way parallelism of this job
    (no sharding, no shared interpreter). Aggregate throughput over the window where both are in steady state."""
    env, cmd = _worker_command(1, args, "fast", repeat=1)
    procs = [subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    res = []
    for p in procs:
        out, err = p.communicate()
        lines = [ln for ln in out.splitlines() if ln.startswith("RESULT ")]
        if p.returncode or not lines:
            raise SystemExit(f"ceiling worker failed:\n{err[-3000:]}")
        res.append(json.loads(lines[-1][7:]))
    lo = max(r["flush_times"][0] for r in res)
    hi = min(r["flush_times"][-1] for r in res)
    steps = int(round(args.duration / args.dt))
    if hi - lo < 2.0:  # a few batches in the window: the count's granularity dominates
        raise SystemExit(f"the two processes' steady phases overlap for {max(hi - lo, 0):.1f} s only (< 2 s): "
                         "use more --schedules (192 gives ~7-10 s here)")
    # batches flushed inside the common window (a batch counts for the interval that ends at its flush)
    n = sum(sum(1 for t in r["flush_times"][1:] if lo < t <= hi) for r in res)
    agg = n * args.batch * steps / (hi - lo)
    return agg, hi - lo, [r["schedule_steps_per_s"] for r in res]


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--schedules", type=int, default=96, help="random on/off combinations")
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--duration", type=float, default=0.5)
    p.add_argument("--dt", type=float, default=0.01)
    p.add_argument("--stride", type=int, default=1)
    p.add_argument("--quantity", default="acceleration")
    p.add_argument("--devices", default="1,2")
    p.add_argument("--mode", default="fast", choices=["fast", "generic", "plain", "all"])
    p.add_argument("--repeat", type=int, default=1)
    p.add_argument("--ceiling", action="store_true",
                   help="also run two independent 1-device processes at once (the machine's two-way limit)")
    p.add_argument("--_worker", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args._worker:
        return worker(args)
    if args.schedules <= args.batch:
        raise SystemExit("--schedules must exceed --batch (the first batch, with compilation, is not timed)")
    devs = [int(d) for d in args.devices.split(",")]
    modes = ["fast", "generic", "plain"] if args.mode == "all" else [args.mode]
    print(f"arm_coarse, linear model, {args.schedules} schedules of {int(round(args.duration / args.dt))} steps "
          f"(dt {args.dt:g} s, stride {args.stride}), batch {args.batch}, {args.quantity}; {os.cpu_count()} CPUs")
    print(f"{'mode':6s} {'devices':>7s} {'snapshots/s':>12s} {'sched-steps/s':>14s} {'first batch s':>14s} "
          f"{'total s':>8s} {'load':>5s}")
    for mode in modes:
        res = {}
        for d in devs:
            r = res[d] = run(d, args, mode)
            print(f"{mode:6s} {r['devices']:7d} {r['snapshots_per_s']:12.1f} {r['schedule_steps_per_s']:14.1f} "
                  f"{r['first_batch_s']:14.2f} {r['total_s']:8.2f} {r['load_before']:5.2f}", flush=True)
        if 1 in res and len(res) > 1:
            for d in devs:
                if d != 1:
                    ratio = res[d]["schedule_steps_per_s"] / res[1]["schedule_steps_per_s"]
                    print(f"{mode}: {d} devices / 1 device = {ratio:.2f}x (goal >= 1.6x)")
        if args.ceiling and mode == "fast" and 1 in res:
            agg, window, each = ceiling(args)
            print(f"ceiling: 2 independent 1-device processes at once: {agg:.1f} sched-steps/s together over a "
                  f"{window:.1f} s common window (each alone in its steady phase: "
                  f"{', '.join(f'{e:.0f}' for e in each)}) = {agg / res[1]['schedule_steps_per_s']:.2f}x one "
                  "device alone", flush=True)
            print(f"machine: 2 processes of single-threaded dgemm at once = {machine_two_way():.2f}x one alone",
                  flush=True)


if __name__ == "__main__":
    main()
