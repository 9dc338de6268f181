"""Why feedback does not speed up the to-curled step (issue 17): the creep mode of the curled linearization.

    python scripts/creep_controllability.py [--mesh coarse] [--out docs/creep_controllability.json]

At the curled pose (curl fraction 1) with the nonlinear plant's own damping D = alpha M + beta K(q_rest) (what
``synthesize_scheduled(damping="plant")`` uses), the ROM of the scheduled point (5 lowest modes + the creep vectors
K phi = lam D phi, lam < 20 1/s). Prints and writes:

* the creep rates lam and the ROM's slowest eigenvalue, its tip observability |C_tip v| and the largest static tip
  displacement it carries for one cavity at max_pressure (l, v: left/right eigenvectors, l v = 1);
* the slowest closed-loop rate of the ROM's LQR gain (the weights of ``lqr_gain``) over input weights 1e-4 ... 1e5;
* the LQR cost (from the creep mode's eigenvector as initial state) of no feedback, of the LQR gain and of a modal
  feedback that moves only the creep pole by 4 1/s;
* the certified synthesis at that point (the family's own, :func:`softjax.control.synthesize_scheduled` with the
  curled pressures alone): the input weight it needs and the ROM's decay rate open / closed loop.
"""

import argparse
import json
import time
import warnings
from pathlib import Path

import numpy as np
import scipy.linalg as sla
import scipy.sparse.linalg as spla

import softjax as sj
from softjax import experiments as X
from softjax.control.design import lqr_gain
from softjax.pipeline._config import shipped_robot_path
from softjax.robot import tip_marker
from softjax.control.scheduled import synthesize_scheduled


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mesh", default="coarse")
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    warnings.filterwarnings("ignore")
    t_all = time.perf_counter()
    robot = sj.load_robot(shipped_robot_path(a.mesh))
    model = sj.FEModel.from_robot(robot)
    zmax = np.broadcast_to(np.asarray(robot.max_pressures, dtype=np.float64), (model.m,))
    eq0 = sj.solve_equilibrium(model)
    lin0 = sj.linearize(model, eq0.u)
    zc = X.curled_pressures(lin0, z_max=zmax)
    # the scheduled family's own point at the curled pose (plant D, 5 modes + creep vectors, certified controller)
    sc, lins = synthesize_scheduled(model, zc[None, :], z_max=zmax, u_rest=eq0.u)
    lin, ctrl = lins[0], sc.points[0]
    rom = ctrl.rom
    lam = spla.eigsh(lin.K.tocsc(), k=4, M=lin.D.tocsc(), sigma=0, which="LM", return_eigenvectors=False)
    tip = list(lin.marker_names).index(tip_marker(lin.marker_names))
    res = {"mesh": a.mesh, "free_dofs": lin.n, "creep_rates_per_s": sorted(float(x) for x in lam),
           "creep_vectors": int(sc.point_info[0]["creep_vectors"])}

    w_, VL, VR = sla.eig(rom.A, left=True, right=True)
    j = int(np.argmax(w_.real))
    v, l = VR[:, j].real, VL[:, j].real
    l = l / (l @ v)
    res["slowest_rom_rate_per_s"] = float(-w_[j].real)
    res["tip_observability_m_per_unit"] = float(np.linalg.norm((rom.C @ v)[3 * tip:3 * tip + 3]))
    res["static_tip_from_mode_mm_per_cavity_at_max"] = float(
        np.abs(np.outer((rom.C @ v)[3 * tip:3 * tip + 3], (l @ rom.B) * zmax) / -w_[j].real).max() * 1e3)
    print(f"arm_{a.mesh}: creep rates {np.round(lam, 3)} 1/s; ROM slowest rate {res['slowest_rom_rate_per_s']:.4f} "
          f"1/s, tip observability {res['tip_observability_m_per_unit']:.3g} m/unit, static tip share up to "
          f"{res['static_tip_from_mode_mm_per_cavity_at_max']:.1f} mm per cavity at max_pressure", flush=True)

    G = lin.static_gain()[3 * tip:3 * tip + 3] * zmax[None, :]
    ps = 0.25 * float(np.linalg.norm(G, axis=0).max())  # synthesize's default position scale
    res["lqr"] = []
    for w in (1e-4, 1e-2, 1.0, 1e2, 1e4, 1e5):
        L = lqr_gain(rom, position_scale=ps, input_scale=zmax, input_weight=w)
        rate = float(np.sort(-np.linalg.eigvals(rom.A - rom.B @ L).real)[0])
        res["lqr"].append({"input_weight": w, "slowest_closed_loop_rate_per_s": rate})
        print(f"  LQR input weight {w:g}: slowest closed-loop rate {rate:.4f} 1/s", flush=True)

    k = rom.k
    Cd = rom.C[:, k:]
    vs = ps * float(np.min(np.abs(np.linalg.eigvals(rom.A))))
    Q = np.zeros((rom.r, rom.r))
    Q[:k, :k] = Cd.T @ Cd / vs**2
    Q[k:, k:] = Cd.T @ Cd / ps**2
    Rm = np.diag(1.0 / zmax**2)  # input weight 1

    def cost(L):
        P = sla.solve_continuous_lyapunov((rom.A - rom.B @ L).T, -(Q + L.T @ Rm @ L))
        return float(v @ P @ v)

    bl = l @ rom.B
    L_modal = 4.0 / (bl @ bl) * np.outer(bl, l)  # moves the creep pole alone by 4 1/s
    res["cost_from_creep_mode"] = {"no_feedback": cost(0 * L_modal),
                                   "lqr_weight_1": cost(lqr_gain(rom, position_scale=ps, input_scale=zmax,
                                                                 input_weight=1.0)),
                                   "modal_feedback": cost(L_modal)}
    res["modal_feedback_rates_per_s"] = [float(x) for x in np.sort(-np.linalg.eigvals(rom.A - rom.B @ L_modal).real)[:3]]
    res["modal_feedback_pa_per_unit"] = float(np.abs(L_modal @ v).max())
    print("  cost from the creep mode: " + ", ".join(f"{k_} {c:.4g}" for k_, c in res["cost_from_creep_mode"].items())
          + f"; modal feedback rates {np.round(res['modal_feedback_rates_per_s'], 3)} 1/s", flush=True)

    res["certified"] = {k_: float(ctrl.info[k_]) for k_ in ("input_weight", "certified_rate", "rom_open_loop_rate",
                                                           "rom_closed_loop_rate")}
    print(f"  certified synthesis: input weight {ctrl.info['input_weight']:g}, ROM decay "
          f"{ctrl.info['rom_open_loop_rate']:.4f} -> {ctrl.info['rom_closed_loop_rate']:.4f} 1/s", flush=True)
    res["seconds"] = time.perf_counter() - t_all
    out = Path(a.out or f"docs/creep_controllability_{a.mesh}.json")
    out.write_text(json.dumps(res, indent=1))
    print("wrote", out)


if __name__ == "__main__":
    main()
