"""Robustness of the controllers to model mismatch (issue 17): the closed-loop experiments on the nonlinear plant
with its Young's modulus and Rayleigh damping off by +-20 % (four corners) and 0.2 mm marker noise.

    python scripts/mismatch_study.py REPORT_DIR [--controller ctrl_scheduled.npz] [--mesh coarse] [--out F.json]

REPORT_DIR: a ``softjax reproduce`` output (its lin.npz and controller files). Checkpoints after every run (the
output JSON) and resumes from it."""

import argparse
import json
from pathlib import Path

import numpy as np

import softjax as sj
from softjax import experiments as X
from softjax.control import load_controller
from softjax.linearize import load_linearization
from softjax.pipeline import experiment_settings
from softjax.pipeline._config import shipped_robot_path, task_options


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("report")
    ap.add_argument("--controller", default="ctrl_scheduled.npz")
    ap.add_argument("--mesh", default="coarse")
    ap.add_argument("--corners", default="1.2,1.2;1.2,0.8;0.8,1.2;0.8,0.8", help="f_E,f_damping;...")
    ap.add_argument("--noise", type=float, default=2e-4, help="marker noise, m")
    ap.add_argument("--feedforward", default="dynamic", choices=("dynamic", "quasi-static"))
    ap.add_argument("--curl-fraction", type=float, default=None,
                    help="pose tasks' fraction of the curled pressures (default: reproduce's mismatch_curl_fraction)")
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    rep = Path(a.report)
    out = Path(a.out or f"docs/mismatch/mismatch_{a.mesh}_{Path(a.controller).stem}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    robot = sj.load_robot(shipped_robot_path(a.mesh))
    model = sj.FEModel.from_robot(robot)
    lin = load_linearization(rep / "lin.npz")
    ctrl = load_controller(rep / a.controller)
    S = experiment_settings(a.mesh)
    cf = S["mismatch_curl_fraction"] if a.curl_fraction is None else a.curl_fraction
    kw = task_options({**S, "circle_feedforward": a.feedforward}, curl_fraction=cf)
    corners = [tuple(float(x) for x in c.split(",")) for c in a.corners.split(";")]
    done = json.loads(out.read_text())["corners"] if out.exists() else None

    def save(entries):
        out.write_text(json.dumps({"mesh": a.mesh, "controller": a.controller, "noise_m": a.noise, "curl_fraction": cf,
                                   "feedforward": a.feedforward, "corners": entries}, indent=1))

    entries = X.mismatch_study(lin, ctrl, model, corners=corners, noise=a.noise, material=robot.material, done=done,
                               on_result=save, task_options=kw)
    save(entries)
    for e in entries:
        row = [f"E x{e['E_factor']:.1f}, damping x{e['damping_factor']:.1f}:"]
        for t in ("to_rest", "to_curled"):
            row.append(f"{t} " + (e[t]["error"] if "error" in e[t] else
                                  f"ITAE {e[t]['improvement_percent']['itae']:.1f} %"))
        c = e["circle"]
        row.append("circle " + (c["error"] if "error" in c else f"max error {1e2 * c['open_loop']['max_error_m']:.2f}"
                                f" -> {1e2 * c['closed_loop']['max_error_m']:.2f} cm"))
        print("  ".join(row), "better on every task:", all(e["better_than_open_loop"].values()))
    print("wrote", out)


if __name__ == "__main__":
    np.set_printoptions(precision=4)
    main()
