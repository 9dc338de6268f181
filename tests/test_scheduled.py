"""Gain-scheduled control (issue 17) on arm_coarse: each frozen point certified and checked independently, the
blend continuous across the change of the nearest point, one point = the single-point controller, the file format,
the quasi-static feedforward and the CLI."""

import json

import numpy as np
import pytest

import softjax as sj
from softjax import control as C
from softjax import experiments as X
from softjax.cli import main as cli_main
from softjax.control.scheduled import ScheduledController, scheduling_pressures, synthesize_scheduled

from conftest import MESHES


@pytest.fixture(scope="module")
def family(arm_robot, arm_model, arm_gravity, arm_ctrl):
    """Rest and the curled pose at half of max_pressure: two certified points."""
    lin = arm_ctrl[0]
    Zs = scheduling_pressures(lin, 2, z_max=arm_robot.max_pressures, curl_fraction=0.5, n_path=1)
    sc, lins = synthesize_scheduled(arm_model, Zs, z_max=arm_robot.max_pressures, u_rest=arm_gravity.u)
    return sc, lins, Zs


def test_factor_reuse_gives_the_same_modes_and_static_gain(family):
    """synthesize_scheduled factorizes each point's K once (modes, creep vectors, static gain, frozen-loop check):
    the results equal those of fresh factorizations."""
    import scipy.sparse.linalg as spla

    from softjax.linalg import SparseSolver

    sc, lins, _ = family
    lin = lins[1]
    Kf = SparseSolver().factorize(lin.K.tocsc())
    f0, V0 = sj.lowest_modes(lin.K, lin.M, 5)
    f1, V1 = sj.lowest_modes(lin.K, lin.M, 5, factor=Kf)
    np.testing.assert_allclose(f1, f0, rtol=1e-10)
    np.testing.assert_allclose(np.abs(V1.T @ lin.M @ V0), np.eye(5), atol=1e-6)
    G = np.asarray(lin.C[:, lin.n:] @ spla.spsolve(lin.K.tocsc(), lin.H.T.toarray()))
    np.testing.assert_allclose(sc.gains[1], G, rtol=1e-8, atol=1e-12 * abs(G).max())


def test_each_point_certified_and_checked_independently(family):
    sc, lins, Zs = family
    assert np.linalg.norm(sc.tips[1] - sc.tips[0]) > 0.02  # the points are centimetres apart
    for i, (p, lin) in enumerate(zip(sc.points, lins)):
        np.testing.assert_allclose(lin.z0, Zs[i])
        # the frozen full-order loop's rightmost eigenvalue (shift-invert Arnoldi), independent of the LMI
        ev = C.closed_loop_rightmost(lin, p.rom, p.L, k=12)
        assert ev.real.max() <= -p.info["certified_rate"] < 0
        assert sc.point_info[i]["full_order_rightmost"] == pytest.approx(float(ev.real.max()), rel=1e-6)
        # the sampled-data loop with the observer at the control period
        assert np.abs(C.sampled_closed_loop_eigenvalues(lin, p, k=12)).max() < 1.0
    # the linearizations differ: the curled point is not the rest one
    assert abs(np.asarray(lins[1].markers_q0) - np.asarray(lins[0].markers_q0)).max() > 0.02


def test_weights_partition_of_unity_and_exact_at_points(family):
    sc = family[0]
    for i, tip in enumerate(sc.tips):
        w = sc.weights(tip)
        assert w[i] == 1.0 and w.sum() == 1.0
    mid = 0.5 * (sc.tips[0] + sc.tips[1])
    w = sc.weights(mid)
    np.testing.assert_allclose(w, [0.5, 0.5], atol=1e-12)


def _command(sc, xi, y, u_ref, xi_ref):
    """The blended command of :meth:`ScheduledController.control` at fixed observer states (no update)."""
    sc.xi = xi.copy()
    sc.reference = lambda t: (u_ref, xi_ref)  # noqa: E731
    z = sc.control(0.0, y)
    sc.xi = xi.copy()
    return z


def test_command_is_continuous_where_the_nearest_point_changes(family):
    sc = family[0]
    rng = np.random.default_rng(0)
    y0 = sc.points[0].y0.reshape(-1, 3).copy()
    xi = 1e-3 * rng.standard_normal(sc.xi.shape)
    u_ref = 0.3 * sc.z_max
    xi_ref = sc.steady_state(u_ref, sc.points[1].y0)
    d = sc.tips[1] - sc.tips[0]
    mid = 0.5 * (sc.tips[0] + sc.tips[1])
    jumps = []
    for eps in (1e-4, 1e-6):  # m on each side of the midpoint, where the nearest point changes
        za, zb = [_command(sc, xi, _with_tip(sc, y0, mid + s * eps * d / np.linalg.norm(d)), u_ref, xi_ref)
                  for s in (-1, 1)]
        jumps.append(float(np.abs(za - zb).max()))
    # the jump vanishes with the distance (Lipschitz blend): no bump at the switch
    assert jumps[1] < 1e-2 * jumps[0] + 1e-6 * sc.z_max.max()
    assert jumps[0] < 0.01 * sc.z_max.max()


def _with_tip(sc, y, tip):
    y = y.copy()
    y[sc.tip_row] = tip
    return y


def test_one_point_is_the_single_point_controller(arm_ctrl):
    lin, rom, ctrl = arm_ctrl
    tip = np.asarray(lin.markers_q0).reshape(-1, 3)[-1]
    row = list(lin.marker_names).index(sj.robot.tip_marker(lin.marker_names))
    sc = ScheduledController(points=[ctrl], tips=tip[None], tip_row=row, gains=lin.static_gain()[None])
    res1 = X.run_experiment(lin, ctrl, "to-rest", "linear", duration=1.0)
    res2 = X.run_experiment(lin, sc, "to-rest", "linear", duration=1.0)
    # one update on the same state: equal to round-off (the scheduled update is stacked: other order of the sums)
    rng = np.random.default_rng(2)
    xi = 1e-3 * rng.standard_normal(ctrl.Aa.shape[0])
    y = ctrl.y0.reshape(-1, 3) + 1e-3 * rng.standard_normal((len(ctrl.y0) // 3, 3))
    ref = (0.2 * ctrl.z_max, 1e-3 * rng.standard_normal(len(xi)))
    ctrl.reset(xi, lambda t: ref)
    sc.reset(xi, lambda t: ref)
    np.testing.assert_allclose(sc.control(0.0, y), ctrl.control(0.0, y), rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(sc.xi, ctrl.xi, rtol=0, atol=1e-11 * np.abs(ctrl.xi).max())
    # whole runs: the saturated loop itself amplifies round-off (the single controller with its reference scaled
    # by 1 + 1e-13 differs by 0.19 Pa, 9e-8 m after 1 s), so they agree to that level
    np.testing.assert_allclose(res2.closed_pressures, res1.closed_pressures, rtol=0, atol=2.0)
    np.testing.assert_allclose(res2.closed_tip, res1.closed_tip, rtol=0, atol=1e-6)
    c1 = X.run_experiment(lin, ctrl, "circle", "linear", period=2.0, periods=0)
    c2 = X.run_experiment(lin, sc, "circle", "linear", period=2.0, periods=0)
    # the circle's feedforward: the rest point's inverse statics on its own static gain = the single controller's
    np.testing.assert_allclose(c2.open_pressures, c1.open_pressures, atol=1e-6 * ctrl.z_max.max())
    np.testing.assert_allclose(c2.closed_tip, c1.closed_tip, rtol=0, atol=1e-6)


def test_file_round_trip(family, tmp_path):
    sc = family[0]
    path = sc.save(tmp_path / "sched.npz")
    sc2 = C.load_controller(path)
    assert isinstance(sc2, ScheduledController) and sc2.n_points == sc.n_points
    for a, b in zip(sc.points, sc2.points):
        np.testing.assert_array_equal(a.L, b.L)
        np.testing.assert_array_equal(a.F, b.F)
        np.testing.assert_array_equal(a.z0, b.z0)
    np.testing.assert_array_equal(sc2.tips, sc.tips)
    np.testing.assert_array_equal(sc2.gains, sc.gains)


def test_quasi_static_feedforward_is_local(family):
    sc, lins, Zs = family
    # at a point's own tip the blend is that point alone, and its inverse statics returns about its pressures
    Z, Y = sc.quasi_static(sc.tips[1][None])
    G = lins[1].static_gain()
    row = sc.tip_row
    reached = sc.tips[1] + G[3 * row:3 * row + 3] @ (Z[0] - Zs[1])
    assert np.linalg.norm((reached - sc.tips[1])[:2]) < 1e-4
    np.testing.assert_allclose(Y[0].reshape(-1, 3)[row], reached, atol=1e-12)
    assert np.all(Z >= 0) and np.all(Z <= sc.z_max)


def test_target_is_an_equilibrium_of_the_scheduled_loop(family):
    """Whatever the weights: at a target (z*, y*), each point's reference is its observer's fixed point."""
    sc = family[0]
    rng = np.random.default_rng(1)
    z_t = 0.4 * sc.z_max * rng.random(len(sc.z0))
    y_t = sc.points[1].y0 + 1e-3 * rng.standard_normal(sc.points[1].y0.shape)
    xi_t = sc.steady_state(z_t - sc.z0, y_t)
    y = y_t.reshape(-1, 3)
    for tip in (sc.tips[0], 0.3 * sc.tips[0] + 0.7 * sc.tips[1]):
        z = _command(sc, xi_t, _with_tip(sc, y, tip), z_t - sc.z0, xi_t)
        np.testing.assert_allclose(z, z_t, atol=1e-9 * sc.z_max.max())
    sc.xi = xi_t.copy()
    sc.control(0.0, y)
    np.testing.assert_allclose(sc.xi, xi_t, atol=1e-9 * (1 + np.abs(xi_t).max()))


def test_bad_scheduling_inputs(arm_model, arm_robot):
    with pytest.raises(C.ControlError, match="columns"):
        synthesize_scheduled(arm_model, np.zeros((2, 3)))
    with pytest.raises(C.ControlError, match="max_pressure"):
        synthesize_scheduled(arm_model, np.full((1, arm_model.m), 1e9))


def test_synthesize_cli_schedule_points(arm_ctrl, tmp_path, capsys):
    lin, rom, _ = arm_ctrl
    robot = str(MESHES / "arm_coarse.toml")
    out = tmp_path / "sched.npz"
    assert cli_main(["synthesize", robot, "--rom", str(rom.save(tmp_path / "rom.npz")), "--schedule-points", "2",
                     "--json", "--out", str(out)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["schedule_points"] == 2 and len(info["points"]) == 2
    assert all(p["full_order_rightmost"] < 0 for p in info["points"])
    sc = C.load_controller(out)
    assert isinstance(sc, ScheduledController) and sc.n_points == 2
    assert cli_main(["experiment", robot, "--controller", str(out), "--task", "to-rest", "--plant", "linear",
                     "--duration", "2", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["improvement_percent"]["itae"] > 30


@pytest.mark.slow
def test_scheduled_reaches_the_curled_pose_on_the_nonlinear_plant(arm_robot, arm_model, arm_gravity, arm_ctrl):
    """Where the single rest point settles 6.8 cm off the curled target (test_control's xfail), three scheduled
    points (rest, half way, the curled pose) reach it."""
    lin = arm_ctrl[0]
    Zs = scheduling_pressures(lin, 3, z_max=arm_robot.max_pressures)
    sc, _ = synthesize_scheduled(arm_model, Zs, z_max=arm_robot.max_pressures, u_rest=arm_gravity.u)
    res = X.run_experiment(lin, sc, "to-curled", "nonlinear", model=arm_model, duration=8.0)
    m = res.metrics
    assert m["step_m"] > 0.10
    assert m["closed_loop"]["settling_time_s"] is not None
    assert np.linalg.norm(res.closed_tip[-1] - res.reference[-1]) < 1e-3
    assert res.closed_pressures.min() >= 0 and np.all(res.closed_pressures <= sc.z_max[None, :])


def test_plant_damping_points_keep_the_plants_D_and_model_the_creep(arm_robot, arm_model, arm_gravity, arm_ctrl):
    """damping="plant": every point linearizes the nonlinear plant with its own constant Rayleigh D (rest
    stiffness), the curled point's basis gains the slow overdamped (creep) vector, and each frozen loop is still
    certified and checked."""
    lin = arm_ctrl[0]
    Zs = scheduling_pressures(lin, 2, z_max=arm_robot.max_pressures, curl_fraction=0.5, n_path=1)
    sc, lins = synthesize_scheduled(arm_model, Zs, z_max=arm_robot.max_pressures, u_rest=arm_gravity.u,
                                    damping="plant")
    D_plant = sj.dynamics.NonlinearSimulator(arm_model, 0.01, reference_u=arm_gravity.u).D
    for L in lins:
        assert abs(L.D - D_plant).max() <= 1e-12 * abs(D_plant).max()
    assert sc.point_info[0]["creep_vectors"] == 0 and sc.point_info[1]["creep_vectors"] >= 1
    assert sc.points[1].rom.k == 5 + sc.point_info[1]["creep_vectors"]
    assert all(p["full_order_rightmost"] < 0 for p in sc.point_info)
    with pytest.raises(C.ControlError, match="damping"):
        synthesize_scheduled(arm_model, Zs[:1], damping="tangent")
