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
figures), PNG figures and, with ``vtu=True`` (``--vtu``), VTU series of the closed-loop runs
(``DIR/vtu/<task>/series.pvd``, ParaView). Stage results are gzip-compressed; the snapshot file is removed once the
POD is done (it is rebuilt only when the reduction has to be recomputed).
"""

from __future__ import annotations

import gzip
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
# the "real arm" of the identification demo (hidden from the fit), relative to the nominal TOML: 20 % stiffer,
# 25 % less stiffness damping; alpha stays at the nominal value (one multi-step recording does not separate alpha
# from beta)
HIDDEN_FACTORS = {"alpha": 1.0, "beta": 0.75, "young_modulus": 1.2}
FITTED = ("beta", "young_modulus")
# identification demo: pressure steps at this fraction of max_pressure (moderate motion, where the linearization
# about rest that the default fit uses is accurate; large-motion fits are future work)
ID_PRESSURE_FRACTION = 0.1
# the demo session's unknown mocap frame (rotation vector in deg, translation in mm, as `softjax record
# --frame-offset`) and the pressure log's clock offset (s): the README's CLI demo values
ID_FRAME_OFFSET = (2.0, -1.0, 3.0, 5.0, -3.0, 10.0)
ID_CLOCK_OFFSET_S = 0.05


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
        self._inner = 0.0  # seconds spent in stages run inside the current one (not counted twice)

    def key(self, name, settings, deps=()):
        h = hashlib.sha256(json.dumps([self.base, name, settings, [self.keys[d] for d in deps]], sort_keys=True,
                                      default=str).encode())
        return h.hexdigest()[:20]

    def run(self, name, settings, fn, deps=(), valid=None):
        """``valid(res)``: a cached result that fails it (e.g. a file it names was removed) is recomputed."""
        k = self.key(name, settings, deps)
        self.keys[name] = k
        path = self.dir / f"{name}-{k}.pkl.gz"
        t = time.perf_counter()
        if path.exists():
            try:
                with gzip.open(path, "rb") as f:
                    res, seconds = pickle.load(f)
                if valid is None or valid(res):
                    self.timings[name] = seconds  # the time the stage took when it was computed
                    self.cached[name] = True
                    print(f"[{time.strftime('%H:%M:%S')}] {name}: cached ({path.name})", flush=True)
                    return res
            except Exception:  # noqa: BLE001 — a truncated file from a killed run: recompute
                path.unlink(missing_ok=True)
        print(f"[{time.strftime('%H:%M:%S')}] {name} ...", flush=True)
        outer, self._inner = self._inner, 0.0
        try:
            res = fn()
        finally:
            elapsed = time.perf_counter() - t
            seconds = elapsed - self._inner  # a stage run inside fn() reports its own time
            self._inner = outer + elapsed
        tmp = path.with_suffix(".tmp")
        with gzip.open(tmp, "wb", compresslevel=1) as f:  # results are mostly float arrays: ~2x smaller
            pickle.dump((res, seconds), f, protocol=pickle.HIGHEST_PROTOCOL)
        tmp.replace(path)  # atomic: a killed run leaves no half-written result
        self.timings[name] = seconds
        self.cached[name] = False
        print(f"  {name}: {self.timings[name]:.1f} s", flush=True)
        return res


# ----------------------------------------------------------------------------------------------- figures
def _render_arm(model, states, path, titles, scale: float = 1.0):
    """3D pictures of the arm (outer surface translucent, cavities coloured) for displacement vectors, at true
    scale unless ``scale`` magnifies the displacement."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    faces = model.mesh.boundary_faces()
    cav = {tuple(sorted(f)) for tris in model.cavity_triangles.values() for f in np.asarray(tris)}
    is_cav = np.array([tuple(sorted(f)) in cav for f in faces])
    fig = plt.figure(figsize=(4.8 * len(states) + 1.6, 7.5))
    X0 = np.asarray(model.mesh.points)
    colors = plt.cm.tab20(np.linspace(0, 1, max(len(model.cavity_triangles), 1)))
    Xall = [X0 + scale * np.asarray(model.full_displacement(u)) for u in states]
    lo = np.min([x.min(0) for x in Xall], axis=0) * 1e3
    hi = np.max([x.max(0) for x in Xall], axis=0) * 1e3
    half = 0.5 * float(np.max(hi - lo)) + 5.0
    mid = 0.5 * (lo + hi)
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
        # equal axes (true proportions), one common box for all panels
        wx = max(0.5 * float(hi[0] - lo[0]), 0.5 * float(hi[1] - lo[1])) + 5.0
        ax.set_xlim(mid[0] - wx, mid[0] + wx)
        ax.set_ylim(mid[1] - wx, mid[1] + wx)
        ax.set_zlim(mid[2] - half, mid[2] + half)
        ax.set_box_aspect((2 * wx, 2 * wx, 2 * half))
        from matplotlib.ticker import MaxNLocator

        for a in (ax.xaxis, ax.yaxis):
            a.set_major_locator(MaxNLocator(3))
        ax.tick_params(labelsize=7)
        ax.set_xlabel("x [mm]", fontsize=8)
        ax.set_ylabel("y [mm]", fontsize=8)
        ax.set_zlabel("z [mm]", fontsize=8)
        ax.set_title(title + ("" if scale == 1 else f"\n(displacement x{scale:g})"), fontsize=8, wrap=True)
        ax.view_init(elev=12, azim=-60)
    from matplotlib.patches import Patch

    handles = [Patch(color=colors[j], label=n) for j, n in enumerate(model.cavity_triangles)]
    fig.legend(handles=handles, loc="center right", fontsize=7, title="cavities (segment-major)",
               title_fontsize=7)
    fig.tight_layout(rect=(0, 0, 1 - 1.4 / fig.get_figwidth(), 1))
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

    c = res.reference[0]  # the reference starts at the rest tip
    fig, ax = plt.subplots(1, 2, figsize=(11, 4.8))
    ax[0].plot((res.reference[:, 0] - c[0]) * 1e3, (res.reference[:, 1] - c[1]) * 1e3, "r-", label="reference")
    ax[0].plot((res.open_tip[:, 0] - c[0]) * 1e3, (res.open_tip[:, 1] - c[1]) * 1e3, "--", color="gray",
               label="open loop (feedforward)")
    ax[0].plot((res.closed_tip[:, 0] - c[0]) * 1e3, (res.closed_tip[:, 1] - c[1]) * 1e3, "b-", lw=1,
               label="closed loop")
    ax[0].set_aspect("equal")
    ax[0].set_xlabel("x - rest tip x [mm]")
    ax[0].set_ylabel("y - rest tip y [mm]")
    ax[0].legend(fontsize=8)
    ax[0].plot([0], [0], "k+", ms=10, label="rest tip")
    ax[1].plot(res.times, np.linalg.norm((res.open_tip - res.reference)[:, :2], axis=1) * 1e3, "--",
               label="open loop")
    ax[1].plot(res.times, np.linalg.norm((res.closed_tip - res.reference)[:, :2], axis=1) * 1e3, label="closed loop")
    ax[1].axvline(res.metrics.get("period_s", 0.0), color="gray", lw=0.8, ls=":", label="end of ramp-in")
    ax[1].set_xlabel("time [s]")
    ax[1].set_ylabel("horizontal tip error [mm]")
    ax[1].legend()
    fig.suptitle("circle tracking, nonlinear full-order plant (Fig. 9)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_workspace(st, exps, model, path):
    """Tip positions (horizontal plane, relative to the rest tip) reached by single cavities and neighbouring
    pairs up to max_pressure, with the curled pose and the circle's reference."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tip0 = np.asarray(st["markers"])[st["tip"]]
    fig, ax = plt.subplots(figsize=(6.4, 6.0))
    colors = plt.cm.tab20(np.linspace(0, 1, max(model.m, 1)))
    fr = sorted({w["fraction"] for w in st["workspace"]})
    for w in st["workspace"]:
        p = (np.asarray(w["tip_m"]) - tip0) * 1e3
        j = model.cavity_names.index(w["cavities"][0])
        single = len(w["cavities"]) == 1
        ax.plot(p[0], p[1], "o" if single else "s", ms=3 + 4 * w["fraction"], color=colors[j],
                mfc=colors[j] if single else "none")
    for j, name in enumerate(model.cavity_names):
        ax.plot([], [], "o", color=colors[j], label=name)
    ax.plot([], [], "s", mfc="none", color="k", label="with the next cavity\nof its segment")
    cur = exps["to-curled"]
    pc = (cur.reference[0] - tip0) * 1e3
    ax.plot(pc[0], pc[1], "k*", ms=14, label=f"curled pose ({np.linalg.norm(pc) / 10:.1f} cm)")
    ci = exps["circle"]
    ax.plot((ci.reference[:, 0] - tip0[0]) * 1e3, (ci.reference[:, 1] - tip0[1]) * 1e3, "r-", lw=1,
            label="circle reference")
    ax.plot(0, 0, "k+", ms=12, label="rest tip")
    ax.set_aspect("equal")
    ax.set_xlabel("x - rest tip x [mm]")
    ax.set_ylabel("y - rest tip y [mm]")
    ax.set_title("tip workspace (nonlinear statics, gravity on): marker size = "
                 + "/".join(f"{f:.2g}" for f in fr) + " x max_pressure", fontsize=9)
    ax.legend(fontsize=6, ncol=2, loc="best")
    ax.grid(alpha=0.3)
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
    return dict(pose_duration=8.0, circle_period=4.0, circle_periods=1, circle_radius=0.035,
                circle_center_offset=0.045, curl_fraction=1.0, snapshot_dt=0.01, snapshot_stride=2,
                snapshot_fraction=0.75, snapshot_duration=0.5, workspace_fractions=(0.5, 1.0), id_duration=3.0,
                id_dt=0.01,
                id_max_iter=60, vtu_stride=25)


def reproduce(mesh: str = "coarse", out: Path = Path("report"), *, stages: str = "all", vtu: bool = False) -> dict:
    """Run the pipeline (module docstring) on ``meshes/arm_<mesh>.toml``; returns the metrics dict. ``vtu``: also
    write VTU series of the closed-loop runs (``DIR/vtu/<task>/series.pvd``, ~20 MB per task on arm_coarse)."""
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
    HIDDEN = {k: f * {"alpha": robot.rayleigh_alpha, "beta": robot.rayleigh_beta,
                      "young_modulus": robot.young_modulus}[k] for k, f in HIDDEN_FACTORS.items()}
    model = FEModel.from_robot(robot)
    mat = Material(robot.young_modulus, robot.poisson_ratio, robot.density)
    zmax = robot.max_pressures
    print(f"arm_{mesh}: {model.mesh.n_nodes} nodes, {model.mesh.n_tets} tets, {model.n} free DOFs, {model.m} "
          f"cavities, mass {model.total_mass(robot.density) * 1e3:.1f} g", flush=True)

    # ---- statics (Fig. 3)
    def statics():
        from .kinematics import state_summary

        eq = solve_equilibrium(model)
        markers = np.asarray(model.marker_positions(eq.u))
        tip = model.marker_names.index("tip") if "tip" in model.marker_names else len(model.marker_names) - 1
        singles = {}
        for i, a in enumerate(robot.actuators):
            z = np.zeros(model.m)
            z[i] = a.max_pressure
            r = solve_equilibrium(model, None, z, u0=eq.u)
            summ = state_summary(model, r.u, eq.u)
            singles[a.name] = {"pressure_pa": a.max_pressure, "tip_displacement_m": summ["tip_displacement_m"],
                               "tip_displacement_norm_m": summ["tip_distance_m"], "iterations": r.iterations,
                               "segment_bend_deg": summ["segment_bend_deg"],
                               "cavity_volume_change": summ["cavity_volume_change"][a.name],
                               "max_principal_stretch": summ["max_principal_stretch"], "min_J": summ["min_J"]}
        # tip workspace: single cavities and neighbouring pairs (same segment, adjacent azimuth) up to max_pressure
        workspace = []
        k_seg = 4 if model.m % 4 == 0 else model.m
        combos = [(i,) for i in range(model.m)] + [(i, (i // k_seg) * k_seg + (i % k_seg + 1) % k_seg)
                                                    for i in range(model.m)] if model.m > 1 else [(0,)]
        for c in combos:
            u = eq.u
            for f in S["workspace_fractions"]:
                name = model.cavity_names[c[0]]
                if len(c) == 1 and f == 1.0:  # solved above
                    p = markers[tip] + np.asarray(singles[name]["tip_displacement_m"])
                else:
                    z = np.zeros(model.m)
                    z[list(c)] = f * zmax[list(c)]
                    r = solve_equilibrium(model, None, z, u0=u)
                    u = r.u
                    p = np.asarray(model.marker_positions(u))[tip]
                workspace.append({"cavities": [model.cavity_names[i] for i in c], "fraction": f, "tip_m": p.tolist()})
        return {"u": eq.u, "iterations": eq.iterations, "residual": eq.residual, "markers": markers, "tip": tip,
                "singles": singles, "workspace": workspace}

    st = cache.run("statics", {"workspace": S["workspace_fractions"]}, statics)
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
    snap_amp = S["snapshot_fraction"] * float(zmax.min())
    snap_settings = {"set": "single", "amplitude": snap_amp, "duration": S["snapshot_duration"],
                     "dt": S["snapshot_dt"], "stride": S["snapshot_stride"], "quantity": "velocity"}

    def snapshots():
        path = out / ".cache" / f"snapshots-{cache.key('snapshots', snap_settings, ('statics',))}.h5"
        t = time.perf_counter()
        generate_snapshots(model, "single", amplitude=snap_amp, duration=S["snapshot_duration"],
                           dt=S["snapshot_dt"], out=path,
                           stride=S["snapshot_stride"], model="nonlinear", quantities=("velocity",),
                           progress=True, overwrite=True)
        return {"path": str(path), "seconds": time.perf_counter() - t}

    cache.keys["snapshots"] = cache.key("snapshots", snap_settings, ("statics",))

    def reduction():
        # the snapshot file (tens of MB) is needed only here: made when the reduction is (re)computed, removed after
        sn = cache.run("snapshots", snap_settings, snapshots, deps=("statics",),
                       valid=lambda r: Path(r["path"]).is_file())
        p = pod_from_file(sn["path"], "velocity", max_rank=60, block=200)
        Path(sn["path"]).unlink(missing_ok=True)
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
        pod_runs = {t: X.run_experiment(lin, ctrl_pod, t, "linear", duration=S["pose_duration"],
                                        curl_fraction=S["curl_fraction"]).metrics for t in ("to-rest", "to-curled")}
        modal_runs = {t: X.run_experiment(lin, ctrl, t, "linear", duration=S["pose_duration"],
                                          curl_fraction=S["curl_fraction"]).metrics for t in ("to-rest", "to-curled")}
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
                                   period=S["circle_period"], periods=S["circle_periods"],
                                   radius=S["circle_radius"], center_offset=S["circle_center_offset"],
                                   curl_fraction=S["curl_fraction"], progress=True,
                                   keep_states=S["vtu_stride"] if vtu else None)
            if vtu:
                write_vtu_series(out / "vtu" / task, model, res.closed_trajectory, mat)
            res.closed_trajectory = None
            return res
        return fn

    exps = {}
    for task in ("to-rest", "to-curled", "circle"):
        settings = {k: S[k] for k in ("pose_duration", "circle_period", "circle_periods", "circle_radius",
                                      "circle_center_offset", "curl_fraction")}
        if vtu:  # a run without VTU does not keep the states: asking for them later recomputes the stage
            settings["vtu_stride"] = S["vtu_stride"]
        exps[task] = cache.run(f"experiment_{task}", settings, experiment(task), deps=("synthesis",))
    X.plot_experiment(exps["to-rest"], out / "fig7_to_rest.png", title="to rest (Fig. 7), nonlinear full-order plant")
    X.plot_experiment(exps["to-curled"], out / "fig8_to_curled.png",
                      title="to curled (Fig. 8), nonlinear full-order plant")
    _plot_circle(exps["circle"], out / "fig9_circle.png")
    _plot_open_loop({"to rest": exps["to-rest"], "to curled": exps["to-curled"]}, out / "fig4_5_open_loop.png")
    zc = np.asarray(exps["to-rest"].metrics["z_curled_pa"])
    u_curled = solve_equilibrium(model, None, zc, u0=st["u"]).u
    _render_arm(model, [st["u"], u_curled], out / "fig3_arm.png",
                ["rest under gravity", f"curled pose ({100 * S['curl_fraction']:.0f} % of max_pressure):\n" + ", ".join(
                    f"{n.replace('cavity_', 'c')} {p / 1e3:.0f}" for n, p in zip(model.cavity_names, zc) if p > 500)
                 + " kPa"])
    _plot_workspace(st, exps, model, out / "workspace.png")

    # ---- identification demo
    def identification():
        import identification as idn
        from .schedule import PressureSchedule

        names = model.cavity_names
        tt = np.array([0.0, 0.3, 1.2, 2.1])
        pz = ID_PRESSURE_FRACTION * float(zmax.min())
        sched = PressureSchedule.from_dict(tt, {names[0]: [pz, 0, 0, 2 * pz / 3], names[5]: [0, 0, 5 * pz / 6, 0],
                                                names[10]: [0, pz, 0, 0]}, names)
        rec, log = idn.synthesize_recording(model, sched, S["id_duration"], parameters=HIDDEN, dt=2e-3,
                                            frame_offset=ID_FRAME_OFFSET, time_offset=ID_CLOCK_OFFSET_S)
        # as a user's session: the mocap frame and the pressure log's clock offset are unknown and fitted too
        fit = idn.fit_parameters(model, [idn.Recording(rec, log, "multi-step")], fit=list(FITTED), dt=S["id_dt"],
                                 frame="auto", time_offset="auto", max_iter=S["id_max_iter"], progress=True,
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
        runs, open_tr = {}, None
        for label, c in (("nominal_controller", ctrl), ("identified_controller", ctrl_id)):
            r = X.run_experiment(lin_h, c, "to-rest", "nonlinear", model=model, material=mat_h,
                                 duration=S["pose_duration"], z_curled=zc, open_loop=open_tr)
            open_tr = r.open_trajectory  # the same open-loop run for both controllers
            runs[label] = r
        X.plot_experiment(runs["identified_controller"], out / "identified_to_rest.png",
                          title="to rest on the 'real' arm (hidden parameters), controller from the identified model")
        fj = fit.to_json()
        return {"fit": fj, "hidden": HIDDEN, "frame_offset": list(ID_FRAME_OFFSET), "clock_offset_s": ID_CLOCK_OFFSET_S,
                "nominal": {"alpha": robot.rayleigh_alpha, "beta": robot.rayleigh_beta,
                                                         "young_modulus": robot.young_modulus},
                "closed_loop": {k: r.metrics for k, r in runs.items()},
                "controller_identified": {k: v for k, v in ctrl_id.info.items() if isinstance(v, (int, float))}}

    idr = cache.run("identification", {"hidden": HIDDEN, "fitted": FITTED, "fraction": ID_PRESSURE_FRACTION,
                                       "frame": ID_FRAME_OFFSET, "clock": ID_CLOCK_OFFSET_S,
                                       **{k: S[k] for k in ("id_duration", "id_dt", "id_max_iter")}},
                    identification, deps=("reduction", "synthesis", "experiment_to-rest"))

    # ---- metrics and report
    table1 = {"to_rest": exps["to-rest"].metrics, "to_curled": exps["to-curled"].metrics}
    info = {k: v for k, v in ctrl.info.items() if isinstance(v, (int, float, bool))}
    metrics = {
        "mesh": {"name": mesh, "nodes": model.mesh.n_nodes, "tets": model.mesh.n_tets, "free_dofs": model.n},
        "mass_kg": model.total_mass(robot.density),
        "equilibrium_gravity": {"iterations": st["iterations"], "residual": st["residual"],
                                "markers": {n: p.tolist() for n, p in zip(model.marker_names, st["markers"])}},
        "robot": {"young_modulus_pa": robot.young_modulus, "poisson_ratio": robot.poisson_ratio,
                  "density_kg_m3": robot.density, "rayleigh_alpha": robot.rayleigh_alpha,
                  "rayleigh_beta": robot.rayleigh_beta, "max_pressure_pa": float(zmax.max()),
                  "pressure_gain": float(np.max(model.cavity_gains))},
        "single_cavity_max_pressure": st["singles"],
        "workspace": st["workspace"],
        "tip_sag_m": float(np.asarray(model.marker_rest)[st["tip"]][2] - st["markers"][st["tip"]][2]),
        "modes_hz": freqs.tolist(), "modal_damping_ratio": zeta.tolist(),
        "reduction": {"r": rom.r, "snapshot_amplitude_pa": snap_amp, "pod_vectors": rom.k,
                      "n_snapshots": red["n_snapshots"],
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
        "vtu_series": bool(vtu),
    }
    _check_contract_keys(metrics)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1, default=float))
    (out / "index.md").write_text(_report(metrics, mesh))
    print(f"wrote {out}/index.md, {out}/metrics.json, figures{', VTU series' if vtu else ''} "
          f"({time.perf_counter() - t_all:.1f} s)")
    return metrics


def _check_contract_keys(m):
    """The keys of metrics.json that users' scripts read (docs: contract section 6): a loud error if one is missing."""
    need = [("table1", t, k) for t in ("to_rest", "to_curled") for k in ("open_loop", "closed_loop",
                                                                          "improvement_percent", "step_m")]
    need += [("circle", k) for k in ("open_loop", "closed_loop", "radius_m", "center_offset_m")]
    need += [("identification",)]
    for path in need:
        d = m
        for k in path:
            if not isinstance(d, dict) or k not in d:
                raise SoftjaxError(f"reproduce: metrics.json lacks {'.'.join(path)}")
            d = d[k]
    for k in ("open_loop", "closed_loop"):
        for t in ("to_rest", "to_curled"):
            if not {"itae", "settling_time_s", "max_error_m"} <= set(m["table1"][t][k]):
                raise SoftjaxError(f"reproduce: metrics.json table1.{t}.{k} lacks itae/settling_time_s/max_error_m")
        if "max_error_m" not in m["circle"][k]:
            raise SoftjaxError(f"reproduce: metrics.json circle.{k} lacks max_error_m")


def _fmt(x, f="{:.3g}"):
    return "—" if x is None else f.format(x)


def _identification_sentence(idr) -> str:
    """One sentence on the fit: each fitted parameter's error against its standard error, convergence."""
    fit = idr["fit"]
    parts = []
    for k in ("alpha", "beta", "young_modulus"):
        sd = fit["std"].get(k)
        if k in fit and sd is not None and np.isfinite(sd) and sd > 0:
            e = fit[k] / idr["hidden"][k] - 1
            parts.append(f"{k} is {abs(e) * 100:.2g} % {'above' if e > 0 else 'below'} the truth "
                         f"({abs(fit[k] - idr['hidden'][k]) / sd:.1f} std)")
    text = "What this shows: " + "; ".join(parts) + "."
    if fit.get("at_bounds"):
        text += f" {', '.join(fit['at_bounds'])} ended on the search bound: not identified from this recording."
    elif not fit["converged"]:
        text += " The optimizer stopped before its convergence test (see metrics.json: history)."
    far = [k for k in ("alpha", "beta", "young_modulus") if k in fit and fit["std"].get(k)
           and np.isfinite(fit["std"][k]) and abs(fit[k] - idr["hidden"][k]) > 3 * fit["std"][k]]
    if far:
        text += (f" {', '.join(far)} lies more than 3 std from the truth: a model error (the linearization about "
                 "rest) rather than noise.")
    return text


def _controller_comparison_sentence(idr, nominal_input_weight=None) -> str:
    cl = idr["closed_loop"]
    a, b = cl["nominal_controller"]["closed_loop"]["itae"], cl["identified_controller"]["closed_loop"]["itae"]
    d = 100 * (b / a - 1)
    w_id = idr.get("controller_identified", {}).get("input_weight")
    if nominal_input_weight and w_id and w_id > nominal_input_weight and d > 0:
        return (f"The controller from the identified model is worse on the 'real' arm (ITAE {d:+.0f} %) although its "
                f"model is closer to the arm: the LMI certified the identified model's LQR gain only at input weight "
                f"{w_id:g} (the nominal one at {nominal_input_weight:g}), i.e. a much weaker gain (the synthesis raises "
                "the weight x10 until the certificate holds). The identified arm has less stiffness damping (beta "
                f"{idr['fit'].get('beta', float('nan')):.3g} vs {idr['nominal']['beta']:.3g} s): the certificate, not "
                "the model error, limits the gain here.")
    if abs(d) < 2:
        return (f"Both controllers perform alike on the 'real' arm (ITAE {d:+.1f} %): the nominal model is close "
                "enough here, and the certified gains are modest, so the identification matters little for this step.")
    if d < 0:
        return f"The controller from the identified model is better on the 'real' arm (ITAE {d:+.1f} %)."
    return (f"The controller from the identified model is worse on the 'real' arm (ITAE {d:+.1f} %): its model is "
            "closer to the arm, but the gain is re-synthesized with the same weights and certified rate, so the closed "
            "loop changes with the model; nothing makes it better by construction (the tuning is not re-optimized).")


def _report(m, mesh) -> str:
    t1, P = m["table1"], PAPER_TABLE1
    c = m["controller"]
    idr = m["identification"]
    fit = idr["fit"]
    rb = m["robot"]
    ci = m["circle"]
    singles = m["single_cavity_max_pressure"]
    tr, tc = t1["to_rest"], t1["to_curled"]

    def within(ours, paper):
        return ours is not None and abs(ours - paper) <= 0.15 * paper

    def pct(x):
        return _fmt(x, "{:.1f} %")

    lines = [
        f"# softjax report — arm_{mesh}", "",
        f"{m['mesh']['nodes']} nodes, {m['mesh']['tets']} tets, {m['mesh']['free_dofs']} free DOFs; mass "
        f"{m['mass_kg'] * 1e3:.1f} g. Material (meshes/README.md): E = {rb['young_modulus_pa'] / 1e3:.0f} kPa, "
        f"nu = {rb['poisson_ratio']}, rho = {rb['density_kg_m3']:.0f} kg/m^3, Rayleigh alpha = "
        f"{rb['rayleigh_alpha']:.4g} 1/s, beta = {rb['rayleigh_beta']:.4g} s, max_pressure = "
        f"{rb['max_pressure_pa'] / 1e3:.0f} kPa" + (f", cavity pressure_gain {rb['pressure_gain']:g}"
                                                     if rb["pressure_gain"] != 1 else "") + ". Lowest frequencies "
        + ", ".join(f"{f:.2f}" for f in m["modes_hz"]) + f" Hz; tip sag under gravity {m['tip_sag_m'] * 1e3:.2f} mm.",
        "", "![arm](fig3_arm.png)", "",
        "## Regime: single cavities, curled pose, workspace", "",
        "Each cavity alone at max_pressure (nonlinear statics, gravity on; one cavity per segment shown, the others "
        "follow by symmetry — all 12 in metrics.json):", "",
        "| cavity | tip moves (mm) | its segment bends (deg) | cavity volume | max principal stretch | Newton its |",
        "|---|---|---|---|---|---|",
    ]
    for k, name in enumerate(list(singles)[::4][:3]):
        r = singles[name]
        lines.append(f"| {name} (segment {k + 1}) | {r['tip_displacement_norm_m'] * 1e3:.1f} | "
                     f"{r['segment_bend_deg'][k]:.1f} | {r['cavity_volume_change']:+.0%} | "
                     f"{r['max_principal_stretch']:.2f} | {r['iterations']} |")
    seg = [singles[n]["segment_bend_deg"][k] for k, n in enumerate(list(singles)[::4][:3])]
    tips = [singles[n]["tip_displacement_norm_m"] for n in list(singles)[::4][:3]]
    lines += [
        "", f"What this shows: one cavity at max_pressure bends its own segment by {min(seg):.0f}-{max(seg):.0f} deg; "
        + ("the tip moves most for the top segment (the whole arm below it turns with it). " if tips[0] == max(tips)
           else "") + "The cavity volume grows "
        "strongly (ballooning of the thin walls between the ribs), which limits the usable pressure "
        "(meshes/README.md).",
        "", f"Curled pose of the experiments: tip {tc['step_m'] * 100:.1f} cm from the rest tip (the paper gives no "
        "number; its Table I ITAE values suggest a step of tens of cm; ours is limited by the cavities' ballooning, "
        "meshes/README.md). Circle: radius "
        f"{ci['radius_m'] * 100:.1f} cm, centre {ci['center_offset_m'] * 100:.1f} cm from the rest tip towards the "
        "curled side.", "", "![workspace](workspace.png)", "",
        "## Reduction (eqs. 13-16)", "",
        f"{m['reduction']['n_snapshots']} velocity snapshots of the nonlinear model (each cavity stepped to "
        f"{m['reduction'].get('snapshot_amplitude_pa', 0) / 1e3:.0f} kPa); 5 POD vectors (r = 10) capture "
        f"{100 * m['reduction']['energy_fraction']:.2f} % of sum sigma^2 and "
        f"{100 * m['reduction']['sigma_fraction']:.1f} % of sum sigma (paper: 71.4 % of the singular values).", "",
        "![POD](pod_singular_values.png)", "",
        "## Controller (eqs. 17-20)", "",
        "The controller uses the ROM on the 5 lowest modes (r = 10), linearized once at the straight rest pose as in "
        "the paper: an invariant subspace, so the reduced and the neglected states couple only through the "
        "actuation and the ROM's LQR gain is certified for the full order at a moderate input weight. The POD ROM "
        f"(above) admits only a weaker certified gain (input weight {m['controller_pod']['input_weight']:g}): on the "
        f"linear full-order plant it improves ITAE by {pct(m['pod_linear']['to-rest']['improvement_percent']['itae'])} "
        f"(to rest) and {pct(m['pod_linear']['to-curled']['improvement_percent']['itae'])} (to curled), the modal one "
        f"by {pct(m['modal_linear']['to-rest']['improvement_percent']['itae'])} and "
        f"{pct(m['modal_linear']['to-curled']['improvement_percent']['itae'])}.", "",
        f"Energy coupling e = {c['e']:.3g}; open-loop energy decay bound {c['open_loop_rate']:.3f} 1/s; certified "
        f"full-order decay rate {c['certified_rate']:.3f} 1/s (LMI margin {c['certificate_margin']:.2e}) for the ROM's "
        f"LQR gain (input weight {c['input_weight']:g}); ROM decay {c['rom_open_loop_rate']:.3f} -> "
        f"{c['rom_closed_loop_rate']:.3f} 1/s. Independent check: rightmost full-order closed-loop eigenvalue "
        f"Re = {c['rightmost_full_order_real']:.3f} 1/s; sampled plant + observer + controller loop max |z| = "
        f"{c['sampled_loop_max_abs_eig']:.5f}. The synthesis stage took {m['timings_s'].get('synthesis', 0):.1f} s "
        f"(LMIs and gain {c['seconds_total']:.1f} s, the rest: the linear-plant runs above).", "",
        "## Table I — closed vs open loop on the nonlinear full-order plant", "",
        "ITAE = ∫ t |e(t)| dt of the tip error norm in mm s² (the paper does not state its unit), 3 % settling "
        "time in s. Paper values (SOFA simulation) beside ours.", "",
        "| | to rest (ours) | to rest (paper) | to curled (ours) | to curled (paper) |",
        "|---|---|---|---|---|",
    ]

    def row(label, key, sub, scale, fmt, pk):
        a = t1["to_rest"][key][sub]
        b = t1["to_curled"][key][sub]
        return (f"| {label} | {_fmt(None if a is None else a * scale, fmt)} | {P['to_rest'][pk]} | "
                f"{_fmt(None if b is None else b * scale, fmt)} | {P['to_curled'][pk]} |")

    lines += [
        row("ITAE open loop (mm s²)", "open_loop", "itae", 1e3, "{:.4g}", "itae_open"),
        row("ITAE closed loop (mm s²)", "closed_loop", "itae", 1e3, "{:.4g}", "itae_closed"),
        f"| ITAE difference | {pct(tr['improvement_percent']['itae'])} | {P['to_rest']['itae_pct']} % | "
        f"{pct(tc['improvement_percent']['itae'])} | {P['to_curled']['itae_pct']} % |",
        row("3 % settling open loop (s)", "open_loop", "settling_time_s", 1, "{:.2f}", "ts_open"),
        row("3 % settling closed loop (s)", "closed_loop", "settling_time_s", 1, "{:.2f}", "ts_closed"),
        f"| settling difference | {pct(tr['improvement_percent']['settling_time'])} | {P['to_rest']['ts_pct']} % | "
        f"{pct(tc['improvement_percent']['settling_time'])} | {P['to_curled']['ts_pct']} % |",
        "", f"Step sizes: {tr['step_m'] * 100:.1f} cm (to rest), {tc['step_m'] * 100:.1f} cm (to curled); pressures "
        f"saturated to [0, max_pressure] — saturated samples {100 * tr['saturated_fraction']:.0f} % / "
        f"{100 * tc['saturated_fraction']:.0f} %.", "",
    ]
    ok_r = within(tr["open_loop"]["settling_time_s"], P["to_rest"]["ts_open"])
    ok_c = within(tc["open_loop"]["settling_time_s"], P["to_curled"]["ts_open"])
    lines += [
        "What this shows: the open-loop settling times, to which the Rayleigh damping was calibrated "
        "(meshes/README.md), are " + ("within" if ok_r else "outside") + " ±15 % of the paper's 6.53 s (to rest) and "
        + ("within" if ok_c else "outside") + " ±15 % of its 3.52 s (to curled). "
        + ("The controller, linearized at rest, makes the step to the curled pose worse than the open loop (ITAE): "
           "far from rest its model is wrong enough that the closed loop settles elsewhere (figure). "
           if (tc["improvement_percent"]["itae"] or 0) < 0 else
           "The controller, linearized at rest, helps less for the step to the curled pose than for the step to "
           "rest (ITAE), as in the paper. " if (tr["improvement_percent"]["itae"] or 0) >
           (tc["improvement_percent"]["itae"] or 0) else
           "Unlike the paper, the controller linearized at rest helps as much or more on the step to the curled "
           "pose as on the step to rest (ITAE). ")
        + "Improvements below the paper's are marked by the numbers themselves; nothing here is tuned per task.", "",
        "![to rest](fig7_to_rest.png)", "", "![to curled](fig8_to_curled.png)", "",
        "![open loop](fig4_5_open_loop.png)", "",
        "## Circle tracking (Fig. 9)", "",
        f"Horizontal circle of radius {ci['radius_m'] * 100:.1f} cm, centre {ci['center_offset_m'] * 100:.1f} cm from "
        f"the rest tip towards the curled side, period {ci['period_s']:.1f} s (one period of spiral-in from the rest "
        "tip, then tracking); feedforward from inverse statics on the linearization at rest (open loop = "
        "feedforward). Max horizontal tip error after the ramp-in:", "",
        "| | open loop | closed loop | paper (closed loop, simulation) |", "|---|---|---|---|",
        f"| max error (cm) | {ci['open_loop']['max_error_m'] * 100:.2f} | {ci['closed_loop']['max_error_m'] * 100:.2f} "
        f"| {PAPER_CIRCLE_MAX_ERROR_M * 100:.3f} |",
        f"| ITAE (mm s²) | {ci['open_loop']['itae'] * 1e3:.4g} | {ci['closed_loop']['itae'] * 1e3:.4g} | — |", "",
        ("The feedback reduces the tracking error of the linear feedforward"
         if ci["closed_loop"]["max_error_m"] < ci["open_loop"]["max_error_m"] else
         "The feedback does not reduce the max error of the linear feedforward here")
        + (" and meets the paper's 1.175 cm." if ci["closed_loop"]["max_error_m"] <= PAPER_CIRCLE_MAX_ERROR_M else
           "; it stays above the paper's 1.175 cm: a single linearization at rest mispredicts the gain this far "
           "from rest (the feedforward and the observer share that model)."), "",
        "![circle](fig9_circle.png)", "",
        "## Identification demo", "",
        "A synthetic 120 Hz recording (0.2 mm noise, gaps) of an arm whose parameters are hidden from the fit "
        "(pressure steps at a moderate fraction of max_pressure, where the linearization about rest that the fit "
        "uses is accurate), in a mocap frame rotated and shifted against the model's and with the pressure log's "
        "clock offset, as a real session: the fit (L-BFGS through the differentiable reduced model, from the "
        "nominal TOML values) estimates beta and E together with the frame and the clock offset; alpha is held (a "
        "single multi-step recording does not separate alpha from beta).",
        "", "| | nominal (start) | hidden truth | identified ± std | error / std |", "|---|---|---|---|---|",
        *[f"| {k} | {idr['nominal'][k]:.4g} | {idr['hidden'][k]:.4g} | "
          + (f"{fit[k]:.4g} ± {fit['std'][k]:.2g} | {(fit[k] - idr['hidden'][k]) / fit['std'][k]:+.1f}"
             if np.isfinite(fit["std"].get(k, float("nan"))) and fit["std"].get(k, 0) > 0 else
             f"{fit[k]:.4g} (fixed) | —") + (" (on its bound: not identified)" if k in fit.get("at_bounds", []) else "")
          + " |"
          for k in ("alpha", "beta", "young_modulus") if k in fit],
        *([f"| clock offset (s) | auto | {idr['clock_offset_s']:.3f} | {fit['time_offsets_s'][0]:.4f} | — |",
           "| mocap frame rotation (deg) | auto | " + ", ".join(f"{x:g}" for x in idr["frame_offset"][:3]) + " | "
           + ", ".join(f"{x:.2f}" for x in fit["frame"][0]["rotation_deg"]) + " | — |",
           "| mocap frame translation (mm) | auto | " + ", ".join(f"{x:g}" for x in idr["frame_offset"][3:]) + " | "
           + ", ".join(f"{1e3 * x:.2f}" for x in fit["frame"][0]["translation_m"]) + " | — |"]
          if "frame_offset" in idr else []),
        "", _identification_sentence(idr), "",
        f"RMSE {fit['rmse_m'] * 1e3:.3f} mm, {fit['iterations']} iterations, {fit['seconds']:.0f} s. Closed loop "
        "to rest on the 'real' arm (same open-loop run for both):", "",
        "| controller | ITAE (mm s²) | 3 % settling (s) | ITAE improvement |", "|---|---|---|---|",
        *[f"| {k.replace('_', ' ')} | {r['closed_loop']['itae'] * 1e3:.4g} | "
          f"{_fmt(r['closed_loop']['settling_time_s'], '{:.2f}')} | {pct(r['improvement_percent']['itae'])} |"
          for k, r in idr["closed_loop"].items()],
        "", _controller_comparison_sentence(idr, c.get("input_weight")),
        "", "![fit](identification_fit.png)", "", "![identified](identified_to_rest.png)", "",
        "## Run time (2-core VM unless stated)", "",
        "| stage | s when computed | from cache in this run |", "|---|---|---|",
        *[f"| {k} | {v:.1f} | {m['cached'].get(k)} |" for k, v in m["timings_s"].items()],
        f"| sum of stages | {sum(m['timings_s'].values()):.1f} | |", f"| this run | {m['total_s']:.1f} | |", "",
        "Cached stages show the time they took when they were computed; a rerun with unchanged inputs takes seconds. "
        "The nonlinear closed-loop experiments dominate: every plant step is a Newton solve of the full-order model.",
        "",
        "Files: `metrics.json`, `lin.npz`, `rom.npz`, `ctrl.npz`, `equilibrium_gravity.vtu`"
        + (", `vtu/<task>/series.pvd` (closed-loop runs, ParaView)." if m.get("vtu_series") else
           "; VTU series of the closed-loop runs with `softjax reproduce --vtu`."), "",
    ]
    return "\n".join(lines)
