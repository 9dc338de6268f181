"""Snapshot jobs: :func:`generate_snapshots` (linear batched or nonlinear, resumable, multi-process) and
:func:`merge_snapshot_files`."""

from __future__ import annotations

import itertools
import logging
import os
import time
from pathlib import Path

import jax
import numpy as np

from ..dynamics import NonlinearSimulator
from ..errors import SoftjaxError
from ..fem import FEModel
from ..integrators import integrator as _integrator, n_steps as _steps
from ..linalg import SparseSolver
from ..robot import Robot, load_robot
from ..rollout import RolloutParams

from ._batched import LinearBatches
from ._sets import normalize_schedules, process_file, process_share
from ._store import FORMAT, FORMAT_VERSION, IDENTITY, QUANTITIES, UNITS, SnapshotFile, SnapshotWriter, json_attr, \
    schedule_tables

log = logging.getLogger("softjax.snapshots")


def _resolve_model(robot_or_model):

    if isinstance(robot_or_model, (str, os.PathLike)):
        robot = load_robot(robot_or_model)
        return robot, FEModel.from_robot(robot)
    if isinstance(robot_or_model, Robot):
        return robot_or_model, FEModel.from_robot(robot_or_model)
    if isinstance(robot_or_model, FEModel):
        return robot_or_model.robot, robot_or_model
    raise SoftjaxError("expected a robot TOML path, a softjax.Robot or a softjax.FEModel")


def _quantities(quantities):
    if isinstance(quantities, str):
        quantities = [q for q in quantities.split(",")]
    qs = []
    for q in quantities:
        q = str(q).strip().lower()
        if q not in QUANTITIES:
            raise SoftjaxError(f"unknown quantity {q!r}; choose from {', '.join(QUANTITIES)}")
        if q not in qs:
            qs.append(q)
    if not qs:
        raise SoftjaxError("no quantity requested")
    return tuple(qs)


def _batches(items, size):
    it = iter(items)
    while True:
        chunk = list(itertools.islice(it, size))
        if not chunk:
            return
        yield chunk


def _progress(total, initial, enabled):
    if not enabled:
        return None
    try:
        from tqdm.auto import tqdm

        return tqdm(total=total, initial=initial, desc="snapshots", unit="schedule", leave=False)
    except ImportError:  # pragma: no cover
        return None


def generate_snapshots(robot_or_model, schedules, *, duration: float, dt: float, out,
                       quantities=("acceleration",), stride: int = 1, model: str = "linear",
                       batch_size: int | None = None, integrator: str = "trapezoidal", progress: bool = True,
                       amplitude=None, seed: int = 0, overwrite: bool = False, process_index: int | None = None,
                       process_count: int | None = None, params=None, fast: bool = True, step: str = "rayleigh",
                       host_mass: bool = True) -> Path:
    """Simulate every schedule over ``duration`` s with step ``dt`` and store snapshots every ``stride`` steps.

    ``robot_or_model``: robot TOML path, :class:`~softjax.Robot` or :class:`~softjax.FEModel`. ``schedules``: a set
    spec for :func:`schedule_set` (``"all"``, ``"single"``, ``"shaking"``, an int N, ``"random:N"``; needs
    ``amplitude`` in Pa) or a sequence of :class:`~softjax.PressureSchedule` (optionally ``(name, schedule)``).
    ``quantities``: subset of acceleration, velocity, displacement (or a comma-separated string). ``model``:
    "linear" (jitted, vmapped, sharded :class:`~softjax.rollout.LinearRollout`) or "nonlinear". ``batch_size``
    (linear): schedules per jitted call, a multiple of the local device count (default 8 per device).
    ``params``: :class:`~softjax.rollout.RolloutParams` (default: the robot's). Returns the path written (for
    process k of several: ``out`` with ``.p{k}`` before the suffix). Rerunning the same call resumes.
    ``step`` (linear, ``fast``): "rayleigh" (the batched carried-products step, default) or "generic" (``vmap`` of
    the two-SpMV step); ``host_mass``: the Rayleigh step's mass product next to the GIL-free solve on the host
    (default) instead of in XLA. All give the same snapshots to round-off.
    """

    t_start = time.perf_counter()
    quantities = _quantities(quantities)
    if model not in ("linear", "nonlinear"):
        raise SoftjaxError(f"unknown model {model!r}; choose linear or nonlinear")
    _integrator(integrator)
    steps = _steps(float(duration), float(dt))
    stride = int(stride)
    if stride < 1 or steps % stride:
        raise SoftjaxError(f"stride {stride} must divide the number of steps {steps} (duration {duration:g} s / "
                           f"dt {dt:g} s)")
    S = steps // stride
    robot, fem = _resolve_model(robot_or_model)
    names = list(fem.cavity_names)
    max_p = robot.max_pressures if robot is not None else None
    sched_names, scheds, desc = normalize_schedules(schedules, names, amplitude=amplitude, dt=float(dt),
                                                     duration=float(duration), seed=seed, max_pressures=max_p)
    if process_index is None:
        process_index = jax.process_index()
    if process_count is None:
        process_count = jax.process_count()
    share = process_share(len(scheds), int(process_index), int(process_count))
    path = process_file(out, int(process_index), int(process_count))
    local = [scheds[i] for i in share]
    if params is None:
        if robot is None:
            raise SoftjaxError("the model has no robot description: pass params=RolloutParams(...)")
        params = RolloutParams(robot.young_modulus, robot.poisson_ratio, robot.density, robot.rayleigh_alpha,
                               robot.rayleigh_beta)
    gravity = [float(x) for x in (robot.gravity if robot is not None else (0.0, 0.0, 0.0))]
    from .. import __version__  # the package's own __init__ (imports this module)

    attrs = {
        "format": FORMAT, "format_version": FORMAT_VERSION, "softjax_version": __version__,
        "robot": str(Path(robot.path).resolve()) if robot is not None and robot.path is not None else "",
        "n": int(fem.n), "m": int(fem.m), "actuator_names": json_attr(names), "dt": float(dt),
        "duration": float(duration), "steps": int(steps), "stride": stride, "snapshots_per_schedule": int(S),
        "model": model, "integrator": integrator, "quantities": json_attr(list(quantities)),
        "params": json_attr({k: float(v) for k, v in zip(params._fields, params)}), "gravity": json_attr(gravity),
        "n_schedules_total": len(scheds), "process_index": int(process_index), "process_count": int(process_count),
        "schedule_set": desc, "units": json_attr(UNITS), "initial_state": "equilibrium under gravity and z(0)",
        "displacement_reference": "q0: equilibrium under gravity at z = 0",
        "acceleration_source": "scan state" if model == "linear" else "recomputed: -M^-1 (D v + grad Pi(u; z, g))",
    }
    times = (np.arange(1, S + 1) * stride) * float(dt)
    offsets, ttab, vtab, interp = schedule_tables(local, fem.m)
    arrays = {
        "free_dofs": np.asarray(fem.free_dofs, dtype=np.int64),
        "schedule_index": np.repeat(share.astype(np.int64), S),
        "time_s": np.tile(times, len(local)),
        "schedules/index": share.astype(np.int64),
        "schedules/names": np.array([sched_names[i] for i in share], dtype=object),
        "schedules/offsets": offsets, "schedules/times": ttab, "schedules/values": vtab,
        "schedules/interpolation": np.array(interp, dtype=object),
    }
    if not local:
        log.warning("process %d of %d has no schedules", process_index, process_count)
    writer = SnapshotWriter(Path(path), attrs, arrays, fem.n, S, quantities, overwrite)
    try:
        todo = [j for j in range(len(local)) if not writer.done[j]]
        n_done = len(local) - len(todo)
        if writer.resumed:
            log.info("%s: resuming, %d of %d schedules done", path, n_done, len(local))
        bar = _progress(len(local), n_done, progress)
        step_times = np.arange(steps + 1) * float(dt)
        if todo and model == "linear":
            runner = LinearBatches(fem, float(dt), integrator, params, stride, quantities, batch_size, fast=fast,
                                   n_todo=len(todo), step=step, host_mass=host_mass)
            B = runner.batch_size
            writer.f.attrs["devices"] = runner.devices  # of the latest run (not part of the job's identity)
            log.info("linear snapshots: %d schedules to do, batches of %d on %d device(s)", len(todo), B,
                     runner.devices)
            def inputs(chunk):
                Z = np.zeros((B, steps + 1, fem.m))
                for r, j in enumerate(chunk):
                    Z[r] = local[j].sample(step_times)
                return Z

            chunks = list(_batches(todo, B))
            pending = runner.submit(inputs(chunks[0]))
            for b, chunk in enumerate(chunks):
                outs = runner.fetch(pending)
                # the next batch computes while this one is checked and written (nothing is written before
                # its batch is complete: a kill loses at most the batches in flight)
                pending = runner.submit(inputs(chunks[b + 1])) if b + 1 < len(chunks) else None
                if not all(np.all(np.isfinite(o[: len(chunk)])) for o in outs):
                    raise SoftjaxError("linear rollout produced non-finite snapshots (unstable time step?)")
                writer.write(chunk, {q: o[: len(chunk)] for q, o in zip(quantities, outs)})
                log.info("batch %d flushed: schedules %s", b + 1, [int(share[j]) for j in chunk])
                if bar is not None:
                    bar.update(len(chunk))
        elif todo:
            _nonlinear(fem, float(dt), integrator, params, robot, local, todo, float(duration), stride,
                       quantities, writer, share, bar)
        if bar is not None:
            bar.close()
    finally:
        writer.close()
    log.info("%s: %d schedules x %d snapshots in %.1f s", path, len(local), S, time.perf_counter() - t_start)
    return Path(path)


def _nonlinear(fem, dt, integrator, params, robot, local, todo, duration, stride, quantities, writer, share, bar):

    mat = params.material
    g = robot.gravity if robot is not None else (0.0, 0.0, 0.0)
    sim = NonlinearSimulator(fem, dt, integrator, material=mat, alpha=params.alpha, beta=params.beta, gravity=g)
    Mf = SparseSolver().factorize(sim.M.tocsc()) if "acceleration" in quantities else None
    for j in todo:
        sched = local[j]
        tr = sim.run(sched, duration, stride=stride)
        u, v, ts = tr.states_u, tr.states_v, tr.state_times
        out = {}
        if "displacement" in quantities:
            out["displacement"] = (u - sim.reference_u[None, :])[None]
        if "velocity" in quantities:
            out["velocity"] = v[None]
        if "acceleration" in quantities:
            Z = sched.sample(ts)
            R = np.stack([sim.D @ v[k] + sim.static_residual(u[k], Z[k]) for k in range(len(ts))], axis=1)
            out["acceleration"] = (-Mf.solve(R)).T[None]
        writer.write([j], out)
        log.info("schedule %d flushed", int(share[j]))
        if bar is not None:
            bar.update(1)


# ---------------------------------------------------------------------------------------------------- merge
def merge_snapshot_files(paths, out, *, overwrite: bool = False) -> Path:
    """Join the per-process files of one job (``snaps.p0.h5``, ``snaps.p1.h5``, ...) into ``out``.

    All files must be complete and from the same job (same attributes except the process share); together they
    must hold every schedule exactly once. Columns are copied schedule by schedule (memory: one schedule)."""
    paths = [Path(p) for p in paths]
    if not paths:
        raise SoftjaxError("no snapshot files to merge")
    out = Path(out)
    if out.exists() and not overwrite:
        raise SoftjaxError(f"{out} exists; pass overwrite=True to replace it")
    readers = [SnapshotFile(p) for p in paths]
    try:
        a0 = readers[0].attrs
        skip = {"process_index", "process_count", "created", "runs"}
        for r in readers:
            a = r.attrs
            for k in IDENTITY:
                if k in skip:
                    continue
                if a.get(k) != a0.get(k):
                    raise SoftjaxError(f"{r.path} is from a different job than {readers[0].path} ({k} differs)")
            if not r.complete:
                raise SoftjaxError(f"{r.path}: {int((~r.done).sum())} schedules are not done; finish that process first")
            if not np.array_equal(r.free_dofs, readers[0].free_dofs):
                raise SoftjaxError(f"{r.path}: free_dofs differ from {readers[0].path}")
        idx = np.concatenate([r.f["schedules/index"][...] for r in readers])
        total = int(a0["n_schedules_total"])
        if idx.size != np.unique(idx).size:
            raise SoftjaxError("the files hold some schedules more than once")
        if idx.size != total:
            missing = sorted(set(range(total)) - set(idx.tolist()))
            raise SoftjaxError(f"the files hold {idx.size} of {total} schedules (missing e.g. {missing[:5]}); "
                               "merge the files of all processes")
        # (file, local index) in global order
        src = sorted((int(g), fi, j) for fi, r in enumerate(readers) for j, g in enumerate(r.f["schedules/index"][...]))
        scheds = [readers[fi].schedule(j) for _, fi, j in src]
        names = [readers[fi].schedule_names[j] for _, fi, j in src]
        S = readers[0].snapshots_per_schedule
        n = int(a0["n"])
        quantities = readers[0].quantities
        attrs = {k: v for k, v in a0.items() if k not in ("created", "runs")}
        attrs.update(process_index=0, process_count=1, merged_from=json_attr([str(p) for p in paths]))
        offsets, ttab, vtab, interp = schedule_tables(scheds, int(a0["m"]))
        order = np.arange(total, dtype=np.int64)
        arrays = {
            "free_dofs": readers[0].free_dofs, "schedule_index": np.repeat(order, S),
            "time_s": np.tile(np.arange(1, S + 1) * int(a0["stride"]) * float(a0["dt"]), total), "schedules/index": order,
            "schedules/names": np.array(names, dtype=object), "schedules/offsets": offsets,
            "schedules/times": ttab, "schedules/values": vtab, "schedules/interpolation": np.array(interp, dtype=object),
        }
        if out.exists():
            out.unlink()
        w = SnapshotWriter(out, attrs, arrays, n, S, quantities, overwrite=True)
        try:
            for g, fi, j in src:
                cols = readers[fi].columns(j)
                w.write([g], {q: readers[fi].f[q][:, cols].T[None] for q in quantities})
            # the merged file's run bookkeeping reflects the source runs
            w.f["run_id"][...] = np.concatenate([r.f["run_id"][...] for r in readers])[
                np.argsort(idx, kind="stable")]
            w.f.flush()
        finally:
            w.close()
    finally:
        for r in readers:
            r.close()
    return out
