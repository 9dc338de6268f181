"""Fixed inputs of the reproduce pipeline: the shipped arm, the experiment settings, the identification demo's
hidden arm, and the paper's numbers the report compares with."""

from __future__ import annotations

import os
from pathlib import Path

from ..errors import SoftjaxError

__all__ = ["PAPER_TABLE1", "PAPER_CIRCLE_MAX_ERROR_M", "HIDDEN_FACTORS", "FITTED", "ID_PRESSURE_FRACTION",
           "ID_VALVE_BANDWIDTH_HZ", "ID_TRUTH_DT", "ID_FRAME_OFFSET", "ID_CLOCK_OFFSET_S", "shipped_robot_path",
           "experiment_settings", "hidden_parameters", "task_options"]

PAPER_TABLE1 = {"to_rest": {"itae_open": 691.52, "itae_closed": 224.56, "itae_pct": 67.53, "ts_open": 6.53,
                            "ts_closed": 2.7, "ts_pct": 58.65},
                "to_curled": {"itae_open": 242.19, "itae_closed": 209.24, "itae_pct": 13.61, "ts_open": 3.52,
                              "ts_closed": 1.6, "ts_pct": 54.55}}
PAPER_CIRCLE_MAX_ERROR_M = 0.01175
# the "real arm" of the identification demo (hidden from the fit), relative to the nominal TOML: 20 % stiffer,
# 50 % more mass damping, 25 % less stiffness damping (the designed schedule separates alpha from beta)
HIDDEN_FACTORS = {"alpha": 1.5, "beta": 0.75, "young_modulus": 1.2}
FITTED = ("alpha", "beta", "young_modulus")
# identification demo: the schedule `softjax design-experiment` proposes (resonant multisines) at this fraction of
# max_pressure, within a valve bandwidth (Hz): large motions, where the linearization about rest is biased and the
# corrected (nonlinear) fit is used
ID_PRESSURE_FRACTION = 0.8
ID_VALVE_BANDWIDTH_HZ = 15.0
# the demo recording's truth: the full-order nonlinear model at this step (s), finer than the fit's (dt / 4)
ID_TRUTH_DT = 1e-3
# the demo session's unknown mocap frame (rotation vector in deg, translation in mm, as `softjax record
# --frame-offset`) and the pressure log's clock offset (s): the README's CLI demo values
ID_FRAME_OFFSET = (2.0, -1.0, 3.0, 5.0, -3.0, 10.0)
ID_CLOCK_OFFSET_S = 0.05


def shipped_robot_path(mesh: str = "coarse") -> Path:
    """Path of ``meshes/arm_<mesh>.toml`` (repo checkout, or $SOFTJAX_MESHES)."""
    candidates = []
    if os.environ.get("SOFTJAX_MESHES"):
        candidates.append(Path(os.environ["SOFTJAX_MESHES"]))
    candidates.append(Path(__file__).resolve().parents[2] / "meshes")
    for d in candidates:
        p = d / f"arm_{mesh}.toml"
        if p.is_file():
            return p
    raise SoftjaxError(f"shipped arm_{mesh}.toml not found in {', '.join(map(str, candidates))}; set SOFTJAX_MESHES")


def experiment_settings(mesh):
    """Experiment settings (the same for both meshes; part of every stage's cache key)."""
    return dict(pose_duration=8.0, circle_period=4.0, circle_periods=1, circle_radius=0.035,
                circle_center_offset=0.045, curl_fraction=1.0, snapshot_dt=0.01, snapshot_stride=2,
                snapshot_fraction=0.75, snapshot_duration=0.5, workspace_fractions=(0.5, 1.0), id_duration=2.0,
                id_dt=0.01,
                id_max_iter=200, vtu_stride=25, schedule_points=11, schedule_path_points=2, schedule_damping="plant",
                circle_feedforward="iterated", mismatch_corners=((1.2, 0.8), (0.8, 1.2)), mismatch_noise=2e-4,
                mismatch_curl_fraction=0.8)


def task_options(settings: dict, *, curl_fraction: float | None = None) -> dict:
    """:func:`softjax.experiments.run_experiment` keywords of each task from the experiment settings (the pose
    tasks' duration and curl fraction, the circle's geometry, period and feedforward)."""
    S = settings
    pose = dict(duration=S["pose_duration"], curl_fraction=S["curl_fraction"] if curl_fraction is None
                else curl_fraction)
    return {"to-rest": pose, "to-curled": dict(pose),
            "circle": dict(period=S["circle_period"], periods=S["circle_periods"], radius=S["circle_radius"],
                           center_offset=S["circle_center_offset"], curl_fraction=S["curl_fraction"],
                           feedforward=S["circle_feedforward"])}


def hidden_parameters(robot) -> dict:
    """The identification demo's "real arm": :data:`HIDDEN_FACTORS` times the robot TOML's values."""
    return {k: f * {"alpha": robot.rayleigh_alpha, "beta": robot.rayleigh_beta,
                    "young_modulus": robot.young_modulus}[k] for k, f in HIDDEN_FACTORS.items()}
