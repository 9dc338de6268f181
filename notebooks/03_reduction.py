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
# # 03 — Model order reduction (paper eqs. 10–16)
# POD of displacement snapshots, the Galerkin ROM with r = 10 (5 POD vectors, as the paper), and its error against
# the full-order linear model on a schedule that is not in the snapshot set.

# %%
import tempfile
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

import softjax as sj
from softjax.pipeline import shipped_robot_path
from softjax.snapshots import generate_snapshots

robot = sj.load_robot(shipped_robot_path("coarse"))
model = sj.FEModel.from_robot(robot)
lin = sj.linearize(model, sj.solve_equilibrium(model).u)
out = Path(tempfile.mkdtemp()) / "snaps.h5"
generate_snapshots(model, "shaking", amplitude=30e3, duration=1.0, dt=0.01, out=out, quantities=("displacement",),
                   progress=False)
p = sj.pod_from_file(out, "displacement", max_rank=40)
print("5 POD vectors capture %.2f %% of sum sigma^2" % (100 * p.energy_fraction(5)))

# %%
plt.semilogy(np.arange(1, 31), p.singular_values[:30] / p.singular_values[0], "o-")
plt.xlabel("index")
plt.ylabel("sigma / sigma_1")
plt.show()

# %%
names = model.cavity_names
t = np.linspace(0, 1.5, 31)
held_out = sj.PressureSchedule.from_dict(t, {names[0]: np.clip(40e3 * t / 0.5, 0, 25e3),
                                             names[7]: np.where(t > 0.2, 20e3, 0.0)}, names)
roms = {f"r={r}": sj.reduce_linearization(lin, p.basis, r, pod=p) for r in (10, 20, 40)}
rows = sj.reduction_error(lin, roms, {"held-out": held_out}, duration=1.5, dt=0.01)
for row in rows:
    print(f"{row['rom']:6s} tip max error {row['tip_max_error_m'] * 1e3:.3f} mm "
          f"({100 * row['tip_error_over_excursion']:.1f} % of the excursion)")
errs = [r["tip_max_error_m"] for r in rows]
assert errs[-1] < errs[0]
