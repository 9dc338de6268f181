"""The corrected (nonlinear) fit on a large-motion recording (issue 18): its derivative by secant (Broyden) updates
with refreshes by sensitivities (the default) vs sensitivities at every accepted step, one after the other in one
run.

    python bench/bench_large_motion_fit.py [--mesh coarse|paper] [--duration 5] [--updates broyden,sensitivities]
                                           [--out DIR]

The schedule ``design_experiment`` proposes for the shipped arm (80 % of max_pressure, 15 Hz valves), recorded by
the full-order nonlinear model at 1 ms (120 Hz, 0.2 mm noise, 2 % gaps, rotated/shifted frame, 0.05 s clock
offset; seed 1, as ``scripts/large_motion_identification.py study``), fitted from ×2 / ÷2 / ×2 of the truth with
``simulator="corrected"`` and the defaults but ``jacobian_update``. Prints and writes (``--out``) per fit the
time, the errors against the truth in units of the reported σ, the correlation and the simulation count. The
recording is cached in ``DIR/recording_<mesh>.pkl`` (a rerun skips it).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import pickle
import platform
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]
RATE, NOISE_MM = 120.0, 0.2
FRAME, CLOCK = (2.0, -1.0, 3.0, 5.0, -3.0, 10.0), 0.05


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mesh", default="coarse", choices=["coarse", "paper"])
    ap.add_argument("--duration", type=float, default=5.0)
    ap.add_argument("--updates", default="broyden,sensitivities")
    ap.add_argument("--out", default="bench_large_motion_fit")
    args = ap.parse_args()
    logging.basicConfig(format="%(asctime)s %(message)s", level=logging.WARNING)
    logging.getLogger("identification.optimize").setLevel(logging.INFO)

    import softjax as sj
    import identification as idn
    from identification.design import design_experiment

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    robot = sj.load_robot(ROOT / "meshes" / f"arm_{args.mesh}.toml")
    model = sj.FEModel.from_robot(robot)
    truth = {"alpha": robot.rayleigh_alpha, "beta": robot.rayleigh_beta, "young_modulus": robot.young_modulus}
    start = {"alpha": truth["alpha"] * 2, "beta": truth["beta"] / 2, "young_modulus": truth["young_modulus"] * 2}
    rec_path = out / f"recording_{args.mesh}.pkl"
    if rec_path.exists():
        rec, log = pickle.loads(rec_path.read_bytes())
    else:
        t = time.perf_counter()
        des = design_experiment(model, args.duration, amplitude_fraction=0.8, valve_bandwidth_hz=15.0)
        print(f"design: {des.name} ({time.perf_counter() - t:.0f} s)", flush=True)
        t = time.perf_counter()
        rec, log = idn.synthesize_recording(model, des.schedule, args.duration, rate=RATE, noise_mm=NOISE_MM,
                                            frame_offset=FRAME, time_offset=CLOCK, dt=1e-3, simulator="nonlinear",
                                            seed=1)
        print(f"recording: {time.perf_counter() - t:.0f} s", flush=True)
        rec_path.write_bytes(pickle.dumps((rec, log)))
    rows = {}
    for update in args.updates.split(","):
        t = time.perf_counter()
        res = idn.fit_parameters(model, [idn.Recording(rec, log, "designed")], initial=start, simulator="corrected",
                                 progress=False, max_iter=200, jacobian_update=update)
        j = res.to_json()
        row = {"seconds": time.perf_counter() - t, "converged": j["converged"],
               "simulations": j["timings_s"].get("nonlinear simulations (count)"),
               "correlation_alpha_beta": j["correlation"].get("alpha,beta"),
               "damping_ratio_mode1": j["damping_ratio_mode1"], "timings_s": j["timings_s"]}
        for k in truth:
            row[k] = {"value": j[k], "error_rel": j[k] / truth[k] - 1, "std_rel": j["std"][k] / j[k],
                      "error_sigma": (j[k] - truth[k]) / j["std"][k]}
        rows[update] = row
        print(f"{update}: {row['seconds']:.0f} s, converged {row['converged']}, "
              + ", ".join(f"{k} {100 * row[k]['error_rel']:+.3f} % ({row[k]['error_sigma']:+.2f} sigma, "
                          f"sigma {100 * row[k]['std_rel']:.3g} %)" for k in truth)
              + f", corr(alpha, beta) {row['correlation_alpha_beta']:+.3f}", flush=True)
    meta = {"machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
            "python": platform.python_version(), "mesh": args.mesh, "duration_s": args.duration, "truth": truth,
            "start": start}
    (out / f"fit_{args.mesh}.json").write_text(json.dumps({"meta": meta, "fits": rows}, indent=1, default=float))


if __name__ == "__main__":
    main()
