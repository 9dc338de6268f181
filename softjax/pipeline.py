"""``softjax reproduce``: the paper pipeline on the shipped arm (so far: model, equilibrium, linearization).

Stages implemented here (paper sections II.A-II.B, IV.A): load the shipped arm, static equilibrium
under gravity, equilibrium under each single cavity at max pressure (bending directions and tip
motion), linearization (eq. 9) exported to ``lin.npz``, lowest natural frequencies, VTU files of the
deformed arm. Writes ``DIR/metrics.json`` and ``DIR/index.md``.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

from .errors import SoftjaxError

__all__ = ["shipped_robot_path", "reproduce"]


def shipped_robot_path(mesh: str = "coarse") -> Path:
    """Path of ``meshes/arm_<mesh>.toml`` (repo checkout, or $SOFTJAX_MESHES)."""
    candidates = []
    if os.environ.get("SOFTJAX_MESHES"):
        candidates.append(Path(os.environ["SOFTJAX_MESHES"]))
    candidates.append(Path(__file__).resolve().parents[1] / "meshes")
    for d in candidates:
        p = d / f"arm_{mesh}.toml"
        if p.is_file():
            return p
    raise SoftjaxError(f"shipped arm_{mesh}.toml not found in {', '.join(map(str, candidates))}; set SOFTJAX_MESHES")


def _stage(name):
    print(f"[{time.strftime('%H:%M:%S')}] {name} ...", flush=True)
    return time.perf_counter()


def reproduce(mesh: str = "coarse", out: Path = Path("report")) -> dict:
    from .equilibrium import solve_equilibrium
    from .fem import FEModel, Material
    from .io import write_vtu
    from .linearize import linearize
    from .modes import lowest_modes, modal_damping_ratios
    from .robot import load_robot

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    timings = {}
    t = _stage("model")
    robot = load_robot(shipped_robot_path(mesh))
    model = FEModel.from_robot(robot)
    mat = Material(robot.young_modulus, robot.poisson_ratio, robot.density)
    timings["model_s"] = time.perf_counter() - t
    print(f"  {model.mesh.n_nodes} nodes, {model.mesh.n_tets} tets, {model.n} free DOFs, "
          f"{model.m} cavities, mass {model.total_mass(robot.density) * 1e3:.1f} g")

    t = _stage("equilibrium under gravity")
    eq = solve_equilibrium(model)
    timings["equilibrium_gravity_s"] = time.perf_counter() - t
    markers = np.asarray(model.marker_positions(eq.u))
    tip = model.marker_names.index("tip") if "tip" in model.marker_names else len(model.marker_names) - 1
    print(f"  converged in {eq.iterations} Newton iterations, residual {eq.residual:.2e}")
    for n, p in zip(model.marker_names, markers):
        print(f"  {n:5s} ({p[0]*1e3:+8.3f}, {p[1]*1e3:+8.3f}, {p[2]*1e3:+9.3f}) mm")
    write_vtu(out / "equilibrium_gravity.vtu", model, eq.u, mat)

    t = _stage("single-cavity equilibria at max pressure")
    rest_tip = markers[tip]
    singles = {}
    for i, a in enumerate(robot.actuators):
        z = np.zeros(model.m)
        z[i] = a.max_pressure
        r = solve_equilibrium(model, None, z, u0=eq.u)
        ptip = np.asarray(model.marker_positions(r.u))[tip]
        d = ptip - rest_tip
        cav_centroid = model.mesh.points[np.unique(model.cavity_triangles[a.name])].mean(axis=0)
        away = -cav_centroid[:2] / max(np.linalg.norm(cav_centroid[:2]), 1e-12)
        singles[a.name] = {
            "pressure_pa": a.max_pressure,
            "tip_displacement_m": d.tolist(),
            "tip_displacement_norm_m": float(np.linalg.norm(d)),
            "bends_away_cosine": float(np.dot(d[:2], away) / max(np.linalg.norm(d[:2]), 1e-15)),
            "iterations": r.iterations,
            "cavity_volume_m3": float(np.asarray(model.cavity_volumes(r.u))[i]),
        }
        print(f"  {a.name:9s} {a.max_pressure/1e3:5.1f} kPa: tip moved {np.linalg.norm(d)*1e3:6.2f} mm "
              f"(lateral {np.linalg.norm(d[:2])*1e3:6.2f} mm, away-cos {singles[a.name]['bends_away_cosine']:+.3f}), "
              f"{r.iterations} its")
        if i == 0:
            write_vtu(out / f"equilibrium_{a.name}.vtu", model, r.u, mat)
    timings["single_cavity_s"] = time.perf_counter() - t

    t = _stage("linearization and modes")
    lin = linearize(model, eq.u, np.zeros(model.m))
    lin.save(out / "lin.npz")
    freqs, _ = lowest_modes(lin.K, lin.M, 6)
    zeta = modal_damping_ratios(freqs, robot.rayleigh_alpha, robot.rayleigh_beta)
    timings["linearization_s"] = time.perf_counter() - t
    for i, (f, zt) in enumerate(zip(freqs, zeta)):
        print(f"  mode {i+1}: {f:8.3f} Hz  (Rayleigh damping ratio {zt:.3f})")

    metrics = {
        "mesh": {"name": mesh, "nodes": model.mesh.n_nodes, "tets": model.mesh.n_tets, "free_dofs": model.n},
        "mass_kg": model.total_mass(robot.density),
        "equilibrium_gravity": {
            "converged": eq.converged, "iterations": eq.iterations, "residual": eq.residual,
            "markers": {n: p.tolist() for n, p in zip(model.marker_names, markers)},
            "tip_dz_m": float(rest_tip[2] - model.marker_rest[tip][2]),  # < 0: the arm hangs lower
        },
        "single_cavity_max_pressure": singles,
        "modes_hz": freqs.tolist(),
        "modal_damping_ratio": zeta.tolist(),
        "timings_s": timings,
    }
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1))
    lines = [
        f"# softjax report — arm_{mesh}",
        "",
        f"{model.mesh.n_nodes} nodes, {model.mesh.n_tets} tets, {model.n} free DOFs; mass {metrics['mass_kg']*1e3:.1f} g.",
        "",
        "## Equilibrium under gravity (marker positions, mm)",
        "",
        "| marker | x | y | z |",
        "|---|---|---|---|",
        *[f"| {n} | {p[0]*1e3:.3f} | {p[1]*1e3:.3f} | {p[2]*1e3:.3f} |" for n, p in zip(model.marker_names, markers)],
        "",
        "## Single cavity at max pressure (tip displacement from the gravity equilibrium)",
        "",
        "| cavity | pressure kPa | |d| mm | dx mm | dy mm | dz mm | bends away (cos) |",
        "|---|---|---|---|---|---|---|",
        *[f"| {k} | {v['pressure_pa']/1e3:.1f} | {v['tip_displacement_norm_m']*1e3:.2f} | "
          f"{v['tip_displacement_m'][0]*1e3:.2f} | {v['tip_displacement_m'][1]*1e3:.2f} | "
          f"{v['tip_displacement_m'][2]*1e3:.2f} | {v['bends_away_cosine']:+.3f} |" for k, v in singles.items()],
        "",
        "## Lowest natural frequencies at the gravity equilibrium",
        "",
        "| mode | f (Hz) | Rayleigh ζ |",
        "|---|---|---|",
        *[f"| {i+1} | {f:.3f} | {z:.3f} |" for i, (f, z) in enumerate(zip(freqs, zeta))],
        "",
        "Files: `lin.npz` (M, K, D, H, C at q0), `equilibrium_gravity.vtu`, `equilibrium_cavity_1.vtu`.",
        "",
    ]
    (out / "index.md").write_text("\n".join(lines))
    print(f"wrote {out}/metrics.json, {out}/index.md, VTU files and lin.npz")
    return metrics
