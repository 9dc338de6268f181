"""Actuation schedule sets for snapshot jobs (paper eq. 13) and the share of a job each process takes."""

from __future__ import annotations

import math
import re
import warnings
from pathlib import Path

import numpy as np

from ..errors import SoftjaxError
from ..schedule import PressureSchedule, parse_pressure


def parse_pressure_value(text) -> float:
    """'30000' (Pa) or with a unit: '30kPa', '300mbar', '0.3bar', '30000Pa' -> Pa (:func:`softjax.schedule.parse_pressure`)."""
    return parse_pressure(text)


def _step_schedule(mask, amplitude, dt, names, source):
    v = np.zeros((2, len(names)))
    v[1] = amplitude * np.asarray(mask, dtype=np.float64)
    return PressureSchedule(np.array([0.0, dt]), v, tuple(names), "zoh", source)


def _bits(c, m):
    return "".join("1" if (c >> j) & 1 else "0" for j in range(m))


def _random_combinations(m, count, seed):
    total = 2**m - 1  # non-empty combinations
    if count > total:
        raise SoftjaxError(f"{count} random combinations requested, but {m} actuators have only {total} "
                           "non-empty on/off combinations")
    rng = np.random.default_rng(seed)
    if m <= 24:
        picks = rng.choice(total, size=count, replace=False) + 1
    else:  # rejection sampling without materializing 2^m
        seen: set = set()
        while len(seen) < count:
            seen.add(int(rng.integers(1, 2**m)))
        picks = np.fromiter(seen, dtype=object)
    return sorted(int(c) for c in picks)


def schedule_set(kind, actuator_names, *, amplitude, dt, duration=None, count=None, seed=0, max_pressures=None,
                 hold=None) -> list:
    """Named schedules ``[(name, PressureSchedule), ...]`` of a standard set (pressures in Pa, times in s).

    ``kind``: ``"all"`` (2^m on/off combinations, the all-off one included), ``"single"`` (m), an int or digit
    string N (N distinct random non-empty combinations), ``"shaking"`` (m triangles 0 -> amplitude -> 0 over
    ``duration``), ``"random"`` with ``count`` N (or ``("random", N)``/``"random:N"``: piecewise-constant, levels
    uniform in [0, amplitude] per actuator, switching every ``hold`` s, default duration/10). On/off sets step
    to ``amplitude`` at t = dt and hold it. ``seed`` makes N and random sets reproducible. Values above
    ``max_pressures`` are clipped with one warning.
    """
    names = tuple(actuator_names)
    m = len(names)
    if m == 0:
        raise SoftjaxError("the robot has no actuators: no schedules to generate")
    amplitude = float(amplitude)
    if not (math.isfinite(amplitude) and amplitude > 0):
        raise SoftjaxError(f"amplitude must be > 0 Pa, got {amplitude}")
    if not (dt > 0 and math.isfinite(dt)):
        raise SoftjaxError(f"time step must be > 0 s, got {dt}")
    if isinstance(kind, tuple):
        kind, count = kind
    if isinstance(kind, str):
        k = kind.strip().lower()
        if re.fullmatch(r"\d+", k):
            kind = int(k)
        elif k.startswith("random:"):
            kind, count = "random", k.split(":", 1)[1]
        else:
            kind = k
    out = []
    if isinstance(kind, (int, np.integer)) and not isinstance(kind, bool):
        for c in _random_combinations(m, int(kind), seed):
            out.append((f"combo_{_bits(c, m)}", _step_schedule([(c >> j) & 1 for j in range(m)], amplitude, dt,
                                                                names, f"combination {_bits(c, m)}")))
    elif kind == "all":
        if m > 20:
            raise SoftjaxError(f"'all' would be 2^{m} schedules; use a number of random combinations instead")
        for c in range(2**m):
            out.append((f"combo_{_bits(c, m)}", _step_schedule([(c >> j) & 1 for j in range(m)], amplitude, dt,
                                                                names, f"combination {_bits(c, m)}")))
    elif kind == "single":
        for j in range(m):
            out.append((f"single_{names[j]}", _step_schedule(np.eye(m)[j], amplitude, dt, names, f"single {names[j]}")))
    elif kind == "shaking":
        if duration is None or not duration > 0:
            raise SoftjaxError("'shaking' schedules need a duration > 0 s")
        for j in range(m):
            v = np.zeros((3, m))
            v[1, j] = amplitude
            out.append((f"shaking_{names[j]}", PressureSchedule(np.array([0.0, duration / 2, duration]), v, names,
                                                                 "linear", f"shaking {names[j]}")))
    elif kind == "random":
        try:
            count = int(count)
        except (TypeError, ValueError):
            raise SoftjaxError(f"'random' schedules need a count N (random:N), got {count!r}") from None
        if count < 1:
            raise SoftjaxError(f"'random' schedules need a count N >= 1, got {count}")
        if duration is None or not duration > 0:
            raise SoftjaxError("'random' schedules need a duration > 0 s")
        hold = dt * max(1, round((duration / 10 if hold is None else hold) / dt))
        times = np.concatenate([[0.0], np.arange(dt, duration - 1e-12 * duration, hold)])
        rng = np.random.default_rng(seed)
        for i in range(count):
            v = rng.uniform(0.0, amplitude, size=(times.size, m))
            v[0] = 0.0
            out.append((f"random_{i:05d}", PressureSchedule(times, v, names, "zoh", f"random schedule {i}")))
    else:
        raise SoftjaxError(f"unknown schedule set {kind!r}; use all, single, shaking, random:N or a number N")
    if max_pressures is not None:
        mx = np.asarray(max_pressures, dtype=np.float64).reshape(-1)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # PressureSchedule.clipped warns per schedule: once for the set below
            out = [(n_, s.clipped(mx)) for n_, s in out]
        over = [names[j] for j in range(m) if amplitude > mx[j]]
        if over:
            warnings.warn(f"schedule set {kind!r}: amplitude {amplitude:g} Pa is above max_pressure of "
                          f"{', '.join(over)}; clipped to max_pressure", stacklevel=2)
    return out


def normalize_schedules(schedules, names, *, amplitude, dt, duration, seed, max_pressures):
    """(names, PressureSchedules, description) from a set spec or a sequence of schedules."""
    if isinstance(schedules, (str, int, np.integer, tuple)) and not (
            isinstance(schedules, tuple) and schedules and isinstance(schedules[0], (PressureSchedule, tuple))):
        if amplitude is None:
            raise SoftjaxError(f"schedule set {schedules!r} needs an amplitude (Pa)")
        pairs = schedule_set(schedules, names, amplitude=amplitude, dt=dt, duration=duration, seed=seed,
                             max_pressures=max_pressures)
        desc = f"{schedules} amplitude={float(amplitude):g}Pa seed={seed}"
    else:
        pairs = []
        for i, s in enumerate(schedules):
            if isinstance(s, tuple):
                name, s = s
            else:
                name = f"schedule_{i:05d}"
            if not isinstance(s, PressureSchedule):
                raise SoftjaxError(f"schedule {i} is not a softjax.PressureSchedule")
            pairs.append((str(name), s))
        desc = "user"
    if not pairs:
        raise SoftjaxError("no schedules given")
    for name, s in pairs:
        if tuple(s.actuator_names) != tuple(names):
            raise SoftjaxError(f"schedule {name!r} has actuators {list(s.actuator_names)}, the model {list(names)}")
    return [p[0] for p in pairs], [p[1] for p in pairs], desc


def process_share(n_items: int, process_index: int, process_count: int) -> np.ndarray:
    """Global indices of process ``process_index``'s contiguous share of ``n_items`` (``np.array_split`` order)."""
    if process_count < 1 or not (0 <= process_index < process_count):
        raise SoftjaxError(f"process index {process_index} out of range for {process_count} processes")
    return np.array_split(np.arange(n_items), process_count)[process_index]


def process_file(out, process_index: int, process_count: int) -> Path:
    """``snaps.h5`` for one process, ``snaps.p{k}.h5`` for process k of several."""
    out = Path(out)
    if process_count <= 1:
        return out
    return out.with_name(f"{out.stem}.p{process_index}{out.suffix or '.h5'}")


