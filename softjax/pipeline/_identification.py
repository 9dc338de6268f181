"""The identification demo stage of reproduce: a large-motion recording of an arm with hidden parameters under the
schedule ``design-experiment`` proposes, the corrected (nonlinear) fit of alpha, beta and E with the mocap frame and
the clock offset, the controller re-synthesized from the identified linearization, and the closed loop to rest on
the hidden arm with the nominal and the identified controller."""

from __future__ import annotations

import time

import numpy as np

from ._config import (FITTED, ID_CLOCK_OFFSET_S, ID_FRAME_OFFSET, ID_PRESSURE_FRACTION, ID_TRUTH_DT,
                      ID_VALVE_BANDWIDTH_HZ)
from ._run import ReproduceRun
from .. import control as C
from .. import experiments as X
from ..equilibrium import solve_equilibrium
from ..linearize import linearize
from ..rom import reduce_linearization

__all__ = ["run_identification"]


def _design(run: ReproduceRun):
    """The schedule ``softjax design-experiment`` proposes for the nominal arm (the user's prior), and its time."""
    from identification.design import design_experiment

    t = time.perf_counter()
    des = design_experiment(run.model, run.settings["id_duration"], amplitude_fraction=ID_PRESSURE_FRACTION,
                            valve_bandwidth_hz=ID_VALVE_BANDWIDTH_HZ)
    return des, time.perf_counter() - t


def _fit(run: ReproduceRun, schedule):
    """The synthetic session (the hidden arm simulated by the full-order nonlinear model) and the corrected fit
    (writes ``identification_fit.png``). Returns (fit, the recording's largest marker excursion in m, seconds)."""
    import identification as idn

    S, model = run.settings, run.model
    t = time.perf_counter()
    rec, log = idn.synthesize_recording(model, schedule, S["id_duration"], parameters=run.hidden, dt=ID_TRUTH_DT,
                                        simulator="nonlinear", frame_offset=ID_FRAME_OFFSET,
                                        time_offset=ID_CLOCK_OFFSET_S)
    rec_s = time.perf_counter() - t
    P = rec.positions
    excursion = float(np.nanmax(np.linalg.norm(P - P[:1], axis=2)))
    # as a user's session: the mocap frame and the pressure log's clock offset are unknown and fitted too
    fit = idn.fit_parameters(model, [idn.Recording(rec, log, "designed")], fit=list(FITTED), dt=S["id_dt"],
                             simulator="corrected", frame="auto", time_offset="auto", max_iter=S["id_max_iter"],
                             progress=True, checkpoint=run.out / ".cache" / "identification_checkpoint.pkl")
    idn.plot_fit(fit, run.out / "identification_fit.png")
    return fit, excursion, rec_s


def _linearization_of(run: ReproduceRun, material, alpha, beta):
    """Linearization at the gravity equilibrium of the arm with ``material`` and Rayleigh ``alpha``, ``beta``."""

    model = run.model
    return linearize(model, solve_equilibrium(model, material).u, np.zeros(model.m), material, alpha=alpha,
                     beta=beta)


def run_identification(run: ReproduceRun, rom, ctrl, z_curled) -> dict:
    """The demo (module docstring) as the ``identification`` stage; writes ``identification_fit.png`` and
    ``identified_to_rest.png``. ``rom``: the controller's ROM (its basis is reused), ``ctrl``: the nominal
    controller, ``z_curled``: the curled pose's pressures (the start of the step to rest)."""

    S, robot, hidden = run.settings, run.robot, run.hidden

    def identification():
        des, design_s = _design(run)
        fit, excursion, rec_s = _fit(run, des.schedule)
        v = fit.values
        lin_id = _linearization_of(run, robot.replace(young_modulus=v.get("young_modulus", robot.young_modulus)
                                                      ).material, v.get("alpha"), v.get("beta"))
        rom_id = reduce_linearization(lin_id, rom.basis, 10)
        ctrl_id = C.synthesize(lin_id, rom_id, z_max=run.zmax)
        # the "real arm": nonlinear model with the hidden parameters
        mat_h = robot.replace(young_modulus=hidden["young_modulus"]).material
        lin_h = _linearization_of(run, mat_h, hidden["alpha"], hidden["beta"])
        runs, open_tr = {}, None
        for label, c in (("nominal_controller", ctrl), ("identified_controller", ctrl_id)):
            r = X.run_experiment(lin_h, c, "to-rest", "nonlinear", model=run.model, material=mat_h,
                                 duration=S["pose_duration"], z_curled=z_curled, open_loop=open_tr)
            open_tr = r.open_trajectory  # the same open-loop run for both controllers
            runs[label] = r
        X.plot_experiment(runs["identified_controller"], run.out / "identified_to_rest.png",
                          title="to rest on the 'real' arm (hidden parameters), controller from the identified model")
        return {"fit": fit.to_json(), "hidden": hidden, "frame_offset": list(ID_FRAME_OFFSET),
                "design": dict(des.to_json(), seconds=design_s, amplitude_fraction=ID_PRESSURE_FRACTION,
                               valve_bandwidth_hz=ID_VALVE_BANDWIDTH_HZ),
                "recording": {"max_marker_excursion_m": excursion, "seconds": rec_s, "truth_dt_s": ID_TRUTH_DT,
                              "simulator": "nonlinear", "duration_s": S["id_duration"]},
                "clock_offset_s": ID_CLOCK_OFFSET_S,
                "nominal": {"alpha": robot.rayleigh_alpha, "beta": robot.rayleigh_beta,
                            "young_modulus": robot.young_modulus},
                "closed_loop": {k: r.metrics for k, r in runs.items()},
                "controller_identified": {k: v for k, v in ctrl_id.info.items() if isinstance(v, (int, float))}}

    settings = {"hidden": hidden, "fitted": FITTED, "fraction": ID_PRESSURE_FRACTION, "frame": ID_FRAME_OFFSET,
                "clock": ID_CLOCK_OFFSET_S, "valve": ID_VALVE_BANDWIDTH_HZ, "truth_dt": ID_TRUTH_DT,
                "simulator": "corrected", **{k: S[k] for k in ("id_duration", "id_dt", "id_max_iter")}}
    return run.cache.run("identification", settings, identification,
                         deps=("reduction", "synthesis", "experiment_to-rest"))
