"""Model-order reduction study (issue 4): singular-value decay and error vs r on held-out schedules.

    python scripts/reduction_study.py [--mesh paper|coarse] [--out reduction_study]

Snapshots: SOFA MOR's "shaking" set (each cavity ramped 0 -> 30 kPa -> 0 over 1 s, dt = 10 ms, linear full-order
model around the gravity equilibrium), displacement (POD, the default of this study) and acceleration (POD-acc,
the paper's choice). Held-out inputs (not in the set):
overlapping ramps of three cavities and a sine + step pair. ROMs: POD + Galerkin (default), POD + the paper's
orthogonal projection, and modal truncation (lowest eigenmodes) with the same r, each against the full-order
linear model, and the default POD ROM also against the nonlinear full-order model. Writes ``singular_values.png``,
``errors.md`` and ``errors.json`` to the output directory.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))


def held_out(names):
    import numpy as np

    import softjax as sj

    t = np.linspace(0.0, 1.5, 31)
    a = {names[0]: np.clip(40e3 * t / 0.5, 0, 25e3), names[5]: np.clip(20e3 * (t - 0.3), 0, 15e3),
         names[10]: 10e3 * (1 - np.cos(2 * np.pi * t / 1.5))}
    b = {names[2]: 12e3 * (1 + np.sin(2 * np.pi * 1.3 * t - np.pi / 2)), names[7]: np.where(t > 0.2, 20e3, 0.0)}
    return {"ramps": sj.PressureSchedule.from_dict(t, a, names),
            "sine+step": sj.PressureSchedule.from_dict(t, b, names)}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--mesh", default="paper")
    ap.add_argument("--out", default="reduction_study")
    ap.add_argument("--ranks", default="2,4,6,10,16,20,30,40,60")
    a = ap.parse_args()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    import softjax as sj
    from softjax.snapshots import generate_snapshots

    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    robot = sj.load_robot(ROOT / "meshes" / f"arm_{a.mesh}.toml")
    model = sj.FEModel.from_robot(robot)
    eq = sj.solve_equilibrium(model)
    lin = sj.linearize(model, eq.u)
    t0 = time.perf_counter()
    snaps = generate_snapshots(model, "shaking", amplitude=30e3, duration=1.0, dt=0.01, out=out / "snaps.h5",
                               progress=False, quantities=("acceleration", "displacement"), overwrite=True)
    t_snap = time.perf_counter() - t0
    t0 = time.perf_counter()
    p = sj.pod_from_file(snaps, "displacement", max_rank=150)
    t_pod = time.perf_counter() - t0
    pa = sj.pod_from_file(snaps, "acceleration", max_rank=150)
    ranks = [int(r) for r in a.ranks.split(",")]
    kmax = max(ranks) // 2
    _, phi = sj.lowest_modes(lin.K, lin.M, kmax)
    roms = {}
    for r in ranks:
        roms[f"POD r={r}"] = sj.reduce_linearization(lin, p.basis, r, pod=p)
        roms[f"POD-acc r={r}"] = sj.reduce_linearization(lin, pa.basis, r, pod=pa)
        roms[f"POD-orth r={r}"] = sj.reduce_linearization(lin, p.basis, r, projection="orthogonal", pod=p)
        roms[f"modal r={r}"] = sj.reduce_linearization(lin, phi, r)
    scheds = held_out(model.cavity_names)
    nonlin = {}
    t0 = time.perf_counter()
    for name, s in scheds.items():
        sim = sj.NonlinearSimulator(model, 0.01, reference_u=eq.u)
        tr = sim.run(s, 1.5, u0=eq.u)
        nonlin[name] = tr.markers
    t_nl = time.perf_counter() - t0
    rows = sj.reduction_error(lin, roms, scheds, duration=1.5, dt=0.01, nonlinear=nonlin, length=0.35)
    rows = [r for r in rows if r["against"] == "linear" or r["rom"].startswith("POD r=")]
    for r in rows:
        r["stable"] = roms[r["rom"]].is_stable()
    # the linear full-order model itself against the nonlinear one (the linearization error, for scale)
    full = sj.LinearSimulator(lin, 0.01)
    lin_vs_nl = {}
    for name, s in scheds.items():
        Y = full.run(s, 1.5, initial="reference").markers
        e = np.linalg.norm(Y - nonlin[name], axis=2)
        lin_vs_nl[name] = {"tip_max_error_m": float(e[:, -1].max()), "max_error_m": float(e.max())}

    c = p.energy_fraction()
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.8))
    s = p.singular_values
    ax[0].semilogy(np.arange(1, len(s) + 1), s / s[0], ".-")
    ax[0].set_xlabel("index i")
    ax[0].set_ylabel("sigma_i / sigma_1")
    sa = pa.singular_values
    ax[0].semilogy(np.arange(1, len(sa) + 1), sa / sa[0], ".-", label="acceleration")
    ax[0].legend(["displacement", "acceleration"])
    ax[0].set_title(f"arm_{a.mesh}: POD of {p.n_snapshots} snapshots")
    ax[0].grid(True, which="both", alpha=0.3)
    ax[1].plot(np.arange(1, len(c) + 1), 100 * c, ".-", label="sum sigma^2 (energy)")
    ax[1].plot(np.arange(1, len(s) + 1), 100 * np.cumsum(s) / s.sum(), ".-", label="sum sigma")
    ax[1].axvline(5, color="k", lw=0.8, ls="--")
    ax[1].set_xlabel("POD vectors k (r = 2k)")
    ax[1].set_ylabel("captured %")
    ax[1].set_xlim(0, 40)
    ax[1].legend()
    ax[1].grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "singular_values.png", dpi=120)

    lines = [f"# Reduction error, arm_{a.mesh} ({lin.n} DOFs)", "",
             f"Snapshots: {p.n_snapshots} displacements and accelerations (shaking: 12 cavities ramped 0-30-0 kPa, "
             f"1 s, dt 10 ms) in {t_snap:.1f} s; streamed POD {t_pod:.1f} s. First 5 POD vectors: displacement "
             f"{100 * c[4]:.1f} % of sum sigma^2 ({100 * p.sigma_fraction(5):.1f} % of sum sigma), acceleration "
             f"{100 * pa.energy_fraction(5):.1f} % ({100 * pa.sigma_fraction(5):.1f} % of sum sigma; the paper: "
             "71.4 %).", "",
             "Held-out schedules, 1.5 s, dt 10 ms, trapezoidal; error = marker position distance; relative to the "
             "largest tip excursion of the full-order linear run.", "",
             "| schedule | ROM | against | r | tip max error (mm) | tip error / excursion | max error (mm) | "
             "RMS error (mm) | stable |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['schedule']} | {r['rom'].rsplit(' ', 1)[0]} | {r['against']} | {r['r']} | "
                     f"{1e3 * r['tip_max_error_m']:.4f} | {100 * r['tip_error_over_excursion']:.2f} % | "
                     f"{1e3 * r['max_error_m']:.4f} | {1e3 * r['rms_error_m']:.4f} | {r['stable']} |")
    lines += ["", "Full-order linear vs nonlinear (linearization error, for scale): " + ", ".join(
        f"{k}: tip {1e3 * v['tip_max_error_m']:.3f} mm" for k, v in lin_vs_nl.items())]
    first1 = {}
    for sname in scheds:
        ok = [r["r"] for r in rows if r["schedule"] == sname and r["rom"].startswith("POD r=")
              and r["against"] == "linear" and r["tip_error_over_excursion"] <= 0.01]
        first1[sname] = min(ok) if ok else None
    lines += ["", f"Smallest r with tip error <= 1 % of the excursion (POD, vs linear): {first1}",
              f"Nonlinear reference runs: {t_nl:.1f} s."]
    (out / "errors.md").write_text("\n".join(lines) + "\n")
    (out / "errors.json").write_text(json.dumps({"rows": rows, "linear_vs_nonlinear": lin_vs_nl,
                                                 "energy_fraction_5": float(c[4]),
                                                 "sigma_fraction_5": p.sigma_fraction(5),
                                                 "first_r_1pct": first1, "n_snapshots": p.n_snapshots,
                                                 "seconds": {"snapshots": t_snap, "pod": t_pod}}, indent=1))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
