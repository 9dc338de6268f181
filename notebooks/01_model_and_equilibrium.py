# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 01 — The arm: model and equilibrium (paper §II.A–B)
# Neo-Hookean tetrahedral FEM of the 3-segment, 12-cavity arm (the coarse test mesh). Forces, stiffness and the
# cavity actuation matrix H all come from automatic differentiation of energies. SI units: m, kg, s, Pa.

# %%
import matplotlib.pyplot as plt
import numpy as np

import softjax as sj
from softjax.pipeline import shipped_robot_path

robot = sj.load_robot(shipped_robot_path("coarse"))
model = sj.FEModel.from_robot(robot)
print(model.mesh.n_nodes, "nodes,", model.mesh.n_tets, "tets,", model.n, "free DOFs,", model.m, "cavities")
print("mass", round(model.total_mass(robot.density) * 1e3, 1), "g")

# %% [markdown]
# Equilibrium q0 under gravity, then with one cavity of the top segment at its maximum pressure.

# %%
eq = sj.solve_equilibrium(model)
tip0 = np.asarray(model.marker_positions(eq.u))[-1]
z = np.zeros(model.m)
z[0] = robot.actuators[0].max_pressure
eq1 = sj.solve_equilibrium(model, None, z, u0=eq.u)
tip1 = np.asarray(model.marker_positions(eq1.u))[-1]
print("gravity sag of the tip: %.3f mm" % ((tip0[2] - model.marker_rest[-1][2]) * 1e3))
print("tip motion with %s at %.0f kPa: %s mm" % (robot.actuators[0].name, z[0] / 1e3, np.round((tip1 - tip0) * 1e3, 3)))
assert eq.converged and eq1.converged

# %% [markdown]
# Linearization (eq. 9): M, K, D = αM + βK, H, C at q0, and the lowest natural frequencies.

# %%
lin = sj.linearize(model, eq.u)
f, shapes = sj.lowest_modes(lin.K, lin.M, 6)
zeta = sj.modal_damping_ratios(f, robot.rayleigh_alpha, robot.rayleigh_beta)
for i, (fi, zi) in enumerate(zip(f, zeta)):
    print(f"mode {i + 1}: {fi:7.3f} Hz, damping ratio {zi:.3f}")

# %%
X = np.asarray(model.mesh.points)
fig, ax = plt.subplots(1, 2, figsize=(8, 5))
for a, u, title in ((ax[0], eq.u, "gravity"), (ax[1], eq1.u, f"{robot.actuators[0].name} at 40 kPa")):
    Y = X + np.asarray(model.full_displacement(u))
    a.plot(Y[:, 0] * 1e3, Y[:, 2] * 1e3, ".", ms=1)
    mk = np.asarray(model.marker_positions(u)) * 1e3
    a.plot(mk[:, 0], mk[:, 2], "ro")
    a.set_xlabel("x [mm]")
    a.set_ylabel("z [mm]")
    a.set_title(title)
    a.set_aspect("equal")
plt.tight_layout()
plt.show()
