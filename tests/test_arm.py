"""The shipped arm (arm_coarse): equilibria, bending directions, gradients (CLI outputs: tests/test_readme.py)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import softjax as sj


def test_arm_model_structure(arm_robot, arm_model):
    assert arm_model.m == 12 and arm_model.marker_names == ["m1", "m2", "m3", "tip"]
    assert len(arm_model.free_dofs) == arm_model.n and np.all(np.diff(arm_model.free_dofs) > 0)
    v = np.asarray(arm_model.cavity_volumes(arm_model.zero()))
    assert np.all(v > 0)
    assert v.max() / v.min() < 1.05  # 12 identical cavities up to meshing
    # base clamped: nodes at z = 0 are fixed
    fixed = arm_model.fixed_nodes
    assert np.all(np.abs(arm_model.mesh.points[fixed, 2]) < 1e-9)


def test_arm_gravity_equilibrium(arm_robot, arm_model, arm_gravity):
    eq = arm_gravity
    # the round-off floor of this arm's internal forces is ~1e-9 relative (measured 1.03e-9 with the element
    # refactor of issue 16, 1.06e-9 on jax < 0.10.1, just below 1e-9 before): 1e-8 checks that Newton reached the
    # floor, tighter than the solver's own floor window (1e3 rtol = 1e-7)
    assert eq.converged and eq.residual <= 1e-8
    tip0 = arm_model.marker_rest[-1]
    tip = np.asarray(arm_model.marker_positions(eq.u))[-1]
    sag = tip0[2] - tip[2]
    assert 1e-4 < sag < 2e-2  # hangs: stretches by 0.1 to 20 mm
    # symmetric arm hanging straight: negligible lateral motion
    assert np.linalg.norm(tip[:2] - tip0[:2]) < 0.05 * sag + 1e-4
    # total reaction = weight
    r = arm_model.gravity_force(sj.Material(arm_robot.young_modulus, arm_robot.poisson_ratio, arm_robot.density),
                                jnp.asarray(arm_robot.gravity))
    W = arm_model.total_mass(arm_robot.density) * 9.81
    # free-node gravity load + the share carried by the clamped base nodes = the whole weight
    base_share = arm_robot.density * 9.81 * arm_model._node_volume[arm_model.fixed_nodes].sum()
    np.testing.assert_allclose(float(-np.asarray(r).reshape(-1, 3)[:, 2].sum()) + base_share, W, rtol=1e-12)


@pytest.mark.parametrize("cavity", [1, 6, 11])
def test_single_cavity_bends_away(arm_robot, arm_model, arm_gravity, cavity):
    i = cavity - 1
    z = np.zeros(12)
    z[i] = arm_robot.actuators[i].max_pressure
    eq = sj.solve_equilibrium(arm_model, None, z, u0=arm_gravity.u)
    assert eq.converged
    d = np.asarray(arm_model.marker_positions(eq.u) - arm_model.marker_positions(arm_gravity.u))[-1]
    c = arm_model.mesh.points[np.unique(arm_model.cavity_triangles[f"cavity_{cavity}"])].mean(axis=0)
    away = -c[:2] / np.linalg.norm(c[:2])
    assert np.linalg.norm(d[:2]) > 5e-4  # at least 0.5 mm at the tip (bottom segment: ~1 mm on arm_coarse)
    assert np.dot(d[:2], away) / np.linalg.norm(d[:2]) > 0.95
    assert float(arm_model.cavity_volumes(eq.u)[i]) > float(arm_model.cavity_volumes(arm_gravity.u)[i])


def test_tip_gradient_wrt_pressure_matches_fd(arm_robot, arm_model, arm_gravity):
    u0 = sj.equilibrium_function(arm_model)
    mat = sj.Material(arm_robot.young_modulus, arm_robot.poisson_ratio, arm_robot.density)
    g = jnp.asarray(arm_robot.gravity)

    def tip_x(p1):  # p1 in kPa, cavity_1
        z = jnp.zeros(12).at[0].set(1e3 * p1)
        return arm_model.marker_positions(u0(mat, z, g))[-1, 0]

    grad = float(jax.grad(tip_x)(10.0))
    h = 0.5
    fd = (float(tip_x(10.0 + h)) - float(tip_x(10.0 - h))) / (2 * h)
    assert grad < 0  # cavity_1 at +x: tip moves to -x
    assert abs(grad - fd) <= 1e-3 * abs(fd)

