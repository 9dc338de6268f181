"""The identification demo stage of reproduce: a synthetic recording of an arm with hidden parameters, fit of beta
and E (alpha held) with the mocap frame and the clock offset, the controller re-synthesized from the identified
linearization, and the closed loop to rest on the hidden arm with the nominal and the identified controller."""

from __future__ import annotations

import numpy as np

from ._config import FITTED, ID_CLOCK_OFFSET_S, ID_FRAME_OFFSET, ID_PRESSURE_FRACTION
from ._run import ReproduceRun
from .. import control as C
from .. import experiments as X
from ..equilibrium import solve_equilibrium
from ..linearize import linearize
from ..rom import reduce_linearization
from ..schedule import PressureSchedule

__all__ = ["run_identification"]


def _demo_schedule(run: ReproduceRun):
    """Pressure steps of three cavities (one per segment) at ID_PRESSURE_FRACTION of the smallest max_pressure."""

    names = run.model.cavity_names
    tt = np.array([0.0, 0.3, 1.2, 2.1])
    pz = ID_PRESSURE_FRACTION * float(run.zmax.min())
    return PressureSchedule.from_dict(tt, {names[0]: [pz, 0, 0, 2 * pz / 3], names[5]: [0, 0, 5 * pz / 6, 0],
                                           names[10]: [0, pz, 0, 0]}, names)


def _fit(run: ReproduceRun):
    """The synthetic session and the fit (writes ``identification_fit.png``)."""
    import identification as idn

    S, model = run.settings, run.model
    rec, log = idn.synthesize_recording(model, _demo_schedule(run), S["id_duration"], parameters=run.hidden,
                                        dt=2e-3, frame_offset=ID_FRAME_OFFSET, time_offset=ID_CLOCK_OFFSET_S)
    # as a user's session: the mocap frame and the pressure log's clock offset are unknown and fitted too
    fit = idn.fit_parameters(model, [idn.Recording(rec, log, "multi-step")], fit=list(FITTED), dt=S["id_dt"],
                             frame="auto", time_offset="auto", max_iter=S["id_max_iter"], progress=True,
                             checkpoint=run.out / ".cache" / "identification_checkpoint.pkl")
    idn.plot_fit(fit, run.out / "identification_fit.png")
    return fit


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
        fit = _fit(run)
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
                "clock_offset_s": ID_CLOCK_OFFSET_S,
                "nominal": {"alpha": robot.rayleigh_alpha, "beta": robot.rayleigh_beta,
                            "young_modulus": robot.young_modulus},
                "closed_loop": {k: r.metrics for k, r in runs.items()},
                "controller_identified": {k: v for k, v in ctrl_id.info.items() if isinstance(v, (int, float))}}

    settings = {"hidden": hidden, "fitted": FITTED, "fraction": ID_PRESSURE_FRACTION, "frame": ID_FRAME_OFFSET,
                "clock": ID_CLOCK_OFFSET_S, **{k: S[k] for k in ("id_duration", "id_dt", "id_max_iter")}}
    return run.cache.run("identification", settings, identification,
                         deps=("reduction", "synthesis", "experiment_to-rest"))
