"""``softjax reproduce``: the paper's method end to end on the shipped arm, with a report.

Stages (paper sections): statics (§II.A, Fig. 3) -> linearization and modes (eq. 9) -> snapshots (nonlinear model,
single-cavity steps, velocity) -> POD and the ROM r = 10 (eqs. 13-16, 12), plus the ROM on the 5 lowest modes used
by the controller -> controller + observer with the full-order certificate (eqs. 17-20) -> closed-loop experiments
on the full-order nonlinear plant: to rest, to curled, circle (Figs. 7-9, Table I) -> identification demo: a
synthetic recording of an arm with hidden parameters, fit of beta and E (alpha held), the
controller re-synthesized from the identified linearization and the closed loop on that arm again.

Every stage caches its result under ``DIR/.cache`` keyed by a content hash of its inputs (robot TOML, mesh, the
stage's settings, the upstream stages' keys and the softjax source): a second run skips finished stages; a run that
was killed resumes at the stage it was in. Writes ``DIR/metrics.json`` (every number), ``DIR/index.md`` (tables and
figures), PNG figures and VTU series of the closed-loop runs (``DIR/vtu/<task>/series.pvd``, ParaView).
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import time
from pathlib import Path

import numpy as np

from .errors import SoftjaxError

__all__ = ["shipped_robot_path", "reproduce", "StageCache"]

PAPER_TABLE1 = {"to_rest": {"itae_open": 691.52, "itae_closed": 224.56, "itae_pct": 67.53, "ts_open": 6.53,
                            "ts_closed": 2.7, "ts_pct": 58.65},
                "to_curled": {"itae_open": 242.19, "itae_closed": 209.24, "itae_pct": 13.61, "ts_open": 3.52,
                              "ts_closed": 1.6, "ts_pct": 54.55}}
PAPER_CIRCLE_MAX_ERROR_M = 0.01175
# the "real arm" of the identification demo (hidden from the fit): stiffer and more damped than the nominal TOML
# alpha stays at the nominal value (one multi-step recording cannot separate alpha from beta: issue 6)
HIDDEN = {"alpha": 0.6, "beta": 0.0045, "young_modulus": 5.4e5}
FITTED = ("beta", "young_modulus")


def shipped_robot_path(mesh: str = "coarse") -> Path:
    """Path of ``meshes/arm_<mesh>.toml`` (repo checkout, or $SOFTJAX_MESHES)."""
    candidates = []
    if os.environ.get("SOFTJAX_MESHES"):
        candidates.append(Path(os.environ["SOFTJAX_MESHES"]))
    candidates.append(Path(__file__).resolve().parents[1] / "meshes")
    for d in candidates:
        p = d / f"arm_{mesh}.toml"
        if p.is_file():
            return p
    raise SoftjaxError(f"shipped arm_{mesh}.toml not found in {', '.join(map(str, candidates))}; set SOFTJAX_MESHES")


def _source_hash() -> str:
    h = hashlib.sha256()
    for pkg in (Path(__file__).resolve().parent, Path(__file__).resolve().parents[1] / "identification"):
        for p in sorted(pkg.glob("*.py")):
            h.update(p.name.encode())
            h.update(p.read_bytes())
    return h.hexdigest()[:16]


class StageCache:
    """Content-addressed stage results: ``run(name, settings, fn, deps)`` returns the cached result of fn()."""

    def __init__(self, directory: Path, base: str):
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.base = base
        self.keys: dict = {}
        self.timings: dict = {}
        self.cached: dict = {}

    def key(self, name, settings, deps=()):
        h = hashlib.sha256(json.dumps([self.base, name, settings, [self.keys[d] for d in deps]], sort_keys=True,
                                      default=str).encode())
        return h.hexdigest()[:20]

    def run(self, name, settings, fn, deps=()):
        k = self.key(name, settings, deps)
        self.keys[name] = k
        path = self.dir / f"{name}-{k}.pkl"
        t = time.perf_counter()
        if path.exists():
            try:
                with path.open("rb") as f:
                    res, seconds = pickle.load(f)
                self.timings[name] = seconds  # the time the stage took when it was computed
                self.cached[name] = True
                print(f"[{time.strftime('%H:%M:%S')}] {name}: cached ({path.name})", flush=True)
                return res
            except Exception:  # noqa: BLE001 — a truncated file from a killed run: recompute
                path.unlink(missing_ok=True)
        print(f"[{time.strftime('%H:%M:%S')}] {name} ...", flush=True)
        res = fn()
        seconds = time.perf_counter() - t
        tmp = path.with_suffix(".tmp")
        with tmp.open("wb") as f:
            pickle.dump((res, seconds), f, protocol=pickle.HIGHEST_PROTOCOL)
        tmp.replace(path)  # atomic: a killed run leaves no half-written result
        self.timings[name] = seconds
        self.cached[name] = False
        print(f"  {name}: {self.timings[name]:.1f} s", flush=True)
        return res


# ----------------------------------------------------------------------------------------------- figures
def _render_arm(model, states, path, titles, scale: float = 10.0):
    """3D pictures of the arm (outer surface translucent, cavities coloured) for displacement vectors, the
    displacement magnified ``scale`` times."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    faces = model.mesh.boundary_faces()
    cav = {tuple(sorted(f)) for tris in model.cavity_triangles.values() for f in np.asarray(tris)}
    is_cav = np.array([tuple(sorted(f)) in cav for f in faces])
    fig = plt.figure(figsize=(4.5 * len(states), 7.5))
    X0 = np.asarray(model.mesh.points)
    colors = plt.cm.tab20(np.linspace(0, 1, max(len(model.cavity_triangles), 1)))
    for i, (u, title) in enumerate(zip(states, titles)):
        ax = fig.add_subplot(1, len(states), i + 1, projection="3d")
        full = np.asarray(model.full_displacement(u))
        X = X0 + scale * full
        outer = faces[~is_cav]
        ax.add_collection3d(Poly3DCollection(X[outer] * 1e3, facecolor=(0.75, 0.78, 0.85, 0.12),
                                             edgecolor=(0.3, 0.3, 0.4, 0.06), linewidths=0.2))
        for j, tris in enumerate(model.cavity_triangles.values()):
            ax.add_collection3d(Poly3DCollection(X[np.asarray(tris)] * 1e3, facecolor=colors[j], edgecolor="none",
                                                 alpha=0.9))
        mk0 = np.asarray(model.marker_rest)
        mk = (mk0 + scale * (np.asarray(model.marker_positions(u)) - mk0)) * 1e3
        ax.scatter(mk[:, 0], mk[:, 1], mk[:, 2], color="k", s=12)
        lo, hi = X0.min(0) * 1e3, X0.max(0) * 1e3
        w = 0.5 * (hi[2] - lo[2]) * 0.45
        ax.set_xlim(-w, w)
        ax.set_ylim(-w, w)
        ax.set_zlim(lo[2] - 5, hi[2] + 5)
        ax.set_box_aspect((2 * w, 2 * w, hi[2] - lo[2] + 10))
        ax.set_xlabel("x [mm]")
        ax.set_ylabel("y [mm]")
        ax.set_zlabel("z [mm]")
        ax.set_title(title + f"\n(displacement x{scale:g})", fontsize=8, wrap=True)
        ax.view_init(elev=12, azim=-60)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_open_loop(results, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, len(results), figsize=(6 * len(results), 3.8), squeeze=False)
    for a, (name, res) in zip(ax[0], results.items()):
        o = res.reference[0]
        for j, c in enumerate("xyz"):
            a.plot(res.times, (res.open_tip[:, j] - o[j]) * 1e3, label=c)
        a.set_title(f"open loop, {name} (nonlinear full order)")
        a.set_xlabel("time [s]")
        a.set_ylabel("tip position - target [mm]")
        a.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_circle(res, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    c = res.reference[0]
    fig, ax = plt.subplots(1, 2, figsize=(11, 4.8))
    ax[0].plot((res.reference[:, 0] - c[0]) * 1e3, (res.reference[:, 1] - c[1]) * 1e3, "r-", label="reference")
    ax[0].plot((res.open_tip[:, 0] - c[0]) * 1e3, (res.open_tip[:, 1] - c[1]) * 1e3, "--", color="gray",
               label="open loop (feedforward)")
    ax[0].plot((res.closed_tip[:, 0] - c[0]) * 1e3, (res.closed_tip[:, 1] - c[1]) * 1e3, "b-", lw=1,
               label="closed loop")
    ax[0].set_aspect("equal")
    ax[0].set_xlabel("x [mm] (0: rest)")
    ax[0].set_ylabel("y [mm]")
    ax[0].legend(fontsize=8)
    ax[1].plot(res.times, np.linalg.norm(res.open_tip - res.reference, axis=1) * 1e3, "--", label="open loop")
    ax[1].plot(res.times, np.linalg.norm(res.closed_tip - res.reference, axis=1) * 1e3, label="closed loop")
    ax[1].set_xlabel("time [s]")
    ax[1].set_ylabel("tip error [mm]")
    ax[1].legend()
    fig.suptitle("circle tracking, nonlinear full-order plant (Fig. 9)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_singular_values(sv, k, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sv = np.asarray(sv)
    e = np.cumsum(sv**2) / np.sum(sv**2)
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.8))
    ax[0].semilogy(np.arange(1, len(sv) + 1), sv / sv[0], "o-", ms=3)
    ax[0].axvline(k, color="r", lw=0.8)
    ax[0].set_xlabel("index")
    ax[0].set_ylabel("singular value / first")
    ax[1].plot(np.arange(1, len(sv) + 1), 100 * e, "o-", ms=3)
    ax[1].axvline(k, color="r", lw=0.8, label=f"{k} vectors (r = {2 * k})")
    ax[1].set_xlabel("POD vectors")
    ax[1].set_ylabel("captured energy sum sigma^2 [%]")
    ax[1].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ----------------------------------------------------------------------------------------------- pipeline
def _settings(mesh):
    """Experiment settings (the same for both meshes; part of every stage's cache key)."""
    return dict(pose_duration=8.0, circle_period=4.0, circle_periods=2, snapshot_dt=0.01, snapshot_stride=2,
                id_duration=3.0, id_dt=0.01, id_max_iter=60, vtu_stride=25)


def reproduce(mesh: str = "coarse", out: Path = Path("report"), *, stages: str = "all") -> dict:
    """Run the pipeline (module docstring) on ``meshes/arm_<mesh>.toml``; returns the metrics dict."""
    from . import control as C
    from . import experiments as X
    from .equilibrium import solve_equilibrium
    from .fem import FEModel, Material
    from .io import write_vtu, write_vtu_series
    from .linearize import linearize
    from .modes import lowest_modes, modal_damping_ratios
    from .pod import pod_from_file
    from .robot import load_robot
    from .rom import reduce_linearization
    from .snapshots import generate_snapshots

    t_all = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    toml = shipped_robot_path(mesh)
    robot = load_robot(toml)
    h = hashlib.sha256(toml.read_bytes() + Path(robot.mesh_file).read_bytes()).hexdigest()[:16]
    cache = StageCache(out / ".cache", f"{h}-{_source_hash()}")
    S = _settings(mesh)
    model = FEModel.from_robot(robot)
    mat = Material(robot.young_modulus, robot.poisson_ratio, robot.density)
    zmax = robot.max_pressures
    print(f"arm_{mesh}: {model.mesh.n_nodes} nodes, {model.mesh.n_tets} tets, {model.n} free DOFs, {model.m} "
          f"cavities, mass {model.total_mass(robot.density) * 1e3:.1f} g", flush=True)

    # ---- statics (Fig. 3)
    def statics():
        eq = solve_equilibrium(model)
        markers = np.asarray(model.marker_positions(eq.u))
        tip = model.marker_names.index("tip") if "tip" in model.marker_names else len(model.marker_names) - 1
        singles = {}
        for i, a in enumerate(robot.actuators):
            z = np.zeros(model.m)
            z[i] = a.max_pressure
            r = solve_equilibrium(model, None, z, u0=eq.u)
            d = np.asarray(model.marker_positions(r.u))[tip] - markers[tip]
            singles[a.name] = {"pressure_pa": a.max_pressure, "tip_displacement_m": d.tolist(),
                               "tip_displacement_norm_m": float(np.linalg.norm(d)), "iterations": r.iterations}
        return {"u": eq.u, "iterations": eq.iterations, "residual": eq.residual, "markers": markers, "tip": tip,
                "singles": singles}

    st = cache.run("statics", {}, statics)
    write_vtu(out / "equilibrium_gravity.vtu", model, st["u"], mat)

    # ---- linearization
    def linearization():
        lin = linearize(model, st["u"], np.zeros(model.m))
        f, _ = lowest_modes(lin.K, lin.M, 6)
        return {"lin": lin, "freqs": f}

    li = cache.run("linearization", {}, linearization, deps=("statics",))
    lin = li["lin"]
    lin.save(out / "lin.npz")
    freqs = li["freqs"]
    zeta = modal_damping_ratios(freqs, robot.rayleigh_alpha, robot.rayleigh_beta)

    # ---- snapshots (nonlinear single-cavity steps) and POD
    snap_settings = {"set": "single", "amplitude": 30e3, "duration": 1.0, "dt": S["snapshot_dt"],
                     "stride": S["snapshot_stride"], "quantity": "velocity"}

    def snapshots():
        path = out / ".cache" / f"snapshots-{cache.key('snapshots', snap_settings, ('statics',))}.h5"
        t = time.perf_counter()
        generate_snapshots(model, "single", amplitude=30e3, duration=1.0, dt=S["snapshot_dt"], out=path,
                           stride=S["snapshot_stride"], model="nonlinear", quantities=("velocity",),
                           progress=True, overwrite=True)
        return {"path": str(path), "seconds": time.perf_counter() - t}

    sn = cache.run("snapshots", snap_settings, snapshots, deps=("statics",))

    def reduction():
        p = pod_from_file(sn["path"], "velocity", max_rank=60, block=200)
        rom_pod = reduce_linearization(lin, p.basis, 10, pod=p)
        _, V = lowest_modes(lin.K, lin.M, 5)
        rom_modal = reduce_linearization(lin, V, 10)
        return {"rom": rom_modal, "rom_pod": rom_pod, "singular_values": p.singular_values,
                "energy_5": p.energy_fraction(5), "sigma_5": p.sigma_fraction(5), "n_snapshots": p.n_snapshots,
                "pod_rom_hz": np.sort(np.abs(rom_pod.eigenvalues().imag))[::2] / (2 * np.pi)}

    red = cache.run("reduction", {"r": 10, "quantity": "velocity"}, reduction, deps=("snapshots", "linearization"))
    rom = red["rom"]
    rom.save(out / "rom.npz")
    red["rom_pod"].save(out / "rom_pod.npz")
    _plot_singular_values(red["singular_values"][:40], 5, out / "pod_singular_values.png")

    # ---- control synthesis (modal ROM: an invariant subspace, see the report; and the POD ROM for comparison)
    def synthesis():
        ctrl = C.synthesize(lin, rom, z_max=zmax)
        ev = C.closed_loop_rightmost(lin, rom, ctrl.L, k=12)
        zs = C.sampled_closed_loop_eigenvalues(lin, ctrl, k=12)
        ctrl_pod = C.synthesize(lin, red["rom_pod"], z_max=zmax)
        pod_runs = {t: X.run_experiment(lin, ctrl_pod, t, "linear", duration=S["pose_duration"]).metrics
                    for t in ("to-rest", "to-curled")}
        modal_runs = {t: X.run_experiment(lin, ctrl, t, "linear", duration=S["pose_duration"]).metrics
                      for t in ("to-rest", "to-curled")}
        return {"ctrl": ctrl, "rightmost": ev, "sampled": zs, "pod_info": dict(ctrl_pod.info), "pod_linear": pod_runs,
                "modal_linear": modal_runs}

    sy = cache.run("synthesis", {"dt": 0.01}, synthesis, deps=("reduction",))
    ctrl = sy["ctrl"]
    ctrl.save(out / "ctrl.npz")

    # ---- closed-loop experiments (nonlinear full-order plant)
    def experiment(task):
        def fn():
            res = X.run_experiment(lin, ctrl, task, "nonlinear", model=model, material=mat,
                                   duration=S["pose_duration"] if task != "circle" else None,
                                   period=S["circle_period"], periods=S["circle_periods"], progress=True,
                                   keep_states=S["vtu_stride"])
            write_vtu_series(out / "vtu" / task, model, res.closed_trajectory, mat)
            res.closed_trajectory = None
            return res
        return fn

    exps = {}
    for task in ("to-rest", "to-curled", "circle"):
        exps[task] = cache.run(f"experiment_{task}", {k: S[k] for k in ("pose_duration", "circle_period",
                                                                       "circle_periods")},
                               experiment(task), deps=("synthesis",))
    X.plot_experiment(exps["to-rest"], out / "fig7_to_rest.png", title="to rest (Fig. 7), nonlinear full-order plant")
    X.plot_experiment(exps["to-curled"], out / "fig8_to_curled.png",
                      title="to curled (Fig. 8), nonlinear full-order plant")
    _plot_circle(exps["circle"], out / "fig9_circle.png")
    _plot_open_loop({"to rest": exps["to-rest"], "to curled": exps["to-curled"]}, out / "fig4_5_open_loop.png")
    zc = np.asarray(exps["to-rest"].metrics["z_curled_pa"])
    u_curled = solve_equilibrium(model, None, zc, u0=st["u"]).u
    _render_arm(model, [st["u"], u_curled], out / "fig3_arm.png",
                ["rest under gravity", "curled pose (inverse statics):\n" + ", ".join(
                    f"{n.replace('cavity_', 'c')} {p / 1e3:.0f}" for n, p in zip(model.cavity_names, zc) if p > 500)
                 + " kPa"])

    # ---- identification demo
    def identification():
        import identification as idn
        from .schedule import PressureSchedule

        names = model.cavity_names
        tt = np.array([0.0, 0.3, 1.2, 2.1])
        sched = PressureSchedule.from_dict(tt, {names[0]: [30e3, 0, 0, 20e3], names[5]: [0, 0, 25e3, 0],
                                                names[10]: [0, 30e3, 0, 0]}, names)
        rec, log = idn.synthesize_recording(model, sched, S["id_duration"], parameters=HIDDEN, dt=2e-3)
        fit = idn.fit_parameters(model, [idn.Recording(rec, log, "multi-step")], fit=list(FITTED), dt=S["id_dt"],
                                 frame="fixed", time_offset=0.0, max_iter=S["id_max_iter"], progress=True,
                                 checkpoint=out / ".cache" / "identification_checkpoint.pkl")
        idn.plot_fit(fit, out / "identification_fit.png")
        v = fit.values
        mat_id = Material(v.get("young_modulus", robot.young_modulus), robot.poisson_ratio, robot.density)
        lin_id = linearize(model, solve_equilibrium(model, mat_id).u, np.zeros(model.m), mat_id,
                           alpha=v.get("alpha"), beta=v.get("beta"))
        rom_id = reduce_linearization(lin_id, rom.basis, 10)
        ctrl_id = C.synthesize(lin_id, rom_id, z_max=zmax)
        # the "real arm": nonlinear model with the hidden parameters
        mat_h = Material(HIDDEN["young_modulus"], robot.poisson_ratio, robot.density)
        lin_h = linearize(model, solve_equilibrium(model, mat_h).u, np.zeros(model.m), mat_h,
                          alpha=HIDDEN["alpha"], beta=HIDDEN["beta"])
        runs = {}
        for label, c in (("nominal_controller", ctrl), ("identified_controller", ctrl_id)):
            r = X.run_experiment(lin_h, c, "to-rest", "nonlinear", model=model, material=mat_h,
                                 duration=S["pose_duration"], z_curled=zc)
            runs[label] = r
        X.plot_experiment(runs["identified_controller"], out / "identified_to_rest.png",
                          title="to rest on the 'real' arm (hidden parameters), controller from the identified model")
        fj = fit.to_json()
        return {"fit": fj, "hidden": HIDDEN, "nominal": {"alpha": robot.rayleigh_alpha, "beta": robot.rayleigh_beta,
                                                         "young_modulus": robot.young_modulus},
                "closed_loop": {k: r.metrics for k, r in runs.items()},
                "controller_identified": {k: v for k, v in ctrl_id.info.items() if isinstance(v, (int, float))}}

    idr = cache.run("identification", {"hidden": HIDDEN, "fitted": FITTED, **{k: S[k] for k in ("id_duration", "id_dt", "id_max_iter")}},
                    identification, deps=("reduction", "synthesis", "experiment_to-rest"))

    # ---- metrics and report
    table1 = {"to_rest": exps["to-rest"].metrics, "to_curled": exps["to-curled"].metrics}
    info = {k: v for k, v in ctrl.info.items() if isinstance(v, (int, float, bool))}
    metrics = {
        "mesh": {"name": mesh, "nodes": model.mesh.n_nodes, "tets": model.mesh.n_tets, "free_dofs": model.n},
        "mass_kg": model.total_mass(robot.density),
        "equilibrium_gravity": {"iterations": st["iterations"], "residual": st["residual"],
                                "markers": {n: p.tolist() for n, p in zip(model.marker_names, st["markers"])}},
        "single_cavity_max_pressure": st["singles"],
        "modes_hz": freqs.tolist(), "modal_damping_ratio": zeta.tolist(),
        "reduction": {"r": rom.r, "pod_vectors": rom.k, "n_snapshots": red["n_snapshots"],
                      "pod_rom_frequencies_hz": red["pod_rom_hz"].tolist(),
                      "energy_fraction": red["energy_5"], "sigma_fraction": red["sigma_5"],
                      "paper_sigma_fraction": 0.714, "singular_values": red["singular_values"][:40].tolist()},
        "controller": {**info, "rightmost_full_order_real": float(np.max(sy["rightmost"].real)),
                       "sampled_loop_max_abs_eig": float(np.max(np.abs(sy["sampled"])))},
        "table1": table1,
        "controller_pod": {k: v for k, v in sy["pod_info"].items() if isinstance(v, (int, float, bool))},
        "pod_linear": sy["pod_linear"], "modal_linear": sy["modal_linear"],
        "circle": {**exps["circle"].metrics, "paper_max_error_m": PAPER_CIRCLE_MAX_ERROR_M},
        "identification": idr,
        "paper_table1": PAPER_TABLE1,
        "timings_s": cache.timings, "cached": cache.cached, "total_s": time.perf_counter() - t_all,
    }
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1, default=float))
    (out / "index.md").write_text(_report(metrics, mesh))
    print(f"wrote {out}/index.md, {out}/metrics.json, figures, VTU series ({time.perf_counter() - t_all:.1f} s)")
    return metrics


def _fmt(x, f="{:.3g}"):
    return "—" if x is None else f.format(x)


def _report(m, mesh) -> str:
    t1, P = m["table1"], PAPER_TABLE1
    c = m["controller"]
    idr = m["identification"]
    fit = idr["fit"]
    lines = [
        f"# softjax report — arm_{mesh}", "",
        f"{m['mesh']['nodes']} nodes, {m['mesh']['tets']} tets, {m['mesh']['free_dofs']} free DOFs; mass "
        f"{m['mass_kg'] * 1e3:.1f} g. Lowest frequencies " + ", ".join(f"{f:.2f}" for f in m["modes_hz"]) + " Hz.",
        "", "![arm](fig3_arm.png)", "",
        "## Reduction (eqs. 13-16)", "",
        f"{m['reduction']['n_snapshots']} velocity snapshots of the nonlinear model (each cavity stepped to 30 kPa, "
        f"1 s); 5 POD vectors (r = 10) capture {100 * m['reduction']['energy_fraction']:.2f} % of sum sigma^2 and "
        f"{100 * m['reduction']['sigma_fraction']:.1f} % of sum sigma (paper: 71.4 % of the singular values).", "",
        "![POD](pod_singular_values.png)", "",
        "## Controller (eqs. 17-20)", "",
        "The controller uses the ROM on the 5 lowest modes (r = 10): an invariant subspace, so the reduced and the "
        "neglected states couple only through the actuation and the ROM's LQR gain is certified for the full order "
        "at a moderate input weight. The POD ROM (above) shares the first modes but its span is not invariant; the "
        "certificate then admits only a much weaker gain (input weight "
        f"{m['controller_pod']['input_weight']:g}): on the linear full-order plant it improves ITAE by "
        f"{_fmt(m['pod_linear']['to-rest']['improvement_percent']['itae'], '{:.1f} %')} (to rest) and "
        f"{_fmt(m['pod_linear']['to-curled']['improvement_percent']['itae'], '{:.1f} %')} (to curled), the modal "
        f"one by {_fmt(m['modal_linear']['to-rest']['improvement_percent']['itae'], '{:.1f} %')} and "
        f"{_fmt(m['modal_linear']['to-curled']['improvement_percent']['itae'], '{:.1f} %')}.", "",
        f"Energy coupling e = {c['e']:.3g}; open-loop energy decay bound {c['open_loop_rate']:.3f} 1/s; certified "
        f"full-order decay rate {c['certified_rate']:.3f} 1/s (LMI margin {c['certificate_margin']:.2e}) for the ROM's "
        f"LQR gain (input weight {c['input_weight']:g}); ROM decay {c['rom_open_loop_rate']:.3f} -> "
        f"{c['rom_closed_loop_rate']:.3f} 1/s. Independent check: rightmost full-order closed-loop eigenvalue "
        f"Re = {c['rightmost_full_order_real']:.3f} 1/s; sampled plant + observer + controller loop max |z| = "
        f"{c['sampled_loop_max_abs_eig']:.5f}. Synthesis {c['seconds_total']:.1f} s.", "",
        "## Table I — closed vs open loop on the nonlinear full-order plant", "",
        "ITAE = ∫ t |e(t)| dt of the tip error norm (mm s², ours; the paper's units are not stated), 3 % settling "
        "time (s). Paper values (SOFA simulation) beside ours.", "",
        "| | to rest (ours) | to rest (paper) | to curled (ours) | to curled (paper) |",
        "|---|---|---|---|---|",
    ]
    def row(label, key, sub, scale, fmt, pk):
        a = t1["to_rest"][key][sub] if key else None
        b = t1["to_curled"][key][sub] if key else None
        return (f"| {label} | {_fmt(None if a is None else a * scale, fmt)} | {P['to_rest'][pk]} | "
                f"{_fmt(None if b is None else b * scale, fmt)} | {P['to_curled'][pk]} |")
    lines += [
        row("ITAE open loop", "open_loop", "itae", 1e6, "{:.4g}", "itae_open"),
        row("ITAE closed loop", "closed_loop", "itae", 1e6, "{:.4g}", "itae_closed"),
        f"| ITAE difference | {_fmt(t1['to_rest']['improvement_percent']['itae'], '{:.2f} %')} | "
        f"{P['to_rest']['itae_pct']} % | {_fmt(t1['to_curled']['improvement_percent']['itae'], '{:.2f} %')} | "
        f"{P['to_curled']['itae_pct']} % |",
        row("3 % settling open loop (s)", "open_loop", "settling_time_s", 1, "{:.2f}", "ts_open"),
        row("3 % settling closed loop (s)", "closed_loop", "settling_time_s", 1, "{:.2f}", "ts_closed"),
        f"| settling difference | {_fmt(t1['to_rest']['improvement_percent']['settling_time'], '{:.2f} %')} | "
        f"{P['to_rest']['ts_pct']} % | {_fmt(t1['to_curled']['improvement_percent']['settling_time'], '{:.2f} %')} | "
        f"{P['to_curled']['ts_pct']} % |",
        "", f"Step sizes: {t1['to_rest']['step_m'] * 1e3:.2f} mm (to rest), {t1['to_curled']['step_m'] * 1e3:.2f} mm "
        f"(to curled); pressures saturated to [0, max] — saturated samples {100 * t1['to_rest']['saturated_fraction']:.0f} % "
        f"/ {100 * t1['to_curled']['saturated_fraction']:.0f} %.", "",
        "![to rest](fig7_to_rest.png)", "", "![to curled](fig8_to_curled.png)", "",
        "![open loop](fig4_5_open_loop.png)", "",
        "## Circle tracking (Fig. 9)", "",
        f"Radius {m['circle']['radius_m'] * 1e3:.2f} mm, period {m['circle']['period_s']:.1f} s. Max tip error after the "
        f"ramp-in: open loop {m['circle']['open_loop']['max_error_m'] * 1e3:.3f} mm, closed loop "
        f"{m['circle']['closed_loop']['max_error_m'] * 1e3:.3f} mm (paper: 11.75 mm on a larger circle); ITAE "
        f"{m['circle']['open_loop']['itae'] * 1e6:.4g} -> {m['circle']['closed_loop']['itae'] * 1e6:.4g} mm s².", "",
        "![circle](fig9_circle.png)", "",
        "## Identification demo", "",
        "A synthetic 120 Hz recording (0.2 mm noise, gaps) of an arm whose parameters are hidden from the fit; fit of "
        "beta and E by L-BFGS through the differentiable linear simulator, starting from the nominal TOML values "
        "(alpha held at its nominal value: a single multi-step recording does not separate alpha from beta).",
        "", "| | nominal (start) | hidden truth | identified ± std |", "|---|---|---|---|",
        *[f"| {k} | {idr['nominal'][k]:.4g} | {idr['hidden'][k]:.4g} | {fit[k]:.4g} ± {fit['std'].get(k, float('nan')):.2g} |"
          for k in ("alpha", "beta", "young_modulus") if k in fit],
        "", f"RMSE {fit['rmse_m'] * 1e3:.3f} mm, {fit['iterations']} iterations, {fit['seconds']:.0f} s. Closed loop "
        "to rest on the 'real' arm:", "",
        "| controller | ITAE (mm s²) | 3 % settling (s) | ITAE improvement |", "|---|---|---|---|",
        *[f"| {k.replace('_', ' ')} | {r['closed_loop']['itae'] * 1e6:.4g} | {_fmt(r['closed_loop']['settling_time_s'], '{:.2f}')} | "
          f"{_fmt(r['improvement_percent']['itae'], '{:.1f} %')} |" for k, r in idr["closed_loop"].items()],
        "", "![fit](identification_fit.png)", "", "![identified](identified_to_rest.png)", "",
        "## Run time (2-core VM unless stated)", "",
        "| stage | s when computed | from cache in this run |", "|---|---|---|",
        *[f"| {k} | {v:.1f} | {m['cached'].get(k)} |" for k, v in m["timings_s"].items()],
        f"| sum of stages | {sum(m['timings_s'].values()):.1f} | |", f"| this run | {m['total_s']:.1f} | |", "",
        "Files: `metrics.json`, `lin.npz`, `rom.npz`, `ctrl.npz`, `vtu/<task>/series.pvd` (closed-loop runs, "
        "ParaView), `equilibrium_gravity.vtu`.", "",
    ]
    return "\n".join(lines)
