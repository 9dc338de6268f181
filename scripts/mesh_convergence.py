"""Mesh-convergence study (issue 16): P1 vs P2 tetrahedra on the arm meshes.

For each case (robot TOML x element) on the nonlinear model, gravity on:
  - tip sag: |tip displacement| of the gravity equilibrium from the undeformed mesh (m)
  - linear tip gain: |C K^-1 H^T| of ``--cavity`` at the gravity equilibrium (m/Pa): the small-pressure response
  - tip response: |tip displacement| of the equilibria with ``--cavity`` at ``--pressures`` (default max_pressure),
    from the gravity equilibrium (m) -- the single-cavity response the shipped calibration is made of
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
             energy_degree: int | None = None, pressures=None) -> dict:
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
    c = model.cavity_names.index(cavity)
    t0 = time.perf_counter()
    lin = sj.linearize(model, grav.u, np.zeros(model.m))
    freqs, _ = sj.lowest_modes(lin.K, lin.M, 2)
    g_lin = lin.static_gain()[3 * tip:3 * tip + 3, c]  # m/Pa, the linear (small-pressure) response at q0
    t_modes = time.perf_counter() - t0
    res = {
        "robot": str(robot_path), "case": path.stem, "element": element,
        "energy_quadrature_degree": model.element.energy_degree,
        "nodes": model.mesh.n_nodes, "tets": model.mesh.n_tets,
        "free_dofs": model.n, "cavity": cavity, "max_pressure_Pa": act.max_pressure,
        "pressure_gain": act.pressure_gain,
        "tip_sag_m": float(np.linalg.norm(x_g - x_rest)),
        "tip_linear_gain_m_per_100kPa": float(np.linalg.norm(g_lin) * 1e5),
        "frequencies_Hz": [float(f) for f in freqs],
        "responses": {},
        "seconds": {"setup": t_setup, "gravity_equilibrium": t_grav, "linearization_modes": t_modes},
    }
    out.mkdir(parents=True, exist_ok=True)
    path.with_suffix(".partial").write_text(json.dumps(res, indent=1))
    u = grav.u
    for p in [act.max_pressure] if pressures is None else pressures:
        z = np.zeros(model.m)
        z[c] = p
        t0 = time.perf_counter()
        try:
            eq = sj.solve_equilibrium(model, None, z, u0=u, max_iter=60)
            ok = bool(eq.converged)
        except sj.SoftjaxError as exc:  # past a limit point: recorded, not fatal
            res["responses"][f"{p:g}"] = {"converged": False, "error": str(exc).splitlines()[0],
                                          "seconds": time.perf_counter() - t0}
            break
        u = eq.u
        x_c = np.asarray(model.marker_positions(eq.u))[tip]
        dv = np.asarray(model.cavity_volumes(eq.u)) / np.asarray(model.cavity_volumes(model.zero())) - 1.0
        res["responses"][f"{p:g}"] = {"tip_response_m": float(np.linalg.norm(x_c - x_g)),
                                      "tip_response_vector_m": (x_c - x_g).tolist(),
                                      "cavity_volume_change": float(dv[c]), "converged": ok,
                                      "newton_iterations": int(eq.iterations), "seconds": time.perf_counter() - t0}
        path.with_suffix(".partial").write_text(json.dumps(res, indent=1))
    top = res["responses"].get(f"{act.max_pressure:g}")
    if top and top["converged"]:  # the headline numbers (the shipped calibration's single-cavity response)
        res["tip_response_m"] = top["tip_response_m"]
        res["cavity_volume_change"] = top["cavity_volume_change"]
    path.write_text(json.dumps(res, indent=1))
    path.with_suffix(".partial").unlink(missing_ok=True)
    print(json.dumps(res, indent=1))
    return res


def _response(r, p):
    x = r.get("responses", {}).get(f"{p:g}")
    return x["tip_response_m"] * 1e3 if x and x.get("converged") else None


def summary(out: Path) -> None:
    """Table (markdown on stdout and summary.json) and figure of every case in ``out`` (finished or partial)."""
    files = sorted(set(out.glob("*.json")) | set(out.glob("*.partial")))
    rows = [json.loads(p.read_text()) for p in files if p.name != "summary.json"]
    table = []
    for r in rows:
        table.append({"case": r["case"], "mesh": Path(r["robot"]).stem, "element": r["element"],
                      "q": r["energy_quadrature_degree"], "gain": r["pressure_gain"], "dofs": r["free_dofs"],
                      "tets": r["tets"], "linear_gain_mm_per_100kPa": r["tip_linear_gain_m_per_100kPa"] * 1e3,
                      "tip_100kPa_mm": _response(r, 1e5), "tip_200kPa_mm": _response(r, 2e5),
                      "volume_200kPa": (r["responses"].get("200000") or {}).get("cavity_volume_change"),
                      "tip_sag_mm": r["tip_sag_m"] * 1e3, "f1": r["frequencies_Hz"][0], "f2": r["frequencies_Hz"][1],
                      "finished": "responses" in r and not str(files[rows.index(r)]).endswith(".partial"),
                      "seconds": sum(r["seconds"].values()) + sum(x["seconds"] for x in r["responses"].values())})
    table.sort(key=lambda t: (not t["mesh"].startswith("arm_coarse"), t["element"], t["dofs"]))
    (out / "summary.json").write_text(json.dumps(table, indent=1))
    fmt = lambda v, f: "—" if v is None else format(v, f)  # noqa: E731
    print("| case | element | free DOFs | tets | linear gain (mm/100 kPa) | tip at 100 kPa (mm) | tip at 200 kPa (mm) "
          "| cavity volume at 200 kPa | tip sag (mm) | f1 (Hz) | f2 (Hz) | time (s) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for t in table:
        print(f"| {t['case']} | {t['element']} (q{t['q']}) | {t['dofs']:,} | {t['tets']:,} "
              f"| {t['linear_gain_mm_per_100kPa']:.2f} | {fmt(t['tip_100kPa_mm'], '.2f')} "
              f"| {fmt(t['tip_200kPa_mm'], '.2f')} | {fmt(t['volume_200kPa'], '+.0%')} | {t['tip_sag_mm']:.3f} "
              f"| {t['f1']:.3f} | {t['f2']:.3f} | {t['seconds']:.0f}{'' if t['finished'] else ' (partial)'} |")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # pragma: no cover
        return
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
    fams = {"curved arm (arm_ccurved, arm_paper, arm_fine)": [t for t in table if not t["mesh"].startswith("arm_coarse")],
            "faceted arm_coarse": [t for t in table if t["mesh"].startswith("arm_coarse") and t["q"] <= 2]}
    for ax, (key, label) in zip(axes, [("linear_gain_mm_per_100kPa", "linear tip gain, cavity_1 (mm / 100 kPa)"),
                                       ("tip_200kPa_mm", "tip response, cavity_1 at 200 kPa (mm)"),
                                       ("f1", "first frequency (Hz)")]):
        for (name, fam), mk in zip(fams.items(), ("o-", "s--")):
            for el, c in (("P1", "C0"), ("P2", "C3")):
                pts = sorted((t["dofs"], t[key]) for t in fam if t["element"] == el and t[key] is not None)
                if pts:
                    x, y = zip(*pts)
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
    r.add_argument("--pressures", default=None, help="comma-separated pressures (Pa) solved in sequence, "
                   "each from the last (default: max_pressure; '' for the linear quantities only)")
    r.add_argument("--out", type=Path, default=Path("docs/mesh_convergence"))
    s = sub.add_parser("summary")
    s.add_argument("--out", type=Path, default=Path("docs/mesh_convergence"))
    a = p.parse_args(argv)
    if a.cmd == "run":
        for robot in a.robot:
            for el in a.element:
                run_case(robot, el, a.cavity, a.out, a.pressure_gain, a.energy_degree,
                         None if a.pressures is None else [float(x) for x in a.pressures.split(",") if x])
    else:
        summary(a.out)


if __name__ == "__main__":
    main()
