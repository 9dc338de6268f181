"""The batched, device-sharded linear step of snapshot jobs: node-block products, the carried-products
Rayleigh step with GIL-free host solves, and the jitted shard_map over the local devices."""

from __future__ import annotations

import functools
import logging
import os
import warnings
import weakref

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import SoftjaxError
from ..linalg import NoGilSolver, NoGilSparse
from ..rollout import LinearRollout

log = logging.getLogger("softjax.snapshots")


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


class SnapshotRollout(LinearRollout):
    """``LinearRollout`` with a fixed linearization (set during tracing), block SpMV and GIL-free solves."""

    def __init__(self, model, dt, integrator="trapezoidal", *, fast=True):
        nogil = bool(fast and NoGilSolver.available())
        super().__init__(model, dt, integrator, solver=NoGilSolver() if nogil else "auto")
        blocks = _block_structure(model.pattern) if fast else None
        self._blocks = blocks
        self._block = _block_spmv(blocks, model.n) if blocks is not None else None
        self._spmm_block = _block_spmm(blocks, model.n) if blocks is not None else None
        self._mass_diagonal_blocks = blocks is not None and _mass_is_scalar_blocks(model, blocks)
        self.block_products = blocks is not None  # node-block products (the batched Rayleigh step needs them)
        if self._block is not None:  # no gradients through snapshots: the block product also in the step
            self.spmv_sym = self._block
        self.nogil = nogil
        self._host_mass = None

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
        tokS = self.factorize(S)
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

        d0 = solve(self.factorize(K), U[0] @ H)
        v0 = jnp.zeros_like(d0)
        a0 = solve(self.factorize(M), U[0] @ H - Kmul(d0)) if (b0 or g0) else jnp.zeros_like(d0)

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
        return self.registry.factor(int(np.asarray(tok))).solve_rows(np.asarray(b))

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



_ROLLOUTS: dict = {}
STEPS = ("rayleigh", "generic")  # the batched carried-products Rayleigh step, or the vmap of the generic step


def clear_cache() -> None:
    """Forget the rollouts (and their factorizations) kept for later snapshot jobs of the same models."""
    _ROLLOUTS.clear()


def _rollout_for(model, dt, integrator, params, fast):
    """(SnapshotRollout, linearization or None), kept per model so that later jobs in the same process skip the
    equilibrium solve and the factorizations (a small cache; entries die with their model)."""
    key = (id(model), float(dt), integrator, tuple(float(v) for v in params), bool(fast))
    hit = _ROLLOUTS.get(key)
    if hit is not None and hit[0]() is model:
        return hit[1], hit[2]
    ro = SnapshotRollout(model, dt, integrator, fast=fast)
    lin = jax.block_until_ready(ro.linearization(params)) if fast else None
    for k in [k for k, v in _ROLLOUTS.items() if v[0]() is None]:
        _ROLLOUTS.pop(k)
    while len(_ROLLOUTS) >= 4:
        _ROLLOUTS.pop(next(iter(_ROLLOUTS)))
    _ROLLOUTS[key] = (weakref.ref(model), ro, lin)
    return ro, lin


def cpu_pool_size() -> int:
    """Worker threads of XLA:CPU's client pool: ``PJRT_NPROC`` if set when JAX started, else the usable cores."""
    env = os.environ.get("PJRT_NPROC") or os.environ.get("NPROC")
    if env and env.isdigit():
        return int(env)
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def local_mesh():
    """The local devices as a 1-D mesh (axis "batch"), minus one if every XLA:CPU worker could sit in a host
    callback at once (a deadlock, measured: 2 forced devices on 2 workers hang): see :func:`softjax.configure`."""
    from jax.sharding import Mesh

    devices = list(jax.local_devices())
    pool = cpu_pool_size()
    if devices and devices[0].platform == "cpu" and len(devices) >= pool > 1:
        keep = pool - 1
        warnings.warn(f"{len(devices)} CPU devices but XLA:CPU has {pool} worker threads: host callbacks of all "
                      f"devices at once can deadlock; using {keep} device(s). Call softjax.configure(host_devices="
                      f"{len(devices)}) before JAX starts, or set PJRT_NPROC={len(devices) + 1}.", stacklevel=3)
        devices = devices[:keep]
    return Mesh(np.array(devices), ("batch",))


class LinearBatches:
    """Jitted, device-sharded batch function: Z (B, T+1, m) -> tuple of (B, S, n) per quantity."""

    def __init__(self, model, dt, integrator, params, stride, quantities, batch_size, fast=True, n_todo=None,
                 step="rayleigh", host_mass=True):
        if step not in STEPS:
            raise SoftjaxError(f"unknown snapshot step {step!r}; choose {' or '.join(STEPS)}")
        from jax.sharding import NamedSharding, PartitionSpec as P

        self.params = params
        self.ro, self.lin = _rollout_for(model, dt, integrator, params, fast)
        if fast and host_mass and step == "rayleigh":
            self.ro.set_host_mass(self.lin[2])
        self.mesh = local_mesh()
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
            if ro.block_products and step == "rayleigh":
                out = ro.batch_states(lin, params, Z, stride, axis_name="batch")
            else:
                out = jax.vmap(lambda z: ro.run(params, z, "equilibrium", stride, lin))(Z)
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


