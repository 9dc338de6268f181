"""Dynamic feedforward (issue 17): the reduced model's bounded inverse dynamics tracks the reference on that model
to round-off (checked against an independent continuous-time simulation), keeps the full-order static gain, beats
inverse statics on a fast reference, falls back to least squares when the reference is out of reach, and the
scheduled blend becomes the single point's solution with one point."""

import numpy as np
import pytest
from scipy import signal

import softjax as sj
from softjax.control import ControlError
from softjax.control.feedforward import feedforward_model, inverse_dynamics
from softjax.control.scheduled import ScheduledController
from softjax.robot import tip_marker


def _tip_rows(lin):
    i = list(lin.marker_names).index(tip_marker(lin.marker_names))
    return i, [3 * i, 3 * i + 1]


def _circle(lin, radius, period, duration, h):
    i, _ = _tip_rows(lin)
    tip0 = np.asarray(lin.markers_q0).reshape(-1, 3)[i]
    t = np.arange(0.0, duration + 0.5 * h, h)
    s = np.clip(t / period, 0, 1)
    s = s * s * (3 - 2 * s)
    ph = 2 * np.pi * t / period
    P = tip0[None, :] + s[:, None] * radius * np.stack([np.cos(ph) - 1, np.sin(ph), 0 * t], axis=1)
    return t, P


def test_foh_discretization_is_exact_for_linear_inputs(arm_ctrl):
    _, rom, _ = arm_ctrl
    h = 0.05
    d = rom.discretize(h, "foh")
    rng = np.random.default_rng(1)
    U = rng.uniform(0, 2e4, (21, rom.B.shape[1]))
    t = np.arange(21) * h
    Y = d.simulate(U)
    _, y_ref, _ = signal.lsim(signal.StateSpace(rom.A, rom.B, rom.C, np.zeros((rom.C.shape[0], rom.B.shape[1]))),
                              U, t, interp=True)
    np.testing.assert_allclose(Y - rom.y0, y_ref, atol=1e-12 * np.abs(y_ref).max() + 1e-15)


def test_inverse_dynamics_tracks_on_the_reduced_model_to_round_off(arm_ctrl, arm_robot):
    lin, rom, ctrl = arm_ctrl
    _, rows = _tip_rows(lin)
    G = lin.static_gain()
    h = 0.05
    t, P = _circle(lin, 0.004, 1.0, 2.0, h)  # 1 Hz: dynamics matter, within the actuators' reach
    Z, info = inverse_dynamics(rom, t, P[:, :2], z_max=arm_robot.max_pressures, rows=rows, static_gain=G,
                               exact=True)
    assert info["mode"] == "exact"
    assert np.all(Z >= 0) and np.all(Z <= np.asarray(arm_robot.max_pressures) + 1e-9)
    scale = np.abs(P[:, :2] - P[0, :2]).max()
    assert info["max_error_m"] < 1e-10 * scale
    # independent: the continuous-time ROM (+ static correction) under linearly interpolated pressures
    _, _, _, C, D, S = feedforward_model(rom, h, G)
    U = Z - rom.z0[None, :]
    _, y, _ = signal.lsim(signal.StateSpace(rom.A, rom.B, C[rows], D[rows]), U, t, X0=S @ U[0], interp=True)
    np.testing.assert_allclose(y + rom.y0[rows][None, :], P[:, :2], rtol=0, atol=1e-9 * scale)
    # the static correction gives the model the full-order static gain
    np.testing.assert_allclose(C @ S + D, G, rtol=1e-10, atol=1e-12 * np.abs(G).max())


def test_inverse_dynamics_beats_inverse_statics_on_a_fast_reference(arm_ctrl, arm_robot):
    """On the model itself, the quasi-static schedule lags a 1 Hz circle; the dynamic one does not."""
    lin, rom, ctrl = arm_ctrl
    i, rows = _tip_rows(lin)
    G = lin.static_gain()
    t, P = _circle(lin, 0.004, 1.0, 2.0, 0.05)
    Zd, info = inverse_dynamics(rom, t, P[:, :2], z_max=arm_robot.max_pressures, rows=rows, static_gain=G,
                                exact=True)
    from softjax import experiments as X

    Zq = np.array([X.inverse_statics(lin, p, z_max=arm_robot.max_pressures, axes=(0, 1))[0] for p in P])
    Ad, B0, B1, C, D, S = feedforward_model(rom, 0.05, G)

    def run(Z):
        U = Z - rom.z0[None, :]
        x = S @ U[0]
        out = [C[rows] @ x + D[rows] @ U[0]]
        for k in range(len(t) - 1):
            x = Ad @ x + B0 @ U[k] + B1 @ U[k + 1]
            out.append(C[rows] @ x + D[rows] @ U[k + 1])
        return np.array(out) + rom.y0[rows][None, :]

    eq = np.abs(run(Zq) - P[:, :2]).max()
    ed = np.abs(run(Zd) - P[:, :2]).max()
    print(f"1 Hz circle r 4 mm on the ROM: quasi-static max error {eq * 1e3:.3f} mm, dynamic {ed * 1e3:.2e} mm")
    assert ed < 1e-6 * eq and eq > 1e-4  # the quasi-static lag is > 0.1 mm


def test_slow_reference_gives_the_inverse_statics(arm_ctrl, arm_robot):
    """The default (penalised) formulation is inverse statics at every sample plus what the dynamics need: on a
    reference 100x slower than the first mode it is the bounded inverse statics."""
    lin, rom, ctrl = arm_ctrl
    from softjax import experiments as X

    t, P = _circle(lin, 0.004, 200.0, 200.0, 5.0)
    Zd, Y, info = ctrl.dynamic_feedforward(t, P, static_gain=lin.static_gain())
    assert info["mode"] == "least-squares"
    Zq = np.array([X.inverse_statics(lin, p, z_max=arm_robot.max_pressures, axes=(0, 1))[0] for p in P])
    zm = np.asarray(arm_robot.max_pressures) * np.ones(Zq.shape[1])
    assert np.abs(Zd - Zq).max() < 2e-3 * zm.max()
    assert np.abs(Zq).max() > 0.05 * zm.max()


def test_unreachable_reference_falls_back_to_least_squares(arm_ctrl, arm_robot):
    lin, rom, ctrl = arm_ctrl
    _, rows = _tip_rows(lin)
    t, P = _circle(lin, 0.5, 1.0, 1.0, 0.05)  # 50 cm: far beyond the linear reach at max_pressure
    Z, info = inverse_dynamics(rom, t, P[:, :2], z_max=arm_robot.max_pressures, rows=rows,
                               static_gain=lin.static_gain(), exact=True)
    assert info["mode"] == "least-squares"
    assert np.all(Z >= 0) and np.all(Z <= np.asarray(arm_robot.max_pressures) + 1e-9)
    assert info["saturated_fraction"] > 0.1


def test_scheduled_blend_with_one_point_is_the_point(arm_ctrl):
    lin, rom, ctrl = arm_ctrl
    i, _ = _tip_rows(lin)
    sc = ScheduledController(points=[ctrl], tips=np.asarray(lin.markers_q0).reshape(-1, 3)[i][None], tip_row=i,
                             gains=lin.static_gain()[None])
    t, P = _circle(lin, 0.003, 2.0, 2.0, 0.1)
    Z1, Y1, _ = ctrl.dynamic_feedforward(t, P, static_gain=lin.static_gain())
    Zs, Ys, info = sc.dynamic_feedforward(t, P)
    assert info["points_used"] == 1
    np.testing.assert_allclose(Zs, Z1, rtol=0, atol=1e-9 * np.abs(Z1).max())
    np.testing.assert_allclose(Ys, Y1, rtol=0, atol=1e-12)


def test_bad_feedforward_inputs(arm_ctrl, arm_robot):
    lin, rom, ctrl = arm_ctrl
    _, rows = _tip_rows(lin)
    t = np.array([0.0, 0.1, 0.3])
    with pytest.raises(ControlError, match="uniform"):
        inverse_dynamics(rom, t, np.zeros((3, 2)), z_max=arm_robot.max_pressures, rows=rows)
    with pytest.raises(ControlError, match="shape"):
        inverse_dynamics(rom, np.arange(3) * 0.1, np.zeros((4, 2)), z_max=arm_robot.max_pressures, rows=rows)
    with pytest.raises(ControlError, match="reg"):
        inverse_dynamics(rom, np.arange(2) * 0.1, np.zeros((2, 2)), z_max=arm_robot.max_pressures, rows=rows, reg=0)
    with pytest.raises(ControlError, match="non-finite"):
        inverse_dynamics(rom, np.arange(2) * 0.1, np.full((2, 2), np.nan), z_max=arm_robot.max_pressures, rows=rows)
    from softjax import experiments as X

    with pytest.raises(sj.SoftjaxError, match="feedforward"):
        X.run_experiment(lin, ctrl, "circle", "linear", feedforward="magic")
    with pytest.raises(sj.SoftjaxError, match="nonlinear plant"):
        X.run_experiment(lin, ctrl, "circle", "linear", plant_mismatch={"E": 1.2})
    with pytest.raises(sj.SoftjaxError, match="positive factors"):
        X.run_experiment(lin, ctrl, "circle", "linear", plant_mismatch={"nu": 1.2})


def test_experiment_cli_dynamic_feedforward(arm_ctrl, tmp_path, capsys):
    """``softjax experiment --feedforward dynamic`` on the circle (linear plant, short): the dynamic schedule's
    model error is reported, and the closed loop stays close to the open loop's small error."""
    import json

    from conftest import MESHES
    from softjax.cli import main as cli_main

    lin, rom, ctrl = arm_ctrl
    path = ctrl.save(tmp_path / "ctrl.npz")
    robot = str(MESHES / "arm_coarse.toml")
    assert cli_main(["experiment", robot, "--controller", str(path), "--task", "circle", "--plant", "linear",
                     "--radius", "0.003", "--center-offset", "0.004", "--period", "2", "--duration", "4",
                     "--feedforward", "dynamic", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["feedforward"] == "dynamic" and res["feedforward_seconds"] > 0
    assert res["open_loop"]["max_error_m"] < 0.1 * 0.003  # the linear plant is the model: the feedforward tracks
    assert "plant_mismatch" not in res


def test_mismatch_study_resumes_without_rerunning(arm_ctrl, arm_model):
    """A corner whose tasks are all in ``done`` is returned as is (the checkpoint/resume path): no run."""
    from softjax import experiments as X

    lin, rom, ctrl = arm_ctrl
    done = [{"E_factor": 1.2, "damping_factor": 0.8, "noise_m": 2e-4, "to_rest": {"x": 1}, "to_curled": {"x": 2},
             "circle": {"error": "no equilibrium"}, "better_than_open_loop": {"to_rest": True, "to_curled": False,
                                                                               "circle": False}}]
    out = X.mismatch_study(lin, ctrl, arm_model, corners=[(1.2, 0.8)], done=done,
                           on_result=lambda e: pytest.fail("nothing should run"))
    assert out == done and out[0] is not done[0]


def test_iterated_feedforward_learns_the_model_it_simulates():
    """Iterative learning on the model with a biased, static inverse (20 % gain error) of a lagged plant: the
    error falls each round, the best iterate is returned, and the tolerance stops it."""
    from softjax.control.feedforward import iterated_feedforward

    t = np.arange(0.0, 4.0, 0.02)
    P = np.stack([0.01 * np.sin(2 * np.pi * t / 2), 0.01 * np.cos(2 * np.pi * t / 2) - 0.01, 0 * t], axis=1)

    def feedforward(Q):
        return Q[:, :2] / 1.2, None, {}  # believes the gain is 1.2 and the response instantaneous

    def simulate(Z):  # gain 1, first-order lag (time constant 0.05 s)
        y, out = np.zeros(2), []
        for z in Z:
            y = y + (0.02 / 0.05) * (z - y) if len(out) else z.copy()
            out.append(np.concatenate([y, [0.0]]))
        return np.array(out)

    Z, Y, info = iterated_feedforward(feedforward, simulate, P, tip_row=0, times=t, after=1.0, iterations=8,
                                      tol=1e-9)
    h = info["history_m"]
    assert info["iterations"] == 8 and len(h) == 8
    assert all(b < a for a, b in zip(h, h[1:]))
    assert h[-1] < 0.05 * h[0] and info["max_error_m"] == min(h) and info["best"] == 7
    np.testing.assert_allclose(Y, simulate(Z))
    _, _, info2 = iterated_feedforward(feedforward, simulate, P, tip_row=0, times=t, after=1.0, iterations=8,
                                       tol=h[2] * 1.0001)
    assert info2["iterations"] == 3
    # an inverse of the wrong sign: learning cannot work; it stops within three rounds, keeping the first iterate
    _, _, info3 = iterated_feedforward(lambda Q: (-Q[:, :2], None, {}), simulate, P, tip_row=0, times=t,
                                       after=1.0, iterations=8)
    assert info3["iterations"] <= 3 and info3["best"] == 0
    # a round whose simulation fails ends the learning with the best iterate so far; a failing first round raises
    calls = []

    def fragile(Z):
        calls.append(1)
        if len(calls) > 2:
            raise sj.ConvergenceError("nonlinear step did not converge")
        return simulate(Z)

    _, _, info5 = iterated_feedforward(feedforward, fragile, P, tip_row=0, times=t, after=1.0, iterations=8, tol=1e-9)
    assert info5["iterations"] == 2 and info5["best"] == 1 and "round 2" in info5["failed"]
    with pytest.raises(sj.ConvergenceError):
        iterated_feedforward(feedforward, fragile, P, tip_row=0)
    # with the Q-filter (2 Hz, the reference's 0.5 Hz passes) it still learns the reference
    _, _, info4 = iterated_feedforward(feedforward, simulate, P, tip_row=0, times=t, after=1.0, iterations=8,
                                       tol=1e-9, lowpass_hz=2.0)
    assert info4["history_m"][-1] < 0.1 * info4["history_m"][0]
    with pytest.raises(ControlError, match="sample times"):
        iterated_feedforward(feedforward, simulate, P, tip_row=0, lowpass_hz=2.0)
    with pytest.raises(ControlError, match="Nyquist"):
        iterated_feedforward(feedforward, simulate, P, tip_row=0, times=t, lowpass_hz=30.0)
    with pytest.raises(ControlError, match="iterations"):
        iterated_feedforward(feedforward, simulate, P, tip_row=0, iterations=0)
    with pytest.raises(ControlError, match="non-finite"):
        iterated_feedforward(feedforward, simulate, np.full_like(P, np.nan), tip_row=0)
    with pytest.raises(ControlError, match="no sample"):
        iterated_feedforward(feedforward, simulate, P, tip_row=0, times=t, after=10.0)


def test_iterated_circle_feedforward_beats_the_reduced_one_on_the_full_order_model(arm_ctrl):
    """``feedforward="iterated"`` on the linear full-order plant (the model it iterates on): the open loop tracks
    better than with the ROM's dynamic feedforward alone, its model error per round is reported, the closed loop is
    the open loop (zero correction on a plant equal to the model), and a second run reuses the cached schedule."""
    from softjax import experiments as X

    lin, rom, ctrl = arm_ctrl
    kw = dict(radius=0.01, center_offset=0.0125, period=0.5, periods=1)  # fast: the ROM misses 0.5 mm
    rd = X.run_experiment(lin, ctrl, "circle", "linear", feedforward="dynamic", **kw)
    ri = X.run_experiment(lin, ctrl, "circle", "linear", feedforward="iterated", **kw)
    m = ri.metrics
    assert m["feedforward"] == "iterated" and m["feedforward_iterations"] >= 2
    h = m["feedforward_model_error_history_m"]
    assert h[0] == pytest.approx(rd.metrics["open_loop"]["max_error_m"], rel=0.05)
    assert m["open_loop"]["max_error_m"] < 0.5 * rd.metrics["open_loop"]["max_error_m"]
    assert m["open_loop"]["max_error_m"] == pytest.approx(min(h), rel=0.15)  # on the grid vs at every step
    # the reference state is the observer run along the model's own trajectory: on a plant equal to the model
    # (no noise) the closed loop is the open loop, the feedback's correction zero
    scale = np.abs(ri.open_tip - ri.open_tip[0]).max()
    np.testing.assert_allclose(ri.closed_tip, ri.open_tip, rtol=0, atol=1e-6 * scale)  # 25 nm; round-off of eq. 17
    np.testing.assert_allclose(ri.closed_pressures, ri.open_pressures[1:len(ri.closed_pressures) + 1], rtol=0,
                               atol=1e-6 * np.abs(ri.open_pressures).max())
    ri2 = X.run_experiment(lin, ctrl, "circle", "linear", feedforward="iterated", **kw)
    assert ri2.metrics["open_loop"]["max_error_m"] == m["open_loop"]["max_error_m"]
    assert ri2.metrics["feedforward_seconds"] == m["feedforward_seconds"]  # the cached schedule
    import pickle

    assert "_feedforward_cache" in ctrl.__dict__
    assert "_feedforward_cache" not in pickle.loads(pickle.dumps(ctrl)).__dict__  # run-time only
