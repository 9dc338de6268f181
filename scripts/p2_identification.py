"""Why the element matters to a user who identifies E (issue 16): one synthetic recording made on the finest P2
model we can afford (arm_paper, P2: 220k DOF), E fitted on coarser discretizations.

The recording: small-motion multi-step schedule (20 kPa steps on three cavities of the three segments, so the
linearization at the gravity equilibrium is the exact model), 3 s at 120 Hz, 0.2 mm noise, 2 % gaps, rotated and
shifted mocap frame, trapezoidal rule at 5 ms, truth E = 983 kPa (the shipped Dragon Skin 30), alpha/beta as in
arm_paper.toml. Each fit estimates E only (alpha, beta at the truth, the frame fitted, no clock offset), with the
reduced linear simulator (the default) from E0 = truth (the fit's E grid presearch then spans truth x/÷ 3; from
2 x truth its top, 6 x truth, has no gravity equilibrium at the rollout's rtol 1e-11 on P2 arm_coarse: the round-off
floor of a stiff P2 model, measured). Every model uses pressure_gain = 1 (a gain is a
calibration, not physics). One JSON per model in --out (resumable).

    python scripts/p2_identification.py --out docs/mesh_convergence/identification
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pickle
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]


import identification as idn  # noqa: E402
import softjax as sj  # noqa: E402


def robot(mesh: str, element: str):
    path = Path(mesh) if mesh.endswith(".toml") else ROOT / "meshes" / f"arm_{mesh}.toml"  # a shipped arm or a TOML
    r = dataclasses.replace(sj.load_robot(path), element=element)
    return dataclasses.replace(r, actuators=tuple(dataclasses.replace(a, pressure_gain=1.0) for a in r.actuators))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("docs/mesh_convergence/identification"))
    ap.add_argument("--truth-mesh", default="paper")
    ap.add_argument("--fit", nargs="+", default=["coarse:P1", "coarse:P2", "paper:P1"])
    ap.add_argument("--start", type=float, default=1.0, help="E0 / truth")
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    truth_robot = robot(a.truth_mesh, "P2")
    truth = {"alpha": truth_robot.rayleigh_alpha, "beta": truth_robot.rayleigh_beta,
             "young_modulus": truth_robot.young_modulus}
    rec_path = a.out / "recording.pkl"
    if rec_path.exists():
        rec, log, meta = pickle.loads(rec_path.read_bytes())
    else:
        t0 = time.perf_counter()
        model = sj.FEModel.from_robot(truth_robot)
        names = model.cavity_names
        sched = sj.PressureSchedule.from_dict([0.0, 0.5, 1.2, 2.0], {names[0]: [20e3, 0, 0, 20e3],
                                                                    names[5]: [0, 0, 20e3, 0],
                                                                    names[10]: [0, 20e3, 0, 0]}, names)
        rec, log = idn.synthesize_recording(model, sched, 3.0, parameters=truth, dt=5e-3,
                                            frame_offset=(2, -1, 3, 5, -3, 10))
        meta = {"truth": truth, "truth_model": f"arm_{a.truth_mesh} P2", "free_dofs": model.n,
                "seconds": time.perf_counter() - t0}
        rec_path.write_bytes(pickle.dumps((rec, log, meta)))
        print(f"recording on arm_{a.truth_mesh} P2 ({model.n} DOF) in {meta['seconds']:.0f} s", flush=True)
        del model
    for spec in a.fit:
        mesh, el = spec.rsplit(":", 1)
        path = a.out / f"fit_{Path(mesh).stem.removeprefix('arm_')}_{el}.json"
        if path.exists():
            print(path.read_text())
            continue
        t0 = time.perf_counter()
        model = sj.FEModel.from_robot(robot(mesh, el))
        fit = idn.fit_parameters(model, [idn.Recording(rec, log, "p2-truth")], fit=("young_modulus",),
                                 initial={**truth, "young_modulus": a.start * truth["young_modulus"]}, dt=5e-3,
                                 progress=False, max_iter=40, time_offset=0.0)
        res = {"model": f"arm_{Path(mesh).stem.removeprefix('arm_')} {el}", "start_over_truth": a.start, "free_dofs": model.n, "young_modulus": fit.values["young_modulus"],
               "std": fit.std.get("young_modulus"), "ratio_to_truth": fit.values["young_modulus"] / truth["young_modulus"],
               "rmse_m": fit.rmse_m, "converged": fit.converged, "iterations": fit.iterations,
               "seconds": time.perf_counter() - t0, "recording": meta,
               # why the fit ended (a stalled line search, a round limit, a bound): its iterations and rounds
               "history": fit.history, "rounds": fit.rounds, "at_bounds": fit.at_bounds, "timings_s": fit.timings}
        path.write_text(json.dumps(res, indent=1, default=float))  # jax / numpy scalars in the history
        print(json.dumps(res, default=float), flush=True)
        del model


if __name__ == "__main__":
    main()
