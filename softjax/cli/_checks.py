"""Argument checks that run before any file is read or model built: numbers out of range, input files that do not
exist, malformed pressures and number lists."""

from __future__ import annotations

import math
from pathlib import Path

from ..errors import SoftjaxError

__all__ = ["parse_pressure", "parse_floats", "check_arguments"]

# option attribute -> option name, for the conditions below
_POSITIVE = {"duration": "--duration", "valve_bandwidth": "--valve-bandwidth", "dt": "--dt", "n": "-n",
             "vtu_stride": "--vtu-stride", "stride": "--stride", "batch": "--batch", "rate": "--rate",
             "log_rate": "--log-rate", "period": "--period", "max_iter": "--max-iter", "n_modes": "--n-modes",
             "max_rank": "--max-rank", "input_weight": "--input-weight", "position_scale": "--position-scale",
             "radius": "--radius", "size": "--size"}
_NONNEGATIVE = {"noise": "--noise", "noise_mm": "--noise-mm", "valve_time_constant": "--valve-time-constant",
                "center_offset": "--center-offset"}
_INPUT_FILES = {"robot": "robot TOML", "schedule": "schedule", "controller": "controller file", "rom": "ROM file",
                "snapshots": "snapshot file", "markers": "marker file", "pressures": "pressure log"}


def parse_pressure(text: str) -> tuple[str, float]:
    """'cavity_1=30000' (Pa) or with an explicit unit: 'cavity_1=30kPa', '300mbar', '30000Pa'."""
    from ..schedule import parse_pressure as parse_value

    if "=" not in text:
        raise SoftjaxError(f"--pressure expects NAME=VALUE (Pa), got {text!r}")
    name, value = text.split("=", 1)
    return name.strip(), parse_value(value, what=f"--pressure {name.strip()}")


def parse_floats(text, n, what):
    """``n`` comma-separated numbers of option ``what``."""
    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        raise SoftjaxError(f"{what}: expected {n} comma-separated numbers, got {text!r}") from None
    if len(v) != n:
        raise SoftjaxError(f"{what}: expected {n} comma-separated numbers, got {len(v)}")
    return v


def check_arguments(args) -> None:
    """Fail fast (before loading a mesh or solving anything): numbers out of range, input files that do not exist."""
    for key, opt in _POSITIVE.items():
        v = getattr(args, key, None)
        if v is not None and not (math.isfinite(v) and v > 0):
            raise SoftjaxError(f"{opt} must be > 0, got {v:g}")
    for key, opt in _NONNEGATIVE.items():
        v = getattr(args, key, None)
        if v is not None and not (math.isfinite(v) and v >= 0):
            raise SoftjaxError(f"{opt} must be >= 0, got {v:g}")
    if getattr(args, "dropout", None) is not None and not 0 <= args.dropout < 1:
        raise SoftjaxError(f"--dropout is a fraction of frames in [0, 1), got {args.dropout:g}")
    if getattr(args, "rate_fraction", None) is not None and not 0 < args.rate_fraction < 1:
        raise SoftjaxError(f"--rate-fraction must be in (0, 1), got {args.rate_fraction:g}")
    if args.command == "simulate" and args.dt > args.duration:
        raise SoftjaxError(f"--dt {args.dt:g} s is longer than --duration {args.duration:g} s")
    for key, what in _INPUT_FILES.items():
        v = getattr(args, key, None)
        for path in (v if isinstance(v, list) else [v] if v else []):
            if not Path(path).is_file():
                raise SoftjaxError(f"{what} not found: {path}")
    for item in getattr(args, "pressure", None) or []:
        parse_pressure(item)
