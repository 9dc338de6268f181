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
# # 05 — Identification from motion capture
# The shipped example recording (`examples/arm_coarse_steps.c3d`, markers in mm, and its pressure log in kPa) is read
# with explicit units; Young's modulus is fitted by L-BFGS through the differentiable simulator (a short fit here:
# the full α, β, E fit is `softjax identify`, see the README).

# %%
from pathlib import Path

import numpy as np

import identification as idn
import softjax as sj
from softjax.pipeline import shipped_robot_path

root = Path(shipped_robot_path("coarse")).parents[1]
robot = sj.load_robot(shipped_robot_path("coarse"))
model = sj.FEModel.from_robot(robot)
markers = idn.read_markers(root / "examples" / "arm_coarse_steps.c3d")
pressures = idn.read_pressures(root / "examples" / "arm_coarse_steps_pressures.csv", model.cavity_names, units="kPa")
print(markers.positions.shape, "frames x markers x 3 (m, mocap frame)")

# %%
res = idn.fit_parameters(model, [idn.Recording(markers, pressures, "steps")], fit=["young_modulus"],
                         initial={"young_modulus": 6e5}, dt=0.02, max_iter=15, progress=False)
print("E = %.4g Pa (truth used to make the recording: 4.5e5), RMSE %.3f mm" % (
    res.values["young_modulus"], res.rmse_m * 1e3))
assert abs(res.values["young_modulus"] / 4.5e5 - 1) < 0.05
