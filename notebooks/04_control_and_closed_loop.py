# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#       format_version: '1.3'
#       jupytext_version: 1.19.8
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 04 — Control: certified reduced feedback and observer (paper eqs. 17–21)
# LQR gain of the ROM certified for the *full-order* closed loop by an exact (m + r + k)-size LMI, an unknown-input
# observer from an ISS-type LMI, and the pose-to-pose experiment on the full-order linear plant.

# %%
import matplotlib.pyplot as plt
import numpy as np

import softjax as sj
from softjax import control, experiments
from softjax.pipeline import shipped_robot_path

robot = sj.load_robot(shipped_robot_path("coarse"))
model = sj.FEModel.from_robot(robot)
lin = sj.linearize(model, sj.solve_equilibrium(model).u)
_, V = sj.lowest_modes(lin.K, lin.M, 5)
rom = sj.reduce_linearization(lin, V, 10)  # a modal basis here (fast); the report uses POD
ctrl = control.synthesize(lin, rom, z_max=robot.max_pressures)

# %% [markdown]
# Independent check of the certificate: the rightmost eigenvalues of the full-order loop A - B L Phi^T.

# %%
ev = control.closed_loop_rightmost(lin, rom, ctrl.L, k=10)
print("rightmost Re = %.3f 1/s, certified <= %.3f 1/s" % (ev.real.max(), -ctrl.info["certified_rate"]))
assert ev.real.max() <= -ctrl.info["certified_rate"]

# %%
res = experiments.run_experiment(lin, ctrl, "to-rest", "linear", duration=6.0)
m = res.metrics
ts = ["not within the run" if x is None else "%.2f s" % x
      for x in (m["open_loop"]["settling_time_s"], m["closed_loop"]["settling_time_s"])]
print("ITAE %.3g -> %.3g m s^2 (%.1f %%), 3 %% settling %s -> %s" % (
    m["open_loop"]["itae"], m["closed_loop"]["itae"], m["improvement_percent"]["itae"], *ts))
t = res.times
plt.plot(t, np.linalg.norm(res.open_tip - res.reference, axis=1) * 1e3, "--", label="open loop")
plt.plot(t, np.linalg.norm(res.closed_tip - res.reference, axis=1) * 1e3, label="closed loop")
plt.xlabel("time [s]")
plt.ylabel("tip error [mm]")
plt.legend()
plt.show()
assert m["closed_loop"]["itae"] < m["open_loop"]["itae"]
