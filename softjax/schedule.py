"""Pressure schedules z(t): arrays or CSV ``time_s, <actuator>, ...`` (contract §5/§6), in Pa inside.

Zero-order hold (default) or linear interpolation; before the first sample the first row holds, after
the last the last row holds. Validation is loud: NaN, negative pressures, unknown actuators, empty or
non-increasing time give a :class:`ScheduleError` naming the file, row and column. Values above an
actuator's ``max_pressure`` are clipped with a warning.
"""

from __future__ import annotations

import csv
import dataclasses
import warnings
import re
from pathlib import Path

import numpy as np

from .errors import SoftjaxError

__all__ = ["ScheduleError", "PressureSchedule", "PRESSURE_UNITS", "format_pressure", "parse_pressure",
           "pressure_unit_warning", "pressure_limit_messages"]

PRESSURE_UNITS = {"Pa": 1.0, "kPa": 1e3, "mbar": 100.0, "bar": 1e5}


class ScheduleError(SoftjaxError, ValueError):
    """A pressure schedule is malformed (NaN, negative, unknown actuator, bad time column)."""


def parse_pressure(text, *, what: str = "pressure") -> float:
    """The one pressure parser: 30000 or '30000' (Pa), or with a unit: '30kPa', '300 mbar', '0.3bar', '30000Pa' -> Pa.
    Units are case-insensitive; ``what`` names the value in the error message."""
    if isinstance(text, (int, float)) and not isinstance(text, bool):
        return float(text)
    m = re.fullmatch(r"\s*([-+0-9.eE]+)\s*([A-Za-z]*)\s*", str(text))
    units = {k.lower(): v for k, v in PRESSURE_UNITS.items()}
    if not m:
        raise ScheduleError(f"{what}: cannot parse {text!r} (a number in Pa, or with a unit: 30kPa, 300mbar, 0.3bar)")
    unit = m.group(2).lower() or "pa"
    if unit not in units:
        raise ScheduleError(f"{what}: unknown unit {m.group(2)!r} in {text!r} (use Pa, kPa, mbar or bar)")
    try:
        value = float(m.group(1))
    except ValueError:
        raise ScheduleError(f"{what}: cannot parse {text!r} (a number in Pa, or with a unit: 30kPa)") from None
    return value * units[unit]


def format_pressure(pa: float) -> str:
    """'200 kPa', '30 Pa', '1.5 kPa': a pressure in Pa written with the unit a reader expects."""
    pa = float(pa)
    return f"{pa / 1e3:.4g} kPa" if abs(pa) >= 1e3 else f"{pa:.4g} Pa"


def pressure_unit_warning(values, max_pressures, *, fraction: float = 0.01) -> str | None:
    """A sentence if every nonzero pressure (Pa) is below ``fraction`` of the smallest ``max_pressure``: the values
    were most likely written in another unit (kPa read as Pa). None when they look plausible or are all zero."""
    v = np.asarray(values, dtype=np.float64)
    nz = v[v > 0]
    if nz.size == 0:
        return None
    limit = float(np.min(max_pressures))
    peak = float(np.max(nz))
    if peak >= fraction * limit:
        return None
    return (f"the largest pressure is {format_pressure(peak)}, below {100 * fraction:g} % of the smallest "
            f"max_pressure ({format_pressure(limit)}): is the unit wrong?")


def pressure_limit_messages(values, actuator_names, max_pressures) -> list[str]:
    """One phrase per actuator whose pressures (Pa, any shape (..., m)) exceed its max_pressure."""
    v = np.asarray(values, dtype=np.float64).reshape(-1, len(actuator_names))
    mx = np.asarray(max_pressures, dtype=np.float64).reshape(-1)
    peak = v.max(axis=0)
    return [f"{n} up to {format_pressure(peak[j])} > max_pressure {format_pressure(mx[j])}"
            for j, n in enumerate(actuator_names) if peak[j] > mx[j]]


@dataclasses.dataclass(frozen=True, eq=False)
class PressureSchedule:
    """Piecewise pressures: ``times`` (K,) strictly increasing in s, ``values`` (K, m) in Pa."""

    times: np.ndarray
    values: np.ndarray
    actuator_names: tuple
    interpolation: str = "zoh"
    source: str = "<array>"

    def __post_init__(self):
        t = np.asarray(self.times, dtype=np.float64).reshape(-1)
        v = np.asarray(self.values, dtype=np.float64)
        if v.ndim == 1:
            v = v[None, :]
        object.__setattr__(self, "times", t)
        object.__setattr__(self, "values", v)
        src = self.source
        if self.interpolation not in ("zoh", "linear"):
            raise ScheduleError(f"{src}: interpolation must be 'zoh' or 'linear', got {self.interpolation!r}")
        if t.size == 0:
            raise ScheduleError(f"{src}: the schedule has no rows")
        if v.shape != (t.size, len(self.actuator_names)):
            raise ScheduleError(
                f"{src}: values have shape {v.shape}, expected ({t.size}, {len(self.actuator_names)}) "
                "(one column per actuator)"
            )
        if not np.all(np.isfinite(t)):
            raise ScheduleError(f"{src}: time column has NaN/inf at row {int(np.where(~np.isfinite(t))[0][0]) + 1}")
        bad = np.where(np.diff(t) <= 0)[0]
        if len(bad):
            i = int(bad[0])
            raise ScheduleError(
                f"{src}: time must be strictly increasing; row {i + 2} has t = {t[i + 1]:g} s after {t[i]:g} s"
            )
        nan = np.argwhere(~np.isfinite(v))
        if len(nan):
            r, c = nan[0]
            raise ScheduleError(f"{src}: pressure of {self.actuator_names[c]!r} is NaN/inf at row {r + 1} (t = {t[r]:g} s)")
        neg = np.argwhere(v < 0)
        if len(neg):
            r, c = neg[0]
            raise ScheduleError(
                f"{src}: negative pressure {v[r, c]:g} Pa for {self.actuator_names[c]!r} at row {r + 1} "
                f"(t = {t[r]:g} s); cavity pressures are gauge pressures >= 0"
            )

    @property
    def m(self) -> int:
        return len(self.actuator_names)

    @property
    def duration(self) -> float:
        return float(self.times[-1])

    def __call__(self, t) -> np.ndarray:
        return self.sample(np.atleast_1d(np.asarray(t, dtype=np.float64)))[0] if np.ndim(t) == 0 else self.sample(t)

    def sample(self, t) -> np.ndarray:
        """Pressures (len(t), m) in Pa at times t."""
        t = np.asarray(t, dtype=np.float64).reshape(-1)
        if self.interpolation == "linear" and self.times.size > 1:
            return np.stack([np.interp(t, self.times, self.values[:, j]) for j in range(self.m)], axis=1)
        idx = np.searchsorted(self.times, t + 1e-12 * max(1.0, abs(self.duration)), side="right") - 1
        return self.values[np.clip(idx, 0, self.times.size - 1)]

    def clipped(self, max_pressures, *, warn: bool = True) -> "PressureSchedule":
        """Copy clipped to [0, max_pressure] per actuator; ``warn``: a warning naming each limit exceeded (the CLI
        reports :func:`pressure_limit_messages` itself)."""
        mx = np.asarray(max_pressures, dtype=np.float64).reshape(-1)
        over = pressure_limit_messages(self.values, self.actuator_names, mx)
        if over and warn:
            warnings.warn(f"{self.source}: {'; '.join(over)}: clipped to max_pressure", stacklevel=2)
        return dataclasses.replace(self, values=np.minimum(self.values, mx[None, :]))

    # ------------------------------------------------------------------ constructors
    @classmethod
    def constant(cls, z, actuator_names) -> "PressureSchedule":
        return cls(np.zeros(1), np.asarray(z, dtype=np.float64)[None, :], tuple(actuator_names))

    @classmethod
    def from_dict(cls, times, columns: dict, actuator_names, *, interpolation="zoh", source="<dict>"):
        """Columns by actuator name (missing actuators stay at 0 Pa); unknown names are errors."""
        names = tuple(actuator_names)
        unknown = [k for k in columns if k not in names]
        if unknown:
            raise ScheduleError(f"{source}: unknown actuator column(s) {unknown}; the robot has {list(names)}")
        t = np.asarray(times, dtype=np.float64)
        v = np.zeros((t.size, len(names)))
        for k, col in columns.items():
            v[:, names.index(k)] = np.asarray(col, dtype=np.float64)
        return cls(t, v, names, interpolation, source)

    @classmethod
    def from_csv(cls, path, actuator_names, *, units: str = "Pa", interpolation: str = "zoh") -> "PressureSchedule":
        """Read ``time_s, <actuator>, ...`` (header row required); ``units`` Pa, kPa, mbar or bar."""
        path = Path(path)
        if units not in PRESSURE_UNITS:
            raise ScheduleError(f"unknown pressure unit {units!r}; use one of {', '.join(PRESSURE_UNITS)}")
        if not path.is_file():
            raise ScheduleError(f"schedule file not found: {path}")
        with path.open(newline="") as fh:
            rows = [r for r in csv.reader(fh) if r and not r[0].lstrip().startswith("#")]
        if not rows:
            raise ScheduleError(f"{path}: empty file")
        header = [h.strip() for h in rows[0]]
        if header[0] != "time_s":
            raise ScheduleError(f"{path}: first column must be 'time_s' (seconds), got {header[0]!r}")
        if len(set(header)) != len(header):
            raise ScheduleError(f"{path}: duplicated column names in {header}")
        data = []
        for i, r in enumerate(rows[1:], start=2):
            if len(r) != len(header):
                raise ScheduleError(f"{path}: row {i} has {len(r)} fields, header has {len(header)}")
            try:
                data.append([float(x) for x in r])
            except ValueError:
                raise ScheduleError(f"{path}: row {i} has a non-numeric value: {r}") from None
        if not data:
            raise ScheduleError(f"{path}: no data rows")
        arr = np.asarray(data)
        cols = {h: arr[:, j + 1] * PRESSURE_UNITS[units] for j, h in enumerate(header[1:])}
        return cls.from_dict(arr[:, 0], cols, actuator_names, interpolation=interpolation, source=str(path))

    def to_csv(self, path) -> None:
        with open(path, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["time_s", *self.actuator_names])
            for t, row in zip(self.times, self.values):
                w.writerow([repr(float(t)), *(repr(float(x)) for x in row)])
