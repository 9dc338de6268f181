"""The library's contract with its host process (issue 15): no global JAX side effects on import, no JAX private
API, host callbacks that never call JAX, one integrator family, explicit device configuration."""

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import softjax as sj
from softjax.integrators import integrator

ROOT = Path(__file__).resolve().parents[1]
SOURCES = [p for d in ("softjax", "identification") for p in (ROOT / d).rglob("*.py")]


def _python(code, **env_extra):
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env.pop("PJRT_NPROC", None)
    env["XLA_FLAGS"] = " ".join(f for f in env.get("XLA_FLAGS", "").split() if "device_count" not in f)
    for k, v in env_extra.items():  # None: unset
        env.pop(k, None) if v is None else env.__setitem__(k, v)
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=600)


def test_import_leaves_jax_configuration_alone():
    """Importing softjax (and its snapshot module) keeps asynchronous dispatch as it was; float64 is the one
    documented setting."""
    r = _python("import jax; a = jax.config.values['jax_cpu_enable_async_dispatch']\n"
                "import softjax, softjax.snapshots, identification\n"
                "assert jax.config.values['jax_cpu_enable_async_dispatch'] == a, 'async dispatch changed'\n"
                "assert jax.config.values['jax_enable_x64']\n"
                "import os; assert 'PJRT_NPROC' not in os.environ, 'import changed the environment'\n"
                "print('ok')")
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr[-2000:]


def test_import_passes_closed_over_arrays_as_arguments_when_first():
    """``import softjax`` before JAX defaults JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS to true: a closed-over 8 MB array is
    passed to the compiled program, not copied into it (on P2 meshes GBs); after JAX, or with the variable set,
    nothing changes."""
    probe = ("import jax, numpy as np\n"
             "big = jax.numpy.asarray(np.arange(1_000_000, dtype=np.float64))\n"
             "n = len(jax.jit(lambda x: x + big).lower(big).as_text())\n"
             "print(jax.config.values['jax_use_simplified_jaxpr_constants'], n < 100_000)")
    env = {"JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS": None}
    first = _python("import softjax\n" + probe, **env)
    assert first.returncode == 0 and first.stdout.split() == ["True", "True"], first.stderr[-2000:]
    after = _python("import jax, os\nimport softjax\nassert not os.environ.get('JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS')\n"
                    + probe, **env)
    assert after.returncode == 0 and after.stdout.split() == ["False", "False"], after.stderr[-2000:]
    kept = _python("import softjax\n" + probe, JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS="false")
    assert kept.returncode == 0 and kept.stdout.split() == ["False", "False"], kept.stderr[-2000:]


def test_no_jax_private_api():
    hits = [f"{p.relative_to(ROOT)}:{i}" for p in SOURCES for i, line in enumerate(p.read_text().splitlines(), 1)
            if "jax._src" in line]
    assert not hits, hits


def test_no_private_names_imported_across_modules():
    """``from .x import _y`` only inside a package's own private modules (``_x``)."""
    bad = []
    for p in SOURCES:
        for i, line in enumerate(p.read_text().splitlines(), 1):
            m = re.match(r"\s*from (\.+)([\w.]*) import (.*)", line)
            if not m:
                continue
            names = [n.strip().split(" as ")[0] for n in m.group(3).strip("()").split(",") if n.strip()]
            if any(n.startswith("_") and not n.startswith("__") for n in names):
                bad.append(f"{p.relative_to(ROOT)}:{i}: {line.strip()}")
    assert not bad, bad


def test_eager_rollout_under_async_dispatch(arm_model):
    """A rollout called eagerly, with JAX's asynchronous dispatch on (the default), does not hang: the equilibrium
    Newton loop and the nonlinear step run in JAX; the host callbacks only solve sparse systems."""
    dt = 0.01
    Z = np.zeros((4, arm_model.m))
    Z[1:, 0] = 20e3
    ro = sj.NonlinearRollout(arm_model, dt)
    y = np.asarray(ro(ro.default_params(), Z))
    lin = np.asarray(sj.LinearRollout(arm_model, dt)(ro.default_params(), Z))
    assert y.shape == lin.shape and np.all(np.isfinite(y))
    assert np.abs(y - lin).max() < 0.05 * np.abs(lin - lin[0]).max() + 1e-9  # small step: nearly linear


def test_one_integrator_family_consistent():
    """predict + correct = advance, retreat inverts advance, the carried Rayleigh products equal the explicit
    ones, for both schemes."""
    rng = np.random.default_rng(0)
    n, h, al, be = 5, 0.01, 0.3, 2e-3
    A = rng.standard_normal((n, n))
    K = A @ A.T + n * np.eye(n)
    M = np.diag(rng.uniform(1, 2, n))
    for name in sj.INTEGRATORS:
        s = integrator(name)
        d, v, a, a1 = (rng.standard_normal(n) for _ in range(4))
        d1, v1 = s.advance(h, d, v, a, a1)
        np.testing.assert_allclose(np.concatenate(s.retreat(h, d1, v1, a, a1)), np.concatenate([d, v]), atol=1e-12)
        cd, ck = s.iteration_weights(h)
        S = M + cd * (al * M + be * K) + ck * K
        f = rng.standard_normal(n)
        pred = s.carried_predict(h, (M @ v, K @ v, K @ d, M @ a, K @ a))
        rhs = s.carried_rhs(f, al, be, pred)
        ds, vs = s.predict(h, d, v, a)
        np.testing.assert_allclose(rhs, f - (al * M + be * K) @ vs - K @ ds, atol=1e-10)
        x = np.linalg.solve(S, rhs)
        prods = s.carried_correct(h, al, be, rhs, pred, M @ x)
        dn, vn = s.correct(h, ds, vs, x)
        for got, want in zip(prods, (M @ vn, K @ vn, K @ dn, M @ x, K @ x)):
            np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)


def test_solver_strategy_passed_as_object(arm_model):
    """Any object with factorize() is a solver: the GIL-free CHOLMOD path through the same protocol."""
    assert isinstance(sj.SparseSolver(), sj.Solver)
    if not sj.NoGilSolver.available():
        pytest.skip("CHOLMOD shared library not found")
    K = arm_model.stiffness(np.zeros(arm_model.n), arm_model.robot.material)
    b = np.ones(arm_model.n)
    x1 = sj.factorize(K, sj.NoGilSolver()).solve(b)
    x2 = sj.factorize(K).solve(b)
    np.testing.assert_allclose(x1, x2, rtol=1e-9, atol=1e-12 * np.abs(x2).max())
    X = sj.NoGilSolver().factorize(K).solve_rows(np.stack([b, 2 * b]))
    # two right-hand sides take another BLAS path: compare at the backward-error level (both solves are exact to
    # round-off) and to the forward error cond(K) eps allows (K's ~1e8: 3.5e-8 measured)
    K1 = float(abs(K).sum(axis=0).max())  # ||K||_1
    for x, rhs in zip(X, (b, 2 * b)):  # normwise backward error (Rigal-Gaches) at round-off
        assert np.linalg.norm(K @ x - rhs, 1) <= 1e-12 * (K1 * np.linalg.norm(x, 1) + np.linalg.norm(rhs, 1))
    np.testing.assert_allclose(X, np.stack([x2, 2 * x2]), rtol=1e-6, atol=1e-9 * np.abs(x2).max())


def test_sparse_solver_keeps_one_symbolic_analysis_per_pattern():
    """One SparseSolver through matrices of several sparsity patterns (the scheduled family's K, P_e, R, ...): each
    pattern is analysed once and every solve is right, also for two patterns of the same shape and nnz."""
    import scipy.sparse as sp

    if not sj.linalg.HAVE_CHOLMOD:
        pytest.skip("CHOLMOD not installed")
    n = 60
    lap = sp.diags([-np.ones(n - 1), 4 * np.ones(n), -np.ones(n - 1)], [-1, 0, 1], format="csc")
    far = lap + sp.csc_matrix(([-1.0, -1.0], ([0, n - 1], [n - 1, 0])), shape=(n, n))  # periodic: other pattern
    near = lap + sp.csc_matrix(([-1.0, -1.0], ([0, 2], [2, 0])), shape=(n, n))  # same shape and nnz as far
    assert far.nnz == near.nnz
    s = sj.SparseSolver(max_patterns=2)
    b = np.arange(1.0, n + 1)
    for A in (lap, far, near, far, lap):
        x = s.factorize(A, positive_definite=True).solve(b)
        np.testing.assert_allclose(A @ x, b, rtol=1e-12, atol=1e-12)
    assert len(s._symbolic) == 2  # the last two patterns (lap, far); near was evicted


def test_snapshots_imported_after_jax_use_the_devices_asked_for(tmp_path):
    """Two CPU devices requested in the environment (XLA_FLAGS + PJRT_NPROC, as documented), JAX used first, then
    softjax.snapshots imported: the job runs on both devices."""
    code = ("import jax, jax.numpy as jnp; jnp.ones(3).block_until_ready()\n"
            "import softjax as sj, softjax.snapshots as sn\n"
            "m = sj.FEModel.from_robot(sj.load_robot(%r))\n"
            "p = sn.generate_snapshots(m, 'single', amplitude=20e3, duration=0.04, dt=0.01, out=%r, batch_size=4, "
            "progress=False)\n"
            "f = sn.SnapshotFile(p); print('devices', f.f.attrs['devices'], f.complete)"
            % (str(ROOT / "meshes" / "arm_coarse.toml"), str(tmp_path / "s.h5")))
    r = _python(code, XLA_FLAGS="--xla_force_host_platform_device_count=2", PJRT_NPROC="3")
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.split()[-2:] == ["2", "True"], r.stdout


def test_configure_devices_explicitly():
    r = _python("import softjax as sj; n = sj.configure(host_devices=2)\n"
                "import jax, os; print(len(jax.devices('cpu')), os.environ.get('PJRT_NPROC'))\n"
                "try:\n    sj.configure(host_devices=3)\nexcept sj.SoftjaxError as e:\n    print('late:', e)")
    assert r.returncode == 0, r.stderr[-2000:]
    lines = r.stdout.splitlines()
    assert lines[0].split()[0] == "2"
    assert lines[1].startswith("late:") and "before any JAX computation" in lines[1]
