"""The physics and control stages of reproduce (paper sections): statics (§II.A, Fig. 3) -> linearization and
modes (eq. 9) -> snapshots and POD, the ROMs (eqs. 13-16, 12) -> controller + observer (eqs. 17-20) ->
closed-loop experiments on the nonlinear full-order plant (Figs. 7-9, Table I).

Each ``run_*`` function runs its stage through the run's :class:`~softjax.pipeline.StageCache` (the stage names,
settings and dependencies are the cache keys) and writes the stage's files into the run's directory.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ._figures import plot_circle, plot_open_loop, plot_singular_values, plot_workspace, render_arm
from ._run import ReproduceRun
from ._config import task_options
from .. import control as C
from .. import experiments as X
from ..equilibrium import solve_equilibrium
from ..io import write_vtu
from ..io import write_vtu_series
from ..kinematics import state_summary
from ..linearize import linearize
from ..modes import lowest_modes
from ..pod import pod_from_file
from ..rom import reduce_linearization
from ..snapshots import generate_snapshots

__all__ = ["TASKS", "run_statics", "run_linearization", "snapshot_amplitude", "run_reduction", "run_synthesis",
           "run_experiments", "run_scheduled", "curled_pressures", "write_experiment_figures",
           "write_scheduled_figures"]

#: the closed-loop experiments, in the order they run
TASKS = ("to-rest", "to-curled", "circle")


# ----------------------------------------------------------------------------------------------- statics
def _single_cavities(run: ReproduceRun, u_rest) -> dict:
    """Each cavity alone at its max_pressure, from the gravity equilibrium ``u_rest``."""

    model = run.model
    singles = {}
    for i, a in enumerate(run.robot.actuators):
        z = np.zeros(model.m)
        z[i] = a.max_pressure
        r = solve_equilibrium(model, None, z, u0=u_rest)
        summ = state_summary(model, r.u, u_rest)
        singles[a.name] = {"pressure_pa": a.max_pressure, "tip_displacement_m": summ["tip_displacement_m"],
                           "tip_displacement_norm_m": summ["tip_distance_m"], "iterations": r.iterations,
                           "segment_bend_deg": summ["segment_bend_deg"],
                           "cavity_volume_change": summ["cavity_volume_change"][a.name],
                           "max_principal_stretch": summ["max_principal_stretch"], "min_J": summ["min_J"]}
    return singles


def _workspace(run: ReproduceRun, u_rest, tip_rest, singles) -> list:
    """Tip workspace: single cavities and neighbouring pairs (same segment, adjacent azimuth) up to max_pressure."""

    model, tip = run.model, run.model.tip_index
    workspace = []
    k_seg = 4 if model.m % 4 == 0 else model.m
    combos = [(i,) for i in range(model.m)] + [(i, (i // k_seg) * k_seg + (i % k_seg + 1) % k_seg)
                                                for i in range(model.m)] if model.m > 1 else [(0,)]
    for c in combos:
        u = u_rest
        for f in run.settings["workspace_fractions"]:
            name = model.cavity_names[c[0]]
            if len(c) == 1 and f == 1.0:  # solved in _single_cavities
                p = tip_rest + np.asarray(singles[name]["tip_displacement_m"])
            else:
                z = np.zeros(model.m)
                z[list(c)] = f * run.zmax[list(c)]
                r = solve_equilibrium(model, None, z, u0=u)
                u = r.u
                p = np.asarray(model.marker_positions(u))[tip]
            workspace.append({"cavities": [model.cavity_names[i] for i in c], "fraction": f, "tip_m": p.tolist()})
    return workspace


def run_statics(run: ReproduceRun) -> dict:
    """Gravity equilibrium, single cavities at max_pressure and the tip workspace (Fig. 3); writes
    ``equilibrium_gravity.vtu``."""

    model = run.model

    def statics():
        eq = solve_equilibrium(model)
        markers = np.asarray(model.marker_positions(eq.u))
        tip = model.tip_index
        singles = _single_cavities(run, eq.u)
        workspace = _workspace(run, eq.u, markers[tip], singles)
        return {"u": eq.u, "iterations": eq.iterations, "residual": eq.residual, "markers": markers, "tip": tip,
                "singles": singles, "workspace": workspace}

    st = run.cache.run("statics", {"workspace": run.settings["workspace_fractions"]}, statics)
    write_vtu(run.out / "equilibrium_gravity.vtu", model, st["u"], run.material)
    return st


# ----------------------------------------------------------------------------------------------- linearization
def run_linearization(run: ReproduceRun, st: dict) -> dict:
    """Linearization at the gravity equilibrium and the 6 lowest frequencies; writes ``lin.npz``."""

    model = run.model

    def linearization():
        lin = linearize(model, st["u"], np.zeros(model.m))
        f, _ = lowest_modes(lin.K, lin.M, 6)
        return {"lin": lin, "freqs": f}

    li = run.cache.run("linearization", {}, linearization, deps=("statics",))
    li["lin"].save(run.out / "lin.npz")
    return li


# ----------------------------------------------------------------------------------------------- reduction
def snapshot_amplitude(run: ReproduceRun) -> float:
    """Pressure (Pa) of the single-cavity snapshot steps."""
    return run.settings["snapshot_fraction"] * float(run.zmax.min())


def run_reduction(run: ReproduceRun, lin) -> dict:
    """Snapshots of the nonlinear model (single-cavity steps, velocity), their POD, the POD ROM and the ROM on the 5
    lowest modes (r = 10 both); writes ``rom.npz``, ``rom_pod.npz`` and ``pod_singular_values.png``.

    The snapshot file (tens of MB) is made only when the reduction is (re)computed, and removed after the POD.
    """

    cache, S = run.cache, run.settings
    snap_amp = snapshot_amplitude(run)
    snap_settings = {"set": "single", "amplitude": snap_amp, "duration": S["snapshot_duration"],
                     "dt": S["snapshot_dt"], "stride": S["snapshot_stride"], "quantity": "velocity"}

    def snapshots():
        path = run.out / ".cache" / f"snapshots-{cache.key('snapshots', snap_settings, ('statics',))}.h5"
        t = time.perf_counter()
        generate_snapshots(run.model, "single", amplitude=snap_amp, duration=S["snapshot_duration"],
                           dt=S["snapshot_dt"], out=path,
                           stride=S["snapshot_stride"], model="nonlinear", quantities=("velocity",),
                           progress=True, overwrite=True)
        return {"path": str(path), "seconds": time.perf_counter() - t}

    cache.keys["snapshots"] = cache.key("snapshots", snap_settings, ("statics",))

    def reduction():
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
    red["rom"].save(run.out / "rom.npz")
    red["rom_pod"].save(run.out / "rom_pod.npz")
    plot_singular_values(red["singular_values"][:40], 5, run.out / "pod_singular_values.png")
    return red


# ----------------------------------------------------------------------------------------------- control
def run_synthesis(run: ReproduceRun, lin, red: dict) -> dict:
    """Controller + observer on the modal ROM (an invariant subspace, see the report) with its full-order checks, and
    the POD ROM's controller for comparison, both on the linear full-order plant; writes ``ctrl.npz``."""

    S = run.settings

    def linear_runs(ctrl):
        return {t: X.run_experiment(lin, ctrl, t, "linear", duration=S["pose_duration"],
                                    curl_fraction=S["curl_fraction"]).metrics for t in ("to-rest", "to-curled")}

    def synthesis():
        ctrl = C.synthesize(lin, red["rom"], z_max=run.zmax)
        ev = C.closed_loop_rightmost(lin, red["rom"], ctrl.L, k=12)
        zs = C.sampled_closed_loop_eigenvalues(lin, ctrl, k=12)
        ctrl_pod = C.synthesize(lin, red["rom_pod"], z_max=run.zmax)
        pod_runs = linear_runs(ctrl_pod)
        modal_runs = linear_runs(ctrl)
        return {"ctrl": ctrl, "rightmost": ev, "sampled": zs, "pod_info": dict(ctrl_pod.info), "pod_linear": pod_runs,
                "modal_linear": modal_runs}

    sy = run.cache.run("synthesis", {"dt": 0.01}, synthesis, deps=("reduction",))
    sy["ctrl"].save(run.out / "ctrl.npz")
    return sy


def run_scheduled(run: ReproduceRun, lin, st: dict) -> dict:
    """The gain-scheduled family (:mod:`softjax.control.scheduled`): rest, the way to the curled pose and points
    on the circle task's path (nonlinear equilibria), each point's modal ROM, certified controller and full-order
    check; writes
    ``ctrl_scheduled.npz``."""
    from ..control.scheduled import scheduling_pressures, synthesize_scheduled

    S = run.settings

    def scheduled():
        Zs = scheduling_pressures(lin, S["schedule_points"], z_max=run.zmax, curl_fraction=S["curl_fraction"],
                                  radius=S["circle_radius"], center_offset=S["circle_center_offset"],
                                  n_path=S["schedule_path_points"], model=run.model, u_rest=st["u"],
                                  return_states=True)
        Zs, starts = Zs
        sc, _ = synthesize_scheduled(run.model, Zs, z_max=run.zmax, u_rest=st["u"], verbose=False,
                                     damping=S["schedule_damping"], starts=starts)
        return {"ctrl": sc, "points": sc.point_info, "seconds": sc.info["seconds_total"]}

    keys = ("schedule_points", "schedule_path_points", "curl_fraction", "circle_radius", "circle_center_offset",
            "schedule_damping")
    sc = run.cache.run("scheduled_synthesis", {k: S[k] for k in keys}, scheduled, deps=("linearization",))
    sc["ctrl"].save(run.out / "ctrl_scheduled.npz")
    return sc


def run_experiments(run: ReproduceRun, lin, ctrl, *, label: str = "", open_loops: dict | None = None) -> dict:
    """The closed-loop experiments (:data:`TASKS`) on the nonlinear full-order plant, one stage each; with
    ``run.vtu`` also their VTU series (``vtu/<task>/series.pvd``). ``label``: a suffix of the stage names (another
    controller); ``open_loops``: earlier results of the same tasks whose open-loop runs are reused where the
    feedforward is the same (the pose steps)."""

    S, vtu = run.settings, run.vtu and not label

    def experiment(task):
        def fn():
            res = X.run_experiment(lin, ctrl, task, "nonlinear", model=run.model, material=run.material,
                                   duration=S["pose_duration"] if task != "circle" else None,
                                   period=S["circle_period"], periods=S["circle_periods"],
                                   radius=S["circle_radius"], center_offset=S["circle_center_offset"],
                                   curl_fraction=S["curl_fraction"], progress=True,
                                   feedforward=S["circle_feedforward"] if task == "circle" else "quasi-static",
                                   keep_states=S["vtu_stride"] if vtu else None,
                                   open_loop=(open_loops[task].open_trajectory if open_loops and task != "circle"
                                              else None))
            if vtu:
                write_vtu_series(run.out / "vtu" / task, run.model, res.closed_trajectory, run.material)
            res.closed_trajectory = None
            if label:
                res.open_trajectory = None
            return res
        return fn

    exps = {}
    for task in TASKS:
        settings = {k: S[k] for k in ("pose_duration", "circle_period", "circle_periods", "circle_radius",
                                      "circle_center_offset", "curl_fraction")}
        if task == "circle":
            settings["feedforward"] = S["circle_feedforward"]
        if vtu:  # a run without VTU does not keep the states: asking for them later recomputes the stage
            settings["vtu_stride"] = S["vtu_stride"]
        deps = ("synthesis",) if not label else ("scheduled_synthesis", "experiment_" + task)
        exps[task] = run.cache.run(f"experiment{label}_{task}", settings, experiment(task), deps=deps)
    return exps


def run_mismatch(run: ReproduceRun, lin, ctrl) -> dict:
    """Robustness of the scheduled controller (issue 17): every task on the nonlinear plant with its E and Rayleigh
    damping ``mismatch_corners`` times the controller's model and ``mismatch_noise`` marker noise
    (:func:`softjax.experiments.mismatch_study`), one stage per corner. The pose tasks at ``mismatch_curl_fraction``
    of the curled pressures: at full max_pressure the 20 % softer arm has no equilibrium (a cavity balloons past
    its limit point at 170 kPa on arm_coarse)."""
    S = run.settings
    kw = task_options(S, curl_fraction=S["mismatch_curl_fraction"])
    entries = []
    for fE, fd in S["mismatch_corners"]:
        settings = {"corner": (fE, fd), "noise": S["mismatch_noise"], **{k: S[k] for k in (
            "pose_duration", "circle_period", "circle_periods", "circle_radius", "circle_center_offset",
            "mismatch_curl_fraction", "circle_feedforward")}}
        entries += run.cache.run(f"mismatch_E{fE:g}_d{fd:g}", settings, lambda c=(fE, fd): X.mismatch_study(
            lin, ctrl, run.model, corners=[c], noise=S["mismatch_noise"], material=run.material, task_options=kw),
            deps=("scheduled_synthesis",))
    return {"controller": "scheduled", "noise_m": S["mismatch_noise"], "curl_fraction": S["mismatch_curl_fraction"],
            "corners": entries,
            "better_than_open_loop_everywhere": all(all(e["better_than_open_loop"].values()) for e in entries)}


def curled_pressures(exps: dict) -> np.ndarray:
    """The cavity pressures (Pa) of the curled pose the experiments use."""
    return np.asarray(exps["to-rest"].metrics["z_curled_pa"])


def write_experiment_figures(run: ReproduceRun, st: dict, exps: dict) -> None:
    """Figs. 7, 8, 9, 4/5 (open loop), the arm at rest and curled (Fig. 3) and the tip workspace."""

    out, model = run.out, run.model
    X.plot_experiment(exps["to-rest"], out / "fig7_to_rest.png", title="to rest (Fig. 7), nonlinear full-order plant")
    X.plot_experiment(exps["to-curled"], out / "fig8_to_curled.png",
                      title="to curled (Fig. 8), nonlinear full-order plant")
    plot_circle(exps["circle"], out / "fig9_circle.png")
    plot_open_loop({"to rest": exps["to-rest"], "to curled": exps["to-curled"]}, out / "fig4_5_open_loop.png")
    zc = curled_pressures(exps)
    u_curled = solve_equilibrium(model, None, zc, u0=st["u"]).u
    render_arm(model, [st["u"], u_curled], out / "fig3_arm.png",
               ["rest under gravity", f"curled pose ({100 * run.settings['curl_fraction']:.0f} % of max_pressure):\n"
                + ", ".join(f"{n.replace('cavity_', 'c')} {p / 1e3:.0f}" for n, p in zip(model.cavity_names, zc)
                            if p > 500) + " kPa"])
    plot_workspace(st, exps, model, out / "workspace.png")


def write_scheduled_figures(run: ReproduceRun, exps: dict) -> None:
    """Figs. 7-9 with the gain-scheduled controller (``*_scheduled.png``)."""
    out = run.out
    X.plot_experiment(exps["to-rest"], out / "fig7_to_rest_scheduled.png",
                      title="to rest, gain-scheduled controller, nonlinear full-order plant")
    X.plot_experiment(exps["to-curled"], out / "fig8_to_curled_scheduled.png",
                      title="to curled, gain-scheduled controller, nonlinear full-order plant")
    plot_circle(exps["circle"], out / "fig9_circle_scheduled.png")
