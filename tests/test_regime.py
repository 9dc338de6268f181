"""The shipped arm in the paper's regime (issue: centimetre-scale curling): the calibrated single-cavity response
and the coarse/paper mesh agreement, convergence across the workspace the experiments use, the loud failure
beyond the model's limit, robust nonlinear steps at the new pressures, the experiments' metrics keys."""

import json
import time

import numpy as np
import pytest

import softjax as sj
from softjax import experiments as X
from softjax.kinematics import state_summary
from softjax.schedule import PressureSchedule

from conftest import ROOT

CAL = ROOT / "docs" / "calibration"


@pytest.fixture(scope="module")
def arm(arm_robot, arm_model):
    rest = sj.solve_equilibrium(arm_model)
    lin = sj.linearize(arm_model, rest.u, np.zeros(arm_model.m))
    return arm_robot, arm_model, rest, lin


def test_material_and_limits_are_the_documented_ones(arm):
    """The TOMLs carry the values meshes/README.md derives (Dragon Skin 30, 200 kPa, the coarse pressure_gain)."""
    robot, model, _, _ = arm
    paper = sj.load_robot(ROOT / "meshes" / "arm_paper.toml")
    for r in (robot, paper):
        assert r.young_modulus == pytest.approx(2 * 0.593e6 / 1.75 * (1 + r.poisson_ratio), rel=1e-3)
        assert r.density == 1080.0 and np.all(r.max_pressures == 200e3)
    gain = json.loads((CAL / "gain_coarse.json").read_text())["pressure_gain"]
    assert all(a.pressure_gain == gain for a in robot.actuators)
    assert all(a.pressure_gain == 1.0 for a in paper.actuators)


def test_single_cavity_response_matches_arm_paper(arm):
    """Each segment's cavity alone at max_pressure: the coarse tip motion within 10 % of arm_paper's (recorded
    by scripts/calibrate_arm.py response --mesh paper), its own segment visibly bent, the walls within limits."""
    robot, model, rest, _ = arm
    ref = json.loads((CAL / "response_paper.json").read_text())["singles"]
    for k, name in enumerate(("cavity_1", "cavity_5", "cavity_9")):
        z = np.zeros(model.m)
        z[model.cavity_names.index(name)] = robot.max_pressures[0]
        eq = sj.solve_equilibrium(model, None, z, u0=rest.u)
        s = state_summary(model, eq.u, rest.u)
        paper_tip = ref[name]["tip_distance_m"]
        assert s["tip_distance_m"] == pytest.approx(paper_tip, rel=0.10), name
        assert s["segment_bend_deg"][k] > 5.0  # its own segment bends visibly ...
        assert max(np.delete(s["segment_bend_deg"], k)) < 0.5 * s["segment_bend_deg"][k]  # ... the others less
        assert s["min_J"] > 0.3 and s["max_principal_stretch"] < 3.0  # Dragon Skin 30 breaks at stretch 4.64
        assert 0 < s["cavity_volume_change"][name] < 2.0
        assert eq.converged and np.min(np.asarray(model.element_jacobians(eq.u))) > 0


@pytest.mark.slow
def test_every_cavity_alone_at_max_pressure_converges(arm):
    """All 12 cavities alone at max_pressure (the default run checks one per segment in
    test_single_cavity_response_matches_arm_paper; the four columns are rotations of each other)."""
    robot, model, rest, lin = arm
    for i in range(model.m):
        z = np.zeros(model.m)
        z[i] = robot.max_pressures[i]
        eq = sj.solve_equilibrium(model, None, z, u0=rest.u)
        assert eq.converged and np.min(np.asarray(model.element_jacobians(eq.u))) > 0


def test_workspace_converges_and_curls_by_centimetres(arm):
    """Equilibria across the workspace: the curled pose (>= 10 cm) and the circle's feedforward pressures, none
    with an inverted element (every cavity alone: the slow test above, one per segment in the default run)."""
    robot, model, rest, lin = arm
    zmax = robot.max_pressures
    zc = X.curled_pressures(lin, z_max=zmax, fraction=1.0)
    assert np.all((zc >= 0) & (zc <= zmax)) and np.count_nonzero(zc) == 6
    eq = sj.solve_equilibrium(model, None, zc, u0=rest.u)
    s = state_summary(model, eq.u, rest.u)
    assert s["tip_distance_m"] >= 0.10
    tip0 = np.asarray(model.marker_positions(rest.u))[-1]
    d = X.curl_direction(lin, z_max=zmax)
    c = tip0 + 0.045 * np.array([d[0], d[1], 0.0])
    u = rest.u
    for ph in np.linspace(0, 2 * np.pi, 6, endpoint=False):
        target = c + 0.035 * np.array([np.cos(ph), np.sin(ph), 0.0])
        p_lin0 = np.asarray(lin.markers_q0).reshape(-1, 3)[-1]
        z, _, _ = X.inverse_statics(lin, target - tip0 + p_lin0, z_max=zmax, axes=(0, 1))
        eq = sj.solve_equilibrium(model, None, z, u0=u)
        u = eq.u
        assert eq.converged and np.min(np.asarray(model.element_jacobians(u))) > 0


@pytest.mark.slow  # 94 s of the default run (2026-12-19); the one-line divergence error is also tested on small meshes
def test_load_beyond_the_limit_fails_loudly(arm):
    """Three times max_pressure on one cavity balloons it past its limit point: a ConvergenceError that names
    the load reached, in kPa, and the cavity's volume there, within a bounded time; the last good state kept."""
    robot, model, rest, _ = arm
    z = np.zeros(model.m)
    z[0] = 3 * robot.max_pressures[0]
    t = time.perf_counter()
    with pytest.raises(sj.ConvergenceError) as ei:
        sj.solve_equilibrium(model, None, z, u0=rest.u)
    assert time.perf_counter() - t < 240
    msg = str(ei.value)
    assert "kPa" in msg and "cavity_1 volume" in msg and "limit point" in msg and "\n" not in msg
    res = ei.value.result
    assert 0.2 < res.load_factor < 1.0 and np.all(np.isfinite(res.u))
    assert np.min(np.asarray(model.element_jacobians(res.u))) > 0


def test_nonlinear_steps_to_and_from_the_curled_pose(arm):
    """The open-loop pressure steps of the experiments (the hardest nonlinear steps: ballooned cavities inflated
    or released at once) converge at dt = 10 ms and move the tip the right way."""
    robot, model, rest, lin = arm
    zc = X.curled_pressures(lin, z_max=robot.max_pressures, fraction=1.0)
    curled = sj.solve_equilibrium(model, None, zc, u0=rest.u)
    sim = sj.NonlinearSimulator(model, 0.01, reference_u=rest.u)
    tip_rest = np.asarray(model.marker_positions(rest.u))[-1]
    tip_curled = np.asarray(model.marker_positions(curled.u))[-1]
    up = sim.run(PressureSchedule.constant(zc, model.cavity_names), 0.15, u0=rest.u)
    down = sim.run(PressureSchedule.constant(np.zeros(model.m), model.cavity_names), 0.15, u0=curled.u)
    step = np.linalg.norm(tip_curled - tip_rest)
    assert np.linalg.norm(up.markers[-1, -1] - tip_rest) > 0.1 * step  # moving towards the curled pose
    assert np.linalg.norm(down.markers[-1, -1] - tip_curled) > 0.1 * step  # released towards rest
    assert np.all(np.isfinite(up.markers)) and np.all(np.isfinite(down.markers))


def test_circle_towards_one_side_metrics(arm, arm_ctrl):
    """The circle of the experiments lies to one side of the rest tip (centre offset >= radius) and reports the
    contract's keys; pose tasks report step_m."""
    lin, rom, ctrl = arm_ctrl
    res = X.run_experiment(lin, ctrl, "circle", "linear", radius=0.035, center_offset=0.045, period=2.0, periods=1)
    m = res.metrics
    assert m["radius_m"] == pytest.approx(0.035) and m["center_offset_m"] == pytest.approx(0.045)
    assert m["center_offset_m"] >= m["radius_m"]
    for k in ("open_loop", "closed_loop"):
        assert {"itae", "max_error_m"} <= set(m[k])
    rest_tip = np.asarray(lin.markers_q0).reshape(-1, 3)[-1]  # the linear plant's rest equilibrium tip
    r = np.linalg.norm(res.reference[-1, :2] - np.asarray(m["center_m"])[:2])
    assert r == pytest.approx(0.035, rel=1e-6)  # on the circle after the spiral-in
    np.testing.assert_allclose(res.reference[0], rest_tip, atol=1e-12)  # the reference starts at the rest tip
    d = X.curl_direction(lin, z_max=ctrl.z_max)
    np.testing.assert_allclose((np.asarray(m["center_m"]) - rest_tip)[:2], 0.045 * d, atol=1e-12)
    pose = X.run_experiment(lin, ctrl, "to-curled", "linear", duration=1.0)
    assert pose.metrics["step_m"] > 0.05


def test_valve_lag_slows_the_applied_step(arm_ctrl):
    """valve_time_constant: the applied pressures follow the commanded step through a first-order lag (open and
    closed loop), so the tip starts moving later than with ideal valves; a negative constant is refused."""
    lin, rom, ctrl = arm_ctrl
    ideal = X.run_experiment(lin, ctrl, "to-curled", "linear", duration=0.3)
    lag = X.run_experiment(lin, ctrl, "to-curled", "linear", duration=0.3, valve_time_constant=0.1)
    k = 5  # 50 ms
    for a, b in ((ideal.open_tip, lag.open_tip), (ideal.closed_tip, lag.closed_tip)):
        assert np.linalg.norm(b[k] - b[0]) < 0.7 * np.linalg.norm(a[k] - a[0])
    with pytest.raises(sj.SoftjaxError, match="valve time constant"):
        X.run_experiment(lin, ctrl, "to-curled", "linear", duration=0.1, valve_time_constant=-1.0)
