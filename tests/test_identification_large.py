"""Identification from large-motion recordings (issue 18): the reduced model linearized at rest is biased there,
the "corrected" model (reduced + the nonlinear model's first-order defect, trust-region rounds) is not; the
corrected surrogate agrees with the nonlinear model to second order about its correction point; the direct
nonlinear model's loss gradient against finite differences. A soft hollow cube (297 DOFs) whose cavity is inflated well into its nonlinear range
keeps these tests fast; the arm's study is scripts/large_motion_identification.py."""

import jax.numpy as jnp
import numpy as np
import pytest

import identification as idn
import softjax as sj
from identification.problem import (
    ParameterSpace, Problem, Recording, Simulation, check_recordings, initial_registration,
)

from conftest import write_cube_robot

# a soft gel cube (E = 10 kPa: first mode ~8.5 Hz), damping of a few percent, four markers on the top face
EXTRA = ('[damping]\nrayleigh_alpha = 2.0\nrayleigh_beta = 0.001\n[gravity]\nvector = [0.0, 0.0, -9.81]\n'
         '[[marker]]\nname = "a"\nposition = [0.0, 0.0, 0.04]\n[[marker]]\nname = "b"\nposition = [0.04, 0.0, 0.04]\n'
         '[[marker]]\nname = "d"\nposition = [0.0, 0.04, 0.04]\n')
RATE = 200.0  # Hz, mocap
DT = 0.005  # s, the fits' step
# the corrected fit's nonlinear step: dt / 8 (the default dt / 4 = 1.25 ms leaves a trapezoidal frequency error of
# ~(w h)^2 / 12 = 6e-4 at the 11 Hz tone: E came out +0.1 % = 3 sigma above the truth over 20 noise realisations)
NL_DT = DT / 8


@pytest.fixture(scope="module")
def cube(tmp_path_factory):
    path = write_cube_robot(tmp_path_factory.mktemp("cube"), "P1", EXTRA, young_modulus=1e4, max_pressure=2e3)
    return sj.FEModel.from_robot(sj.load_robot(path))


def _schedule(model, duration, amplitude):
    """Steps up to ``amplitude`` and back, then a two-tone sine between 0 and ``amplitude`` (Pa)."""
    t = np.arange(0.0, duration, 0.02)
    z = np.where(t < 0.3, amplitude, np.where(t < 0.6, 0.2 * amplitude, 0.0))
    w = t >= 0.6
    z[w] = amplitude * (0.5 + 0.25 * np.sin(2 * np.pi * 3.0 * t[w]) + 0.25 * np.sin(2 * np.pi * 11.0 * t[w]))
    return sj.PressureSchedule(t, z[:, None], tuple(model.cavity_names), "zoh", "test")


def _recording(model, amplitude, seed=0):
    return idn.synthesize_recording(model, _schedule(model, 1.6, amplitude), 1.5, rate=RATE, pressure_rate=50.0,
                                    frame_offset=(2, -1, 3, 5, -3, 10), time_offset=0.03, dt=5e-4,
                                    simulator="nonlinear", noise_mm=0.02, seed=seed)


START = {"alpha": 4.0, "beta": 0.0005, "young_modulus": 2e4}  # x2, /2, x2 of the truth


@pytest.fixture(scope="module")
def large(cube):  # ~4 min on 2 cores: used by a slow test only
    """A 1.5 s recording at 200 Hz whose inflation is ~2x past the linear range (the nonlinear tip motion is 40 %
    below the linearization's), 0.02 mm noise, gaps, rotated frame, clock offset; fitted by both models."""
    rec, log = _recording(cube, 1.8e3)
    recs = [idn.Recording(rec, log, "large")]
    kw = dict(initial=START, dt=DT, progress=False, max_iter=200)
    return (idn.fit_parameters(cube, recs, simulator="reduced", **kw),
            idn.fit_parameters(cube, recs, simulator="corrected", nonlinear_dt=NL_DT, **kw))


@pytest.mark.slow
def test_corrected_fit_is_unbiased_on_large_motions(cube, large):
    reduced, corrected = large
    robot = cube.robot
    truth = {"alpha": robot.rayleigh_alpha, "beta": robot.rayleigh_beta, "young_modulus": robot.young_modulus}
    print("\nlarge-motion cube fit: parameter, truth, reduced (error / sigma), corrected (error / sigma)")
    for k, v in truth.items():
        print(f"  {k}: {v:.4g}, {reduced.values[k]:.4g} ({(reduced.values[k] - v) / reduced.std[k]:+.1f} sigma), "
              f"{corrected.values[k]:.4g} ({(corrected.values[k] - v) / corrected.std[k]:+.1f} sigma)")
    print(f"  rms residual: reduced {reduced.rmse_m * 1e3:.3f} mm, corrected {corrected.rmse_m * 1e3:.4f} mm; "
          f"rounds {len(corrected.rounds)}")
    # the linearized model cannot follow the motion: residuals far above the noise, E biased by many sigma
    assert reduced.rmse_m > 3 * 0.02e-3 * np.sqrt(3)
    assert abs(reduced.values["young_modulus"] - truth["young_modulus"]) > 5 * reduced.std["young_modulus"]
    # the corrected fit: converged to its fixed point, residuals at the noise, every parameter within 3 sigma
    assert corrected.converged and corrected.simulator == "corrected"
    assert corrected.rmse_m < 1.2 * 0.02e-3 * np.sqrt(3)
    for k, v in truth.items():
        assert abs(corrected.values[k] - v) <= 3 * corrected.std[k], (k, corrected.values[k], corrected.std[k])
    assert abs(corrected.values["young_modulus"] / truth["young_modulus"] - 1) < 0.02
    # the trust-region steps: every accepted one lowered the nonlinear loss; the reduced model's Fisher sigma too
    losses = [r["nonlinear_loss_mm2"] for r in corrected.rounds if r.get("accepted")]
    assert all(b <= a for a, b in zip(losses, losses[1:]))
    assert set(corrected.std_details) == {"std_fisher_reduced"}
    out = corrected.to_json()
    assert out["simulator"] == "corrected" and "std_fisher_reduced" in out


def test_nonlinear_model_loss_gradient_matches_finite_differences(cube):
    """The fit's loss through the full-order nonlinear rollout (simulator "nonlinear", implicit-function adjoint)
    on a moderate-motion recording: its gradient in the fitted parameters and the clock offset vs central
    differences."""
    rec, log = idn.synthesize_recording(cube, _schedule(cube, 0.5, 1.0e3), 0.4, rate=RATE, dt=1e-3,
                                        simulator="nonlinear", noise_mm=0.02, time_offset=0.02)
    p0 = {"alpha": 2.4, "beta": 0.0012, "young_modulus": 1.1e4}
    offs = ["auto"]
    recs = check_recordings(cube, [Recording(rec, log)], offs, 0.1)
    sim = Simulation(cube, recs, offs, p0, simulator="nonlinear", dt=DT, integrator="trapezoidal", n_modes=8,
                     max_offset=0.1)
    Y0 = [np.asarray(y) for y, _ in sim.jitted(p0)]
    reg = initial_registration(recs, Y0, offs, sim.steps, frame="auto", dt=DT, max_offset=0.1)
    lo_hi = {k: (v / 10, v * 10) for k, v in p0.items()}
    space = ParameterSpace(list(p0), p0, lo_hi, reg, rot_fit=True, fit_time_offset=True)
    problem = Problem(sim, reg, space, rot_fit=True)
    import jax

    th = np.array([0.05, -0.08, 0.03, 0.1])  # log alpha, beta, E off the start; offset +1 ms
    f = jax.jit(problem.loss_mm2)
    g = np.asarray(jax.jit(jax.grad(problem.loss_mm2))(th))
    for i, h in enumerate((1e-4, 1e-4, 1e-5, 1e-4)):
        e = np.zeros(4)
        e[i] = h
        fd = (float(f(th + e)) - float(f(th - e))) / (2 * h)
        assert g[i] == pytest.approx(fd, rel=2e-4, abs=1e-6 * abs(g).max()), (i, g[i], fd)



def test_nonlinear_sensitivities_match_central_differences(cube):
    """:meth:`softjax.NonlinearSimulator.run`'s ``sensitivities`` (the tangent-linear model of the discrete steps,
    the reference and initial equilibria's dependence on E included) vs central differences of runs converged to
    rtol 1e-10, on a large inflation of the cube started from its pressurised equilibrium; the markers of the run
    are those of the run without sensitivities."""
    r = cube.robot
    sch = _schedule(cube, 0.5, 1.8e3)
    p0 = {"alpha": r.rayleigh_alpha, "beta": r.rayleigh_beta, "young_modulus": r.young_modulus}
    names = ("alpha", "beta", "young_modulus")

    def run(p, sens=None, sens_rtol=None, **kw):
        mat = sj.Material(p["young_modulus"], r.poisson_ratio, r.density)
        nl = sj.NonlinearSimulator(cube, 5e-4, material=mat, alpha=p["alpha"], beta=p["beta"], **kw)
        nl.sensitivity_rtol = sens_rtol or nl.sensitivity_rtol
        return nl.run(sch, 0.4, sensitivities=sens)

    tr = run(p0, names)  # the default sensitivity_rtol (1e-4)
    tight = run(p0, names, sens_rtol=1e-9)  # the method itself: the solves converged to round-off
    assert tr.sensitivity_names == names and tr.marker_sensitivities.shape == tr.markers.shape + (3,)
    np.testing.assert_array_equal(tr.markers, run(p0).markers)
    assert tr.sensitivity_iterations[1:].max() <= 10
    h = 1e-4
    for j, k in enumerate(names):
        up = run(dict(p0, **{k: p0[k] * np.exp(h)}), rtol=1e-10, utol=0).markers
        dn = run(dict(p0, **{k: p0[k] * np.exp(-h)}), rtol=1e-10, utol=0).markers
        fd = (up - dn) / (2 * h)
        scale = np.abs(fd).max()
        err = np.abs(tight.marker_sensitivities[..., j] - fd).max() / scale
        err_default = np.abs(tr.marker_sensitivities[..., j] - fd).max() / scale
        print(f"{k}: max |d markers / d log p| {scale * 1e3:.4g} mm, relative error {err:.1e} "
              f"(default sensitivity_rtol: {err_default:.1e})")
        assert err < 1e-5, (k, err)
        assert err_default < 1e-3, (k, err_default)
    with pytest.raises(sj.SoftjaxError, match="sensitivities"):
        run(p0, ("alpha", "poisson_ratio"))


def test_corrected_surrogate_is_first_order_in_the_parameters(cube):
    """After :meth:`Simulation.correct_at` the surrogate equals the nonlinear model at the correction point and
    differs from it by O(delta^2) at log p + delta (the defect alone, zeroth order: O(delta)), on a large
    inflation of the cube."""
    rec, log = idn.synthesize_recording(cube, _schedule(cube, 0.5, 1.8e3), 0.4, rate=RATE, dt=1e-3,
                                        simulator="nonlinear", noise_mm=0.0)
    p0 = {"alpha": 2.0, "beta": 0.001, "young_modulus": 1e4}
    offs = [0.0]
    recs = check_recordings(cube, [Recording(rec, log)], offs, 0.1)
    sim = Simulation(cube, recs, offs, p0, simulator="corrected", dt=DT, integrator="trapezoidal", n_modes=8,
                     max_offset=0.1, nonlinear_dt=DT / 4, fd_step=1e-3, coarse_start=False)
    sim.correct_at(p0)
    Y_sur, Yd_sur = sim.jitted(p0, sim.basis)[0]
    Y_nl, Yd_nl = sim.nonlinear(p0)[0]
    np.testing.assert_allclose(np.asarray(Y_sur), np.asarray(Y_nl), atol=1e-12)
    np.testing.assert_allclose(np.asarray(Yd_sur), np.asarray(Yd_nl), atol=1e-9)
    zeroth = sim.basis._replace(defects=[(c, cd, 0 * D, 0 * Dd) for c, cd, D, Dd in sim.basis.defects])
    motion = float(np.abs(np.asarray(Y_nl) - np.asarray(Y_nl)[0]).max())
    direction = {"alpha": 1.0, "beta": -1.0, "young_modulus": 0.5}
    err1, err0 = [], []
    for delta in (0.1, 0.05):
        ph = {k: v * float(np.exp(direction[k] * delta)) for k, v in p0.items()}
        y_nl = np.asarray(sim.nonlinear(ph)[0][0])
        err1.append(np.abs(np.asarray(sim.jitted(ph, sim.basis)[0][0]) - y_nl).max())
        err0.append(np.abs(np.asarray(sim.jitted(ph, zeroth)[0][0]) - y_nl).max())
    print(f"\nsurrogate error / motion ({motion * 1e3:.2f} mm) at delta 0.1, 0.05: first order "
          f"{err1[0] / motion:.2e}, {err1[1] / motion:.2e}; defect only {err0[0] / motion:.2e}, {err0[1] / motion:.2e}")
    assert err1[0] / err1[1] > 3.0  # second-order remainder (4 in the limit)
    assert err0[0] / err0[1] < 2.5  # the zeroth-order correction leaves a first-order error
    assert err1[1] < 0.2 * err0[1]
    # the "linear" (Gauss-Newton) form: y_nl(theta_k) + J_nl (log p - log p_k), the same slopes, no reduced model
    sim.surrogate = "linear"
    sim.correct_at(p0)
    assert sim.basis.V is None
    # the derivative's provenance (the secant updates' refresh rules): whole by sensitivities at p0 and this step;
    # not at another point, another step, or once a given (secant) derivative replaced it
    assert sim.jacobian_is_fresh(p0) and not sim.jacobian_is_fresh(dict(p0, alpha=2.1))
    sim.nonlinear_dt, dt_fine = DT, sim.nonlinear_dt
    assert not sim.jacobian_is_fresh(p0)
    sim.nonlinear_dt = dt_fine
    np.testing.assert_allclose(np.asarray(sim.jitted(p0, sim.basis)[0][0]), np.asarray(Y_nl), atol=1e-12)
    errl = []
    for delta in (0.1, 0.05):
        ph = {k: v * float(np.exp(direction[k] * delta)) for k, v in p0.items()}
        errl.append(np.abs(np.asarray(sim.jitted(ph, sim.basis)[0][0]) - np.asarray(sim.nonlinear(ph)[0][0])).max())
    print(f"linear surrogate error / motion at delta 0.1, 0.05: {errl[0] / motion:.2e}, {errl[1] / motion:.2e}")
    assert errl[0] / errl[1] > 3.0
    sim.correct_at(p0, sim.nonlinear(p0), jacobian=sim.J_nl)
    assert not sim.jacobian_is_fresh(p0)
    with pytest.raises(sj.SoftjaxError, match="form"):
        sim.surrogate = "reduced"
        sim.correct_at(p0, jacobian=False)


class _TrustMock:
    """One parameter E, phi = log E: the optimizer's round results and the losses scripted by the test."""

    def __init__(self):
        import types

        from identification.problem import Corrected

        self.fit = ("young_modulus",)
        self.corrected = True
        self.basis = Corrected(None, [], None, -np.inf * np.ones(1), np.inf * np.ones(1))
        self.corrections, self.nl_loss, self.pred_loss = [], {}, None
        self.coarse, self.nonlinear_dt, self.surrogate, self.surrogate_policy = False, 0.01, "reduced", "reduced"
        self.space = types.SimpleNamespace(fit=["young_modulus"])
        self.loss_of_jit = lambda Ys, th: self.pred_loss if Ys == "surrogate" else self.nl_loss[round(Ys[1], 9)]

    # sim
    def jitted(self, phys, basis):  # the surrogate is the nonlinear model at its correction point
        exact = self.corrections and self.corrections[-1][0] == phys["young_modulus"]
        return self.nonlinear(phys) if exact else "surrogate"

    def nonlinear(self, phys, jacobian=False):
        return ("nonlinear", phys["young_modulus"])

    def correct_at(self, phys, base=None, jacobian=True):
        self.corrections.append((phys["young_modulus"], base is not None, jacobian))
        if not (jacobian is False):  # a given derivative (the secant's) is not a whole one
            self.fresh = phys["young_modulus"] if jacobian is True else None

    def jacobian_is_fresh(self, phys):
        return getattr(self, "fresh", None) == phys["young_modulus"]

    # objective
    @property
    def problem(self):
        return self

    def inside_bounds(self, phi):
        return phi

    def to_theta(self, phi):
        return phi

    def parameters(self, phi):
        return {"young_modulus": float(np.exp(phi[0]))}

    def at_bounds(self, phi):
        return list(getattr(self, "bounds_hit", []))


def test_trust_region_steps_accept_reject_and_converge():
    """The corrected fit's round logic: the first correction point at the start, a rejected step (radius cut, back to the point),
    an accepted step that reached the box as predicted (radius doubled, correction rebuilt with its slope), and
    convergence on an accepted step below round_rtol."""
    from identification.optimize import OptimizerRun, Stopping, _end_of_corrected_round, start_trust_region

    m = _TrustMock()
    stop = Stopping(max_iter=100, gtol=1e-6, ftol=1e-7, max_rounds=10, round_rtol=1e-4, trust_radius=0.5)
    run = OptimizerRun(np.array([0.0]), None)
    m.pred_loss, m.nl_loss[1.0] = 5.0, 4.0
    start_trust_region(run, m, m, stop)  # the first correction point: the start, E = 1
    assert m.corrections == [(1.0, False, True)] and run.trust["radius"] == 0.5 and run.trust["loss"] == 4.0
    np.testing.assert_allclose([m.basis.lo[0], m.basis.hi[0]], [-0.5, 0.5])
    # a step to log E = 0.5 predicted 2.0, the nonlinear loss rose: rejected
    run.theta, m.pred_loss = np.array([0.5]), 2.0
    m.nl_loss[round(float(np.exp(0.5)), 9)] = 6.0
    assert not _end_of_corrected_round(run, m, m, stop, True)
    assert run.trust["radius"] == pytest.approx(0.125) and run.theta[0] == 0.0 and len(m.corrections) == 1
    assert not run.rounds[-1]["accepted"]
    np.testing.assert_allclose([m.basis.lo[0], m.basis.hi[0]], [-0.125, 0.125])
    # a step to the box edge, decrease as predicted: accepted, radius doubled, correction rebuilt there
    run.theta, m.pred_loss = np.array([0.125]), 3.0
    m.nl_loss[round(float(np.exp(0.125)), 9)] = 3.05
    assert not _end_of_corrected_round(run, m, m, stop, True)
    assert run.trust["radius"] == pytest.approx(0.25) and run.rounds[-1]["accepted"]
    assert m.corrections[-1] == (pytest.approx(np.exp(0.125)), True, True)
    np.testing.assert_allclose([m.basis.lo[0], m.basis.hi[0]], [0.125 - 0.25, 0.125 + 0.25])
    # the next proposal moves by 5e-5 relative: converged at the correction point, the proposal not simulated
    anchor, n_corr = float(run.theta[0]), len(m.corrections)
    run.theta = np.array([anchor + 5e-5])
    assert _end_of_corrected_round(run, m, m, stop, True)
    assert run.converged and float(run.theta[0]) == anchor and len(m.corrections) == n_corr
    assert run.trust["steps"][-1]["simulated"] is False
    # with the sample count known: a larger step whose predicted chi^2 decrease is < chi2_tol ends the fit
    # (loss 3.05 mm^2 over 1000 samples: chi^2 decrease = 1000 * 1e-5 / 3.05 = 3.3e-3 < 0.01), not simulated
    m.n_total, run.converged = 1000, False
    run.theta, m.pred_loss = np.array([anchor + 0.01]), run.trust["loss"] - 1e-5
    assert _end_of_corrected_round(run, m, m, stop, True)
    assert run.converged and float(run.theta[0]) == anchor
    assert run.trust["steps"][-1]["predicted_chi2_decrease"] == pytest.approx(1e-2 / 3.05, rel=1e-3)
    # ... and one worth more (chi^2 decrease 3.3) is simulated and taken
    run.theta, m.pred_loss = np.array([anchor + 0.01]), run.trust["loss"] - 1e-2
    m.nl_loss[round(float(np.exp(anchor + 0.01)), 9)] = run.trust["loss"] - 1e-2
    assert not _end_of_corrected_round(run, m, m, stop, True)
    assert run.trust["steps"][-1]["simulated"] and run.rounds[-1]["accepted"]


def test_trust_region_coarse_start_refines():
    """The coarse start (nonlinear steps at the fit's dt): an accepted step cutting the loss by < 20 % switches to the
    fine step (one simulation at the accepted point, the surrogate to Gauss-Newton, the fit goes on), and so does a
    tiny proposal at the coarse step instead of ending the fit; at the fine step a tiny proposal ends it."""
    from identification.optimize import OptimizerRun, Stopping, _end_of_corrected_round, start_trust_region

    m = _TrustMock()
    m.coarse, m.surrogate_policy, m.surrogate, m.nonlinear_dt = True, "auto", "reduced", 0.01
    m.refine = lambda: setattr(m, "coarse", False) or setattr(m, "nonlinear_dt", 0.0025)
    stop = Stopping(max_iter=100, gtol=1e-6, ftol=1e-7, max_rounds=10, round_rtol=1e-4, trust_radius=0.5)
    run = OptimizerRun(np.array([0.0]), None)
    m.pred_loss, m.nl_loss[1.0] = 5.0, 4.0
    start_trust_region(run, m, m, stop)
    # a good step (4 -> 1): accepted, still coarse
    run.theta, m.pred_loss = np.array([0.3]), 1.2
    E1 = round(float(np.exp(0.3)), 9)
    m.nl_loss[E1] = 1.0
    assert not _end_of_corrected_round(run, m, m, stop, True)
    assert m.coarse and run.trust["loss"] == 1.0
    # a step cutting the loss by 10 %: accepted, then refined there: the fine simulation's loss is the new reference
    run.theta, m.pred_loss = np.array([0.35]), 0.88
    E2 = round(float(np.exp(0.35)), 9)
    m.nl_loss[E2] = 0.9
    n_corr = len(m.corrections)

    def fine_loss(*a):  # the refinement's correction: from here on E2's loss is the fine step's
        m.corrections.append((a[0]["young_modulus"], len(a) > 1, True))
        m.nl_loss[E2] = 0.95

    m.correct_at = fine_loss
    assert not _end_of_corrected_round(run, m, m, stop, True)
    assert not m.coarse and m.surrogate == "linear" and run.trust["nonlinear_dt"] == 0.0025
    assert len(m.corrections) == n_corr + 1 and run.trust["loss"] == 0.95 and run.rounds[-1]["refined_to_dt"]
    assert float(run.trust["phi"][0]) == pytest.approx(0.35)
    # at the fine step a tiny proposal ends the fit at the correction point
    run.theta = np.array([0.35 + 1e-6])
    m.correct_at = lambda *a, **k: m.corrections.append((a[0]["young_modulus"], len(a) > 1, True))
    assert _end_of_corrected_round(run, m, m, stop, True)
    assert run.converged and float(run.theta[0]) == pytest.approx(0.35) and m.surrogate == "reduced"
    # a tiny proposal while still coarse refines instead of stopping
    m2 = _TrustMock()
    m2.coarse, m2.nonlinear_dt = True, 0.01
    m2.refine = lambda: setattr(m2, "coarse", False)
    run2 = OptimizerRun(np.array([0.0]), None)
    m2.pred_loss, m2.nl_loss[1.0] = 5.0, 4.0
    start_trust_region(run2, m2, m2, stop)
    run2.theta = np.array([1e-6])
    assert not _end_of_corrected_round(run2, m2, m2, stop, True)
    assert not m2.coarse and not run2.converged and float(run2.theta[0]) == 0.0


def test_secant_update_is_exact_along_the_step_and_carried_across_step_sizes():
    """Broyden's update (``jacobian_update="broyden"``): the updated derivative maps the step onto the change of the
    outputs exactly, leaves directions across the step unchanged, keeps a linear model's exact derivative, and is
    carried over unchanged when the step size of the simulations changed (the switch to the fine step)."""
    import types

    rng = np.random.default_rng(0)
    A = rng.standard_normal((7, 4, 3, 3))  # a linear model y = y0 + A log p on a (T+1, k, 3) grid

    def outputs(lp):
        return [(jnp.asarray(A @ lp), jnp.asarray(2 * A @ lp))]

    fit = ("alpha", "beta", "young_modulus")
    p0 = {"alpha": 1.0, "beta": 0.01, "young_modulus": 1e5}
    lp0 = np.log([p0[k] for k in fit])
    J_wrong = [(jnp.asarray(A + 0.3 * rng.standard_normal(A.shape)), jnp.asarray(2 * A))]
    s = types.SimpleNamespace(fit=fit, nonlinear_dt=0.0025, J_nl=J_wrong, _J_at=(p0, outputs(lp0), 0.0025))
    p1 = {"alpha": 1.5, "beta": 0.008, "young_modulus": 1.1e5}
    lp1 = np.log([p1[k] for k in fit])
    dx = lp1 - lp0
    J1 = Simulation.secant_jacobian(s, p1, outputs(lp1))
    np.testing.assert_allclose(np.asarray(J1[0][0]) @ dx, A @ dx, rtol=1e-12, atol=1e-12)  # along the step
    np.testing.assert_allclose(np.asarray(J1[0][1]) @ dx, 2 * A @ dx, rtol=1e-12, atol=1e-12)
    across = np.cross(dx, [1.0, 0.0, 0.0])
    np.testing.assert_allclose(np.asarray(J1[0][0]) @ across, np.asarray(J_wrong[0][0]) @ across, atol=1e-12)
    s.J_nl = [(jnp.asarray(A), jnp.asarray(2 * A))]  # the exact derivative stays exact
    np.testing.assert_allclose(np.asarray(Simulation.secant_jacobian(s, p1, outputs(lp1))[0][0]), A, atol=1e-12)
    s.nonlinear_dt = 0.01  # another step size: carried over as it is
    assert Simulation.secant_jacobian(s, p1, outputs(lp1)) is s.J_nl


def test_trust_region_with_secant_updates_needs_plain_simulations_only():
    """``jacobian_update="broyden"``: after the first correction (with sensitivities) every step is simulated
    without sensitivities and an accepted step rebuilds the correction there with the secant-updated derivative;
    the derivative is recomputed whole (sensitivities) at the correction point after a rejected step, before a
    step to a parameter bound is simulated, and once near the estimate at the fine step -- at most once per
    correction point (a whole derivative is kept through further rejections)."""
    from identification.optimize import OptimizerRun, Stopping, _end_of_corrected_round, start_trust_region

    m = _TrustMock()
    calls = []
    m.nonlinear = lambda phys, jacobian=False: calls.append(jacobian) or ("nonlinear", phys["young_modulus"])
    m.secant_jacobian = lambda phys, base: ("secant", phys["young_modulus"])
    stop = Stopping(max_iter=100, gtol=1e-6, ftol=1e-7, max_rounds=10, round_rtol=1e-4, trust_radius=0.5)
    run = OptimizerRun(np.array([0.0]), None)
    m.pred_loss, m.nl_loss[1.0] = 5.0, 4.0
    start_trust_region(run, m, m, stop)
    assert m.corrections[-1] == (1.0, False, True) and m.jacobian_is_fresh({"young_modulus": 1.0})
    m.updates_by_secant, m.J_nl, m.secant_refreshed = True, "J0", True
    # accepted: the correction there with the secant update (not a whole derivative)
    run.theta, m.pred_loss = np.array([0.3]), 3.0
    E1 = round(float(np.exp(0.3)), 9)
    m.nl_loss[E1] = 3.1
    assert not _end_of_corrected_round(run, m, m, stop, True)
    assert calls[-1] is False and m.corrections[-1] == (pytest.approx(E1), True, ("secant", pytest.approx(E1)))
    assert not m.jacobian_is_fresh({"young_modulus": float(np.exp(0.3))})
    # rejected: back at E1, the derivative there recomputed whole, the radius cut
    run.theta, m.pred_loss = np.array([0.6]), 2.0
    m.nl_loss[round(float(np.exp(0.6)), 9)] = 3.5
    assert not _end_of_corrected_round(run, m, m, stop, True)
    assert calls[-1] is False and not run.rounds[-1]["accepted"] and run.trust["radius"] == pytest.approx(0.075)
    assert m.corrections[-1] == (pytest.approx(E1), False, True) and m.jacobian_is_fresh({"young_modulus": float(np.exp(0.3))})
    assert all(c is False for c in calls)
    # rejected again: that whole derivative is kept (no new correction), the radius cut again
    n_corr = len(m.corrections)
    run.theta, m.pred_loss = np.array([0.37]), 2.5
    m.nl_loss[round(float(np.exp(0.37)), 9)] = 3.2
    assert not _end_of_corrected_round(run, m, m, stop, True)
    assert len(m.corrections) == n_corr and not run.rounds[-1]["accepted"]
    # accepted (secant again), then a proposal on a parameter bound: the derivative recomputed first, the round
    # repeated without simulating the proposal; with the whole derivative the same proposal is simulated
    run.theta, m.pred_loss = np.array([0.31]), 3.0
    E3 = round(float(np.exp(0.31)), 9)
    m.nl_loss[E3] = 3.05
    assert not _end_of_corrected_round(run, m, m, stop, True) and run.rounds[-1]["accepted"]
    n_calls, m.bounds_hit = len(calls), ["young_modulus"]
    run.theta, m.pred_loss = np.array([0.32]), 2.9
    assert not _end_of_corrected_round(run, m, m, stop, True)
    assert len(calls) == n_calls and m.corrections[-1] == (pytest.approx(E3), False, True)
    assert run.rounds[-1]["refreshed_jacobian"] and float(run.theta[0]) == pytest.approx(0.31)
    m.nl_loss[round(float(np.exp(0.32)), 9)] = 3.0
    run.theta = np.array([0.32])
    assert not _end_of_corrected_round(run, m, m, stop, True)
    assert len(calls) == n_calls + 1 and run.rounds[-1]["accepted"]
    m.bounds_hit = []
    # accepted but mispredicted (rho = 0.05 / 0.5 = 0.1 < 0.25): the whole derivative at the new point (simulated
    # again with sensitivities), not the secant update
    E5 = round(float(np.exp(0.33)), 9)
    run.theta, m.pred_loss = np.array([0.33]), 2.5
    m.nl_loss[E5] = 2.95
    assert not _end_of_corrected_round(run, m, m, stop, True)
    assert run.rounds[-1]["accepted"] and run.rounds[-1]["refreshed_jacobian"]
    assert m.corrections[-1] == (pytest.approx(E5), True, True) and m.jacobian_is_fresh({"young_modulus": float(np.exp(0.33))})
    m.secant_refreshed = True
    run.theta, m.pred_loss = np.array([0.32]), 2.94  # back, as predicted: the secant update again
    E4 = round(float(np.exp(0.32)), 9)
    m.nl_loss[E4] = 2.94
    assert not _end_of_corrected_round(run, m, m, stop, True)
    assert m.corrections[-1] == (pytest.approx(E4), True, ("secant", pytest.approx(E4)))
    # near the estimate at the fine step (a proposal worth <= refresh_chi2) the derivative is recomputed once, by
    # sensitivities, at the correction point, and the round repeated from there (the proposal not simulated)
    m.secant_refreshed, m.n_total = False, 1000
    n_calls = len(calls)
    run.theta, m.pred_loss = np.array([0.321]), run.trust["loss"] - 0.05  # chi^2 decrease 1000 * 0.05 / 2.94 = 17
    assert not _end_of_corrected_round(run, m, m, stop, True)
    assert m.secant_refreshed and m.corrections[-1] == (pytest.approx(E4), False, True) and len(calls) == n_calls
    assert float(run.theta[0]) == pytest.approx(0.32) and run.rounds[-1]["refreshed_jacobian"]


def test_identify_cli_takes_the_jacobian_update():
    """``softjax identify --jacobian-update``: broyden (default) or sensitivities; anything else is refused."""
    from softjax.cli._parser import build_parser

    base = ["identify", "robot.toml", "--markers", "a.c3d", "--pressures", "a.csv", "--model", "corrected"]
    assert build_parser().parse_args(base).jacobian_update == "broyden"
    assert build_parser().parse_args(base + ["--jacobian-update", "sensitivities"]).jacobian_update == "sensitivities"
    with pytest.raises(SystemExit):
        build_parser().parse_args(base + ["--jacobian-update", "secant"])
