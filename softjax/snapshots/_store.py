"""Snapshot files (HDF5 via h5py): the writer that streams and resumes, the reader, the layout constants."""

from __future__ import annotations

import functools
import json
import os
import time
from pathlib import Path

import numpy as np

from ..errors import SoftjaxError
from ..schedule import PressureSchedule

QUANTITIES = ("acceleration", "velocity", "displacement")
UNITS = {"acceleration": "m/s^2", "velocity": "m/s", "displacement": "m", "time_s": "s", "pressure": "Pa",
         "dt": "s", "duration": "s"}
FORMAT = "softjax-snapshots"
FORMAT_VERSION = 1
#: attributes that identify a job: a rerun must match all of them (and the schedule tables and free_dofs)
IDENTITY = ("format", "format_version", "robot", "n", "m", "actuator_names", "dt", "duration", "steps", "stride",
             "snapshots_per_schedule", "model", "integrator", "quantities", "params", "gravity", "n_schedules_total",
             "process_index", "process_count")


# ---------------------------------------------------------------------------------------------------- schedules

# ---------------------------------------------------------------------------------------------------- HDF5 file
def _h5py():
    try:
        import h5py
    except ImportError:  # pragma: no cover
        raise SoftjaxError("snapshot files need h5py (pip install h5py)") from None
    return h5py


def json_attr(v):
    return json.dumps(v, sort_keys=True)


def schedule_tables(schedules, m):
    offsets = np.zeros(len(schedules) + 1, dtype=np.int64)
    offsets[1:] = np.cumsum([s.times.size for s in schedules])
    times = np.concatenate([s.times for s in schedules]) if schedules else np.zeros(0)
    values = np.concatenate([s.values for s in schedules], axis=0) if schedules else np.zeros((0, m))
    interp = [s.interpolation for s in schedules]
    return offsets, times, values, interp


def _describe(v):
    s = repr(v)
    return s if len(s) <= 60 else s[:57] + "..."


class SnapshotWriter:
    """Creates or reopens (resume) a snapshot file; writes schedules' columns and flushes ``done``."""

    def __init__(self, path: Path, attrs: dict, arrays: dict, n: int, S: int, quantities, overwrite: bool):
        h5py = _h5py()
        self.path, self.S, self.n, self.quantities = path, S, n, tuple(quantities)
        n_sched = arrays["schedules/index"].size
        if path.exists() and not overwrite:
            try:
                f = h5py.File(path, "r+")
            except OSError as exc:
                raise SoftjaxError(f"{path} exists but cannot be opened as HDF5 ({exc}); pass overwrite=True "
                                   "(--overwrite) or choose another output") from None
            try:
                self._check_same_job(f, attrs, arrays)
            except BaseException:
                f.close()
                raise
            self.f = f
            self.resumed = True
        else:
            # build the skeleton under a temporary name: a file at ``path`` is always complete
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(path.name + ".part")
            with h5py.File(tmp, "w") as f:
                self._create(f, attrs, arrays, n, S, n_sched)
            os.replace(tmp, path)
            self.f = h5py.File(path, "r+")
            self.resumed = False
        self.run = int(self.f.attrs.get("runs", 0)) + 1
        self.f.attrs["runs"] = self.run
        self.f.flush()
        self.done = np.asarray(self.f["done"][...], dtype=bool)

    @staticmethod
    def _check_same_job(f, attrs, arrays):
        if f.attrs.get("format") != FORMAT:
            raise SoftjaxError(f"{f.filename} is not a softjax snapshot file; pass overwrite=True (--overwrite) or "
                               "choose another output")
        for key in IDENTITY:
            old = f.attrs.get(key)
            old = old.decode() if isinstance(old, bytes) else old
            new = attrs[key]
            same = (old == new) if not isinstance(new, float) else (old is not None and float(old) == new)
            if not same:
                raise SoftjaxError(
                    f"{f.filename} holds a different snapshot job ({key}: file has {_describe(old)}, this run "
                    f"{_describe(new)}); pass overwrite=True (--overwrite) or choose another output")
        for key, new in arrays.items():
            if key not in f:
                raise SoftjaxError(f"{f.filename} lacks {key}: not a complete softjax snapshot file")
            old = f[key][...]
            if old.dtype.kind in "SO":
                old = np.array([x.decode() if isinstance(x, bytes) else x for x in old.reshape(-1)]).reshape(old.shape)
            if old.shape != np.shape(new) or not np.array_equal(old, new):
                what = "pressure schedules" if key.startswith("schedules/") else key
                raise SoftjaxError(f"{f.filename} holds a different snapshot job (its {what} differ from this run's); "
                                   "pass overwrite=True (--overwrite) or choose another output")

    def _create(self, f, attrs, arrays, n, S, n_sched):
        h5py = _h5py()
        for k, v in attrs.items():
            f.attrs[k] = v
        f.attrs["created"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        str_dt = h5py.string_dtype()
        for key, v in arrays.items():
            v = np.asarray(v)
            if v.dtype.kind in "UO":
                f.create_dataset(key, data=np.array(v, dtype=object), dtype=str_dt)
            else:
                f.create_dataset(key, data=v)
        ncols = n_sched * S
        # column blocks of ~1 MiB aligned with the schedules' column ranges
        target = max(1, (1 << 20) // (8 * n))
        cols_per_chunk = S * max(1, target // S) if S <= target else max(c for c in range(1, target + 1) if S % c == 0)
        for q in self.quantities:
            if ncols == 0:
                d = f.create_dataset(q, shape=(n, 0), dtype="f8")
            else:
                dcpl = h5py.h5p.create(h5py.h5p.DATASET_CREATE)
                # chunks allocated now: later writes touch raw data only (no metadata), safer if the job is killed
                dcpl.set_alloc_time(h5py.h5d.ALLOC_TIME_EARLY)
                d = f.create_dataset(q, shape=(n, ncols), dtype="f8", chunks=(n, min(cols_per_chunk, ncols)),
                                     dcpl=dcpl, fill_time="never")
            d.attrs["units"] = UNITS[q]
        f.create_dataset("done", data=np.zeros(n_sched, dtype=bool))
        f.create_dataset("run_id", data=np.zeros(n_sched, dtype=np.int32))
        f.create_dataset("finished_at", data=np.full(n_sched, np.nan))
        f["finished_at"].attrs["units"] = "s since the epoch"
        f["time_s"].attrs["units"] = "s"
        f["schedules/times"].attrs["units"] = "s"
        f["schedules/values"].attrs["units"] = "Pa"
        f.flush()

    def write(self, local_indices, blocks: dict):
        """``blocks[q]``: (len(local_indices), S, n) snapshots; writes columns, then marks done and flushes."""
        for q in self.quantities:
            d = self.f[q]
            for r, j in enumerate(local_indices):
                d[:, j * self.S:(j + 1) * self.S] = np.ascontiguousarray(blocks[q][r].T)
        idx = np.asarray(sorted(local_indices))
        now = time.time()
        done, run_id, fin = self.f["done"], self.f["run_id"], self.f["finished_at"]
        for j in idx:  # few per batch; plain element writes keep h5py's selection simple
            done[j] = True
            run_id[j] = self.run
            fin[j] = now
        self.done[idx] = True
        self.f.flush()

    def close(self):
        if self.f:
            self.f.close()
            self.f = None


class SnapshotFile:
    """Reader of a snapshot file: ``with SnapshotFile(path) as s: S = s.array("acceleration")``."""

    def __init__(self, path):
        h5py = _h5py()
        self.path = Path(path)
        if not self.path.is_file():
            raise SoftjaxError(f"snapshot file not found: {self.path}")
        try:
            self.f = h5py.File(self.path, "r")
        except OSError as exc:
            raise SoftjaxError(f"{self.path}: cannot open as HDF5 ({exc})") from None
        if self.f.attrs.get("format") != FORMAT:
            self.f.close()
            raise SoftjaxError(f"{self.path} is not a softjax snapshot file")

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self):
        self.f.close()

    @property
    def attrs(self) -> dict:
        return {k: (v.decode() if isinstance(v, bytes) else v) for k, v in self.f.attrs.items()}

    @property
    def quantities(self) -> list:
        return json.loads(self.f.attrs["quantities"])

    @property
    def snapshots_per_schedule(self) -> int:
        return int(self.f.attrs["snapshots_per_schedule"])

    @property
    def n_schedules(self) -> int:
        return int(self.f["done"].shape[0])

    @property
    def done(self) -> np.ndarray:
        return np.asarray(self.f["done"][...], dtype=bool)

    @property
    def complete(self) -> bool:
        return bool(self.done.all())

    @property
    def schedule_index(self) -> np.ndarray:
        return self.f["schedule_index"][...]

    @property
    def time_s(self) -> np.ndarray:
        return self.f["time_s"][...]

    @property
    def free_dofs(self) -> np.ndarray:
        return self.f["free_dofs"][...]

    @functools.cached_property
    def schedule_names(self) -> list:
        return [x.decode() if isinstance(x, bytes) else str(x) for x in self.f["schedules/names"][...]]

    @functools.cached_property
    def _tables(self):
        interp = [x.decode() if isinstance(x, bytes) else str(x) for x in self.f["schedules/interpolation"][...]]
        return (self.f["schedules/offsets"][...], self.f["schedules/times"][...], self.f["schedules/values"][...],
                interp, tuple(json.loads(self.f.attrs["actuator_names"])))

    def schedule(self, j: int) -> PressureSchedule:
        """The j-th schedule of this file (local index) as a PressureSchedule."""
        off, times, values, interp, names = self._tables
        return PressureSchedule(times[off[j]:off[j + 1]], values[off[j]:off[j + 1]], names, interp[j],
                                self.schedule_names[j])

    def columns(self, j: int) -> slice:
        S = self.snapshots_per_schedule
        return slice(j * S, (j + 1) * S)

    def dataset(self, quantity: str):
        if quantity not in self.f or quantity not in QUANTITIES:
            raise SoftjaxError(f"{self.path} has no {quantity!r} snapshots (it has {', '.join(self.quantities)})")
        return self.f[quantity]

    def array(self, quantity: str = "acceleration", *, allow_incomplete: bool = False) -> np.ndarray:
        """The (n, N) snapshot matrix; columns of schedules not done are an error unless ``allow_incomplete``."""
        d = self.dataset(quantity)
        if not allow_incomplete and not self.complete:
            missing = int((~self.done).sum())
            raise SoftjaxError(f"{self.path}: {missing} of {self.n_schedules} schedules are not done "
                               "(rerun the same command to finish, or allow_incomplete=True)")
        return d[...]


def load_snapshots(path, quantity: str = "acceleration", *, lazy: bool = False, allow_incomplete: bool = False):
    """Snapshot matrix (n, N) of ``quantity`` as a NumPy array, or with ``lazy=True`` the h5py dataset (the file
    stays open while the dataset is referenced; slice it column block by column block for large files)."""
    s = SnapshotFile(path)
    if lazy:
        d = s.dataset(quantity)
        if not allow_incomplete and not s.complete:
            s.close()
            raise SoftjaxError(f"{path}: not all schedules are done")
        return d
    try:
        return s.array(quantity, allow_incomplete=allow_incomplete)
    finally:
        s.close()


# ---------------------------------------------------------------------------------------------------- main entry
