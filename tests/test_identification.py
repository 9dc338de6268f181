"""Identification package: recordings (C3D / CSV, units, gaps, errors), frame registration, time alignment,
identified TOML, and the fit of alpha, beta, E from synthetic recordings on arm_coarse."""

import json

import numpy as np
import pytest

import identification as idn
import softjax as sj
from softjax.cli import main as cli_main

from conftest import MESHES

TOML = MESHES / "arm_coarse.toml"


def _rec(F=50, k=4, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(F) / 120.0
    P = rng.uniform(-0.2, 0.2, (F, k, 3))
    P[5:9, 1] = np.nan
    return idn.MarkerRecording(t, P, [f"m{i}" for i in range(k)], "test")


def test_c3d_and_csv_roundtrip_in_mm_with_gaps(tmp_path):
    rec = _rec()
    for path in (rec.write_c3d(tmp_path / "r.c3d"), rec.write_csv(tmp_path / "r.csv")):
        back = idn.read_markers(path)  # CSV default units mm; C3D units from POINT:UNITS
        assert back.names == rec.names and back.units_in_file == "mm"
        np.testing.assert_allclose(back.times, rec.times, atol=1e-9)
        assert np.array_equal(np.isnan(back.positions), np.isnan(rec.positions))
        np.testing.assert_allclose(back.positions, rec.positions, atol=1e-7, equal_nan=True)  # float32 in C3D
    rec.write_csv(tmp_path / "m.csv", units="m")
    np.testing.assert_allclose(idn.read_markers(tmp_path / "m.csv", units="m").positions, rec.positions,
                               equal_nan=True)
    # wrong units: a CSV in mm read as metres is refused
    with pytest.raises(idn.RecordingError, match="wrong units"):
        idn.read_markers(tmp_path / "r.csv", units="m")


def test_bad_recordings_give_clear_errors(tmp_path):
    rec = _rec()
    with pytest.raises(idn.RecordingError, match=r"missing markers \['tip'\].*not in the robot \['m3'\]"):
        rec.select(["m0", "m1", "m2", "tip"])
    dead = _rec()
    dead.positions[:, 2] = np.nan
    dead.write_csv(tmp_path / "dead.csv")
    with pytest.raises(idn.RecordingError, match=r"never visible.*m2"):
        idn.read_markers(tmp_path / "dead.csv")
    back = _rec()
    back.times[10] = back.times[9]
    back.write_csv(tmp_path / "t.csv")
    with pytest.raises(idn.RecordingError, match="not strictly increasing at frame 10"):
        idn.read_markers(tmp_path / "t.csv")
    names = ["cavity_1", "cavity_2"]
    (tmp_path / "p.csv").write_text("time_s,cavity_1,cavity_9\n0,0,0\n1,10,0\n")
    with pytest.raises(idn.RecordingError, match=r"unknown actuators \['cavity_9'\]"):
        idn.read_pressures(tmp_path / "p.csv", names, units="kPa")
    (tmp_path / "n.csv").write_text("time_s,cavity_1\n0,0\n1,-3\n")
    with pytest.raises(idn.RecordingError, match="negative"):
        idn.read_pressures(tmp_path / "n.csv", names, units="kPa")
    (tmp_path / "k.csv").write_text("time_s,cavity_1\n0,0\n1,30\n")
    with pytest.raises(idn.RecordingError, match="kPa values read as Pa"):
        idn.read_pressures(tmp_path / "k.csv", names, units="Pa")
    z = idn.read_pressures(tmp_path / "k.csv", names, units="kPa")
    np.testing.assert_allclose(z.sample([0.5, 1.0]), [[0.0, 0.0], [30e3, 0.0]])  # zero-order hold, Pa
    with pytest.raises(idn.RecordingError, match="not found"):
        idn.read_markers(tmp_path / "none.c3d")


def test_kabsch_rotation_vector_and_offset_estimate():
    import jax

    rng = np.random.default_rng(4)
    w = np.radians([3.0, -2.0, 5.0])
    R = np.asarray(idn.rotation_matrix(w))
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-14)
    np.testing.assert_allclose(idn.rotation_vector(R), w, atol=1e-12)
    assert np.all(np.isfinite(jax.grad(lambda v: idn.rotation_matrix(v)[0, 1])(np.zeros(3))))
    P = rng.standard_normal((20, 3))
    Q = P @ R.T + np.array([0.01, -0.02, 0.005])
    R2, t2 = idn.kabsch(P, Q)
    np.testing.assert_allclose(R2, R, atol=1e-12)
    from identification.registration import _kabsch_np  # the offset search's NumPy twin

    for QQ in (Q, Q * np.array([1.0, 1.0, -1.0])):  # also a reflected cloud: still a proper rotation
        Rn, tn = _kabsch_np(P, QQ)
        Rj, tj = idn.kabsch(P, QQ)
        np.testing.assert_allclose(Rn, Rj, atol=1e-12)
        np.testing.assert_allclose(tn, tj, atol=1e-12)
        assert np.linalg.det(Rn) == pytest.approx(1.0)
    # time offset: a decaying oscillation sampled with a shift of 0.05 s, in a rotated frame
    dt = 0.002
    tt = np.arange(0, 3, dt)
    Y = np.stack([np.stack([0.3 * np.exp(-tt) * np.cos(7 * tt + j), 0.2 + 0 * tt, 0.01 * j + 0.02 * np.sin(5 * tt)],
                           1) for j in range(4)], 1)
    Y[:, :, 1] += np.arange(4)[None, :] * 0.05
    tm = np.arange(0, 2.5, 1 / 120)
    meas = np.stack([np.stack([np.interp(tm + 0.05, tt, Y[:, j, c]) for c in range(3)], 1) for j in range(4)], 1)
    meas = (meas - np.array([0.01, 0.0, -0.02])) @ R
    R3, t3, tau, rms, method = idn.estimate_frame_and_offset(tm, meas, Y, dt, max_offset=0.2)
    assert abs(tau - 0.05) <= 1 / 120 and rms < 1e-3 and "kabsch" in method
    np.testing.assert_allclose(R3, R, atol=2e-2)


def test_identified_toml_keeps_the_file_usable(tmp_path):
    out = idn.write_identified_toml(TOML, {"alpha": 1.25, "young_modulus": 5.1e5}, tmp_path / "sub" / "id.toml")
    r = sj.load_robot(out)
    assert r.rayleigh_alpha == 1.25 and r.young_modulus == 5.1e5
    assert r.rayleigh_beta == sj.load_robot(TOML).rayleigh_beta
    assert r.mesh_file.exists()


def _schedules(names):
    """Informative schedules (several cavities, multi-step): release from an actuated pose, steps to others."""
    t = np.array([0.0, 0.4, 1.2, 2.0, 2.6])
    a = sj.PressureSchedule.from_dict(t, {names[0]: [30e3, 0, 0, 20e3, 0], names[5]: [0, 0, 25e3, 0, 0],
                                          names[10]: [0, 30e3, 0, 0, 30e3]}, names)
    return a


TRUTH = {"alpha": 0.6, "beta": 0.006, "young_modulus": 4.5e5}


def _recording(arm_model):
    names = arm_model.cavity_names
    return idn.synthesize_recording(arm_model, _schedules(names), 3.2, frame_offset=(2, -1, 3, 5, -3, 10),
                                    time_offset=0.05, parameters=TRUTH, dt=2e-3)


START = {"alpha": 1.5, "beta": 0.015, "young_modulus": 9e5}


@pytest.fixture(scope="module")
def recording(arm_model):
    """Synthetic 3.2 s, 120 Hz recording: 0.2 mm noise, 2 % gaps, rotated and shifted frame, 0.05 s clock offset,
    pressure log at 50 Hz, simulated by the full-order trapezoidal model at 2 ms."""
    return _recording(arm_model)


@pytest.fixture(scope="module")
def coarse_fit(arm_model, recording):
    """Fit at the default dt = 10 ms (reduced linear model) from values off by 2.5x / 2x (~45 s on 2 cores)."""
    rec, log = recording
    return idn.fit_parameters(arm_model, [idn.Recording(rec, log, "multi-step")], initial=START, progress=False,
                              max_iter=80)


def test_fit_recovers_hidden_parameters_on_arm_coarse(coarse_fit):
    res = coarse_fit
    assert res.converged and res.simulator == "reduced"
    assert abs(res.values["young_modulus"] / TRUTH["young_modulus"] - 1) < 0.02
    f1 = res.frequency_mode1_hz
    zeta_true = float(sj.modal_damping_ratios([f1], TRUTH["alpha"], TRUTH["beta"])[0])
    assert abs(res.damping_ratio_mode1 / zeta_true - 1) < 0.05
    assert res.not_identifiable == ["alpha,beta"]  # a single multi-step recording: alpha and beta trade off
    assert abs(res.time_offsets[0] - 0.05) < 0.2 / 120  # within a fifth of a marker frame
    np.testing.assert_allclose(res.transforms[0]["rotation_deg"], [2, -1, 3], atol=0.25)
    np.testing.assert_allclose(res.transforms[0]["translation_m"], [5e-3, -3e-3, 10e-3], atol=0.2e-3)
    assert res.rmse_m < 0.36e-3  # the noise: sqrt(3) * 0.2 mm = 0.346 mm per marker
    # the reduced model's truncation (twice the modes) is far below the marker noise
    assert res.reduction_check_m < 0.02e-3
    assert len(res.rounds) >= 2  # the basis was rebuilt at the estimate at least once


def test_fit_standard_errors_cover_the_truth(coarse_fit):
    """Honest standard errors: |error| <= 3 sigma for every fitted parameter (the reduced model has no time-step
    bias; before, at dt = 20 ms with the trapezoidal full-order model, E was off by 6 sigma)."""
    for k in TRUTH:
        assert abs(coarse_fit.values[k] - TRUTH[k]) <= 3 * coarse_fit.std[k], (k, coarse_fit.values[k])


@pytest.mark.slow
def test_fitted_damping_does_not_depend_on_the_fit_time_step(arm_model, recording, coarse_fit):
    rec, log = recording
    fine = idn.fit_parameters(arm_model, [idn.Recording(rec, log, "multi-step")], initial=START, dt=0.0025,
                              progress=False, max_iter=80)
    assert fine.converged
    assert abs(fine.damping_ratio_mode1 / coarse_fit.damping_ratio_mode1 - 1) < 0.03
    assert abs(fine.values["young_modulus"] / coarse_fit.values["young_modulus"] - 1) < 0.005


@pytest.mark.slow
def test_killed_fit_resumes_from_its_checkpoint(arm_model, recording, tmp_path):
    rec, log = recording
    kw = dict(initial=START, time_offset=0.05, progress=False)
    recs = [idn.Recording(rec, log, "multi-step")]
    full = idn.fit_parameters(arm_model, recs, max_iter=80, **kw)
    ck = tmp_path / "fit.ckpt"
    part = idn.fit_parameters(arm_model, recs, max_iter=4, checkpoint=ck, **kw)  # "killed" after 4 iterations
    assert ck.exists() and part.iterations == 4 and not part.converged
    resumed = idn.fit_parameters(arm_model, recs, max_iter=80, checkpoint=ck, **kw)
    assert resumed.history[:4] == part.history[:4] and abs(resumed.iterations - full.iterations) <= 3
    for k in TRUTH:
        assert abs(resumed.values[k] / full.values[k] - 1) < 1e-5


def test_identified_toml_chain_to_a_certified_controller(tmp_path, arm_model, arm_gravity, capsys):
    """identify --out identified.toml -> linearize -> reduce -> synthesize: the controller is built on the identified
    linearization (its certificate uses the identified alpha, E)."""
    from softjax import control

    out = idn.write_identified_toml(TOML, {"alpha": 0.8, "beta": 0.005, "young_modulus": 5.0e5}, tmp_path / "id.toml")
    lin = sj.linearize(arm_model, arm_gravity.u)
    _, V = sj.lowest_modes(lin.K, lin.M, k=5)
    rom_path = sj.reduce_linearization(lin, V, 10).save(tmp_path / "rom.npz")
    assert cli_main(["synthesize", str(out), "--rom", str(rom_path), "--out", str(tmp_path / "c.npz"), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    ctrl = control.load_controller(tmp_path / "c.npz")
    assert ctrl.rom.alpha == pytest.approx(0.8) and ctrl.rom.beta == pytest.approx(0.005)
    assert info["certified_rate"] > 0 and info["certificate_margin"] > 0
    # the controller's ROM is the identified robot's model projected on the given basis (not the nominal ROM)
    rid = sj.load_robot(out)
    mid = sj.FEModel.from_robot(rid)
    lin_id = sj.linearize(mid, sj.solve_equilibrium(mid).u)
    np.testing.assert_allclose(ctrl.rom.A, sj.reduce_linearization(lin_id, V, 10).A, rtol=1e-6, atol=1e-8)
    assert not np.allclose(ctrl.rom.A, sj.reduce_linearization(lin, V, 10).A, rtol=1e-3)


def test_predicted_cramer_rao_sigma_matches_the_fit(arm_model, recording, coarse_fit):
    """identification.predicted_uncertainty (no recording: the schedule alone, all markers visible, frame and clock as
    nuisance), evaluated at the fitted values, predicts the standard errors the fit reports on the actual noisy
    recording (2 % gaps) within 10 % (measured: 3 %)."""
    rec, log = recording
    pred = idn.predicted_uncertainty(arm_model, _schedules(arm_model.cavity_names), 3.2,
                                     parameters={k: coarse_fit.values[k] for k in TRUTH},
                                     noise_m=2e-4, rate=120.0)
    for k in TRUTH:
        fit_rel = coarse_fit.std[k] / coarse_fit.values[k]
        assert pred["std"][k] == pytest.approx(fit_rel, rel=0.1), (k, pred["std"][k], fit_rel)
    assert pred["not_identifiable"] == ["alpha,beta"] and coarse_fit.not_identifiable == ["alpha,beta"]


@pytest.mark.slow
def test_designed_experiment_separates_alpha_and_beta(arm_model):
    """design-experiment on the shipped arm_coarse: the proposed schedule makes alpha and beta separately
    identifiable (|corr| < 0.95) where a plain step schedule of the same length does not, with smaller sigma."""
    d = idn.design_experiment(arm_model, 4.0)
    assert not d.predicted["not_identifiable"] and abs(d.predicted["correlation"]["alpha,beta"]) < 0.9  # the margin
    assert abs(d.baseline["correlation"]["alpha,beta"]) > 0.95
    assert d.predicted["std"]["alpha"] < 0.5 * d.baseline["std"]["alpha"]
    assert d.predicted["std"]["beta"] < 0.5 * d.baseline["std"]["beta"]
    assert np.all(d.schedule.values >= 0) and np.all(d.schedule.values <= 0.1 * arm_model.robot.max_pressures + 1e-9)


def test_fit_input_errors_are_one_line_and_early(arm_model):
    """Bad inputs name the recording and the problem before any simulation: markers of another robot, a pressure log
    that ends before the markers do, a recording where no marker is ever visible."""
    import time

    names = arm_model.cavity_names
    t = np.arange(0, 2.0, 1 / 120)
    P = np.tile(np.asarray(arm_model.marker_rest)[None], (t.size, 1, 1))
    good = idn.MarkerRecording(t, P, list(arm_model.marker_names), "good")
    log = sj.PressureSchedule.from_dict([0.0, 2.1], {names[0]: [0.0, 1e4]}, names)
    short = sj.PressureSchedule.from_dict([0.0, 1.0], {names[0]: [0.0, 1e4]}, names)
    other = idn.MarkerRecording(t, P, ["a", "b", "c", "d"], "other robot")
    dark = idn.MarkerRecording(t, np.full_like(P, np.nan), list(arm_model.marker_names), "dark")
    cases = [([idn.Recording(other, log, "other robot")], "missing markers"),
             ([idn.Recording(good, short, "short log")], r"short log: the pressure log \(0-1 s\) does not cover"),
             ([idn.Recording(dark, log, "dark")], "dark: no marker is visible")]
    for recs, msg in cases:
        t0 = time.perf_counter()
        with pytest.raises(sj.SoftjaxError, match=msg) as ei:
            idn.fit_parameters(arm_model, recs, time_offset=0.0, progress=False)
        assert "\n" not in str(ei.value) and time.perf_counter() - t0 < 2.0


@pytest.mark.slow
def test_several_recordings_in_one_fit(arm_model):
    """Two sessions (different schedules, mocap frames and clock offsets) fitted together: shared E, alpha, beta, a
    frame and an offset per recording, one covariance; each session's frame and offset recovered."""
    names = arm_model.cavity_names
    s1 = sj.PressureSchedule.from_dict([0.0, 0.4, 1.4], {names[0]: [30e3, 0, 20e3], names[10]: [0, 25e3, 0]}, names)
    s2 = sj.PressureSchedule.from_dict([0.0, 0.5, 1.5], {names[5]: [0, 30e3, 0], names[2]: [20e3, 0, 30e3]}, names)
    geo = [((2, -1, 3, 5, -3, 10), 0.05), ((-1, 2, 0.5, -4, 6, 2), 0.12)]
    recs = []
    for k, (s, (frame, off)) in enumerate(zip((s1, s2), geo)):
        rec, log = idn.synthesize_recording(arm_model, s, 2.5, frame_offset=frame, time_offset=off, parameters=TRUTH,
                                            dt=2e-3, seed=k)
        recs.append(idn.Recording(rec, log, f"session {k + 1}"))
    res = idn.fit_parameters(arm_model, recs, initial=START, progress=False, max_iter=80)
    assert res.converged
    for k in TRUTH:
        assert abs(res.values[k] - TRUTH[k]) <= 3 * res.std[k], (k, res.values[k], res.std[k])
    assert abs(res.values["young_modulus"] / TRUTH["young_modulus"] - 1) < 0.02
    for (frame, off), T, tau in zip(geo, res.transforms, res.time_offsets):
        assert abs(tau - off) < 0.2 / 120
        np.testing.assert_allclose(T["rotation_deg"], frame[:3], atol=0.3)
        np.testing.assert_allclose(T["translation_m"], np.asarray(frame[3:]) * 1e-3, atol=0.3e-3)
