"""The README's Python example runs as written (on arm_coarse)."""

import os
import re

from conftest import ROOT


def test_readme_python_example(monkeypatch, tmp_path):
    text = (ROOT / "README.md").read_text()
    code = re.search(r"## Python API\n\n```python\n(.*?)```", text, re.S).group(1)
    code = code.replace('"meshes/arm_coarse.toml"', repr(str(ROOT / "meshes" / "arm_coarse.toml")))
    monkeypatch.chdir(tmp_path)
    ns: dict = {}
    exec(compile(code, "README.md", "exec"), ns)
    assert (tmp_path / "lin.mat").exists()
    assert ns["dtip_dE"] > 0  # stiffer arm: tip x (pushed to -x by cavity_1) moves back towards 0
    assert 0.5 < ns["f_hz"][0] < 5


def _commands(block: str) -> list[list[str]]:
    """The shell lines of a README block (continuations joined, comments dropped), split like a shell."""
    import shlex

    text = re.sub(r"\\\n\s*", " ", block)
    return [shlex.split(line, comments=True) for line in text.splitlines() if line.strip().startswith("softjax ")]


def test_readme_command_line_examples(monkeypatch, tmp_path, capsys):
    """The README's command-line block runs as written from the repository root (simulate with the shipped
    examples/ schedule), and its outputs follow docs/formats.md (sections 3, 4, 6); `mesh` and `reproduce` are
    exercised by test_meshing and CI's main job."""
    import json

    import numpy as np

    import softjax as sj
    from softjax.cli import main

    text = (ROOT / "README.md").read_text()
    block = re.search(r"## Command line.*?```bash\n(.*?)```", text, re.S).group(1)
    cmds = _commands(block)
    assert [c[1] for c in cmds] == ["equilibrium", "linearize", "modes", "simulate", "mesh", "reproduce"]
    monkeypatch.chdir(tmp_path)
    outs = {}
    for c in cmds[:4]:
        argv = [str(ROOT / a) if (a.startswith(("meshes/", "examples/"))) else a for a in c[1:]]
        assert main(argv) == 0, c
        cap = capsys.readouterr()
        assert "warning" not in cap.err, cap.err  # the pressures are in range and in the stated unit
        assert not cap.out.startswith("\n") and not cap.err.startswith("\n")  # (meshio's .msh probe printed one)
        outs[c[1]] = cap.out
    robot = sj.load_robot(ROOT / "meshes" / "arm_coarse.toml")
    eq = json.loads(outs["equilibrium"])  # section 4: one JSON object on stdout
    assert set(eq) >= {"converged", "iterations", "residual", "markers", "cavity_volumes"}
    assert eq["converged"] and len(eq["cavity_volumes"]) == 12 and len(eq["markers"]["tip"]) == 3
    assert eq["markers"]["tip"][0] < robot.markers[-1].position[0] - 1e-3  # cavity_1 at +x bends the tip to -x
    f = json.loads(outs["modes"])["frequencies_hz"]
    assert len(f) == 6 and np.all(np.diff(f) >= 0) and 0.3 < f[0] < 10
    lin = sj.load_linearization(tmp_path / "lin.mat")  # section 3
    assert lin.H.shape == (12, lin.n) and lin.C.shape == (12, 2 * lin.n)
    full = np.zeros((12, 3 * len(lin.rest)))  # H = dV/dq is translation invariant: no net force on a cavity
    full[:, lin.free_dofs] = lin.H.toarray()
    assert np.abs(full.reshape(12, -1, 3).sum(axis=1)).max() < 1e-10 * np.abs(full).sum(axis=1).max()
    for f in ("q0.vtu", "run.csv", "run_vtu/series.pvd"):
        assert (tmp_path / f).exists(), f
    rows = (tmp_path / "run.csv").read_text().splitlines()  # section 6: positions in m, every step
    assert rows[0] == "time_s," + ",".join(f"{m}_{c}" for m in robot.marker_names for c in "xyz")
    assert len(rows) == 1 + 101  # 1 s at 10 ms, t = 0 included
