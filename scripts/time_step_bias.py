"""Bias of the corrected fit from its nonlinear time step (issue 18): the Gauss-Newton estimate of how far the
estimates move when the fitted model steps at dt / 4 (the default) and the recording came from a finer step.

    python scripts/time_step_bias.py --recording docs/large_motion/...pkl

At the truth, the markers of the nonlinear model at ``--fine`` (default dt / 8) minus those at the fit's
``nonlinear_dt`` (dt / 4), on the fit's 120 Hz grid, are regressed on the sensitivities d markers / d log p at
dt / 4: delta log p = lstsq(J, y_fine - y_fit) — the first-order shift of a least-squares fit, frame and clock
offset held (a simplification: the fit also re-registers).
"""

from __future__ import annotations

import argparse
import os
import pickle
from pathlib import Path

import numpy as np

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]
NAMES = ("alpha", "beta", "young_modulus")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recording", required=True, help="pickle (recording, pressure log, meta) of the study script")
    ap.add_argument("--mesh", default="coarse")
    ap.add_argument("--rate", type=float, default=120.0)
    ap.add_argument("--duration", type=float, default=5.5)
    ap.add_argument("--fine", type=int, default=8, help="the finer step is dt / FINE")
    args = ap.parse_args()
    import softjax as sj

    rec, log, meta = pickle.loads(Path(args.recording).read_bytes())
    robot = sj.load_robot(ROOT / "meshes" / f"arm_{args.mesh}.toml")
    model = sj.FEModel.from_robot(robot)
    dt = 1.0 / args.rate
    out = {}
    for div, sens in ((4, NAMES), (args.fine, None)):
        nl = sj.NonlinearSimulator(model, dt / div)
        tr = nl.run(log, args.duration, sensitivities=sens)
        out[div] = (tr.markers[::div], None if sens is None else tr.marker_sensitivities[::div], tr.seconds)
        print(f"dt / {div}: {tr.seconds:.0f} s", flush=True)
    y4, J, _ = out[4]
    yf = out[args.fine][0]
    n = min(len(y4), len(yf))
    d = (yf[:n] - y4[:n]).reshape(-1)
    A = J[:n].reshape(-1, len(NAMES))
    shift = np.linalg.lstsq(A, d, rcond=None)[0]
    print(f"rms marker difference dt/{args.fine} - dt/4: {np.sqrt(np.mean(d ** 2)) * 1e3:.4f} mm")
    for k, s in zip(NAMES, shift):
        print(f"  first-order shift of a fit at dt / 4 to data from dt / {args.fine}: {k} {100 * s:+.4f} %")


if __name__ == "__main__":
    main()
