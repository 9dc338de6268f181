"""Mocap frame + clock-offset grid search (``identification.estimate_frame_and_offset``): the NumPy Kabsch it uses
now vs the JAX ``kabsch`` it called before (eager dispatch per candidate offset), in the same run.

    python bench/bench_registration.py [--seconds 5] [--repeat 3]

A 5 s, 120 Hz recording of 4 markers against a simulated trajectory at dt = 10 ms, offsets searched over +-0.5 s
in steps of one marker frame (121 candidates) — what the fit's E grid start does 7 times per recording.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    import numpy as np

    import identification.registration as reg

    rng = np.random.default_rng(0)
    dt = 0.01
    tt = np.arange(0, a.seconds + 0.6, dt)
    Y = np.stack([np.stack([0.03 * np.exp(-tt) * np.cos(7 * tt + j), 0.2 + 0 * tt, 0.01 * j + 0.02 * np.sin(5 * tt)],
                           1) for j in range(4)], 1)
    tm = np.arange(0, a.seconds, 1 / 120)
    R = np.asarray(reg.rotation_matrix(np.radians([2.0, -1.0, 3.0])))
    meas = np.stack([np.stack([np.interp(tm + 0.05, tt, Y[:, j, c]) for c in range(3)], 1) for j in range(4)], 1)
    meas = (meas - np.array([0.005, -0.003, 0.01])) @ R + 2e-4 * rng.standard_normal(meas.shape)

    def run():
        t = time.perf_counter()
        out = reg.estimate_frame_and_offset(tm, meas, Y, dt, max_offset=0.5)
        return time.perf_counter() - t, out

    numpy_kabsch = reg._kabsch_np
    rows = {}
    # the JAX path first, cold: the frames that fall outside the simulated span change with the offset, so every
    # candidate has another point count and eager JAX compiles each op for each new shape (once per process)
    for label, impl in (("JAX kabsch, eager (before)", lambda P, Q: tuple(np.asarray(x) for x in reg.kabsch(P, Q))),
                        ("NumPy Kabsch (now)", numpy_kabsch)):
        reg._kabsch_np = impl
        cold, res = run()
        ts = [run()[0] for _ in range(a.repeat)]
        rows[label] = (cold, min(ts), res)
    reg._kabsch_np = numpy_kabsch
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores")
    print("| implementation | first grid search in the process (121 offsets) | later ones | offset found (s) | rms (mm) |")
    print("|---|---|---|---|---|")
    for label, (c, t, res) in rows.items():
        print(f"| {label} | {c * 1e3:.0f} ms | {t * 1e3:.1f} ms | {res[2]:.4f} | {res[3] * 1e3:.3f} |")
    a_, b_ = rows.values()
    print(f"speed-up first {a_[0] / b_[0]:.0f}x, later {a_[1] / b_[1]:.1f}x; same result: {abs(a_[2][2] - b_[2][2]) < 1e-12}")


if __name__ == "__main__":
    main()
