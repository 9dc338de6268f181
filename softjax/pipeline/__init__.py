"""``softjax reproduce``: the paper's method end to end on the shipped arm, with a report.

Stages (paper sections): statics (§II.A, Fig. 3) -> linearization and modes (eq. 9) -> snapshots (nonlinear model,
single-cavity steps, velocity) -> POD and the ROM r = 10 (eqs. 13-16, 12), plus the ROM on the 5 lowest modes used
by the controller -> controller + observer with the full-order certificate (eqs. 17-20) -> closed-loop experiments
on the full-order nonlinear plant: to rest, to curled, circle (Figs. 7-9, Table I) -> identification demo: a
large-motion synthetic recording (full-order nonlinear model) of an arm with hidden parameters under the
schedule design-experiment proposes, the corrected fit of alpha, beta and E, the controller re-synthesized from the
identified linearization and the closed loop on that arm again.

Every stage caches its result under ``DIR/.cache`` keyed by a content hash of its inputs (robot TOML, mesh, the
stage's settings, the upstream stages' keys and the softjax source): a second run skips finished stages; a run that
was killed resumes at the stage it was in. Writes ``DIR/metrics.json`` (every number), ``DIR/index.md`` (tables and
figures), PNG figures and, with ``vtu=True`` (``--vtu``), VTU series of the closed-loop runs
(``DIR/vtu/<task>/series.pvd``, ParaView). Stage results are gzip-compressed; the snapshot file is removed once the
POD is done (it is rebuilt only when the reduction has to be recomputed).

The package: :mod:`._config` (the shipped arm, settings, the paper's numbers), :mod:`._cache` (:class:`StageCache`),
:mod:`._stages` (statics to the closed-loop experiments), :mod:`._identification` (the demo), :mod:`._figures`,
:mod:`._metrics` (metrics.json), :mod:`._report` (index.md) and :mod:`._reproduce` (the composition).
"""

from __future__ import annotations

from ._cache import StageCache, source_hash  # noqa: F401
from ._config import (  # noqa: F401 (re-exported: the fixed inputs of the pipeline)
    FITTED,
    HIDDEN_FACTORS,
    ID_CLOCK_OFFSET_S,
    ID_FRAME_OFFSET,
    ID_PRESSURE_FRACTION,
    PAPER_CIRCLE_MAX_ERROR_M,
    PAPER_TABLE1,
    experiment_settings,
    hidden_parameters,
    shipped_robot_path,
)
from ._reproduce import reproduce

__all__ = ["shipped_robot_path", "reproduce", "StageCache"]
