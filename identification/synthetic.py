"""Synthetic motion-capture recordings for demos and tests (what a real session looks like, with known truth).

The pressure schedule is first sampled on the pressure log's own clock and rate (zero-order hold: the log is
what the fit will see), then simulated with the *given* parameters on a finer step than a fit uses (default
1 ms), and sampled on the marker clock: marker time t corresponds to pressure time t + time_offset. Then the
markers are moved to a mocap frame by a rigid transform, noise is added (Gaussian, noise_mm per coordinate),
gaps are cut (runs of missing frames per marker) and the file is written in mm.
"""

from __future__ import annotations

import numpy as np

import softjax as sj
from softjax.errors import SoftjaxError
from softjax.schedule import PressureSchedule

from .recordings import MarkerRecording
from .registration import rotation_matrix

__all__ = ["synthesize_recording"]


def synthesize_recording(model, schedule: PressureSchedule, duration: float, *, rate: float = 120.0,
                         pressure_rate: float = 50.0, noise_mm: float = 0.2, dropout: float = 0.02,
                         gap_frames: int = 6, frame_offset=(0.0, 0.0, 0.0, 0.0, 0.0, 0.0), time_offset: float = 0.0,
                         dt: float = 1e-3, integrator: str = "trapezoidal", simulator: str = "linear",
                         parameters: dict | None = None, seed: int = 0):
    """(MarkerRecording in the mocap frame, PressureSchedule of the log) with the truth in ``parameters``
    (alpha, beta, young_modulus; default the robot's). ``frame_offset``: (rx, ry, rz) in degrees (rotation
    vector) and (tx, ty, tz) in mm, applied as y_mocap = R^T (y_model - t). ``dropout``: fraction of frames
    missing per marker, in gaps of ``gap_frames``."""
    robot = model.robot
    par = {"alpha": robot.rayleigh_alpha, "beta": robot.rayleigh_beta, "young_modulus": robot.young_modulus}
    par.update(parameters or {})
    rng = np.random.default_rng(seed)
    # the pressure log on its own clock (covering the marker span shifted by the offset)
    t_log = np.arange(0.0, duration + time_offset + 1.0 / pressure_rate + 1e-12, 1.0 / pressure_rate)
    log = PressureSchedule(t_log, schedule.sample(t_log), tuple(schedule.actuator_names), "zoh", "synthetic log")
    mat = sj.Material(par["young_modulus"], robot.poisson_ratio, robot.density)
    T_end = duration + max(time_offset, 0.0) + 2 * dt
    if simulator == "linear":
        eq = sj.solve_equilibrium(model, mat)
        lin = sj.linearize(model, eq.u, None, mat, alpha=par["alpha"], beta=par["beta"])
        tr = sj.LinearSimulator(lin, dt, integrator).run(log, T_end, initial="equilibrium")
    elif simulator == "nonlinear":
        sim = sj.NonlinearSimulator(model, dt, integrator, material=mat, alpha=par["alpha"], beta=par["beta"])
        tr = sim.run(log, T_end, initial="equilibrium")
    else:
        raise SoftjaxError(f"unknown simulator {simulator!r}")
    t_mk = np.arange(0.0, duration + 1e-12, 1.0 / rate)
    s = t_mk + time_offset
    if np.any(s < 0):
        raise SoftjaxError("time_offset makes marker frames precede the pressure log")
    Y = np.stack([np.stack([np.interp(s, tr.times, tr.markers[:, k, c]) for c in range(3)], 1)
                  for k in range(tr.markers.shape[1])], 1)  # (F, k, 3) model frame
    w = np.radians(np.asarray(frame_offset[:3], float))
    R = np.asarray(rotation_matrix(w))
    t = np.asarray(frame_offset[3:], float) * 1e-3
    Ym = (Y - t) @ R  # y_mocap = R^T (y - t); the fit estimates (R, t) with y = R y_mocap + t
    Ym = Ym + rng.normal(0.0, noise_mm * 1e-3, Ym.shape)
    F, k = Ym.shape[:2]
    if dropout > 0:
        n_gaps = int(round(dropout * F / gap_frames))
        for j in range(k):
            for _ in range(n_gaps):
                a = int(rng.integers(0, max(F - gap_frames, 1)))
                Ym[a:a + gap_frames, j] = np.nan
    rec = MarkerRecording(t_mk, Ym, list(model.marker_names), "synthetic", "mm")
    return rec, log
