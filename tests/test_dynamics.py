"""Time integration: numerical damping of the integrators, modal damping, energy, linear vs nonlinear."""

import warnings

import numpy as np
import pytest

import softjax as sj
from softjax.dynamics import LinearSimulator, NonlinearSimulator, integrator_amplification
from softjax.schedule import PressureSchedule, ScheduleError

from conftest import box_mesh, hollow_cube

MAT = sj.Material(1e5, 0.45, 1070.0)


def test_amplification_factors_match_theory():
    for wh in [0.01, 0.1, 0.5, 2.0, 10.0]:
        assert abs(abs(integrator_amplification("trapezoidal", wh)) - 1.0) < 1e-12
        assert abs(abs(integrator_amplification("backward-euler", wh)) - 1 / np.sqrt(1 + wh**2)) < 1e-12


def _beam():
    mesh = box_mesh(11, 3, 3)
    model = sj.FEModel(mesh, fixed_nodes=np.where(mesh.points[:, 0] < 1e-12)[0],
                       markers={"tip": (0.1, 0.005, 0.005)})
    return model


def _modal_decay(model, alpha, beta, integrator, dt, periods=6):
    """Release from mode 1; return (omega, measured decay per period, steps per period)."""
    lin = sj.linearize(model, model.zero(), None, MAT, alpha=alpha, beta=beta)
    f, phi = sj.lowest_modes(lin.K, lin.M, 1)
    w = 2 * np.pi * f[0]
    T = 1 / f[0]
    steps_per_period = 40
    dt = T / steps_per_period if dt is None else dt
    sim = LinearSimulator(lin, dt, integrator)
    sched = PressureSchedule.constant(np.zeros(0), [])
    duration = dt * steps_per_period * periods
    d0 = 1e-4 * phi[:, 0] / np.abs(phi[:, 0]).max()
    # modal coordinate history via the full state (stride 1)
    tr = sim.run(sched, duration, d0=d0, stride=1)
    q = (tr.states_u - (lin.q0 - lin.rest).reshape(-1)[lin.free_dofs]) @ (lin.M @ phi[:, 0])
    q = np.concatenate([[d0 @ (lin.M @ phi[:, 0])], q])
    # amplitude of the discrete oscillation: energy-like invariant at each period boundary
    ks = np.arange(0, len(q) - 1, steps_per_period)
    peaks = np.array([np.abs(q[k : k + steps_per_period]).max() for k in ks[:-1]])
    return w, peaks[1:] / peaks[:-1], dt


def test_trapezoidal_has_no_numerical_damping_and_backward_euler_matches_theory():
    model = _beam()
    w, ratio, dt = _modal_decay(model, 0.0, 0.0, "trapezoidal", None)
    np.testing.assert_allclose(ratio, 1.0, atol=2e-3)  # peak sampling error only; no decay
    w, ratio_be, dt = _modal_decay(model, 0.0, 0.0, "backward-euler", None)
    expected = (1 / np.sqrt(1 + (w * dt) ** 2)) ** 40
    np.testing.assert_allclose(ratio_be, expected, rtol=0.02)
    # the pitfall: at 40 steps/period BE loses ~40 % per period, an artificial damping ratio ~ omega h / 2
    zeta_num = -np.log(ratio_be.mean()) / (2 * np.pi)
    assert expected < 0.7 and abs(zeta_num - w * dt / 2) < 0.05 * w * dt / 2


def test_modal_damping_matches_rayleigh_formula():
    model = _beam()
    alpha, beta = 0.8, 2e-4
    w, ratio, dt = _modal_decay(model, alpha, beta, "trapezoidal", None, periods=5)
    zeta = alpha / (2 * w) + beta * w / 2
    # log decrement delta = 2 pi zeta / sqrt(1 - zeta^2)
    zeta_measured = (-np.log(ratio.mean())) / np.sqrt(4 * np.pi**2 + np.log(ratio.mean()) ** 2)
    assert abs(zeta_measured - zeta) < 0.02 * zeta


def _cube():
    mesh = hollow_cube()
    return sj.FEModel(mesh, fixed_nodes=mesh.group_nodes("bottom"), cavities={"c": "cavity"},
                      markers={"top": (0.02, 0.02, 0.04)})


def test_energy_conserved_undamped_and_decreasing_damped():
    model = _cube()
    G = np.array([0.0, 0.0, -9.81 * 20])  # strong gravity: large, nonlinear oscillation
    sched = PressureSchedule.constant(np.zeros(1), ["c"])
    sim = NonlinearSimulator(model, 2e-4, "trapezoidal", material=MAT, alpha=0.0, beta=0.0, gravity=G,
                             reference_u=np.zeros(model.n), rtol=1e-10)
    tr = sim.run(sched, 0.04, initial="rest", stride=1)
    E = np.array([sim.energy(u, v) for u, v in zip(tr.states_u, tr.states_v)])
    E0 = sim.energy(np.zeros(model.n), np.zeros(model.n))
    kin = np.array([0.5 * v @ (sim.M @ v) for v in tr.states_v])
    assert kin.max() > 0  # it moves
    assert np.abs(E - E0).max() < 1e-3 * kin.max()  # trapezoidal: energy error tiny vs exchanged energy
    damped = NonlinearSimulator(model, 2e-4, "trapezoidal", material=MAT, alpha=20.0, beta=1e-3, gravity=G,
                                reference_u=np.zeros(model.n), rtol=1e-10)
    tr = damped.run(sched, 0.04, initial="rest", stride=1)
    Ed = np.array([damped.energy(u, v) for u, v in zip(tr.states_u, tr.states_v)])
    assert np.all(np.diff(Ed) < 1e-9 * kin.max())
    assert Ed[-1] < Ed[0] - 0.1 * kin.max()


def test_linear_and_nonlinear_agree_for_small_pressures():
    model = _cube()
    G = np.zeros(3)
    eq = sj.solve_equilibrium(model, MAT, np.zeros(1), G)
    lin = sj.linearize(model, eq.u, np.zeros(1), MAT, alpha=5.0, beta=1e-3)
    errs = []
    for amp in [2e3, 2e2]:
        sched = PressureSchedule.from_dict([0.0, 0.005], {"c": [0.0, amp]}, ["c"])
        tl = LinearSimulator(lin, 5e-4).run(sched, 0.03, initial="reference")
        tn = NonlinearSimulator(model, 5e-4, material=MAT, alpha=5.0, beta=1e-3, gravity=G,
                                reference_u=eq.u, rtol=1e-11).run(sched, 0.03, u0=eq.u)
        dl = tl.markers - tl.markers[0]
        dn = tn.markers - tn.markers[0]
        errs.append(np.abs(dl - dn).max() / np.abs(dn).max())
    assert errs[0] < 0.05
    assert errs[1] < 0.2 * errs[0]  # relative error -> 0 linearly with the amplitude


def test_fast_paths_match_reference(arm_model, arm_gravity):
    """The one-SpMV Rayleigh linear step equals the generic step; the default nonlinear tolerance (with the
    displacement-correction test) stays within 5 um of a tight residual-only run on the arm."""
    model = arm_model
    lin = sj.linearize(model, arm_gravity.u)
    sched = PressureSchedule.from_dict([0.0, 0.05], {"cavity_1": [0.0, 40e3]}, model.cavity_names)
    sim = LinearSimulator(lin, 0.01)
    assert sim._is_rayleigh()
    fast = sim.run(sched, 1.5)
    sim._rayleigh = False
    generic = sim.run(sched, 1.5)
    assert np.abs(fast.markers - generic.markers).max() < 1e-10
    assert np.abs(generic.markers - generic.markers[0]).max() > 1e-3
    # K a is recovered from S a = rhs (not multiplied): also exact for backward Euler and a small step
    for integ, dt in (("backward-euler", 0.01), ("trapezoidal", 1e-3)):
        sim = LinearSimulator(lin, dt, integ)
        fast = sim.run(sched, 0.3)
        sim._rayleigh = False
        assert np.abs(fast.markers - sim.run(sched, 0.3).markers).max() < 1e-10, integ
    tight = NonlinearSimulator(model, 0.01, reference_u=arm_gravity.u, rtol=1e-9, utol=0.0).run(sched, 0.3,
                                                                                                 u0=arm_gravity.u)
    default = NonlinearSimulator(model, 0.01, reference_u=arm_gravity.u)
    assert 2e-7 < default.utol < 1e-6
    dflt = default.run(sched, 0.3, u0=arm_gravity.u)
    assert np.abs(dflt.markers - tight.markers).max() < 5e-6
    assert dflt.newton_iterations[1:].mean() < tight.newton_iterations[1:].mean()


def test_anderson_acceleration_keeps_the_solution_and_saves_refactorizations(arm_model, arm_gravity):
    """Anderson-accelerated modified Newton (anderson_memory=3) and the plain one (the default) reach the same
    steps: both within 10 um of a tight residual-only run through a 69 mm curl at 10 ms (two cavities ramped to
    max_pressure in 50 ms, the hardest steps on the ramp's end), the accelerated one with fewer iterations +
    refactorizations (~18 iterations each)."""
    model = arm_model
    pmax = model.robot.max_pressures
    p = {n: [0.0, 0.0] for n in model.cavity_names}
    for c in (0, 4):
        p[model.cavity_names[c]] = [0.0, pmax[c]]
    sched = PressureSchedule.from_dict([0.0, 0.05], p, model.cavity_names)
    runs = {m: NonlinearSimulator(model, 0.01, reference_u=arm_gravity.u, anderson_memory=m).run(sched, 0.3,
                                                                                                 u0=arm_gravity.u)
            for m in (0, 3)}
    tight = NonlinearSimulator(model, 0.01, reference_u=arm_gravity.u, rtol=1e-9, utol=0.0,
                               anderson_memory=0).run(sched, 0.3, u0=arm_gravity.u)
    assert np.abs(tight.markers - tight.markers[0]).max() > 0.05  # the large-motion regime
    cost = {}
    for m, tr in runs.items():
        assert np.abs(tr.markers - tight.markers).max() < 1e-5, m  # measured: plain 7.3 um, accelerated 0.5 um
        cost[m] = tr.newton_iterations[1:].sum() + 18 * tr.refactorizations
    assert cost[3] < cost[0]
    for bad in (-1, 2.5, "3"):
        with pytest.raises(sj.SoftjaxError, match="anderson_memory"):
            NonlinearSimulator(model, 0.01, reference_u=arm_gravity.u, anderson_memory=bad)


def test_schedule_errors_and_clipping(tmp_path):
    names = ["a", "b"]
    with pytest.raises(ScheduleError, match="NaN"):
        PressureSchedule(np.array([0.0, 1.0]), np.array([[0.0, 1.0], [np.nan, 0.0]]), names)
    with pytest.raises(ScheduleError, match="negative pressure"):
        PressureSchedule(np.array([0.0]), np.array([[-5.0, 0.0]]), names)
    with pytest.raises(ScheduleError, match="strictly increasing"):
        PressureSchedule(np.array([0.0, 1.0, 0.5]), np.zeros((3, 2)), names)
    p = tmp_path / "p.csv"
    p.write_text("time_s,a,zz\n0,1,2\n")
    with pytest.raises(ScheduleError, match="unknown actuator column"):
        PressureSchedule.from_csv(p, names)
    p.write_text("t,a\n0,1\n")
    with pytest.raises(ScheduleError, match="first column must be 'time_s'"):
        PressureSchedule.from_csv(p, names)
    p.write_text("time_s,a\n0,1\n1,x\n")
    with pytest.raises(ScheduleError, match="non-numeric"):
        PressureSchedule.from_csv(p, names)
    p.write_text("time_s,b\n0,10\n1,30\n")
    s = PressureSchedule.from_csv(p, names, units="kPa")
    np.testing.assert_allclose(s.sample([0.0, 0.5, 1.0, 5.0]), [[0, 1e4], [0, 1e4], [0, 3e4], [0, 3e4]])
    s_lin = PressureSchedule.from_csv(p, names, units="kPa", interpolation="linear")
    np.testing.assert_allclose(s_lin.sample([0.5]), [[0, 2e4]])
    with pytest.warns(UserWarning, match="b up to 30 kPa > max_pressure 20 kPa: clipped to max_pressure"):
        c = s.clipped([1e5, 2e4])
    assert c.values.max() == 2e4
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # warn=False: the caller (the CLI) reports the limits itself
        assert np.array_equal(s.clipped([1e5, 2e4], warn=False).values, c.values)
    s.to_csv(tmp_path / "back.csv")
    np.testing.assert_allclose(PressureSchedule.from_csv(tmp_path / "back.csv", names).values, s.values)


def test_cli_simulate_writes_contract_csv(tmp_path, arm_robot):
    from softjax.cli import main

    sched = tmp_path / "p.csv"
    sched.write_text("time_s,cavity_1\n0,0\n0.05,30\n")
    for model in ["linear", "nonlinear"]:
        out = tmp_path / f"{model}.csv"
        assert main(["simulate", str(arm_robot.path), "--schedule", str(sched), "--pressure-units", "kPa",
                     "--duration", "0.2", "--dt", "0.01", "--model", model, "--out", str(out), "--quiet",
                     "--vtu", str(tmp_path / f"vtu_{model}"), "--vtu-stride", "10"]) == 0
        rows = out.read_text().splitlines()
        assert rows[0] == "time_s," + ",".join(f"{m}_{c}" for m in ["m1", "m2", "m3", "tip"] for c in "xyz")
        assert len(rows) == 22
        data = np.loadtxt(out, delimiter=",", skiprows=1)
        assert data[-1, 10] < data[0, 10] - 1e-4  # cavity_1 (+x) pushes the tip to -x
        assert (tmp_path / f"vtu_{model}" / "series.pvd").exists()
    lin = np.loadtxt(tmp_path / "linear.csv", delimiter=",", skiprows=1)
    non = np.loadtxt(tmp_path / "nonlinear.csv", delimiter=",", skiprows=1)
    assert np.abs(lin - non)[:, 1:].max() < 0.1 * np.abs(non[:, 10] - non[0, 10]).max()
