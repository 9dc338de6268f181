"""Motion-capture marker recordings and pressure logs (contract section 5), converted to SI at the edge.

* Markers: C3D (ezc3d; units from POINT:UNITS; a point is invalid when NaN or its residual is < 0) or CSV with the
  header ``time_s, <marker>_x, <marker>_y, <marker>_z, ...`` in ``units`` (mm by default). Stored in metres; gaps
  stay NaN (masked out of losses, never interpolated across).
* Pressures: CSV ``time_s, <actuator>, ...`` in Pa / kPa / mbar, zero-order hold, on its own clock and rate.
"""

from __future__ import annotations

import csv
import dataclasses
from pathlib import Path

import numpy as np
from jaxtyping import Bool, Float

from softjax.errors import SoftjaxError
from softjax.schedule import PressureSchedule

__all__ = ["RecordingError", "MarkerRecording", "read_markers", "read_pressures", "write_pressures_csv"]

_LENGTH = {"m": 1.0, "mm": 1e-3, "cm": 1e-2}
_PRESSURE = {"pa": 1.0, "kpa": 1e3, "mbar": 100.0, "bar": 1e5}


class RecordingError(SoftjaxError):
    """A recording or log that cannot be used as it is (names the file and the problem)."""


@dataclasses.dataclass
class MarkerRecording:
    """Marker positions ``positions`` (F, k, 3) in m (NaN = not visible) at ``times`` (F,) s, mocap frame."""

    times: Float[np.ndarray, "F"]
    positions: Float[np.ndarray, "F k 3"]
    names: list
    source: str = ""
    units_in_file: str = "m"

    @property
    def rate(self) -> float:
        return float(1.0 / np.median(np.diff(self.times))) if len(self.times) > 1 else float("nan")

    @property
    def visible(self) -> Bool[np.ndarray, "F k"]:
        """(F, k) bool: marker seen in the frame."""
        return np.all(np.isfinite(self.positions), axis=2)

    def select(self, names) -> "MarkerRecording":
        """The markers ``names`` in that order (error naming missing and extra markers)."""
        names = list(names)
        missing = [n for n in names if n not in self.names]
        extra = [n for n in self.names if n not in names]
        if missing or extra:
            parts = []
            if missing:
                parts.append(f"missing markers {missing}")
            if extra:
                parts.append(f"markers not in the robot {extra}")
            raise RecordingError(f"{self.source}: {'; '.join(parts)} (robot markers: {names})")
        idx = [self.names.index(n) for n in names]
        return dataclasses.replace(self, positions=self.positions[:, idx], names=names)

    def write_c3d(self, path, units: str = "mm") -> Path:
        """C3D with POINT:UNITS ``units``; invisible points written as NaN (invalid)."""
        import ezc3d  # only for C3D files (a compiled extension: not loaded for CSV work)

        path = Path(path)
        c = ezc3d.c3d()
        c["parameters"]["POINT"]["RATE"]["value"] = [self.rate]
        c["parameters"]["POINT"]["LABELS"]["value"] = tuple(self.names)
        c["parameters"]["POINT"]["UNITS"]["value"] = [units]
        pts = np.ones((4, len(self.names), len(self.times)))
        pts[:3] = np.transpose(self.positions, (2, 1, 0)) / _LENGTH[units]
        c["data"]["points"] = pts
        path.parent.mkdir(parents=True, exist_ok=True)
        c.write(str(path))
        return path

    def write_csv(self, path, units: str = "mm") -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["time_s"] + [f"{n}_{c}" for n in self.names for c in "xyz"])
            P = self.positions.reshape(len(self.times), -1) / _LENGTH[units]
            for t, row in zip(self.times, P):
                w.writerow([repr(float(t))] + ["nan" if not np.isfinite(v) else repr(float(v)) for v in row])
        return path


def _check(times, pos, names, source):
    if len(times) < 2:
        raise RecordingError(f"{source}: fewer than 2 frames")
    if not np.all(np.isfinite(times)):
        raise RecordingError(f"{source}: non-finite time stamps")
    if np.any(np.diff(times) <= 0):
        k = int(np.nonzero(np.diff(times) <= 0)[0][0])
        raise RecordingError(f"{source}: time is not strictly increasing at frame {k + 1} "
                             f"({times[k]:.6g} s -> {times[k + 1]:.6g} s)")
    vis = np.all(np.isfinite(pos), axis=2)
    dead = [n for n, v in zip(names, vis.T) if not v.any()]
    if dead:
        raise RecordingError(f"{source}: markers never visible (all NaN): {dead}")
    span = np.nanmax(np.abs(pos))
    if span > 50.0:  # metres: the arm is 0.35 m long; 50 m means the units are wrong
        raise RecordingError(f"{source}: marker coordinates up to {span:.3g} m after unit conversion; "
                             "wrong units? (CSV: pass marker units mm or m; C3D: check POINT:UNITS)")


def read_markers(path, units: str | None = None) -> MarkerRecording:
    """Read a C3D or CSV marker file into metres. ``units`` (CSV only): "mm" (default) or "m"."""
    path = Path(path)
    if not path.exists():
        raise RecordingError(f"{path}: marker file not found")
    if path.suffix.lower() == ".c3d":
        import ezc3d  # only for C3D files (a compiled extension: not loaded for CSV work)

        try:
            c = ezc3d.c3d(str(path))
        except Exception as exc:  # ezc3d raises plain exceptions
            raise RecordingError(f"{path}: not a readable C3D file ({exc})") from None
        pt = c["parameters"]["POINT"]
        u = str(pt["UNITS"]["value"][0]).strip().lower() if "UNITS" in pt and pt["UNITS"]["value"] else ""
        if u not in _LENGTH:
            raise RecordingError(f"{path}: POINT:UNITS is {u!r}; expected mm, cm or m")
        rate = float(np.asarray(pt["RATE"]["value"]).reshape(-1)[0])
        names = [str(n).strip() for n in pt["LABELS"]["value"]]
        P = np.asarray(c["data"]["points"][:3], dtype=np.float64)  # (3, k, F)
        res = np.asarray(c["data"]["meta_points"]["residuals"]).reshape(P.shape[1], P.shape[2])
        P = np.transpose(P, (2, 1, 0)) * _LENGTH[u]
        P[(res < 0).T] = np.nan
        first = int(c["header"]["points"]["first_frame"])
        times = (first + np.arange(P.shape[0])) / rate
        rec = MarkerRecording(times, P, names, str(path), u)
    else:
        u = (units or "mm").lower()
        if u not in _LENGTH:
            raise RecordingError(f"{path}: unknown marker units {units!r} (mm or m)")
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
        if not rows:
            raise RecordingError(f"{path}: empty file")
        head = [h.strip() for h in rows[0]]
        if head[0] != "time_s" or (len(head) - 1) % 3:
            raise RecordingError(f"{path}: header must be time_s, <marker>_x, <marker>_y, <marker>_z, ... "
                                 f"(got {', '.join(head[:4])}...)")
        names = []
        for j in range(1, len(head), 3):
            base = head[j][:-2]
            if [head[j], head[j + 1], head[j + 2]] != [f"{base}_x", f"{base}_y", f"{base}_z"]:
                raise RecordingError(f"{path}: columns {head[j:j + 3]} are not <name>_x, <name>_y, <name>_z")
            names.append(base)
        try:
            data = np.array([[float(v) if v.strip() not in ("", "nan", "NaN") else np.nan for v in r]
                             for r in rows[1:] if r], dtype=np.float64)
        except ValueError as exc:
            raise RecordingError(f"{path}: non-numeric value ({exc})") from None
        times = data[:, 0]
        P = data[:, 1:].reshape(len(times), len(names), 3) * _LENGTH[u]
        rec = MarkerRecording(times, P, names, str(path), u)
    _check(rec.times, rec.positions, rec.names, rec.source)
    return rec


def read_pressures(path, actuator_names, units: str = "Pa") -> PressureSchedule:
    """Pressure log CSV ``time_s, <actuator>, ...`` -> zero-order-hold schedule in Pa (unknown actuators: error;
    actuators absent from the log: 0 Pa)."""
    path = Path(path)
    if not path.exists():
        raise RecordingError(f"{path}: pressure log not found")
    u = units.lower()
    if u not in _PRESSURE:
        raise RecordingError(f"{path}: unknown pressure units {units!r} (Pa, kPa, mbar, bar)")
    with open(path, newline="") as f:
        rows = [r for r in csv.reader(f) if r]
    head = [h.strip() for h in rows[0]]
    if head[0] != "time_s":
        raise RecordingError(f"{path}: first column must be time_s (got {head[0]!r})")
    unknown = [h for h in head[1:] if h not in actuator_names]
    if unknown:
        raise RecordingError(f"{path}: pressures for unknown actuators {unknown} (robot: {list(actuator_names)})")
    try:
        data = np.array([[float(v) for v in r] for r in rows[1:]], dtype=np.float64)
    except ValueError as exc:
        raise RecordingError(f"{path}: non-numeric value ({exc})") from None
    t = data[:, 0]
    if np.any(np.diff(t) <= 0):
        k = int(np.nonzero(np.diff(t) <= 0)[0][0])
        raise RecordingError(f"{path}: time is not strictly increasing at row {k + 2}")
    vals = data[:, 1:] * _PRESSURE[u]
    if not np.all(np.isfinite(vals)):
        raise RecordingError(f"{path}: NaN/inf pressures")
    if np.any(vals < 0):
        raise RecordingError(f"{path}: negative pressures (gauge pressure expected; vacuum is not modelled)")
    if u == "pa" and np.nanmax(vals) < 500 and np.nanmax(vals) > 0:
        raise RecordingError(f"{path}: pressures at most {np.nanmax(vals):.3g} Pa; kPa values read as Pa? "
                             "(pass the pressure units)")
    return PressureSchedule.from_dict(t, {h: vals[:, j] for j, h in enumerate(head[1:])}, list(actuator_names),
                                      interpolation="zoh")


def write_pressures_csv(path, times, values, names, units: str = "kPa") -> Path:
    """Write a pressure log (values in Pa, written in ``units``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    s = _PRESSURE[units.lower()]
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["time_s"] + list(names))
        for t, row in zip(times, np.asarray(values)):
            w.writerow([repr(float(t))] + [repr(float(v / s)) for v in row])
    return path
