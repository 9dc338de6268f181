"""``reproduce``: the pipeline's stages in order, then metrics.json and the report."""

from __future__ import annotations

import json
import time
from pathlib import Path

from ._identification import run_identification
from ._metrics import check_contract_keys, collect_metrics
from ._report import report_markdown
from ._run import start_run
from ._stages import (curled_pressures, run_experiments, run_linearization, run_mismatch, run_reduction,
                      run_scheduled, run_statics, run_synthesis, write_experiment_figures, write_scheduled_figures)

__all__ = ["reproduce"]


def reproduce(mesh: str = "coarse", out: Path = Path("report"), *, stages: str = "all", vtu: bool = False) -> dict:
    """Run the pipeline (:mod:`softjax.pipeline`) on ``meshes/arm_<mesh>.toml``; returns the metrics dict. ``vtu``:
    also write VTU series of the closed-loop runs (``DIR/vtu/<task>/series.pvd``, ~20 MB per task on arm_coarse)."""
    run = start_run(mesh, out, vtu)
    st = run_statics(run)
    li = run_linearization(run, st)
    red = run_reduction(run, li["lin"])
    sy = run_synthesis(run, li["lin"], red)
    exps = run_experiments(run, li["lin"], sy["ctrl"])
    write_experiment_figures(run, st, exps)
    sch = run_scheduled(run, li["lin"], st)
    exps_s = run_experiments(run, li["lin"], sch["ctrl"], label="_scheduled", open_loops=exps)
    write_scheduled_figures(run, exps_s)
    mis = run_mismatch(run, li["lin"], sch["ctrl"])
    idr = run_identification(run, red["rom"], sy["ctrl"], curled_pressures(exps))
    metrics = collect_metrics(run, st, li, red, sy, exps, idr, sch, exps_s, mis)
    check_contract_keys(metrics)
    (run.out / "metrics.json").write_text(json.dumps(metrics, indent=1, default=float))
    (run.out / "index.md").write_text(report_markdown(metrics, mesh))
    print(f"wrote {run.out}/index.md, {run.out}/metrics.json, figures{', VTU series' if vtu else ''} "
          f"({time.perf_counter() - run.t_start:.1f} s)")
    return metrics
