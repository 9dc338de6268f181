"""Paper-size arm (44.9k tets): slow, run with `pytest -m slow`."""

import numpy as np
import pytest

import softjax as sj
from conftest import MESHES

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def paper():
    robot = sj.load_robot(MESHES / "arm_paper.toml")
    model = sj.FEModel.from_robot(robot)
    return robot, model, sj.solve_equilibrium(model)


def test_paper_arm_gravity_and_single_cavities(paper):
    robot, model, eq = paper
    assert model.mesh.n_tets > 40000 and eq.converged
    for i in (0, 5, 10):
        z = np.zeros(12)
        z[i] = robot.actuators[i].max_pressure
        r = sj.solve_equilibrium(model, None, z, u0=eq.u)
        d = np.asarray(model.marker_positions(r.u) - model.marker_positions(eq.u))[-1]
        c = model.mesh.points[np.unique(model.cavity_triangles[robot.actuators[i].name])].mean(axis=0)
        assert r.converged and np.dot(d[:2], -c[:2]) > 0.95 * np.linalg.norm(d[:2]) * np.linalg.norm(c[:2])


def test_paper_arm_modes(paper):
    robot, model, eq = paper
    lin = sj.linearize(model, eq.u)
    f, _ = sj.lowest_modes(lin.K, lin.M, 6)
    assert 0.5 < f[0] < 5 and abs(f[0] - f[1]) < 0.02 * f[0]  # symmetric arm: paired bending modes
