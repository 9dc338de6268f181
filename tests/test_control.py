"""LMI control (softjax.control) and closed-loop experiments (softjax.experiments): the reduced LMIs against the
full-order ones, the certificate checked independently, observer convergence, saturation, errors, the arm."""

import dataclasses
import json

import numpy as np
import pytest
import scipy.sparse as sp

import softjax as sj
from softjax import control as C
import softjax.control.certificate as CC  # white-box: private helpers of the certificate
import softjax.control.design as CD
from softjax import experiments as X
from softjax.cli import main as cli_main
from softjax.rom import reduce_linearization

from conftest import MESHES, box_mesh

MAT = sj.Material(1e5, 0.45, 1070.0)


# P2 in the slow run only (its full-order LMI alone was 41 s of the default run, 2026-12-19)
@pytest.fixture(scope="module", params=["P1", pytest.param("P2", marks=pytest.mark.slow)])
def small(request):
    """Cantilever of 36 (P1: 3 cubes) or 54 (P2: 1 cube) free DOFs with 3 synthetic actuators (random H) and a
    Galerkin ROM on a random basis (r = 6): strong coupling to the neglected states, small enough for dense 2n x 2n
    checks and the full-order LMI."""
    mesh = box_mesh(4 if request.param == "P1" else 2, 2, 2, size=(0.06, 0.01, 0.01))
    if request.param == "P2":
        mesh = sj.quadratic_mesh(mesh)
    model = sj.FEModel(mesh, fixed_nodes=np.nonzero(mesh.points[:, 0] < 1e-9)[0], element=request.param,
                       markers={"m": (0.03, 0.005, 0.005), "tip": (0.06, 0.005, 0.005)})
    eq = sj.solve_equilibrium(model, MAT, np.zeros(0), np.array([0.0, 0.0, -9.81]))
    lin = sj.linearize(model, eq.u, np.zeros(0), MAT, alpha=0.6, beta=0.006)
    rng = np.random.default_rng(0)
    lin = dataclasses.replace(lin, H=sp.csr_matrix(rng.standard_normal((3, lin.n)) * 1e-4), z0=np.zeros(3),
                              actuator_names=["a", "b", "c"])
    rom = reduce_linearization(lin, rng.standard_normal((lin.n, 3)), 6)
    return lin, rom


def test_open_loop_rate_matches_modal_formula(small):
    lin, rom = small
    f, _ = sj.lowest_modes(lin.K, lin.M, k=4)
    for e in (0.3, 1.0):
        g = C.open_loop_rate(lin, e)
        # Rayleigh damping: the pencil decouples into 2 x 2 blocks per mode; the lowest mode sets the rate here
        g_modes = CC._mode_rate(2 * np.pi * f, e, lin.alpha, lin.beta)
        assert g == pytest.approx(g_modes.min(), rel=1e-8)
    with pytest.raises(C.ControlError, match="not positive definite"):
        CC._block_inverse(dataclasses.replace(lin, D=0 * lin.D), 0.5)  # undamped: (1+e) D - e M < 0


def test_reduced_lmi_equals_full_order_lmi(small):
    """Paper form (P_d = 0): the (m + r)-size LMI and the 2n x 2n LMI give the same optimum and gain."""
    lin, rom = small
    e = 1.0
    g = 0.5 * C.open_loop_rate(lin, e)
    cert = C.reduced_certificate(lin, rom.test_basis, e, g)
    L_des = C.lqr_gain(rom, position_scale=1e-3, input_scale=np.full(3, 40e3), input_weight=1.0)
    L1, info = C.certified_gain(cert, L_des, margin=0.0)
    L2, v2 = C.direct_certificate_lmi(lin, rom.test_basis, e, g, L_des, cert=cert)
    assert info["projected"] and info["distance"] > 0
    assert info["distance"] == pytest.approx(v2, rel=1e-6)
    np.testing.assert_allclose(L1, L2, atol=2e-3 * np.abs(L1).max())
    # and the gain satisfies the full-order LMI (to solver tolerance)
    A, B, _ = lin.dense_state_space()
    P, Q0 = C.energy_matrices(lin, e)
    _, Phi = CC._U(lin, rom.test_basis, e)
    N = (Q0 + 2 * g * P).toarray() - P.toarray() @ B @ L1 @ Phi.T - Phi @ L1.T @ B.T @ P.toarray()
    d = 1 / np.sqrt(np.abs(np.diag(N)))
    assert np.linalg.eigvalsh(N * np.outer(d, d)).max() < 1e-5


def test_extended_certificate_is_exact(small):
    """S'^-1 + X'(L, P_d) >= 0  <=>  A_cl^T P + P A_cl + 2 g P <= 0 (full order), for random (L, P_d), and the same
    boundary along a segment of P_d (bisection on exact eigenvalues, no SDP solver involved)."""
    lin, rom = small
    e = 1.0
    g = 0.4 * C.open_loop_rate(lin, e)
    cert = C.extended_certificate(lin, rom, e, g)
    rng = np.random.default_rng(5)
    L0 = C.lqr_gain(rom, position_scale=1e-3, input_scale=np.full(3, 40e3), input_weight=1e4)
    ok, t, P1 = C.certify_gain(cert, rom, L0)
    assert ok and P1 is not None
    agree = 0
    for trial in range(12):
        L = L0 * (1 + 0.5 * rng.standard_normal(L0.shape)) * (3.0 ** rng.integers(-1, 3))
        Pd = P1 * (1 + 0.3 * rng.standard_normal(P1.shape))
        Pd = 0.5 * (Pd + Pd.T)
        full, pmin = C.full_order_certificate(lin, rom, e, g, L, Pd)
        red = C.reduced_certificate_value(cert, rom, L, Pd)
        if abs(full) > 1e-7 and abs(red) > 1e-7:
            assert (full <= 0) == (red >= 0), (trial, full, red)
            agree += 1
    assert agree >= 8

    def boundary(fun):
        lo, hi = 0.0, 1.0  # tau = 1: certified; tau = 0: not
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            lo, hi = (lo, mid) if fun(mid) else (mid, hi)
        return hi

    L, P1 = L0, P1
    Rn = rng.standard_normal(P1.shape)
    P0 = P1 + 5 * np.abs(P1).max() * (Rn + Rn.T)  # not a certificate; the segment P0 -> P1 crosses the boundary
    assert C.full_order_certificate(lin, rom, e, g, L, P0)[0] > 0
    seg = lambda tau: (1 - tau) * P0 + tau * P1  # noqa: E731
    tf = boundary(lambda tau: C.full_order_certificate(lin, rom, e, g, L, seg(tau))[0] <= 0)
    tr = boundary(lambda tau: C.reduced_certificate_value(cert, rom, L, seg(tau)) >= 0)
    assert 0 < tf < 1 and tr == pytest.approx(tf, rel=1e-6)


def test_certificate_holds_and_closed_loop_is_stable(small):
    lin, rom = small
    ctrl = C.synthesize(lin, rom, dt=0.01, input_weight=1.0, verbose=False)
    info = ctrl.info
    g = info["certified_rate"]
    assert 0 < g < info["open_loop_rate"]
    # P_e > 0 and the full-order LMI at the certified rate, checked densely
    P, _ = C.energy_matrices(lin, info["e"])
    assert np.linalg.eigvalsh(P.toarray()).min() > 0
    full, pmin = C.full_order_certificate(lin, rom, info["e"], g, ctrl.L, ctrl.P_d)
    assert full <= 1e-7 and pmin > 0
    # the decay of the full-order loop (all eigenvalues, dense) is at least the certified rate
    ev = C.closed_loop_rightmost(lin, rom, ctrl.L)
    assert len(ev) == 2 * lin.n and ev.real.max() <= -g
    # sampled-data loop: plant + observer + controller, all eigenvalues inside the unit circle
    z = C.sampled_closed_loop_eigenvalues(lin, ctrl)
    assert np.abs(z).max() < 1.0


def test_observer_error_converges(small):
    """The observer on the augmented ROM itself (true x_r, constant unknown force w): estimate -> truth."""
    lin, rom = small
    h = 0.01
    F, info = C.design_observer(rom, h)
    Aa, Ba, Ca, _ = CD._augmented(rom, h)
    assert info["max_abs_eig"] < info["rho"] + 1e-6
    rng = np.random.default_rng(1)
    xi = np.concatenate([rng.standard_normal(rom.r) * 1e-3, rng.standard_normal(rom.k) * 1e-3])
    est = np.zeros_like(xi)
    e0 = np.linalg.norm(xi - est)
    for k in range(400):
        u = 1e3 * np.sin(0.1 * k) * np.ones(3)
        y = Ca @ xi
        est = Aa @ est + Ba @ u + F @ (y - Ca @ est)
        xi = Aa @ xi + Ba @ u
    assert np.linalg.norm(xi - est) < 1e-6 * e0


def test_errors_name_the_cause(small):
    lin, rom = small
    with pytest.raises(C.InfeasibleLMI, match="open-loop bound"):
        C.reduced_certificate(lin, rom.test_basis, 1.0, 1.1 * C.open_loop_rate(lin, 1.0))
    with pytest.raises(C.ControlError, match="rate_fraction"):
        C.synthesize(lin, rom, rate_fraction=1.5, verbose=False)
    other = reduce_linearization(lin, np.random.default_rng(2).standard_normal((lin.n, 3)), 6, projection="orthogonal")
    with pytest.raises(C.ControlError, match="galerkin"):
        C.synthesize(lin, other, verbose=False)
    bad = dataclasses.replace(lin, H=lin.H[:2], actuator_names=["a", "b"])
    with pytest.raises(C.ControlError, match="inputs"):
        C.synthesize(bad, rom, verbose=False)
    cert = C.reduced_certificate(lin, rom.test_basis, 1.0, 0.2)
    with pytest.raises(C.ControlError, match="3 x 6"):
        C.certified_gain(cert, np.zeros((2, 6)))
    with pytest.raises(C.ControlError, match="not found"):
        C.load_controller("/nonexistent/ctrl.npz")


# ------------------------------------------------------------------------------------------------ the arm


def test_inverse_statics_reaches_target(arm_robot, arm_model, arm_ctrl):
    lin, _, ctrl = arm_ctrl
    target = X.curled_target(lin, z_max=ctrl.z_max, fraction=0.5)
    z, p, info = X.inverse_statics(lin, target, model=arm_model, gravity=np.asarray(arm_robot.gravity),
                                   z_max=ctrl.z_max)
    assert np.all(z >= 0) and np.all(z <= ctrl.z_max)
    assert info["error_m"] < 2e-5 and np.linalg.norm(p - target) < 2e-5
    assert np.linalg.norm(target - np.asarray(lin.markers_q0).reshape(-1, 3)[-1]) > 0.03  # centimetres


@pytest.mark.parametrize("task", ["to-rest", "to-curled"])
def test_closed_loop_beats_open_loop_on_arm_linear(arm_ctrl, task):
    lin, rom, ctrl = arm_ctrl
    res = X.run_experiment(lin, ctrl, task, "linear", duration=6.0)
    m = res.metrics
    assert m["closed_loop"]["itae"] < 0.5 * m["open_loop"]["itae"]
    assert m["closed_loop"]["settling_time_s"] is not None
    # the lightly damped arm (first-mode damping ratio 1.4 %) may not settle open loop within the run at all
    ts_open = m["open_loop"]["settling_time_s"]
    assert ts_open is None or m["closed_loop"]["settling_time_s"] < 0.6 * ts_open
    # saturation respected at every sample
    assert res.closed_pressures.min() >= 0 and np.all(res.closed_pressures <= ctrl.z_max[None, :])
    assert m["pressure_max_pa"] <= ctrl.z_max.max()


def test_arm_certificate_rightmost_eigenvalues(arm_ctrl):
    lin, rom, ctrl = arm_ctrl
    ev = C.closed_loop_rightmost(lin, rom, ctrl.L, k=12)
    assert ev.real.max() <= -ctrl.info["certified_rate"]
    z = C.sampled_closed_loop_eigenvalues(lin, ctrl, k=12)
    assert np.abs(z).max() < 1.0


def test_synthesize_and_experiment_cli(arm_ctrl, tmp_path, capsys):
    lin, rom, ctrl = arm_ctrl
    robot = str(MESHES / "arm_coarse.toml")
    rom_path = rom.save(tmp_path / "rom.npz")
    out = tmp_path / "ctrl.npz"
    assert cli_main(["synthesize", robot, "--rom", str(rom_path), "--out", str(out)]) == 0
    c2 = C.load_controller(out)
    np.testing.assert_allclose(c2.L, ctrl.L, rtol=1e-6, atol=1e-9 * np.abs(ctrl.L).max())
    capsys.readouterr()
    assert cli_main(["experiment", robot, "--controller", str(out), "--task", "to-rest", "--plant", "linear",
                     "--duration", "4", "--json", "--plot", str(tmp_path / "fig.png")]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["task"] == "to-rest"
    for k in ("itae", "settling_time_s", "max_error_m"):
        assert k in res["open_loop"] and k in res["closed_loop"]
    assert set(res["improvement_percent"]) >= {"itae", "settling_time"}
    assert res["improvement_percent"]["itae"] > 30
    assert (tmp_path / "fig.png").stat().st_size > 10_000
    assert cli_main(["experiment", robot, "--controller", str(tmp_path / "missing.npz"), "--task", "to-rest"]) != 0
    assert "not found" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.parametrize("task", ["to-rest", pytest.param("to-curled", marks=pytest.mark.xfail(
    strict=True, reason="the paper's limitation, stronger on the calibrated arm: the single linearization at rest "
                        "settles 6.8 cm off the curled target on arm_coarse (README); the scheduled controller reaches it "
                        "(test_scheduled.py)"))])
def test_closed_loop_beats_open_loop_on_arm_nonlinear(arm_model, arm_ctrl, task):
    lin, rom, ctrl = arm_ctrl
    res = X.run_experiment(lin, ctrl, task, "nonlinear", model=arm_model, duration=8.0)
    m = res.metrics
    assert m["closed_loop"]["itae"] < 0.5 * m["open_loop"]["itae"]
    assert m["closed_loop"]["settling_time_s"] < 0.6 * m["open_loop"]["settling_time_s"]
