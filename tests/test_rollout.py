"""Differentiable linear rollouts: agreement with the host simulator, gradients vs finite differences, vmap."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import softjax as sj
from softjax.dynamics import LinearSimulator
from softjax.rollout import LinearRollout, RolloutParams
from softjax.schedule import PressureSchedule


@pytest.fixture(scope="module")
def setup(arm_model, arm_robot):
    ro = LinearRollout(arm_model, 0.01, checkpoint=16)
    sched = PressureSchedule.from_dict([0.0, 0.05, 0.3], {"cavity_1": [20e3, 0.0, 10e3], "cavity_7": [0, 0, 15e3]},
                                       arm_robot.actuator_names)
    Z = sched.sample(np.arange(61) * 0.01)
    return ro, sched, Z


def test_rollout_matches_host_simulator(setup, arm_model, arm_gravity):
    ro, sched, Z = setup
    Y = np.asarray(ro(ro.default_params(), Z))
    lin = sj.linearize(arm_model, arm_gravity.u)
    tr = LinearSimulator(lin, 0.01).run(sched, 0.6)
    assert Y.shape == tr.markers.shape
    assert np.abs(Y - tr.markers).max() < 1e-10


def test_rollout_gradients_match_finite_differences(setup):
    ro, sched, Z = setup
    p = ro.default_params()
    target = np.asarray(ro(p, Z)) + 1e-3

    @jax.jit
    def loss(q):
        return jnp.sum((ro(q, Z) - target) ** 2)

    g = jax.grad(loss)(p)
    for i, name in enumerate(p._fields):
        # q0 is re-solved (to ~1e-11) in every evaluation: steps large enough to sit above that noise
        h = (1e-2 if name in ("alpha", "beta") else 1e-3) * p[i]
        up = list(p)
        up[i] = p[i] + h
        dn = list(p)
        dn[i] = p[i] - h
        fd = (float(loss(RolloutParams(*up))) - float(loss(RolloutParams(*dn)))) / (2 * h)
        tol = 1e-3 if name in ("alpha", "beta") else 1e-4  # FD truncation vs q0 noise
        assert abs(float(g[i]) - fd) <= tol * abs(fd), name
    # w.r.t. the input schedule (one direction)
    gZ = jax.grad(lambda Z_: jnp.sum(ro(p, Z_)[:, -1, 0]))(jnp.asarray(Z))
    e = np.zeros_like(Z)
    e[20:, 0] = 1.0
    h = 10.0
    fd = (float(jnp.sum(ro(p, Z + h * e)[:, -1, 0])) - float(jnp.sum(ro(p, Z - h * e)[:, -1, 0]))) / (2 * h)
    assert abs(float(jnp.sum(gZ * e)) - fd) <= 1e-6 * abs(fd)


def test_vmap_batches_schedules_with_multi_rhs_solves(setup):
    ro, sched, Z = setup
    p = ro.default_params()
    Zb = np.stack([Z, 0.5 * Z, np.zeros_like(Z)])
    Yb = jax.jit(jax.vmap(lambda z: ro(p, z)))(Zb)
    for k in range(3):
        np.testing.assert_allclose(Yb[k], ro(p, Zb[k]), atol=1e-12)


def test_state_snapshots_match_host_simulator(setup, arm_model, arm_gravity):
    ro, sched, Z = setup
    snaps = ro.states(ro.default_params(), Z, stride=10)
    lin = sj.linearize(arm_model, arm_gravity.u)
    tr = LinearSimulator(lin, 0.01).run(sched, 0.6, stride=10)
    base = (lin.q0 - lin.rest).reshape(-1)[lin.free_dofs]
    assert snaps["displacement"].shape == (6, arm_model.n)
    np.testing.assert_allclose(snaps["displacement"], tr.states_u - base, atol=1e-12)
    np.testing.assert_allclose(snaps["velocity"], tr.states_v, atol=1e-9)


def test_nonlinear_rollout_matches_simulator_and_gradients(arm_model, arm_robot, arm_gravity):
    from softjax.dynamics import NonlinearSimulator
    from softjax.rollout import NonlinearRollout

    ro = NonlinearRollout(arm_model, 0.01, checkpoint=10)
    p = ro.default_params()
    sched = PressureSchedule.from_dict([0.0, 0.05, 0.15], {"cavity_1": [20e3, 0.0, 10e3]}, arm_robot.actuator_names)
    Z = jnp.asarray(sched.sample(np.arange(13) * 0.01))  # 12 steps: both pressure changes, a short horizon
    Y = np.asarray(ro(p, Z))
    tr = NonlinearSimulator(arm_model, 0.01, reference_u=arm_gravity.u, rtol=1e-9).run(sched, 0.12)
    assert np.abs(Y - tr.markers).max() < 1e-10
    target = Y + 1e-3

    @jax.jit
    def loss(q, Z_):
        return jnp.sum((ro(q, Z_) - target) ** 2)

    g, gZ = jax.grad(loss, argnums=(0, 1))(p, Z)
    for i, name in enumerate(p._fields):
        if name == "poisson_ratio":
            continue
        h = 1e-3 * p[i]  # (1 % steps leave a 3e-3 truncation error in beta: the loss is far from quadratic there)
        up, dn = list(p), list(p)
        up[i] += h
        dn[i] -= h
        fd = (float(loss(RolloutParams(*up), Z)) - float(loss(RolloutParams(*dn), Z))) / (2 * h)
        assert abs(float(g[i]) - fd) <= 1e-4 * abs(fd), name
    e = np.zeros(Z.shape)
    e[8:, 0] = 1.0
    fd = (float(loss(p, Z + 20.0 * e)) - float(loss(p, Z - 20.0 * e))) / 40.0
    assert abs(float(jnp.sum(gZ * e)) - fd) <= 1e-4 * abs(fd)


@pytest.fixture(scope="module")
def reduced(arm_model):
    return sj.ReducedRollout(arm_model, 0.01, n_modes=16)


def test_reduced_rollout_is_exact_in_statics_and_converges_to_the_full_order_model(setup, reduced, arm_model):
    """Static shapes in the basis: the initial equilibrium equals the full-order static response; the dynamic
    response matches a tight full-order trapezoidal run (dt = 2 ms) to the latter's own time-step error."""
    ro, sched, Z = setup
    # a well-damped case (alpha 0.6 1/s, beta 0.006 s, the previous arm's): with the shipped arm's light damping
    # (first-mode damping ratio 1.4 %) the 16 + 12 vector basis is 1.1-1.2 % of the excursion off (measured)
    p = ro.default_params()._replace(alpha=0.6, beta=0.006)
    V = np.asarray(reduced.V)
    M = arm_model.pattern.matrix(np.asarray(arm_model.mass_values(p.density)))
    np.testing.assert_allclose(V.T @ (M @ V), np.eye(V.shape[1]), atol=1e-9)
    Zc = np.tile(Z[:1], (61, 1))  # constant pressures: the state stays at the static response
    Yr = np.asarray(reduced(p, Zc))
    Yf = np.asarray(ro(p, Zc))
    assert np.abs(Yr[0] - Yf[0]).max() < 1e-9 and np.abs(Yr - Yr[0]).max() < 1e-10
    fine = LinearRollout(arm_model, 0.002)
    Zf = np.repeat(Z[:-1], 5, axis=0)  # the same zero-order-hold input on the fine grid
    Zf = np.vstack([Zf, Z[-1:]])
    Yfine = np.asarray(fine(p, Zf))[::5]
    Yred = np.asarray(reduced(p, Z))
    Ycoarse = np.asarray(ro(p, Z))
    err_red = np.abs(Yred - Yfine).max()
    err_trap = np.abs(Ycoarse - Yfine).max()
    excursion = np.abs(Yfine - Yfine[0]).max()
    assert err_red < 0.01 * excursion and err_red < 0.5 * err_trap, (err_red, err_trap, excursion)


def test_reduced_rollout_gradients_match_finite_differences(setup, reduced):
    ro, sched, Z = setup
    p = ro.default_params()
    target = np.asarray(reduced(p, Z)) + 1e-3

    @jax.jit
    def loss(q):
        Y, Yd = reduced(q, Z, rates=True)
        return jnp.sum((Y - target) ** 2) + 1e-4 * jnp.sum(Yd**2)

    g = jax.grad(loss)(p)
    for i, name in enumerate(p._fields):
        if name == "poisson_ratio":
            continue
        h = 1e-3 * p[i]  # (1 % steps leave a 3e-3 truncation error in beta: the loss is far from quadratic there)
        up, dn = list(p), list(p)
        up[i], dn[i] = p[i] + h, p[i] - h
        fd = (float(loss(RolloutParams(*up))) - float(loss(RolloutParams(*dn)))) / (2 * h)
        assert abs(float(g[i]) - fd) <= 1e-3 * abs(fd), (name, float(g[i]), fd)


@pytest.mark.slow  # 38 s of the default run (2026-12-19); the default adjoint is checked against differences
def test_stored_and_checkpointed_adjoints_agree(setup, arm_model):
    """The hand-written reverse sweep (default) and JAX's autodiff of the checkpointed scan give the same gradient."""
    ro, sched, Z = setup
    chk = LinearRollout(arm_model, 0.01, checkpoint=16, adjoint="checkpointed")
    p = ro.default_params()
    w = np.random.default_rng(0).normal(size=(Z.shape[0], len(arm_model.marker_names), 3))

    def grads(r):
        return jax.grad(lambda q, Z_: jnp.sum(w * r(q, Z_)), argnums=(0, 1))(p, jnp.asarray(Z))

    (gp_s, gZ_s), (gp_c, gZ_c) = grads(ro), grads(chk)
    for name, a, b in zip(p._fields, gp_s, gp_c):
        assert abs(float(a) - float(b)) <= 1e-7 * abs(float(b)) + 1e-300, name
    np.testing.assert_allclose(np.asarray(gZ_s), np.asarray(gZ_c), rtol=1e-7, atol=1e-7 * np.abs(gZ_c).max())
