"""Mesh-convergence study (issue 16): P1 vs P2 tetrahedra on the arm meshes.

For each case (robot TOML x element) on the nonlinear model, gravity on:
  - tip sag: |tip displacement| of the gravity equilibrium from the undeformed mesh (m)
  - tip response: |tip displacement| of the equilibrium with ``--cavity`` at its max_pressure, from the gravity
    equilibrium (m) -- the single-cavity response the shipped calibration is made of
  - the first two natural frequencies of the linearization at the gravity equilibrium (Hz)
Each case is one JSON in --out (resumable: finished cases are skipped); ``summary`` prints the table
(docs/mesh_convergence.md's numbers) and writes summary.json and a figure.

    python scripts/mesh_convergence.py run --robot meshes/arm_paper.toml --element P2 --out docs/mesh_convergence
    python scripts/mesh_convergence.py summary --out docs/mesh_convergence
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np


def run_case(robot_path: Path, element: str, cavity: str, out: Path, gain: float | None = None,
             energy_degree: int | None = None) -> dict:
    import softjax as sj

    tag = ("" if gain is None else f"_gain{gain:g}") + ("" if energy_degree is None else f"_q{energy_degree}")
    path = out / f"{robot_path.stem}{tag}_{element}.json"
    if path.exists():
        print(f"{path} exists, skipped")
        return json.loads(path.read_text())
    robot = dataclasses.replace(sj.load_robot(robot_path), element=element)
    if gain is not None:
        robot = dataclasses.replace(robot, actuators=tuple(dataclasses.replace(a, pressure_gain=gain) for a in robot.actuators))
    t0 = time.perf_counter()
    if energy_degree is not None:  # the quadrature check: the same model with another energy rule
        elem = dataclasses.replace(sj.elements.element(element), energy_degree=energy_degree)
        base = sj.FEModel.from_robot(robot)
        model = sj.FEModel(base.mesh, fixed_nodes=base.fixed_nodes, robot=robot, element=elem,
                           cavities={a.name: a.surface for a in robot.actuators},
                           markers={m.name: m.position for m in robot.markers}, mass=robot.mass,
                           cavity_gains=[a.pressure_gain for a in robot.actuators])
    else:
        model = sj.FEModel.from_robot(robot)
    t_setup = time.perf_counter() - t0
    tip = model.tip_index
    x_rest = np.asarray(model.marker_positions(model.zero()))[tip]
    t0 = time.perf_counter()
    grav = sj.solve_equilibrium(model)
    t_grav = time.perf_counter() - t0
    x_g = np.asarray(model.marker_positions(grav.u))[tip]
    act = {a.name: a for a in robot.actuators}[cavity]
    z = np.zeros(model.m)
    z[model.cavity_names.index(cavity)] = act.max_pressure
    t0 = time.perf_counter()
    eq = sj.solve_equilibrium(model, None, z, u0=grav.u, max_iter=60)
    t_cav = time.perf_counter() - t0
    x_c = np.asarray(model.marker_positions(eq.u))[tip]
    dv = np.asarray(model.cavity_volumes(eq.u)) / np.asarray(model.cavity_volumes(model.zero())) - 1.0
    t0 = time.perf_counter()
    lin = sj.linearize(model, grav.u, np.zeros(model.m))
    freqs, _ = sj.lowest_modes(lin.K, lin.M, 2)
    t_modes = time.perf_counter() - t0
    res = {
        "robot": str(robot_path), "case": path.stem, "element": element,
        "energy_quadrature_degree": model.element.energy_degree, "nodes": model.mesh.n_nodes, "tets": model.mesh.n_tets,
        "free_dofs": model.n, "cavity": cavity, "max_pressure_Pa": act.max_pressure,
        "pressure_gain": act.pressure_gain,
        "tip_sag_m": float(np.linalg.norm(x_g - x_rest)),
        "tip_response_m": float(np.linalg.norm(x_c - x_g)),
        "tip_response_vector_m": (x_c - x_g).tolist(),
        "cavity_volume_change": float(dv[model.cavity_names.index(cavity)]),
        "frequencies_Hz": [float(f) for f in freqs],
        "converged": bool(grav.converged and eq.converged),
        "newton_iterations": {"gravity": int(grav.iterations), "cavity": int(eq.iterations)},
        "seconds": {"setup": t_setup, "gravity_equilibrium": t_grav, "cavity_equilibrium": t_cav, "modes": t_modes},
    }
    out.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(res, indent=1))
    print(json.dumps(res, indent=1))
    return res


QUANTITIES = [("tip_response_m", 1e3, "tip response (mm)"), ("tip_sag_m", 1e3, "tip sag (mm)"),
              ("f1", 1.0, "f1 (Hz)"), ("f2", 1.0, "f2 (Hz)")]


def _value(r, key):
    return r["frequencies_Hz"][int(key[1]) - 1] if key in ("f1", "f2") else r[key]


def summary(out: Path) -> None:
    """Table (markdown on stdout and summary.json) and figure of every finished case in ``out``."""
    rows = [json.loads(p.read_text()) for p in sorted(out.glob("*.json")) if p.name != "summary.json"]
    table = []
    for r in rows:
        table.append({"case": r.get("case", Path(r["robot"]).stem), "mesh": Path(r["robot"]).stem,
                      "element": r["element"], "q": r.get("energy_quadrature_degree", 1 if r["element"] == "P1" else 2), "gain": r["pressure_gain"],
                      "dofs": r["free_dofs"], "tets": r["tets"],
                      **{k: _value(r, k) * s for k, s, _ in QUANTITIES},
                      "volume_change": r["cavity_volume_change"], "converged": r["converged"],
                      "seconds": sum(r["seconds"].values())})
    table.sort(key=lambda t: (t["gain"] != 1.0, t["element"], t["dofs"]))
    (out / "summary.json").write_text(json.dumps(table, indent=1))
    print("| case | element | free DOFs | tets | tip response (mm) | cavity volume | tip sag (mm) | f1 (Hz) | f2 (Hz) "
          "| time (s) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for t in table:
        print(f"| {t['case']} | {t['element']} (q{t['q']}) | {t['dofs']:,} | {t['tets']:,} | {t['tip_response_m']:.2f} "
              f"| {t['volume_change']:+.0%} | {t['tip_sag_m']:.3f} | {t['f1']:.3f} | {t['f2']:.3f} | {t['seconds']:.0f} |")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # pragma: no cover
        return
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
    curved = [t for t in table if t["gain"] == 1.0 and not t["mesh"].startswith("arm_coarse")]
    faceted = [t for t in table if t["gain"] == 1.0 and t["mesh"].startswith("arm_coarse") and t["q"] in (1, 2)]
    for ax, (key, label) in zip(axes, [("tip_response_m", "tip response, cavity_1 at 200 kPa (mm)"),
                                       ("f1", "first frequency (Hz)"), ("tip_sag_m", "tip sag under gravity (mm)")]):
        for fam, mk in ((curved, "o-"), (faceted, "s--")):
            for el, c in (("P1", "C0"), ("P2", "C3")):
                pts = sorted((t["dofs"], t[key]) for t in fam if t["element"] == el)
                if pts:
                    x, y = zip(*pts)
                    name = "curved arm" if fam is curved else "faceted arm_coarse"
                    ax.plot(x, y, mk, color=c, label=f"{el}, {name}")
        ax.set_xscale("log")
        ax.set_xlabel("free DOFs")
        ax.set_title(label, fontsize=9)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "mesh_convergence.png", dpi=120)
    print(f"wrote {out / 'mesh_convergence.png'}")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("--robot", type=Path, required=True, action="append")
    r.add_argument("--element", choices=["P1", "P2"], action="append", required=True)
    r.add_argument("--cavity", default="cavity_1")
    r.add_argument("--pressure-gain", type=float, default=None, help="override every actuator's pressure_gain")
    r.add_argument("--energy-degree", type=int, default=None, help="quadrature degree of the energy (check)")
    r.add_argument("--out", type=Path, default=Path("docs/mesh_convergence"))
    s = sub.add_parser("summary")
    s.add_argument("--out", type=Path, default=Path("docs/mesh_convergence"))
    a = p.parse_args(argv)
    if a.cmd == "run":
        for robot in a.robot:
            for el in a.element:
                run_case(robot, el, a.cavity, a.out, a.pressure_gain, a.energy_degree)
    else:
        summary(a.out)


if __name__ == "__main__":
    main()
