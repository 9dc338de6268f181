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
