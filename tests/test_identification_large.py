"""Identification from large-motion recordings (issue 18): the reduced model linearized at rest is biased there,
the "corrected" model (reduced + the nonlinear model's defect, rounds to a fixed point) is not; the direct
nonlinear model's loss gradient against finite differences; the fixed-point acceleration and the sandwich
covariance on their own. A soft hollow cube (297 DOFs) whose cavity is inflated well into its nonlinear range
keeps these tests fast; the arm's study is scripts/large_motion_identification.py."""

import numpy as np
import pytest

import identification as idn
import softjax as sj
from identification.optimize import anderson_step
from identification.problem import (
    ParameterSpace, Problem, Recording, Simulation, check_recordings, initial_registration,
)
from identification.uncertainty import covariance, sandwich_covariance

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
    # its standard errors are the sandwich of the reduced and nonlinear Jacobians; the nonlinear Fisher bound too
    assert set(corrected.std_details) == {"std_fisher_nonlinear", "std_fisher_reduced"}
    for k in truth:
        assert corrected.std_details["std_fisher_nonlinear"][k] <= corrected.std[k] * (1 + 1e-6)
    out = corrected.to_json()
    assert out["simulator"] == "corrected" and "std_fisher_nonlinear" in out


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


def test_anderson_step_solves_a_slow_linear_fixed_point():
    """x = G(x) = A x + b with a slow contraction (0.97) and a rotation: plain iteration needs ~500 steps for 1e-6,
    the accelerated one dim + 2."""
    rng = np.random.default_rng(1)
    Q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    A = Q @ np.diag([0.97, -0.6, 0.3]) @ Q.T
    b = rng.standard_normal(3) * 0.1
    x_star = np.linalg.solve(np.eye(3) - A, b)
    x, hist = np.zeros(3), []
    for _ in range(5):
        hist.append((x, A @ x + b))
        x = anderson_step(hist, max_step=10.0)
    assert np.abs(x - x_star).max() < 1e-8
    y = np.zeros(3)
    for _ in range(5):
        y = A @ y + b
    assert np.abs(y - x_star).max() > 1e-2
    # a wild accelerated step falls back to the plain one
    # (secant through f(0) = 1, f(1) = 0.9: the fixed point at 10, 8.1 from G(x_k) = 1.9)
    assert np.array_equal(anderson_step([(np.zeros(3), np.ones(3)), (np.ones(3), np.full(3, 1.9))],
                                        max_step=0.5), np.full(3, 1.9))


def test_sandwich_covariance_reduces_to_fisher_and_matches_monte_carlo():
    rng = np.random.default_rng(2)
    J = rng.standard_normal((400, 3))
    r = rng.standard_normal(400) * 0.1
    np.testing.assert_allclose(sandwich_covariance(J, J, r), covariance(J, r), rtol=1e-12)
    # estimator solving J_fit^T (y - J_mod theta) = 0, data y = J_mod theta_0 + noise: its spread is the sandwich
    J_mod = J * np.array([0.4, 1.0, 1.5]) + 0.3 * rng.standard_normal((400, 3))
    est = []
    for k in range(400):
        n = rng.standard_normal(400) * 0.1
        est.append(np.linalg.solve(J.T @ J_mod, J.T @ n))
    emp = np.cov(np.array(est).T)
    pred = sandwich_covariance(J, J_mod, np.full(400, 0.1) * np.sqrt((400 - 3) / 400))
    np.testing.assert_allclose(np.sqrt(np.diag(emp)), np.sqrt(np.diag(pred)), rtol=0.12)
