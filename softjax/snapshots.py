"""Batch snapshot generation for POD (paper eq. 13; the snapshot stage of SOFA's ModelOrderReduction).

For a set of actuation schedules z(t), the full-order model is simulated and the state is stored every
``stride`` steps as the columns of snapshot matrices S = [s_1 ... s_N] (one per quantity: acceleration by
default, velocity, displacement d = q - q0), which a later POD reduces (S = U Sigma V^T).

Schedule sets (:func:`schedule_set`): ``"all"`` on/off combinations of the m actuators (2^m), ``"single"``
(each actuator alone), an integer N (N distinct random non-empty combinations, seeded), ``"shaking"`` (each
actuator ramped 0 -> amplitude -> 0 as a triangle over the duration, one at a time: SOFA MOR's "shaking"
animation) and ``"random:N"`` (N random piecewise-constant schedules, seeded). The on/off sets step from 0 Pa
to ``amplitude`` at t = dt and hold it, so every snapshot is a transient from the rest equilibrium (under
gravity). Amplitudes above an actuator's ``max_pressure`` are clipped (one warning).

Linear model (default): the linearized trapezoidal / backward-Euler step of
:class:`softjax.rollout.LinearRollout` for a whole batch of schedules at once, jitted once per batch shape (the last
batch is padded with zero schedules), with the batch axis split over all local devices (``jax.sharding.Mesh``
with axis ``"batch"``, inputs placed with ``NamedSharding(mesh, PartitionSpec("batch"))``, the body under
``jax.shard_map`` so that every device calls the sparse solver on its own shard). What makes it fast (measured,
1 vs 2 devices and against the plain call: ``bench/bench_snapshots.py``):

* the linearization (q0(E), K, M, H) is computed once per job and passed to the jitted batch function as an
  argument (the plain ``states`` call re-solves the equilibrium and re-assembles K in every call);
* one multi-right-hand-side solve per step for the device's whole shard, through CHOLMOD by ``ctypes``
  (``cholmod_solve2`` reading and writing the (B, n) rows in place), which releases the GIL, so the solves of
  the device shards run in parallel (scikit-sparse's ``solve_A`` holds the GIL: two threads were no faster
  than one);
* with Rayleigh damping D = aM + bK (always, here) a step needs one mass product instead of the two products
  D v, K d: the products M v, K v, K d, M a, K a are carried along, K a following from S a = rhs, and are
  recomputed exactly every ~64 steps (as :class:`softjax.dynamics.LinearSimulator`); the mass product runs in
  the same host call as the solve (``cholmod_sdmult``, GIL-free), so a device's step is one single-threaded
  host call plus a few fused vector updates (``SOFTJAX_SNAPSHOT_HOST_MASS=0``: the product in XLA instead;
  ``SOFTJAX_SNAPSHOT_STEP=generic``: ``vmap`` of the generic two-product step);
* the stiffness products (the exact recomputations; every step in the generic step) use the 3x3 node-block
  structure of the pattern with the batch as the minor axis (a ``custom_vmap`` rule for the generic step):
  ~6x faster than the CSR ``segment_sum`` under vmap on the arm, identical up to summation order.

``fast=False`` runs ``LinearRollout.states`` as it is (the code path of a direct call), for comparison.

XLA:CPU runs a host callback on a worker of the client's thread pool (size = cores, or ``PJRT_NPROC``). When
every worker is inside a callback (forced host devices >= cores), the copy of a large callback operand has no
thread left and the program deadlocks. Importing this module before JAX starts its backend sets
``PJRT_NPROC = devices + 1`` in that case; a backend started earlier with too few workers is used with fewer
devices (warning).

Nonlinear model (``model="nonlinear"``): :class:`softjax.dynamics.NonlinearSimulator` per schedule (no vmap);
velocity and displacement u - u_ref (u_ref: gravity equilibrium at z = 0, the linearization point of the linear
model) from the stored states; the acceleration is *recomputed* from the equation of motion at each stored state,
a = -M^-1 (D v + grad Pi(u; z(t), g)), i.e. the acceleration consistent with the converged step (to the Newton
tolerance), independent of the stride (no finite differences).

Storage (HDF5 via h5py, SI units, float64): one dataset per quantity of shape (n, N_snapshots), chunked by blocks
of columns and allocated at creation; ``schedule_index`` (N_snapshots,) global schedule index of each column,
``time_s`` (N_snapshots,), ``free_dofs`` (n,), the schedules' pressure tables under ``schedules/`` (times,
values, offsets, names, interpolation, global index), per-schedule ``done`` (bool), ``run_id`` and
``finished_at``; attributes robot, dt, duration, steps, stride, model, integrator, quantities, units,
params, softjax version, process share. Columns of schedule j are ``[j*S, (j+1)*S)`` with S = steps // stride.
Snapshots stream to disk batch by batch (memory: one batch), ``done`` is flushed after every batch: rerunning
the same job resumes (schedules done are skipped, none recomputed); a different job on an existing file is an
error unless ``overwrite=True``.

Multi-host: start one process per machine (or per group of devices) and call, before anything else in JAX::

    jax.distributed.initialize(coordinator_address="host0:1234", num_processes=P, process_id=k)
    generate_snapshots(robot, "all", amplitude=30e3, duration=1.0, dt=0.01, out="snaps.h5")

Each process takes the contiguous share ``k`` of the schedules (``process_index``/``process_count`` default to
``jax.process_index()``/``jax.process_count()``), shards it over its local devices and writes its own file
``snaps.p{k}.h5`` (no cross-host communication during the run); :func:`merge_snapshot_files` joins the shares
into one file. From the command line: ``softjax snapshots ... --coordinator host0:1234 --num-processes P
--process-id k``. The share logic also works without ``jax.distributed`` (pass the two numbers by hand).
"""

from __future__ import annotations

import functools
import itertools
import json
import logging
import math
import os
import re
import time
import warnings
from pathlib import Path


def _configure_cpu_pool():
    """Make sure the XLA:CPU thread pool has a worker left when every forced host device sits in a host callback
    (see the module docstring), through PJRT_NPROC, which XLA reads when its CPU backend starts: it takes effect
    only if this module is imported before JAX's first computation (JAX has no public way to ask whether its
    backend has started; the device check in :func:`_local_mesh` then still guards). Returns the pool size."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        cpus = os.cpu_count() or 1
    env = os.environ.get("PJRT_NPROC") or os.environ.get("NPROC")
    if env:
        return int(env) if env.isdigit() else None
    m = re.search(r"--xla_force_host_platform_device_count=(\d+)", os.environ.get("XLA_FLAGS", ""))
    forced = int(m.group(1)) if m else 1
    if forced >= cpus:
        os.environ["PJRT_NPROC"] = str(forced + 1)
        return forced + 1
    return cpus


_CPU_POOL = _configure_cpu_pool()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from .cholmod_ctypes import NoGilSolver, NoGilSparse  # noqa: E402
from .errors import SoftjaxError  # noqa: E402
from .schedule import PressureSchedule, parse_pressure  # noqa: E402

__all__ = [
    "QUANTITIES", "UNITS", "schedule_set", "parse_pressure_value", "generate_snapshots", "load_snapshots",
    "SnapshotFile", "merge_snapshot_files", "process_share", "process_file",
]

log = logging.getLogger("softjax.snapshots")

QUANTITIES = ("acceleration", "velocity", "displacement")
UNITS = {"acceleration": "m/s^2", "velocity": "m/s", "displacement": "m", "time_s": "s", "pressure": "Pa",
         "dt": "s", "duration": "s"}
FORMAT = "softjax-snapshots"
FORMAT_VERSION = 1
#: attributes that identify a job: a rerun must match all of them (and the schedule tables and free_dofs)
_IDENTITY = ("format", "format_version", "robot", "n", "m", "actuator_names", "dt", "duration", "steps", "stride",
             "snapshots_per_schedule", "model", "integrator", "quantities", "params", "gravity", "n_schedules_total",
             "process_index", "process_count")


# ---------------------------------------------------------------------------------------------------- schedules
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


def _normalize_schedules(schedules, names, *, amplitude, dt, duration, seed, max_pressures):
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


# ---------------------------------------------------------------------------------------------------- batched rollout
def _block_structure(pattern):
    """(perm, block_rows, block_cols) if the CSR pattern consists of full 3x3 node blocks, else None;
    ``data[perm].reshape(-1, 3, 3)`` are the blocks sorted by (block row, block column)."""
    n = pattern.n
    if n % 3:
        return None
    rows = np.repeat(np.arange(n), np.diff(pattern.indptr))
    cols = np.asarray(pattern.indices)
    nb = n // 3
    key = (rows // 3).astype(np.int64) * nb + cols // 3
    blocks, inv = np.unique(key, return_inverse=True)
    if blocks.size * 9 != cols.size:
        return None
    pos = inv * 9 + (rows % 3) * 3 + cols % 3
    perm = np.full(pos.size, -1, dtype=np.int64)
    perm[pos] = np.arange(pos.size)
    if np.any(perm < 0):
        return None
    return (jnp.asarray(perm, dtype=jnp.int32), jnp.asarray(blocks // nb, dtype=jnp.int32),
            jnp.asarray(blocks % nb, dtype=jnp.int32))


def _block_spmm(blocks, n):
    """Y = A X for CSR values ``data`` of a 3x3-block pattern and X (n, k), the batch as the minor axis:
    (n/3, 3, k) gathers and scatters of contiguous rows, ~6x faster than the CSR ``segment_sum`` under vmap on the
    arm (k = 8) and free of tiny batched dots. XLA:CPU's gathers/scatters slow down ~3x per vector past ~12
    vectors, so wider X goes in chunks of ``_SPMM_CHUNK`` columns."""
    perm, brow, bcol = blocks
    nb = n // 3

    def spmm(data, X):
        A = data[perm].reshape(-1, 3, 3)
        k = X.shape[1]

        def chunk(Xc):
            XJ = Xc.reshape(nb, 3, -1)[bcol]
            Y = (A[:, :, 0, None] * XJ[:, None, 0, :] + A[:, :, 1, None] * XJ[:, None, 1, :]
                 + A[:, :, 2, None] * XJ[:, None, 2, :])
            return jax.ops.segment_sum(Y, brow, num_segments=nb, indices_are_sorted=True).reshape(n, -1)

        if k <= _SPMM_CHUNK:
            return chunk(X)
        pad = -k % _SPMM_CHUNK
        Xp = jnp.concatenate([X, jnp.zeros((n, pad), X.dtype)], axis=1) if pad else X
        Xs = jnp.transpose(Xp.reshape(n, -1, _SPMM_CHUNK), (1, 0, 2))
        return jnp.transpose(jax.lax.map(chunk, Xs), (1, 0, 2)).reshape(n, -1)[:, :k]

    return spmm


def _block_spmv(blocks, n):
    """y = A x with :func:`_block_spmm` and a ``jax.vmap`` rule that multiplies all vectors of the batch at once."""
    from jax import custom_batching

    spmm = _block_spmm(blocks, n)

    @custom_batching.custom_vmap
    def spmv(data, x):
        return spmm(data, x[:, None])[:, 0]

    @spmv.def_vmap
    def _batched(axis_size, in_batched, data, x):
        data_b, x_b = in_batched
        if data_b:  # a batch of matrices: one at a time
            xs = x if x_b else jnp.broadcast_to(x, (axis_size,) + x.shape)
            return jax.lax.map(lambda dx: spmm(dx[0], dx[1][:, None])[:, 0], (data, xs)), True
        if not x_b:
            return spmm(data, x[:, None])[:, 0], False
        return spmm(data, x.T).T, True

    return spmv


_SPMM_CHUNK = 8
_RESYNC_STEPS = 64  # the batched Rayleigh step recomputes its carried products exactly every ~64 steps


def _varying(x, axis_name):
    """Mark x as varying over a shard_map axis (no-op where it already is)."""
    try:
        return jax.lax.pcast(x, axis_name, to="varying")
    except (ValueError, TypeError):
        return x


def _mass_is_scalar_blocks(model, blocks) -> bool:
    """Whether the consistent mass is M_s (x) I3 on the node blocks (true for the P1 tetrahedral mass)."""
    try:
        M = np.asarray(model.mass_values(1.0))[np.asarray(blocks[0])].reshape(-1, 3, 3)
    except Exception:  # pragma: no cover - a model without mass_values
        return False
    diag = M[:, 0, 0]
    off = M - diag[:, None, None] * np.eye(3)[None]
    return bool(np.abs(off).max() <= 1e-14 * max(np.abs(diag).max(), 1e-300))


def _fast_rollout_class():
    from .rollout import LinearRollout

    class SnapshotRollout(LinearRollout):
        """``LinearRollout`` with a fixed linearization (set during tracing), block SpMV and GIL-free solves."""

        def __init__(self, model, dt, integrator="trapezoidal", *, fast=True):
            super().__init__(model, dt, integrator)
            blocks = _block_structure(model.pattern) if fast else None
            self._blocks = blocks
            self._block = _block_spmv(blocks, model.n) if blocks is not None else None
            self._spmm_block = _block_spmm(blocks, model.n) if blocks is not None else None
            self._mass_diagonal_blocks = blocks is not None and _mass_is_scalar_blocks(model, blocks)
            if self._block is not None:  # no gradients through snapshots: the block product also in the step
                self.spmv_sym = self._block
            self.nogil = bool(fast and NoGilSolver.available())
            self._host_mass = None
            if self.nogil:
                self.registry._solver = NoGilSolver()

        def batch_states(self, lin, params, Z, stride, axis_name=None):
            """``states`` for a whole batch Z (B, T+1, m) at once, traced inside the sharded job (eq. 9 stepped,
            eq. 13 snapshots): the state is carried as (B, n) rows (CHOLMOD's column-major n x B, solved in place;
            the block products see the transpose), and with Rayleigh damping D = aM + bK a step costs one mass
            product and one multi-RHS solve — the products M v, K v, K d, M a, K a are carried along (K a from
            S a = rhs) and recomputed exactly every ~64 steps, as in :class:`softjax.dynamics.LinearSimulator`.
            Returns {quantity: (B, T // stride, n)}."""
            u_eq, K, M, H = lin
            b0, b1, g0, g1 = self.coeffs
            h = self.dt
            cd, ck = g1 * h, b1 * h * h
            al, be = params.alpha, params.beta
            D = al * M + be * K
            S = M + cd * D + ck * K
            tokS = self._factorize(S)
            U = jnp.transpose(Z - self.z0[None, None, :], (1, 0, 2))  # (T+1, B, m)
            T = U.shape[0] - 1
            if stride < 1 or T % stride:
                raise SoftjaxError(f"stride {stride} must divide the number of steps {T}")
            # state as (B, n) rows: CHOLMOD reads and writes them in place; the products see (n, B) columns
            ms = self._mass_scalars(M) if self._mass_diagonal_blocks else None

            def Kmul(X):
                return self._spmm(K, X.T).T

            def Mmul(X):
                return (self._mass_spmm(ms, X.T) if ms is not None else self._spmm(M, X.T)).T

            def solve(tok, b):
                x = jax.pure_callback(self._host_solve_rows, jax.ShapeDtypeStruct(b.shape, b.dtype), tok, b)
                return x if axis_name is None else _varying(x, axis_name)

            host_mass = self._host_mass

            def solve_and_mass(tok, b):  # (S^-1 b, M S^-1 b): one host call, GIL-free, no XLA work
                if host_mass is None:
                    x = solve(tok, b)
                    return x, Mmul(x)
                spec = jax.ShapeDtypeStruct(b.shape, b.dtype)
                x, mx = jax.pure_callback(functools.partial(self._host_solve_rows_mass, host_mass), (spec, spec),
                                          tok, b)
                return (x, mx) if axis_name is None else (_varying(x, axis_name), _varying(mx, axis_name))

            d0 = solve(self._factorize(K), U[0] @ H)
            v0 = jnp.zeros_like(d0)
            a0 = solve(self._factorize(M), U[0] @ H - Kmul(d0)) if (b0 or g0) else jnp.zeros_like(d0)

            def exact(d, v, a):
                return Mmul(v), Kmul(v), Kmul(d), Mmul(a), Kmul(a)

            def step(carry, uk):
                d, v, a, (Mv, Kv, Kd, Ma, Ka) = carry
                vs = v + (g0 * h) * a
                ds = d + h * v + (b0 * h * h) * a
                Mvs = Mv + (g0 * h) * Ma
                Kvs = Kv + (g0 * h) * Ka
                Kds = Kd + h * Kv + (b0 * h * h) * Ka
                rhs = uk @ H - al * Mvs - be * Kvs - Kds
                a1, Ma1 = solve_and_mass(tokS, rhs)
                Ka1 = (rhs - (1.0 + cd * al) * Ma1) / (cd * be + ck)
                v1 = vs + (g1 * h) * a1
                d1 = ds + (b1 * h * h) * a1
                prods = (Mvs + (g1 * h) * Ma1, Kvs + (g1 * h) * Ka1, Kds + (b1 * h * h) * Ka1, Ma1, Ka1)
                return (d1, v1, a1, prods), None

            def block(carry, us):  # stride steps -> one snapshot
                carry, _ = jax.lax.scan(step, carry, us)
                d, v, a, _ = carry
                return carry, {"acceleration": a, "velocity": v, "displacement": d}

            def group(state, us):  # q blocks; the carried products recomputed exactly at the start
                d, v, a = state
                carry, snaps = jax.lax.scan(block, (d, v, a, exact(d, v, a)), us)
                return carry[:3], snaps

            def mark(x):  # inside shard_map the carry varies over the batch axis from the start
                return x if axis_name is None else jax.tree.map(lambda y: _varying(y, axis_name), x)

            nblk = T // stride
            q = max(1, min(nblk, _RESYNC_STEPS // stride))  # blocks per group: ~64 steps between exact products
            Ub = U[1:].reshape(nblk, stride, *U.shape[1:])
            state, parts = mark((d0, v0, a0)), []
            nfull = nblk // q
            if nfull:
                state, snaps = jax.lax.scan(group, state, Ub[: nfull * q].reshape(nfull, q, *Ub.shape[1:]))
                parts.append({k: x.reshape(-1, *x.shape[2:]) for k, x in snaps.items()})
            if nblk % q:
                state, snaps = group(state, Ub[nfull * q:])
                parts.append(snaps)
            snaps = {k: jnp.concatenate([p_[k] for p_ in parts]) if len(parts) > 1 else parts[0][k]
                     for k in parts[0]}
            return {name: jnp.transpose(x, (1, 0, 2)) for name, x in snaps.items()}  # (S, B, n) -> (B, S, n)

        def _host_solve_rows(self, tok, b):
            """(B, n) right-hand sides (rows) of one factorization -> (B, n) solutions, on the host."""
            f = self.registry.factor(int(np.asarray(tok)))
            rows = getattr(f, "solve_rows", None)
            b = np.asarray(b)
            return rows(b) if rows is not None else np.ascontiguousarray(f.solve(b.T).T)

        def _host_solve_rows_mass(self, mass, tok, b):
            x = self._host_solve_rows(tok, b)
            return x, mass.matmul_rows(x)

        def set_host_mass(self, M_data):
            """The mass values of the fixed linearization, for GIL-free host products next to the solves
            (with the GIL-free solver only: then a device's whole step but a few fused vector updates is one
            single-threaded host call, and forced host devices run side by side)."""
            self._host_mass = NoGilSparse(self.model.pattern.symmetric_csc(np.asarray(M_data))) if self.nogil \
                else None

        def _spmm(self, data, X):
            return self._spmm_block(data, X)

        def _mass_scalars(self, M):
            perm = self._blocks[0]
            return M[perm].reshape(-1, 3, 3)[:, 0, 0]

        def _mass_spmm(self, ms, X):  # M = Ms (x) I3 on the node blocks: one scalar per block
            _, brow, bcol = self._blocks
            nb, k = X.shape[0] // 3, X.shape[1]
            Y = ms[:, None] * X.reshape(nb, 3 * k)[bcol]
            return jax.ops.segment_sum(Y, brow, num_segments=nb, indices_are_sorted=True).reshape(-1, k)

        def spmv(self, data, x):
            if self._block is None:
                return super().spmv(data, x)
            return self._block(data, x)

    return SnapshotRollout


_ROLLOUTS: dict = {}
_RAYLEIGH_STEP = os.environ.get("SOFTJAX_SNAPSHOT_STEP", "rayleigh") != "generic"  # "generic": vmap of states
_HOST_MASS = os.environ.get("SOFTJAX_SNAPSHOT_HOST_MASS", "1") != "0"  # "0": the mass product in XLA


def _rollout_for(model, dt, integrator, params, fast):
    """(SnapshotRollout, linearization or None), kept per model so that later jobs in the same process skip the
    equilibrium solve and the factorizations (a small cache; entries die with their model)."""
    import weakref

    key = (id(model), float(dt), integrator, tuple(float(v) for v in params), bool(fast))
    hit = _ROLLOUTS.get(key)
    if hit is not None and hit[0]() is model:
        return hit[1], hit[2]
    ro = _fast_rollout_class()(model, dt, integrator, fast=fast)
    lin = jax.block_until_ready(ro.linearization(params)) if fast else None
    for k in [k for k, v in _ROLLOUTS.items() if v[0]() is None]:
        _ROLLOUTS.pop(k)
    while len(_ROLLOUTS) >= 4:
        _ROLLOUTS.pop(next(iter(_ROLLOUTS)))
    _ROLLOUTS[key] = (weakref.ref(model), ro, lin)
    return ro, lin


def _local_mesh():
    from jax.sharding import Mesh

    devices = list(jax.local_devices())
    pool = _CPU_POOL
    if pool is None:
        env = os.environ.get("PJRT_NPROC") or os.environ.get("NPROC")
        try:
            pool = int(env) if env else len(os.sched_getaffinity(0))
        except (ValueError, AttributeError):
            pool = os.cpu_count() or 1
    if devices and devices[0].platform == "cpu" and len(devices) >= pool > 1:
        keep = pool - 1
        warnings.warn(f"{len(devices)} CPU devices but XLA:CPU has {pool} worker threads: host callbacks of all "
                      f"devices at once can deadlock; using {keep} device(s). Set PJRT_NPROC={len(devices) + 1} "
                      "before JAX starts (or import softjax.snapshots first).", stacklevel=3)
        devices = devices[:keep]
    return Mesh(np.array(devices), ("batch",))


class _LinearBatches:
    """Jitted, device-sharded batch function: Z (B, T+1, m) -> tuple of (B, S, n) per quantity."""

    def __init__(self, model, dt, integrator, params, stride, quantities, batch_size, fast=True, n_todo=None):
        from jax.sharding import NamedSharding, PartitionSpec as P

        self.params = params
        self.ro, self.lin = _rollout_for(model, dt, integrator, params, fast)
        if fast and _HOST_MASS:
            self.ro.set_host_mass(self.lin[2])
        self.mesh = _local_mesh()
        ndev = self.mesh.size
        if batch_size is None:
            batch_size = 8 * ndev
        batch_size = int(batch_size)
        if batch_size < 1:
            raise SoftjaxError(f"batch size must be >= 1, got {batch_size}")
        if batch_size % ndev:
            new = -(-batch_size // ndev) * ndev
            log.warning("batch size %d rounded up to %d (a multiple of the %d devices)", batch_size, new, ndev)
            batch_size = new
        if n_todo:  # no padding beyond what the job needs
            batch_size = min(batch_size, -(-int(n_todo) // ndev) * ndev)
        self.batch_size = batch_size
        self.sharding = NamedSharding(self.mesh, P("batch"))
        self.fast = fast
        ro = self.ro

        def body(lin, Z):
            # the job's fixed linearization is an argument of the traced body, passed down explicitly
            if ro._spmm_block is not None and _RAYLEIGH_STEP:
                out = ro.batch_states(lin, params, Z, stride, axis_name="batch")
            else:
                out = jax.vmap(lambda z: ro._run(params, z, "equilibrium", stride, lin))(Z)
            return tuple(out[q] for q in quantities)

        if fast:
            self._fn = jax.jit(jax.shard_map(body, mesh=self.mesh, in_specs=(P(), P("batch")), out_specs=P("batch")))
        else:
            self._fn = jax.jit(lambda Z: tuple(
                jax.vmap(lambda z: ro.states(params, z, stride=stride))(Z)[q] for q in quantities),
                in_shardings=self.sharding)

    @property
    def devices(self):
        return int(self.mesh.size)

    def submit(self, Z):
        """Start a batch (asynchronous dispatch); :meth:`fetch` waits for it."""
        Zd = jax.device_put(np.asarray(Z, dtype=np.float64), self.sharding)
        return self._fn(self.lin, Zd) if self.fast else self._fn(Zd)

    @staticmethod
    def fetch(handle):
        return [np.asarray(o) for o in handle]

    def __call__(self, Z):
        return self.fetch(self.submit(Z))


# ---------------------------------------------------------------------------------------------------- HDF5 file
def _h5py():
    try:
        import h5py
    except ImportError:  # pragma: no cover
        raise SoftjaxError("snapshot files need h5py (pip install h5py)") from None
    return h5py


def _json(v):
    return json.dumps(v, sort_keys=True)


def _schedule_tables(schedules, m):
    offsets = np.zeros(len(schedules) + 1, dtype=np.int64)
    offsets[1:] = np.cumsum([s.times.size for s in schedules])
    times = np.concatenate([s.times for s in schedules]) if schedules else np.zeros(0)
    values = np.concatenate([s.values for s in schedules], axis=0) if schedules else np.zeros((0, m))
    interp = [s.interpolation for s in schedules]
    return offsets, times, values, interp


def _describe(v):
    s = repr(v)
    return s if len(s) <= 60 else s[:57] + "..."


class _SnapshotWriter:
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
        for key in _IDENTITY:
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
def _resolve_model(robot_or_model):
    from .fem import FEModel
    from .robot import Robot, load_robot

    if isinstance(robot_or_model, (str, os.PathLike)):
        robot = load_robot(robot_or_model)
        return robot, FEModel.from_robot(robot)
    if isinstance(robot_or_model, Robot):
        return robot_or_model, FEModel.from_robot(robot_or_model)
    if isinstance(robot_or_model, FEModel):
        return getattr(robot_or_model, "robot", None), robot_or_model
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
                       process_count: int | None = None, params=None, fast: bool = True) -> Path:
    """Simulate every schedule over ``duration`` s with step ``dt`` and store snapshots every ``stride`` steps.

    ``robot_or_model``: robot TOML path, :class:`~softjax.Robot` or :class:`~softjax.FEModel`. ``schedules``: a set
    spec for :func:`schedule_set` (``"all"``, ``"single"``, ``"shaking"``, an int N, ``"random:N"``; needs
    ``amplitude`` in Pa) or a sequence of :class:`~softjax.PressureSchedule` (optionally ``(name, schedule)``).
    ``quantities``: subset of acceleration, velocity, displacement (or a comma-separated string). ``model``:
    "linear" (jitted, vmapped, sharded :class:`~softjax.rollout.LinearRollout`) or "nonlinear". ``batch_size``
    (linear): schedules per jitted call, a multiple of the local device count (default 8 per device).
    ``params``: :class:`~softjax.rollout.RolloutParams` (default: the robot's). Returns the path written (for
    process k of several: ``out`` with ``.p{k}`` before the suffix). Rerunning the same call resumes.
    """
    from .dynamics import _coeffs, _steps

    t_start = time.perf_counter()
    quantities = _quantities(quantities)
    if model not in ("linear", "nonlinear"):
        raise SoftjaxError(f"unknown model {model!r}; choose linear or nonlinear")
    _coeffs(integrator)
    steps = _steps(float(duration), float(dt))
    stride = int(stride)
    if stride < 1 or steps % stride:
        raise SoftjaxError(f"stride {stride} must divide the number of steps {steps} (duration {duration:g} s / "
                           f"dt {dt:g} s)")
    S = steps // stride
    robot, fem = _resolve_model(robot_or_model)
    names = list(fem.cavity_names)
    max_p = robot.max_pressures if robot is not None else None
    sched_names, scheds, desc = _normalize_schedules(schedules, names, amplitude=amplitude, dt=float(dt),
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
        from .rollout import RolloutParams

        params = RolloutParams(robot.young_modulus, robot.poisson_ratio, robot.density, robot.rayleigh_alpha,
                               robot.rayleigh_beta)
    gravity = [float(x) for x in (robot.gravity if robot is not None else (0.0, 0.0, 0.0))]
    from . import __version__

    attrs = {
        "format": FORMAT, "format_version": FORMAT_VERSION, "softjax_version": __version__,
        "robot": str(Path(robot.path).resolve()) if robot is not None and robot.path is not None else "",
        "n": int(fem.n), "m": int(fem.m), "actuator_names": _json(names), "dt": float(dt),
        "duration": float(duration), "steps": int(steps), "stride": stride, "snapshots_per_schedule": int(S),
        "model": model, "integrator": integrator, "quantities": _json(list(quantities)),
        "params": _json({k: float(v) for k, v in zip(params._fields, params)}), "gravity": _json(gravity),
        "n_schedules_total": len(scheds), "process_index": int(process_index), "process_count": int(process_count),
        "schedule_set": desc, "units": _json(UNITS), "initial_state": "equilibrium under gravity and z(0)",
        "displacement_reference": "q0: equilibrium under gravity at z = 0",
        "acceleration_source": "scan state" if model == "linear" else "recomputed: -M^-1 (D v + grad Pi(u; z, g))",
    }
    times = (np.arange(1, S + 1) * stride) * float(dt)
    offsets, ttab, vtab, interp = _schedule_tables(local, fem.m)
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
    writer = _SnapshotWriter(Path(path), attrs, arrays, fem.n, S, quantities, overwrite)
    try:
        todo = [j for j in range(len(local)) if not writer.done[j]]
        n_done = len(local) - len(todo)
        if writer.resumed:
            log.info("%s: resuming, %d of %d schedules done", path, n_done, len(local))
        bar = _progress(len(local), n_done, progress)
        step_times = np.arange(steps + 1) * float(dt)
        if todo and model == "linear":
            runner = _LinearBatches(fem, float(dt), integrator, params, stride, quantities, batch_size, fast=fast,
                                    n_todo=len(todo))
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
    from .dynamics import NonlinearSimulator
    from .fem import Material
    from .linalg import SparseSolver

    mat = Material(params.young_modulus, params.poisson_ratio, params.density)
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
            for k in _IDENTITY:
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
        attrs.update(process_index=0, process_count=1, merged_from=_json([str(p) for p in paths]))
        offsets, ttab, vtab, interp = _schedule_tables(scheds, int(a0["m"]))
        order = np.arange(total, dtype=np.int64)
        arrays = {
            "free_dofs": readers[0].free_dofs, "schedule_index": np.repeat(order, S),
            "time_s": np.tile(np.arange(1, S + 1) * int(a0["stride"]) * float(a0["dt"]), total), "schedules/index": order,
            "schedules/names": np.array(names, dtype=object), "schedules/offsets": offsets,
            "schedules/times": ttab, "schedules/values": vtab, "schedules/interpolation": np.array(interp, dtype=object),
        }
        if out.exists():
            out.unlink()
        w = _SnapshotWriter(out, attrs, arrays, n, S, quantities, overwrite=True)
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
