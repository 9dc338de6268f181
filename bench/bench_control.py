"""Controller synthesis and closed-loop benchmarks (issue 5).

    python bench/bench_control.py [--mesh paper|coarse]

ROMs: r = 10 from 5 displacement-POD vectors of the linear responses to 12 single-cavity 30 kPa steps (1 s at
10 ms), and r = 10 on the 5 lowest modes (what ``softjax reproduce`` uses). Synthesis (``softjax.control.synthesize``,
m = 12, r = 10) for both, stage by stage (modal ROM); the certificate data S' once more with
SuperLU instead of CHOLMOD (baseline, same run). Independent verification: rightmost eigenvalues of the full-order
state-feedback loop and the slowest eigenvalues of the sampled plant + observer + controller loop (Arnoldi).
Closed-loop step rate: discrete ROM plant + observer + controller (10^4 steps), next to the full-order linear
plant with the same controller (300 steps). The authors' toolbox: 30 min for 855 nodes (paper §III, quoted).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
import warnings
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--mesh", default="paper")
    ap.add_argument("--out", default=None, help="JSON results")
    a = ap.parse_args()
    warnings.filterwarnings("ignore")
    import numpy as np

    import softjax as sj
    from softjax import control as C
    from softjax.pod import pod
    from softjax.rom import reduce_linearization
    from softjax.schedule import PressureSchedule

    res = {"mesh": a.mesh, "machine": f"{platform.node()} {os.cpu_count()} cores, {platform.processor() or platform.machine()}"}
    robot = sj.load_robot(ROOT / "meshes" / f"arm_{a.mesh}.toml")
    model = sj.FEModel.from_robot(robot)
    eq = sj.solve_equilibrium(model)
    lin = sj.linearize(model, eq.u)
    res["free_dofs"] = lin.n
    t = time.perf_counter()
    sim = sj.LinearSimulator(lin, 0.01)
    cols = []
    for i, name in enumerate(lin.actuator_names):
        z = np.zeros(lin.H.shape[0])
        z[i] = 30e3
        tr = sim.run(PressureSchedule.constant(z, lin.actuator_names), 1.0, initial="reference", stride=5)
        cols.append(tr.states_u.T - ((lin.q0 - lin.rest).reshape(-1)[lin.free_dofs])[:, None])
    p = pod(np.hstack(cols), max_rank=20)
    rom = reduce_linearization(lin, p.basis, 10, pod=p)
    res["rom_seconds"] = time.perf_counter() - t
    print(f"ROM r = 10 from {p.n_snapshots} snapshots in {res['rom_seconds']:.1f} s "
          f"(energy {100 * p.energy_fraction(5):.2f} %)", flush=True)

    t = time.perf_counter()
    ctrl_pod = C.synthesize(lin, rom, z_max=robot.max_pressures)
    res["synthesis_pod_seconds"] = time.perf_counter() - t
    res["synthesis_pod"] = {k: v for k, v in ctrl_pod.info.items() if isinstance(v, (int, float, bool))}
    print(f"POD ROM: synthesis {res['synthesis_pod_seconds']:.1f} s, certified at input weight "
          f"{ctrl_pod.info['input_weight']:g}", flush=True)
    _, V = sj.lowest_modes(lin.K, lin.M, 5)
    rom = reduce_linearization(lin, V, 10)  # the ROM softjax reproduce's controller uses
    t = time.perf_counter()
    ctrl = C.synthesize(lin, rom, z_max=robot.max_pressures)
    res["synthesis_seconds"] = time.perf_counter() - t
    res["synthesis"] = {k: v for k, v in ctrl.info.items() if isinstance(v, (int, float, bool))}
    print(f"modal ROM: synthesis {res['synthesis_seconds']:.1f} s, certified at input weight "
          f"{ctrl.info['input_weight']:g}", flush=True)
    t = time.perf_counter()
    C.extended_certificate(lin, rom, ctrl.info["e"], ctrl.info["certified_rate"], solver="superlu")
    res["certificate_data_superlu_seconds"] = time.perf_counter() - t
    print(f"synthesis {res['synthesis_seconds']:.1f} s; certificate data {ctrl.info['seconds_certificate_data']:.2f} s "
          f"(CHOLMOD) vs {res['certificate_data_superlu_seconds']:.2f} s (SuperLU baseline): "
          f"{res['certificate_data_superlu_seconds'] / ctrl.info['seconds_certificate_data']:.1f}x", flush=True)

    t = time.perf_counter()
    ev = C.closed_loop_rightmost(lin, rom, ctrl.L, k=12)
    res["rightmost_seconds"] = time.perf_counter() - t
    res["rightmost_real"] = float(ev.real.max())
    t = time.perf_counter()
    zs = C.sampled_closed_loop_eigenvalues(lin, ctrl, k=12)
    res["sampled_seconds"] = time.perf_counter() - t
    res["sampled_max_abs"] = float(np.abs(zs).max())
    print(f"verification: rightmost Re {res['rightmost_real']:.3f} 1/s (certified <= {-ctrl.info['certified_rate']:.3f}) "
          f"in {res['rightmost_seconds']:.1f} s; sampled loop max |z| {res['sampled_max_abs']:.5f} in "
          f"{res['sampled_seconds']:.1f} s", flush=True)

    # closed-loop step rate: ROM plant + observer + controller
    d = rom.discretize(ctrl.h, "zoh")
    ctrl.reset(np.zeros(ctrl.Aa.shape[0]))
    x = np.zeros(rom.r)
    x[rom.k:] = 1e-3 * rom.equilibrium(np.full(12, 10e3))[rom.k:] / max(np.abs(rom.equilibrium(np.full(12, 10e3))).max(), 1e-30)
    N = 10_000
    t = time.perf_counter()
    for k in range(N):
        y = d.y0 + d.C @ x
        z = ctrl.control(k * ctrl.h, y)
        x = d.Ad @ x + d.B0 @ (z - ctrl.z0)
    res["rom_loop_steps_per_s"] = N / (time.perf_counter() - t)
    ctrl.reset(np.zeros(ctrl.Aa.shape[0]))
    t = time.perf_counter()
    sim.run(PressureSchedule.constant(np.zeros(12), lin.actuator_names), 3.0, initial="reference",
            feedback=ctrl.feedback())
    res["full_loop_steps_per_s"] = 300 / (time.perf_counter() - t)
    print(f"closed-loop steps/s: ROM + observer + controller {res['rom_loop_steps_per_s']:.0f}, full-order linear "
          f"plant + controller {res['full_loop_steps_per_s']:.0f} "
          f"({res['rom_loop_steps_per_s'] / res['full_loop_steps_per_s']:.0f}x)", flush=True)
    print(json.dumps(res, indent=1))
    if a.out:
        Path(a.out).write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    sys.exit(main())
