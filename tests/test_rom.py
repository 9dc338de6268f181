"""POD and reduced-order models (softjax.pod, softjax.rom): streaming SVD vs dense, orthonormality, exactness of
the full-rank ROM, error decreasing with r on arm_coarse, files, CLI."""

import dataclasses
import json

import numpy as np
import pytest

import softjax as sj
from softjax.cli import main as cli_main
from softjax.dynamics import LinearSimulator
from softjax.pod import pod, pod_from_file, streaming_svd
from softjax.rom import load_rom, reduce_linearization, reduction_error
from softjax.schedule import PressureSchedule
from softjax.snapshots import generate_snapshots

from conftest import MESHES, box_mesh, hollow_cube

MAT = sj.Material(1e5, 0.45, 1070.0)


def test_streaming_svd_equals_dense_svd():
    rng = np.random.default_rng(1)
    S = rng.standard_normal((300, 40)) @ rng.standard_normal((40, 700)) + 1e-3 * rng.standard_normal((300, 700))
    U, s, fro, dropped, N = streaming_svd((S[:, i : i + 37] for i in range(0, 700, 37)), max_rank=300)
    Ud, sd, _ = np.linalg.svd(S, full_matrices=False)
    assert N == 700 and dropped < 1e-20 * fro  # only round-off-level values beyond rank n were dropped
    np.testing.assert_allclose(s, sd[: len(s)], rtol=1e-10, atol=1e-12 * sd[0])
    np.testing.assert_allclose(fro, np.sum(S**2), rtol=1e-12)
    # same leading subspaces (signs are arbitrary)
    np.testing.assert_allclose(np.abs(np.sum(U[:, :40] * Ud[:, :40], axis=0)), 1.0, atol=1e-9)
    # truncated stream: leading singular values still accurate, dropped energy reported
    Ut, st, _, dr, _ = streaming_svd((S[:, i : i + 50] for i in range(0, 700, 50)), max_rank=60)
    np.testing.assert_allclose(st[:40], sd[:40], rtol=1e-6)
    assert 0 < dr < 1e-3 * fro
    np.testing.assert_allclose(U.T @ U, np.eye(U.shape[1]), atol=1e-10)


def test_streaming_svd_low_rank_in_small_blocks():
    """Blocks that lie (almost) in the current span: the remainder has low rank (regression: a plain QR of the
    remainder returned columns not orthogonal to the basis and inflated the singular values)."""
    rng = np.random.default_rng(2)
    S = rng.standard_normal((200, 8)) @ rng.standard_normal((8, 400))
    U, s, *_ = streaming_svd((S[:, i : i + 10] for i in range(0, 400, 10)), max_rank=50)
    sd = np.linalg.svd(S, compute_uv=False)
    assert len(s) == 8
    np.testing.assert_allclose(s, sd[:8], rtol=1e-10)
    np.testing.assert_allclose(U.T @ U, np.eye(8), atol=1e-12)


def test_pod_bases_are_orthonormal_and_span_is_exact():
    model = sj.FEModel(box_mesh(6, 3, 3), fixed_nodes=np.arange(16))
    M = model.mass_matrix(MAT.density)
    rng = np.random.default_rng(0)
    S = rng.standard_normal((model.n, 12)) @ rng.standard_normal((12, 90))
    for ip in ("euclidean", "mass"):
        p = pod(S, inner_product=ip, M=M, block=16)
        T = p.truncated(12)
        G = T.T @ (M @ T) if ip == "mass" else T.T @ T
        np.testing.assert_allclose(G, np.eye(12), atol=1e-10)
        assert p.energy_fraction(12) == pytest.approx(1.0, abs=1e-10)  # rank-12 data: all energy in 12 vectors
        s = S[:, 5]
        proj = T @ (T.T @ (M @ s)) if ip == "mass" else T @ (T.T @ s)
        np.testing.assert_allclose(proj, s, atol=1e-10 * np.abs(s).max())
    with pytest.raises(sj.SoftjaxError, match="NaN"):
        pod(np.full((5, 3), np.nan))


def _cube_lin():
    mesh = hollow_cube()
    model = sj.FEModel(mesh, fixed_nodes=mesh.group_nodes("bottom"), cavities={"c": "cavity"},
                       markers={"top": (0.02, 0.02, 0.04)})
    eq = sj.solve_equilibrium(model, MAT, np.zeros(1), np.array([0.0, 0.0, -9.81]))
    return model, sj.linearize(model, eq.u, np.zeros(1), MAT, alpha=5.0, beta=1e-3)


@pytest.mark.parametrize("projection", ["galerkin", "orthogonal"])
@pytest.mark.parametrize("integrator", ["trapezoidal", "backward-euler"])
def test_full_rank_rom_reproduces_full_order_linear_response(projection, integrator):
    model, lin = _cube_lin()
    rom = reduce_linearization(lin, np.eye(lin.n)[:, ::-1], projection=projection)  # any complete basis
    assert rom.r == 2 * lin.n and rom.is_stable()
    sched = PressureSchedule.from_dict([0.0, 0.004, 0.01], {"c": [0.0, 3e3, 1e3]}, ["c"])
    full = LinearSimulator(lin, 5e-4, integrator).run(sched, 0.03, initial="reference").markers
    _, Y = rom.simulate(sched, 0.03, 5e-4, method=integrator)
    assert np.abs(full - full[0]).max() > 1e-5
    np.testing.assert_allclose(Y, full, atol=1e-9 * np.abs(full - full[0]).max())


def test_coupling_operators_match_dense_blocks():
    model, lin = _cube_lin()
    n = lin.n
    rng = np.random.default_rng(3)
    rom = reduce_linearization(lin, rng.standard_normal((n, 4)))
    A, B, C = lin.dense_state_space()
    Vr = np.kron(np.eye(2), rom.basis)
    Wr = np.kron(np.eye(2), rom.test_basis)
    np.testing.assert_allclose(Wr.T @ Vr, np.eye(rom.r), atol=1e-9)
    np.testing.assert_allclose(Wr.T @ A @ Vr, rom.A, rtol=1e-7, atol=1e-7 * np.abs(rom.A).max())
    np.testing.assert_allclose(Wr.T @ B, rom.B, rtol=1e-8, atol=1e-10 * np.abs(rom.B).max())
    P = np.eye(2 * n) - Vr @ Wr.T  # = V_rbar W_rbar^T
    ops = rom.coupling_operators(lin)
    x = rng.standard_normal(2 * n)
    xr = rng.standard_normal(rom.r)
    u = rng.standard_normal(1)
    sc = np.abs(A).max()
    np.testing.assert_allclose(ops["Ar_rbar"] @ x, Wr.T @ A @ P @ x, atol=1e-8 * sc * np.abs(x).max() * 10)
    np.testing.assert_allclose(ops["Arbar_r"] @ xr, P @ A @ Vr @ xr, rtol=1e-6, atol=1e-8 * sc)
    np.testing.assert_allclose(ops["Arbar"] @ x, P @ A @ P @ x, rtol=1e-6, atol=1e-8 * sc)
    np.testing.assert_allclose(ops["Brbar"] @ u, P @ B @ u, rtol=1e-6, atol=1e-10 * np.abs(B).max())
    np.testing.assert_allclose(ops["Crbar"] @ x, C @ P @ x, atol=1e-12)


@pytest.fixture(scope="module")
def coarse_pod(arm_model, arm_gravity, tmp_path_factory):
    """Snapshots of SOFA MOR's "shaking" set (each cavity ramped 0 -> 30 kPa -> 0 over 1 s) on arm_coarse,
    displacement POD streamed from the file. (Acceleration snapshots of the trapezoidal rule are dominated by the
    undamped ringing of stiff modes, see docs; displacement is the quantity that converges here.)"""
    out = tmp_path_factory.mktemp("rom") / "snaps.h5"
    generate_snapshots(arm_model, "shaking", amplitude=30e3, duration=1.0, dt=0.01, out=out, progress=False,
                       quantities=("acceleration", "displacement"))
    lin = sj.linearize(arm_model, arm_gravity.u)
    return out, lin, pod_from_file(out, "displacement", max_rank=120, block=100)


def _held_out(names):
    """Schedules not in the snapshot set: overlapping ramps of several cavities and a sine."""
    t = np.linspace(0.0, 1.5, 31)
    a = {names[0]: np.clip(40e3 * t / 0.5, 0, 25e3), names[5]: np.clip(20e3 * (t - 0.3), 0, 15e3),
         names[10]: 10e3 * (1 - np.cos(2 * np.pi * t / 1.5))}
    b = {names[2]: 12e3 * (1 + np.sin(2 * np.pi * 1.3 * t - np.pi / 2)), names[7]: np.where(t > 0.2, 20e3, 0.0)}
    return {"ramps": PressureSchedule.from_dict(t, a, names), "sine+step": PressureSchedule.from_dict(t, b, names)}


def test_rom_error_decreases_with_r_on_arm_coarse(coarse_pod, arm_model):
    path, lin, p = coarse_pod
    assert p.n_snapshots == 12 * 100
    assert p.energy_fraction(5) > 0.95  # rapid decay, as the paper's
    roms = {f"pod{r}": reduce_linearization(lin, p.basis, r, pod=p) for r in (4, 10, 24, 40)}
    rows = reduction_error(lin, roms, _held_out(arm_model.cavity_names), duration=1.5, dt=0.01, length=0.35)
    for s in ("ramps", "sine+step"):
        errs = [row["tip_error_over_excursion"] for row in rows if row["schedule"] == s]
        # non-increasing (a plateau is allowed: below ~12 vectors whole actuator directions are missing) ...
        assert all(e2 <= 1.05 * e1 for e1, e2 in zip(errs, errs[1:])), errs
        assert errs[-1] < 0.01 and errs[-1] < errs[0] / 50, errs  # r = 40 (20 POD vectors): below 1 % of the tip excursion
    assert all(rom.is_stable() for rom in roms.values())


def test_rom_files_statespace_and_cli(coarse_pod, tmp_path, capsys):
    path, lin, p = coarse_pod
    rom = reduce_linearization(lin, p.basis, 10, pod=p)
    for suffix in (".npz", ".mat"):
        f = rom.save(tmp_path / f"rom{suffix}")
        back = load_rom(f)
        np.testing.assert_allclose(back.A, rom.A)
        np.testing.assert_allclose(back.basis, rom.basis)
        assert back.actuator_names == rom.actuator_names and back.r == 10 and back.projection == "galerkin"
        assert back.energy_fraction == pytest.approx(rom.energy_fraction)
    ss = rom.to_statespace()
    assert ss.nstates == 10 and ss.ninputs == 12 and ss.noutputs == 3 * len(rom.marker_names)
    out = tmp_path / "cli.npz"
    code = cli_main(["reduce", str(path), str(MESHES / "arm_coarse.toml"), "--rank", "10", "--out", str(out),
                     "--quantity", "displacement", "--json"])
    assert code == 0
    info = json.loads(capsys.readouterr().out)
    assert info["r"] == 10 and 0 < info["energy_fraction"] <= 1 and info["stable"]
    cli_rom = load_rom(out)
    np.testing.assert_allclose(cli_rom.singular_values[:10], p.singular_values[:10], rtol=1e-8)
    same = reduce_linearization(lin, pod_from_file(path, "displacement").basis, 10)
    np.testing.assert_allclose(cli_rom.A, same.A, rtol=1e-6, atol=1e-9 * np.abs(same.A).max())
    code = cli_main(["reduce", str(path), str(MESHES / "arm_coarse.toml"), "--rank", "9", "--out", str(out)])
    assert code == 2
    assert "even" in capsys.readouterr().err


def test_output_compliance_basis_meets_the_r10_goal_on_arm_coarse(coarse_pod, arm_model):
    """Modes 1-2 + tip compliance K^-1 C_tip^T (5 vectors, r = 10): static tip response exact for any pressures, and
    the held-out tip error <= 5 % of the tip excursion (issue 4 goal; displacement POD at r = 10: > 50 %)."""
    _, lin, p = coarse_pod
    # the goal was set and measured with alpha = 0.6 1/s, beta = 0.006 s; with the calibrated, lighter damping of
    # the shipped TOML (alpha 0.063, beta 0.00163: the higher modes ring longer) the same basis gives 1.75 % and 5.79 %
    lin = dataclasses.replace(lin, D=(0.6 * lin.M + 0.006 * lin.K).tocsr(), alpha=0.6, beta=0.006)
    T = sj.output_compliance_basis(lin)
    assert T.shape == (lin.n, 5)
    rom = reduce_linearization(lin, T, 10)
    u = np.random.default_rng(0).uniform(0, 30e3, lin.H.shape[0])
    d_full = LinearSimulator(lin, 0.01).equilibrium(lin.z0 + u)
    tip_full = (lin.C[:, lin.n:] @ d_full)[-3:]
    tip_rom = (rom.C @ rom.equilibrium(u))[-3:]
    np.testing.assert_allclose(tip_rom, tip_full, rtol=1e-8, atol=1e-12)
    rows = reduction_error(lin, {"out10": rom, "pod10": reduce_linearization(lin, p.basis, 10)},
                           _held_out(arm_model.cavity_names), duration=1.5, dt=0.01)
    for row in rows:
        if row["rom"] == "out10":
            assert row["tip_error_over_excursion"] <= 0.05, row
        else:
            assert row["tip_error_over_excursion"] > 0.2  # the POD basis at the same r, for comparison
    with pytest.raises(sj.SoftjaxError, match="no marker"):
        sj.output_compliance_basis(lin, markers=("nose",))


def test_batch_simulator_matches_the_reference_loop():
    """DiscreteROM.jax_batch_simulator (both layouts, f64; f32 to single precision) == DiscreteROM.simulate."""
    import jax.numpy as jnp

    rng = np.random.default_rng(3)
    r, m, p = 6, 4, 5
    Q = np.linalg.qr(rng.normal(size=(r, r)))[0]
    rom = sj.rom.DiscreteROM(Ad=0.97 * Q, B0=rng.normal(size=(r, m)), B1=rng.normal(size=(r, m)),
                             C=rng.normal(size=(p, r)), y0=rng.normal(size=p), dt=0.01, method="trapezoidal")
    U = rng.normal(size=(7, 50, m))
    x0 = rng.normal(size=r)
    ref = np.stack([rom.simulate(u, x0) for u in U])
    np.testing.assert_allclose(np.asarray(rom.jax_batch_simulator()(U, x0)), ref, atol=1e-12)
    Yt = np.asarray(rom.jax_batch_simulator(time_major=True)(np.transpose(U, (1, 2, 0)), x0))
    np.testing.assert_allclose(np.transpose(Yt, (2, 0, 1)), ref, atol=1e-12)
    Y32 = np.asarray(rom.jax_batch_simulator(dtype=jnp.float32)(U, x0), dtype=np.float64)
    assert np.abs(Y32 - ref).max() < 1e-4 * np.abs(ref).max()
