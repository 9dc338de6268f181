"""Outputs of a fit: the identified robot TOML and a plot of measured vs simulated tip trajectories."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from softjax.errors import SoftjaxError

__all__ = ["write_identified_toml", "plot_fit"]

_KEYS = {"young_modulus": "young_modulus", "alpha": "rayleigh_alpha", "beta": "rayleigh_beta"}


def write_identified_toml(robot_toml, values: dict, out, note: str = "") -> Path:
    """Copy of ``robot_toml`` with the fitted values (other lines, comments and order kept); a relative mesh path
    is rewritten so that it still resolves from the new file's directory."""
    src = Path(robot_toml)
    out = Path(out)
    text = src.read_text()
    for k, v in values.items():
        key = _KEYS[k]
        pat = re.compile(rf"^(\s*{key}\s*=\s*)([^#\n]+?)(\s*(#.*)?)$", re.M)
        if not pat.search(text):
            raise SoftjaxError(f"{src}: no `{key} = ...` line to update")
        text = pat.sub(lambda m: f"{m.group(1)}{float(v)!r}{m.group(3)}", text, count=1)
    m = re.search(r'^(\s*file\s*=\s*")([^"]+)(")', text, re.M)
    if m and not Path(m.group(2)).is_absolute() and src.parent.resolve() != out.parent.resolve():
        text = text[: m.start(2)] + str((src.parent / m.group(2)).resolve()) + text[m.end(2):]
    header = f"# identified by softjax identify from {src.name}{': ' + note if note else ''}\n"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(header + text)
    return out


def plot_fit(result, path, marker: int = -1, names=None) -> Path:
    """Measured (registered into the model frame) vs simulated x, y, z of one marker (default: the last, the tip)
    for every recording, with the residuals below (the paper's Figs. 4-6 layout)."""
    import matplotlib  # heavy, only for the plot: not loaded by ``import identification``

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(result.simulated)
    fig, ax = plt.subplots(2, n, figsize=(6 * n, 6), squeeze=False, sharex="col")
    for i in range(n):
        t = result.times[i]
        ym, ys = result.measured[i][:, marker] * 1e3, result.simulated[i][:, marker] * 1e3
        ref = ys[0].copy()  # positions relative to the simulated start, so that x, y, z share one axis
        ym, ys = ym - ref, ys - ref
        for c, col in enumerate("xyz"):
            ax[0, i].plot(t, ym[:, c], ".", ms=2, color=f"C{c}", label=f"measured {col}")
            ax[0, i].plot(t, ys[:, c], "-", lw=1, color=f"C{c}", label=f"simulated {col}")
            ax[1, i].plot(t, ym[:, c] - ys[:, c], ".", ms=2, color=f"C{c}")
        ax[0, i].set_ylabel("position - start (mm), model frame")
        ax[0, i].set_title((names[i] if names else f"recording {i + 1}") + " — tip")
        ax[1, i].set_ylabel("residual (mm)")
        ax[1, i].set_xlabel("time (s), marker clock")
        ax[0, i].legend(fontsize=7, ncol=3)
    v = result.values
    fig.suptitle(f"alpha = {v['alpha']:.4g} 1/s, beta = {v['beta']:.4g} s, E = {v['young_modulus']:.4g} Pa\n"
                 f"RMSE {result.rmse_m * 1e3:.3f} mm", fontsize=10)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
