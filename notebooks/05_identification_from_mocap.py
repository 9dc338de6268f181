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
# # 05 — Identification from motion capture
# A synthetic mocap session (C3D, markers in mm, 120 Hz, 0.2 mm noise, gaps) is recorded from an arm whose damping
# and stiffness differ from the TOML, read back with explicit units, and β and Young's modulus are fitted by L-BFGS
# through the differentiable simulator. (The full α, β, E fit with frame registration and clock offset on the shipped
# `examples/` session is `softjax identify`, see the README.)

# %%
import tempfile
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

import identification as idn
import softjax as sj
from softjax.cli import main as softjax_cli
from softjax.pipeline import shipped_robot_path

toml = shipped_robot_path("coarse")
root = Path(toml).parents[1]
d = Path(tempfile.mkdtemp())
softjax_cli(["record", str(toml), "--schedule", str(root / "examples" / "arm_coarse_steps_kpa.csv"),
             "--pressure-units", "kPa", "--duration", "2.0", "--dt", "0.002", "--out", str(d / "rec.c3d"),
             "--set", "beta=0.0045", "--set", "young_modulus=5.2e5"])
robot = sj.load_robot(toml)
model = sj.FEModel.from_robot(robot)
markers = idn.read_markers(d / "rec.c3d")  # units from the C3D header (mm) -> m
pressures = idn.read_pressures(d / "rec_pressures.csv", model.cavity_names, units="kPa")
print(markers.positions.shape, "frames x markers x 3 (m)")

# %%
res = idn.fit_parameters(model, [idn.Recording(markers, pressures, "steps")], fit=["beta", "young_modulus"],
                         frame="fixed", time_offset=0.0, max_iter=40, progress=False)
print({k: f"{res.values[k]:.4g} ± {s:.2g}" for k, s in res.std.items()}, "RMSE %.3f mm" % (res.rmse_m * 1e3))
assert abs(res.values["young_modulus"] / 5.2e5 - 1) < 0.03
assert abs(res.values["beta"] / 4.5e-3 - 1) < 0.1 and not res.at_bounds  # from 2.8x below, E from 1.9x above

# %%
t = res.times[0]
plt.plot(t, res.measured[0][:, -1, 0] * 1e3, ".", ms=2, label="measured tip x")
plt.plot(t, res.simulated[0][:, -1, 0] * 1e3, label="fitted model")
plt.xlabel("time [s]")
plt.ylabel("tip x [mm]")
plt.legend()
plt.show()
