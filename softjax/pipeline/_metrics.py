"""``metrics.json`` of reproduce: every number of the run, and a loud check of the keys users' scripts read."""

from __future__ import annotations

import time

import numpy as np

from ..errors import SoftjaxError
from ._config import PAPER_CIRCLE_MAX_ERROR_M, PAPER_TABLE1
from ._run import ReproduceRun
from ._stages import snapshot_amplitude
from ..modes import modal_damping_ratios

__all__ = ["collect_metrics", "check_contract_keys"]


def collect_metrics(run: ReproduceRun, st: dict, li: dict, red: dict, sy: dict, exps: dict, idr: dict, sch: dict,
                    exps_s: dict, mis: dict) -> dict:
    """The metrics dict from the stages' results (statics, linearization, reduction, synthesis, experiments,
    identification, the scheduled controller, its experiments and the mismatch study)."""

    model, robot, zmax, cache = run.model, run.robot, run.zmax, run.cache
    freqs, rom = li["freqs"], red["rom"]
    zeta = modal_damping_ratios(freqs, robot.rayleigh_alpha, robot.rayleigh_beta)
    table1 = {"to_rest": exps["to-rest"].metrics, "to_curled": exps["to-curled"].metrics}
    info = {k: v for k, v in sy["ctrl"].info.items() if isinstance(v, (int, float, bool))}
    return {
        "mesh": {"name": run.mesh, "nodes": model.mesh.n_nodes, "tets": model.mesh.n_tets, "free_dofs": model.n},
        "mass_kg": model.total_mass(robot.density),
        "equilibrium_gravity": {"iterations": st["iterations"], "residual": st["residual"],
                                "markers": {n: p.tolist() for n, p in zip(model.marker_names, st["markers"])}},
        "robot": {"young_modulus_pa": robot.young_modulus, "poisson_ratio": robot.poisson_ratio,
                  "density_kg_m3": robot.density, "rayleigh_alpha": robot.rayleigh_alpha,
                  "rayleigh_beta": robot.rayleigh_beta, "max_pressure_pa": float(zmax.max()),
                  "pressure_gain": float(np.max(model.cavity_gains))},
        "single_cavity_max_pressure": st["singles"],
        "workspace": st["workspace"],
        "tip_sag_m": float(np.asarray(model.marker_rest)[st["tip"]][2] - st["markers"][st["tip"]][2]),
        "modes_hz": freqs.tolist(), "modal_damping_ratio": zeta.tolist(),
        "reduction": {"r": rom.r, "snapshot_amplitude_pa": snapshot_amplitude(run), "pod_vectors": rom.k,
                      "n_snapshots": red["n_snapshots"],
                      "pod_rom_frequencies_hz": red["pod_rom_hz"].tolist(),
                      "energy_fraction": red["energy_5"], "sigma_fraction": red["sigma_5"],
                      "paper_sigma_fraction": 0.714, "singular_values": red["singular_values"][:40].tolist()},
        "controller": {**info, "rightmost_full_order_real": float(np.max(sy["rightmost"].real)),
                       "sampled_loop_max_abs_eig": float(np.max(np.abs(sy["sampled"])))},
        "table1": table1,
        "controller_pod": {k: v for k, v in sy["pod_info"].items() if isinstance(v, (int, float, bool))},
        "pod_linear": sy["pod_linear"], "modal_linear": sy["modal_linear"],
        "circle": {**exps["circle"].metrics, "paper_max_error_m": PAPER_CIRCLE_MAX_ERROR_M},
        "table1_scheduled": {"to_rest": exps_s["to-rest"].metrics, "to_curled": exps_s["to-curled"].metrics},
        "circle_scheduled": {**exps_s["circle"].metrics, "paper_max_error_m": PAPER_CIRCLE_MAX_ERROR_M},
        "scheduled_controller": {"n_points": len(sch["points"]), "points": sch["points"], "seconds": sch["seconds"]},
        "mismatch_study": mis,
        "identification": idr,
        "paper_table1": PAPER_TABLE1,
        "timings_s": cache.timings, "cached": cache.cached, "total_s": time.perf_counter() - run.t_start,
        "vtu_series": bool(run.vtu),
    }


def check_contract_keys(m):
    """The keys of metrics.json that users' scripts read (docs: contract section 6): a loud error if one is missing."""
    need = [("table1", t, k) for t in ("to_rest", "to_curled") for k in ("open_loop", "closed_loop",
                                                                          "improvement_percent", "step_m")]
    need += [("circle", k) for k in ("open_loop", "closed_loop", "radius_m", "center_offset_m")]
    need += [("table1_scheduled", t, k) for t in ("to_rest", "to_curled") for k in ("open_loop", "closed_loop",
                                                                                    "improvement_percent", "step_m")]
    need += [("circle_scheduled", k) for k in ("open_loop", "closed_loop", "radius_m", "center_offset_m")]
    need += [("identification",), ("mismatch_study", "corners")]
    for path in need:
        d = m
        for k in path:
            if not isinstance(d, dict) or k not in d:
                raise SoftjaxError(f"reproduce: metrics.json lacks {'.'.join(path)}")
            d = d[k]
    for k in ("open_loop", "closed_loop"):
        for t in ("to_rest", "to_curled"):
            if not {"itae", "settling_time_s", "max_error_m"} <= set(m["table1"][t][k]):
                raise SoftjaxError(f"reproduce: metrics.json table1.{t}.{k} lacks itae/settling_time_s/max_error_m")
        if "max_error_m" not in m["circle"][k]:
            raise SoftjaxError(f"reproduce: metrics.json circle.{k} lacks max_error_m")

