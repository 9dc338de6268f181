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
  host call plus a few fused vector updates (``host_mass=False``: the product in XLA instead;
  ``step="generic"``: ``vmap`` of the generic two-product step);
* the stiffness products (the exact recomputations; every step in the generic step) use the 3x3 node-block
  structure of the pattern with the batch as the minor axis (a ``custom_vmap`` rule for the generic step):
  ~6x faster than the CSR ``segment_sum`` under vmap on the arm, identical up to summation order.

``fast=False`` runs ``LinearRollout.states`` as it is (the code path of a direct call), for comparison.

XLA:CPU runs a host callback on a worker of the client's thread pool (size = cores, or ``PJRT_NPROC``). When
every worker is inside a callback (forced host devices >= cores), the copy of a large callback operand has no
thread left and the program deadlocks (measured: 2 forced devices on a 2-worker pool hang). Several CPU devices
are therefore configured explicitly, before JAX starts: :func:`softjax.configure` ``(host_devices=N)`` sets
``--xla_force_host_platform_device_count=N`` and ``PJRT_NPROC = N + 1`` (or set both in the environment). Importing
this module has no side effect and may come at any time; a backend started with too few workers is used with one
device fewer (warning).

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

from ._batched import clear_cache
from ._generate import generate_snapshots, merge_snapshot_files
from ._sets import parse_pressure_value, process_file, process_share, schedule_set
from ._store import QUANTITIES, UNITS, SnapshotFile, load_snapshots

__all__ = [
    "QUANTITIES", "UNITS", "schedule_set", "parse_pressure_value", "generate_snapshots", "load_snapshots",
    "SnapshotFile", "merge_snapshot_files", "process_share", "process_file", "clear_cache",
]
