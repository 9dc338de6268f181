"""Snapshot generation (softjax.snapshots): schedule sets, agreement with LinearRollout.states, HDF5 layout,
resume after SIGKILL, device sharding, multi-process share + merge (jax.distributed on localhost), errors, CLI."""

import os
import signal
import socket
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

import softjax as sj
from softjax import snapshots as sn
from softjax.linalg import NoGilSolver, NoGilSparse
from softjax.cli import main as cli_main
from softjax.rollout import LinearRollout

from conftest import MESHES, ROOT

h5py = pytest.importorskip("h5py")

TOML = str(MESHES / "arm_coarse.toml")
# the job shared by the reference, resume, sharding and multi-process tests
JOB = dict(schedules="single", amplitude=30e3, duration=0.6, dt=0.01, stride=5,
           quantities=("acceleration", "displacement"))
JOB_CLI = ["--combinations", "single", "--amplitude", "30kPa", "--duration", "0.6", "--dt", "0.01", "--stride", "5",
           "--quantity", "acceleration,displacement", "--quiet"]


@pytest.fixture(scope="module")
def jax_cache(tmp_path_factory):
    """A persistent compilation cache shared by the subprocesses (halves their start-up)."""
    return tmp_path_factory.mktemp("jaxcache")


def _env(jax_cache, devices=None):
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env["JAX_COMPILATION_CACHE_DIR"] = str(jax_cache)
    env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    env["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "0"
    env.pop("PJRT_NPROC", None)
    flags = [f for f in env.get("XLA_FLAGS", "").split() if "force_host_platform_device_count" not in f]
    if devices:
        flags.append(f"--xla_force_host_platform_device_count={devices}")
    env["XLA_FLAGS"] = " ".join(flags)
    return env


def _cli(out, *extra):
    return [sys.executable, "-m", "softjax.cli", "snapshots", TOML, *JOB_CLI, "--out", str(out), *extra]


@pytest.fixture(scope="module")
def reference(arm_model, tmp_path_factory):
    """The shared job, uninterrupted, in this process on one device."""
    out = tmp_path_factory.mktemp("ref") / "ref.h5"
    path = sn.generate_snapshots(arm_model, out=out, batch_size=12, progress=False, **JOB)
    with sn.SnapshotFile(path) as f:
        data = {q: f.array(q) for q in JOB["quantities"]}
    return path, data


def _same_snapshots(path, ref, rtol=5e-9):  # round-off of two paths over 50 steps: up to 2e-9 measured
    with sn.SnapshotFile(path) as f:
        assert f.complete
        for q, r in ref.items():
            got = f.array(q)
            assert got.shape == r.shape
            scale = np.abs(r).max(axis=0, keepdims=True) + 1e-300
            assert np.max(np.abs(got - r) / scale) < rtol, q


# ------------------------------------------------------------------ schedule sets
def test_schedule_sets_counts_uniqueness_amplitude():
    names = [f"c{j}" for j in range(12)]
    dt = 0.01
    all_ = sn.schedule_set("all", names, amplitude=20e3, dt=dt)
    assert len(all_) == 4096
    masks = np.array([s.sample([dt])[0] > 0 for _, s in all_])
    assert len({m.tobytes() for m in masks}) == 4096 and len({n for n, _ in all_}) == 4096
    for _, s in all_[:50]:
        z = s.sample(np.arange(5) * dt)
        assert np.all(z[0] == 0) and set(np.unique(z[1:])) <= {0.0, 20e3}  # step at t = dt, held
    single = sn.schedule_set("single", names, amplitude=20e3, dt=dt)
    assert len(single) == 12
    assert np.array_equal(np.array([s.sample([1.0])[0] for _, s in single]), 20e3 * np.eye(12))
    r1 = sn.schedule_set(100, names, amplitude=20e3, dt=dt, seed=3)
    r2 = sn.schedule_set("100", names, amplitude=20e3, dt=dt, seed=3)
    r3 = sn.schedule_set(100, names, amplitude=20e3, dt=dt, seed=4)
    assert [n for n, _ in r1] == [n for n, _ in r2] != [n for n, _ in r3]
    assert len({n for n, _ in r1}) == 100 and "combo_000000000000" not in {n for n, _ in r1}
    with pytest.raises(sj.SoftjaxError, match="only 7"):
        sn.schedule_set(8, names[:3], amplitude=1.0, dt=dt)
    shake = sn.schedule_set("shaking", names, amplitude=20e3, dt=dt, duration=1.0)
    assert len(shake) == 12
    z = shake[2][1].sample([0.0, 0.25, 0.5, 0.75, 1.0])
    np.testing.assert_allclose(z[:, 2], [0, 10e3, 20e3, 10e3, 0])
    assert np.all(np.delete(z, 2, axis=1) == 0)
    rnd = sn.schedule_set("random:5", names, amplitude=20e3, dt=dt, duration=1.0, seed=1)
    rnd2 = sn.schedule_set(("random", 5), names, amplitude=20e3, dt=dt, duration=1.0, seed=1)
    assert len(rnd) == 5 and all(np.array_equal(a.values, b.values) for (_, a), (_, b) in zip(rnd, rnd2))
    v = np.concatenate([s.values for _, s in rnd])
    assert v.min() >= 0 and v.max() <= 20e3 and len(np.unique(v)) > 100
    with pytest.warns(UserWarning, match="clipped"):
        clipped = sn.schedule_set("single", names, amplitude=50e3, dt=dt, max_pressures=np.full(12, 40e3))
    assert max(s.values.max() for _, s in clipped) == 40e3
    for bad in ("none", "random"):
        with pytest.raises(sj.SoftjaxError):
            sn.schedule_set(bad, names, amplitude=1.0, dt=dt, duration=1.0)
    assert sn.parse_pressure_value("30kPa") == 30e3 and sn.parse_pressure_value("300mbar") == 30e3


def test_process_share_and_file_names():
    shares = [sn.process_share(4096, k, 3) for k in range(3)]
    assert np.array_equal(np.concatenate(shares), np.arange(4096))
    assert max(len(s) for s in shares) - min(len(s) for s in shares) <= 1
    assert sn.process_file("a/snaps.h5", 1, 2).name == "snaps.p1.h5"
    assert sn.process_file("a/snaps.h5", 0, 1).name == "snaps.h5"
    with pytest.raises(sj.SoftjaxError):
        sn.process_share(10, 2, 2)


def test_nogil_cholmod_matches_sparse_solver(arm_model):
    if not NoGilSolver.available():
        pytest.skip("libcholmod not loadable through ctypes")
    import scipy.sparse as sp

    A = arm_model.pattern.symmetric_csc(np.asarray(arm_model.mass_values(1070.0)))
    b = np.random.default_rng(0).standard_normal((arm_model.n, 3))
    x = NoGilSolver().factorize(A).solve(b)
    np.testing.assert_allclose(A @ x, b, atol=1e-9 * np.abs(b).max())
    assert NoGilSolver().factorize(A).solve(b[:, 0]).shape == (arm_model.n,)
    f = NoGilSolver().factorize(sp.csc_matrix(-A))  # not positive definite: falls back to LU
    np.testing.assert_allclose(-(A @ f.solve(b)), b, atol=1e-9 * np.abs(b).max())
    # row blocks (k, n) in place through cholmod_solve2, and GIL-free sparse products (cholmod_sdmult)
    rows = np.ascontiguousarray(b.T)
    xr = NoGilSolver().factorize(A).solve_rows(rows)
    assert xr.shape == rows.shape and xr.flags.c_contiguous
    np.testing.assert_allclose(xr, x.T, rtol=0, atol=1e-12 * np.abs(x).max())
    Ah = NoGilSparse(A)
    assert Ah.nnz < A.nnz  # the mass's structural zeros dropped
    np.testing.assert_allclose(Ah.matmul_rows(rows), (A @ b).T, rtol=1e-13, atol=1e-13 * np.abs(A @ b).max())
    with pytest.raises(ValueError, match="right-hand sides"):
        NoGilSolver().factorize(A).solve_rows(rows[:, :-1])


# ------------------------------------------------------------------ agreement with LinearRollout.states
def test_snapshots_equal_direct_linear_rollout(arm_model, arm_robot, tmp_path):
    names = arm_robot.actuator_names
    dt, duration, stride = 0.01, 0.3, 3
    scheds = [sn.schedule_set("single", names, amplitude=30e3, dt=dt)[4],
              sn.schedule_set("shaking", names, amplitude=30e3, dt=dt, duration=duration)[9],
              sn.schedule_set("random:1", names, amplitude=30e3, dt=dt, duration=duration, seed=2)[0]]
    q = ("acceleration", "velocity", "displacement")
    path = sn.generate_snapshots(arm_model, scheds, duration=duration, dt=dt, out=tmp_path / "s.h5", quantities=q,
                                 stride=stride, batch_size=2, progress=False)  # 2 batches, the last padded
    ro = LinearRollout(arm_model, dt)
    p = ro.default_params()
    Z = np.stack([s.sample(np.arange(31) * dt) for _, s in scheds])
    ref = jax.jit(jax.vmap(lambda z: ro.states(p, z, stride=stride)))(Z)
    with sn.SnapshotFile(path) as f:
        assert f.complete and f.quantities == list(q)
        assert np.array_equal(f.schedule_index, np.repeat(np.arange(3), 10))
        np.testing.assert_allclose(f.time_s, np.tile(np.arange(1, 11) * stride * dt, 3))
        assert np.array_equal(f.free_dofs, arm_model.free_dofs)
        a = f.attrs
        assert a["dt"] == dt and a["stride"] == stride and a["model"] == "linear" and a["n"] == arm_model.n
        assert f.dataset("acceleration").chunks[0] == arm_model.n and f.dataset("acceleration").dtype == np.float64
        for j in range(3):
            for name in q:
                r = np.asarray(ref[name][j]).T
                got = f.dataset(name)[:, f.columns(j)]
                assert np.abs(got - r).max() <= 1e-9 * np.abs(r).max(), (j, name)
            s = f.schedule(j)
            assert s.interpolation == scheds[j][1].interpolation
            np.testing.assert_array_equal(s.values, scheds[j][1].values)
    np.testing.assert_array_equal(sn.load_snapshots(path, "velocity"), sn.SnapshotFile(path).array("velocity"))
    # fast=False: LinearRollout.states as it is (no fixed linearization, CSR SpMV, scikit-sparse solves)
    plain = sn.generate_snapshots(arm_model, scheds[1:2], duration=duration, dt=dt, out=tmp_path / "plain.h5",
                                  quantities="displacement", stride=stride, progress=False, fast=False)
    r = np.asarray(ref["displacement"][1]).T
    assert np.abs(sn.load_snapshots(plain, "displacement") - r).max() <= 1e-9 * np.abs(r).max()


def test_batched_rayleigh_step_over_resync_groups(arm_model, arm_robot, tmp_path):
    """The batched snapshot step carries M v, K v, K d, M a, K a and recomputes them every ~64 steps: over
    several groups and a remainder (130 steps, stride 5: 2 groups of 12 snapshots + 2) it equals the plain
    ``LinearRollout.states``."""
    names = arm_robot.actuator_names
    dt, duration, stride = 0.01, 1.3, 5
    scheds = [sn.schedule_set("shaking", names, amplitude=30e3, dt=dt, duration=duration)[3],
              sn.schedule_set("random:1", names, amplitude=30e3, dt=dt, duration=duration, seed=5)[0]]
    path = sn.generate_snapshots(arm_model, scheds, duration=duration, dt=dt, out=tmp_path / "s.h5",
                                 quantities=("acceleration", "displacement"), stride=stride, progress=False)
    ro = LinearRollout(arm_model, dt)
    Z = np.stack([s.sample(np.arange(131) * dt) for _, s in scheds])
    ref = jax.jit(jax.vmap(lambda z: ro.states(ro.default_params(), z, stride=stride)))(Z)
    with sn.SnapshotFile(path) as f:
        for j in range(2):
            for name in ("acceleration", "displacement"):
                r = np.asarray(ref[name][j]).T
                assert r.shape == (arm_model.n, 26)
                got = f.dataset(name)[:, f.columns(j)]
                assert np.abs(got - r).max() <= 1e-9 * np.abs(r).max(), (j, name)


def test_snapshot_step_variants_agree(arm_model, arm_robot, tmp_path, monkeypatch):
    """The batched Rayleigh step with the host mass product (default), with the mass product in XLA, and the
    vmap of the generic two-SpMV step give the same snapshots."""
    sched = sn.schedule_set("random:2", arm_robot.actuator_names, amplitude=30e3, dt=0.01, duration=0.2, seed=1)
    kw = dict(duration=0.2, dt=0.01, quantities="velocity", stride=2, progress=False)
    out, calls = {}, []
    monkeypatch.setattr(NoGilSparse, "matmul_rows",
                        lambda self, X, _f=NoGilSparse.matmul_rows: calls.append(1) or _f(self, X))
    used = {}
    for name, step, host in (("default", "rayleigh", True), ("xla-mass", "rayleigh", False),
                             ("generic", "generic", True)):
        sn.clear_cache()
        calls.clear()
        out[name] = sn.load_snapshots(sn.generate_snapshots(arm_model, sched, out=tmp_path / f"{name}.h5", step=step,
                                                            host_mass=host, **kw), "velocity")
        used[name] = len(calls)
    sn.clear_cache()
    if NoGilSolver.available():  # the host mass product ran in the default path only
        assert used["default"] >= 20 and used["xla-mass"] == 0 and used["generic"] == 0, used
    scale = np.abs(out["generic"]).max()
    assert scale > 0
    for name in ("default", "xla-mass"):
        assert np.abs(out[name] - out["generic"]).max() <= 1e-9 * scale, name
        assert not np.array_equal(out[name], out["generic"]), name  # really another code path (summation order)


def test_same_job_twice_in_one_process(arm_model, arm_robot, tmp_path):
    """A second job of the same shapes re-traces the batch function: nothing of the first trace may leak into it
    (a compiled ``states`` inside the traced body once cached the first trace's linearization tracer)."""
    sched = sn.schedule_set("single", arm_robot.actuator_names, amplitude=20e3, dt=0.01)[:2]
    kw = dict(duration=0.05, dt=0.01, quantities="displacement", batch_size=2, progress=False)
    a = sn.load_snapshots(sn.generate_snapshots(arm_model, sched, out=tmp_path / "a.h5", **kw), "displacement")
    b = sn.load_snapshots(sn.generate_snapshots(arm_model, sched, out=tmp_path / "b.h5", **kw), "displacement")
    assert a.shape == (arm_model.n, 10) and np.abs(a).max() > 0
    np.testing.assert_array_equal(a, b)


def test_nonlinear_small_amplitude_close_to_linear(arm_model, arm_robot, tmp_path):
    sched = sn.schedule_set("single", arm_robot.actuator_names, amplitude=500.0, dt=0.01)[0:1]
    kw = dict(duration=0.02, dt=0.01, quantities="acceleration,displacement", progress=False)
    pn = sn.generate_snapshots(arm_model, sched, out=tmp_path / "nl.h5", model="nonlinear", **kw)
    pl = sn.generate_snapshots(arm_model, sched, out=tmp_path / "l.h5", **kw)
    for q in ("acceleration", "displacement"):
        a, b = sn.load_snapshots(pn, q), sn.load_snapshots(pl, q)
        assert a.shape == b.shape == (arm_model.n, 2)
        assert np.abs(a - b).max() < 3e-2 * np.abs(b).max(), q  # ~1e-3 typical: first-order nonlinearity


# ------------------------------------------------------------------ errors, rerun, CLI
def test_bad_input_gives_clear_errors(arm_model, reference, tmp_path):
    path, _ = reference
    kw = dict(out=tmp_path / "x.h5", progress=False)
    with pytest.raises(sj.SoftjaxError, match="unknown quantity 'strain'"):
        sn.generate_snapshots(arm_model, "single", amplitude=1e3, duration=0.1, dt=0.01, quantities="strain", **kw)
    with pytest.raises(sj.SoftjaxError, match="stride 3 must divide the number of steps 10"):
        sn.generate_snapshots(arm_model, "single", amplitude=1e3, duration=0.1, dt=0.01, stride=3, **kw)
    with pytest.raises(sj.SoftjaxError, match="not a multiple of dt"):
        sn.generate_snapshots(arm_model, "single", amplitude=1e3, duration=0.105, dt=0.01, **kw)
    with pytest.raises(sj.SoftjaxError, match="needs an amplitude"):
        sn.generate_snapshots(arm_model, "single", duration=0.1, dt=0.01, **kw)
    with pytest.raises(sj.SoftjaxError, match="unknown model"):
        sn.generate_snapshots(arm_model, "single", amplitude=1e3, duration=0.1, dt=0.01, model="modal", **kw)
    before = h5py.File(path, "r")["run_id"][...].copy()
    job = dict(JOB, out=path, progress=False)
    with pytest.raises(sj.SoftjaxError, match=r"different snapshot job \(dt"):
        sn.generate_snapshots(arm_model, **dict(job, dt=0.02))
    with pytest.raises(sj.SoftjaxError, match="pressure schedules differ"):
        sn.generate_snapshots(arm_model, **dict(job, amplitude=20e3))
    with pytest.raises(sj.SoftjaxError, match="quantities"):
        sn.generate_snapshots(arm_model, **dict(job, quantities=("velocity",)))
    # the same job again: nothing to do, nothing recomputed
    sn.generate_snapshots(arm_model, **job)
    assert np.array_equal(h5py.File(path, "r")["run_id"][...], before)
    (tmp_path / "junk.h5").write_text("not hdf5")
    with pytest.raises(sj.SoftjaxError, match="overwrite"):
        sn.generate_snapshots(arm_model, **dict(job, out=tmp_path / "junk.h5"))


def test_cli_errors_exit_2(tmp_path, capsys):
    rc = cli_main(["snapshots", TOML, *JOB_CLI[:-3], "--quantity", "jerk", "--out", str(tmp_path / "a.h5")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "unknown quantity 'jerk'" in err[0]
    rc = cli_main(["snapshots", TOML, "--combinations", "some", "--amplitude", "1kPa", "--duration", "0.1",
                   "--dt", "0.01", "--out", str(tmp_path / "a.h5")])
    assert rc == 2 and "--combinations" in capsys.readouterr().err


def _wait_for_done(path, proc, timeout=120):
    t0 = time.time()
    while time.time() - t0 < timeout:
        if proc.poll() is not None:
            return None
        if path.exists():
            try:
                with h5py.File(path, "r", locking=False) as f:
                    if "done" in f and f["done"][...].any():
                        return True
            except (OSError, KeyError):
                pass
        time.sleep(0.02)
    return None


def test_cli_resume_after_kill_two_devices(reference, jax_cache, tmp_path):
    """CLI on 2 forced host devices, killed (SIGKILL) after its first flushed batch; the rerun finishes the job,
    recomputing nothing done, and the file equals the uninterrupted one-device run (so sharding is checked too)."""
    ref_path, ref = reference
    out = tmp_path / "snaps.h5"
    env = _env(jax_cache, devices=2)
    proc = subprocess.Popen(_cli(out, "--batch", "2"), env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        flushed = _wait_for_done(out, proc)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert flushed, proc.stderr.read().decode()[-2000:]
    with h5py.File(out, "r") as f:
        done_first = f["done"][...].copy()
        assert f.attrs["devices"] == 2
    assert 0 < done_first.sum() < 12, "the kill came too late to test resuming"
    r = subprocess.run(_cli(out, "--batch", "2"), env=env, capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "12/12 schedules done" in r.stderr and "on 2 device(s)" in r.stderr, r.stderr[-1000:]
    with h5py.File(out, "r") as f:
        run_id = f["run_id"][...]
        assert f.attrs["runs"] == 2
    assert np.all(run_id[done_first] == 1) and np.all(run_id[~done_first] == 2)
    _same_snapshots(out, ref)


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_processes_jax_distributed_and_merge(reference, jax_cache, tmp_path):
    """Two processes on localhost (jax.distributed): each writes its share, merge equals the one-process run."""
    ref_path, ref = reference
    out = tmp_path / "mp.h5"
    addr = f"127.0.0.1:{_free_port()}"
    procs = [subprocess.Popen(_cli(out, "--coordinator", addr, "--num-processes", "2", "--process-id", str(k)),
                              env=_env(jax_cache), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for k in range(2)]
    outs = []
    try:
        for p in procs:
            outs.append(p.communicate(timeout=180))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    for p, (_, err) in zip(procs, outs):
        assert p.returncode == 0, err[-2000:]
    parts = [tmp_path / "mp.p0.h5", tmp_path / "mp.p1.h5"]
    for k, part in enumerate(parts):
        with sn.SnapshotFile(part) as f:
            assert f.attrs["process_index"] == k and f.attrs["process_count"] == 2
            assert np.array_equal(f.f["schedules/index"][...], sn.process_share(12, k, 2))
    merged = sn.merge_snapshot_files(parts, tmp_path / "merged.h5")
    _same_snapshots(merged, ref)
    with sn.SnapshotFile(merged) as f, sn.SnapshotFile(ref_path) as g:
        assert np.array_equal(f.schedule_index, g.schedule_index) and np.array_equal(f.time_s, g.time_s)
        assert f.schedule_names == g.schedule_names
    with pytest.raises(sj.SoftjaxError, match="6 of 12"):
        sn.merge_snapshot_files(parts[:1], tmp_path / "half.h5")
