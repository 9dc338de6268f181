"""Command-line interface: ``softjax <command> ...``; file formats, units and JSON keys in docs/formats.md.

Errors: exit status 2 and a one-line message on stderr (no traceback unless --debug).

The package: :mod:`._parser` (the argparse definitions), :mod:`._checks` (argument checks before any work),
:mod:`._output` (--json: one object on stdout, everything else on stderr), :mod:`._common` (loading the robot,
checked pressures and schedules) and the commands, grouped by stage: :mod:`._commands` (equilibrium, linearize,
modes, simulate, snapshots, mesh, reproduce), :mod:`._commands_control` (reduce, synthesize, experiment),
:mod:`._commands_identification` (record, identify, design-experiment).

The numerical modules (the mesh, equilibrium, control, identification, ...) are imported inside the command
functions, not at module level, on purpose: the arguments are parsed and checked (:func:`check_arguments`) before
the heavy imports, JAX's backend start and the mesh load, so a wrong argument fails fast.
"""

from __future__ import annotations

import sys

from ..errors import SoftjaxError
from ._checks import check_arguments, parse_floats, parse_pressure
from ._commands import (cmd_equilibrium, cmd_linearize, cmd_mesh, cmd_modes, cmd_reproduce, cmd_simulate,
                        cmd_snapshots)
from ._commands_control import cmd_experiment, cmd_reduce, cmd_synthesize
from ._commands_identification import cmd_design_experiment, cmd_identify, cmd_record
from ._output import StdoutToStderr, print_json
from ._parser import build_parser

__all__ = ["main", "build_parser", "check_arguments", "parse_pressure", "parse_floats", "print_json",
           "StdoutToStderr", "cmd_equilibrium", "cmd_linearize", "cmd_modes", "cmd_simulate", "cmd_snapshots",
           "cmd_reduce", "cmd_synthesize", "cmd_experiment", "cmd_record", "cmd_identify", "cmd_design_experiment",
           "cmd_mesh", "cmd_reproduce"]


def main(argv=None) -> int:
    """``softjax`` with ``argv`` (default: sys.argv[1:]); returns the exit status (2 on an error)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        check_arguments(args)
        if getattr(args, "json", False):
            with StdoutToStderr():
                return int(args.func(args) or 0)
        return int(args.func(args) or 0)
    except (SoftjaxError, OSError, KeyboardInterrupt) as exc:
        if args.debug:
            raise
        print(f"softjax {args.command}: error: {exc}", file=sys.stderr)
        return 2
