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
# # 02 — Dynamics and snapshots (paper eqs. 1, 9)
# Full-order nonlinear and linearized time integration of a pressure step (trapezoidal rule, 10 ms), then jitted,
# vmapped snapshot generation over a set of actuation schedules.

# %%
import tempfile
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

import softjax as sj
from softjax.pipeline import shipped_robot_path
from softjax.snapshots import SnapshotFile, generate_snapshots

robot = sj.load_robot(shipped_robot_path("coarse"))
model = sj.FEModel.from_robot(robot)
eq = sj.solve_equilibrium(model)
lin = sj.linearize(model, eq.u)
names = model.cavity_names
step = sj.PressureSchedule.from_dict([0.0, 0.05], {names[0]: [0.0, 30e3]}, names)

# %%
nl = sj.NonlinearSimulator(model, 0.01).run(step, 1.0)
li = sj.LinearSimulator(lin, 0.01).run(step, 1.0, initial="reference")
print("nonlinear: %.1f steps/s, linear: %.1f steps/s" % (len(nl.times) / nl.seconds, len(li.times) / li.seconds))
print("max tip difference linear vs nonlinear: %.3f mm" % (np.abs(nl.tip - li.tip).max() * 1e3))

# %%
fig, ax = plt.subplots(figsize=(7, 3.5))
for j, c in enumerate("xy"):
    ax.plot(nl.times, (nl.tip[:, j] - nl.tip[0, j]) * 1e3, label=f"{c} nonlinear")
    ax.plot(li.times, (li.tip[:, j] - li.tip[0, j]) * 1e3, "--", label=f"{c} linear")
ax.set_xlabel("time [s]")
ax.set_ylabel("tip displacement [mm]")
ax.legend()
plt.show()

# %% [markdown]
# Batch snapshots: the 12 single-cavity steps through the jitted, vmapped linear rollout, streamed to HDF5.

# %%
out = Path(tempfile.mkdtemp()) / "snaps.h5"
generate_snapshots(model, "single", amplitude=30e3, duration=0.5, dt=0.01, out=out, quantities=("displacement",),
                   progress=False)
with SnapshotFile(out) as f:
    ds = f.dataset("displacement")
    print("snapshot matrix", ds.shape, "(DOFs x snapshots)")
    assert ds.shape[0] == model.n
