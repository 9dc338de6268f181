"""``index.md`` of reproduce: the report's text (tables and figures) from the metrics dict."""

from __future__ import annotations

import numpy as np

from ._config import PAPER_CIRCLE_MAX_ERROR_M, PAPER_TABLE1

__all__ = ["report_markdown"]


def _fmt(x, f="{:.3g}"):
    return "—" if x is None else f.format(x)


def _pct(x):
    return _fmt(x, "{:.1f} %")


def _within(ours, paper):
    return ours is not None and abs(ours - paper) <= 0.15 * paper


def _design_clause(idr) -> str:
    """The demo design's name, amplitude and its predicted sigma / alpha-beta correlation vs plain steps."""
    d = idr.get("design")
    if not d:
        return ""
    pr, st = d["predicted"], d["step_baseline"]

    def cr(p):
        return p.get("correlation", {}).get("alpha,beta", float("nan"))

    return (f" ({d['design']} at {100 * d['amplitude_fraction']:.0f} % of max_pressure, valve bandwidth "
            f"{d['valve_bandwidth_hz']:g} Hz; predicted by the linearized model: corr(alpha, beta) {cr(pr):+.3f} vs "
            f"{cr(st):+.3f} for plain steps of the same length)")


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
        text += (f" {', '.join(far)} lies more than 3 std from the truth: a model or discretization error rather "
                 "than noise.")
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


def _overview(m, mesh) -> list:
    """Title, mesh, material, frequencies and the picture of the arm."""
    rb = m["robot"]
    return [
        f"# softjax report — arm_{mesh}", "",
        f"{m['mesh']['nodes']} nodes, {m['mesh']['tets']} tets, {m['mesh']['free_dofs']} free DOFs; mass "
        f"{m['mass_kg'] * 1e3:.1f} g. Material (meshes/README.md): E = {rb['young_modulus_pa'] / 1e3:.0f} kPa, "
        f"nu = {rb['poisson_ratio']}, rho = {rb['density_kg_m3']:.0f} kg/m^3, Rayleigh alpha = "
        f"{rb['rayleigh_alpha']:.4g} 1/s, beta = {rb['rayleigh_beta']:.4g} s, max_pressure = "
        f"{rb['max_pressure_pa'] / 1e3:.0f} kPa" + (f", cavity pressure_gain {rb['pressure_gain']:g}"
                                                     if rb["pressure_gain"] != 1 else "") + ". Lowest frequencies "
        + ", ".join(f"{f:.2f}" for f in m["modes_hz"]) + f" Hz; tip sag under gravity {m['tip_sag_m'] * 1e3:.2f} mm.",
        "", "![arm](fig3_arm.png)", "",
    ]


def _regime(m) -> list:
    """Single cavities at max_pressure (one per segment), the curled pose, the circle and the workspace."""
    singles = m["single_cavity_max_pressure"]
    tc, ci = m["table1"]["to_curled"], m["circle"]
    lines = [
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
    ]
    return lines


def _reduction_and_controller(m) -> list:
    """POD energy of the reduction and the controller's certificate and checks."""
    c = m["controller"]
    return [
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
        "linear full-order plant it improves ITAE by "
        f"{_pct(m['pod_linear']['to-rest']['improvement_percent']['itae'])} "
        f"(to rest) and {_pct(m['pod_linear']['to-curled']['improvement_percent']['itae'])} (to curled), the modal one "
        f"by {_pct(m['modal_linear']['to-rest']['improvement_percent']['itae'])} and "
        f"{_pct(m['modal_linear']['to-curled']['improvement_percent']['itae'])}.", "",
        f"Energy coupling e = {c['e']:.3g}; open-loop energy decay bound {c['open_loop_rate']:.3f} 1/s; certified "
        f"full-order decay rate {c['certified_rate']:.3f} 1/s (LMI margin {c['certificate_margin']:.2e}) for the ROM's "
        f"LQR gain (input weight {c['input_weight']:g}); ROM decay {c['rom_open_loop_rate']:.3f} -> "
        f"{c['rom_closed_loop_rate']:.3f} 1/s. Independent check: rightmost full-order closed-loop eigenvalue "
        f"Re = {c['rightmost_full_order_real']:.3f} 1/s; sampled plant + observer + controller loop max |z| = "
        f"{c['sampled_loop_max_abs_eig']:.5f}. The synthesis stage took {m['timings_s'].get('synthesis', 0):.1f} s "
        f"(LMIs and gain {c['seconds_total']:.1f} s, the rest: the linear-plant runs above).", "",
    ]


def _table1(m) -> list:
    """Table I (closed vs open loop, ours beside the paper's) and what it shows."""
    t1, P = m["table1"], PAPER_TABLE1
    tr, tc = t1["to_rest"], t1["to_curled"]
    lines = [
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
        f"| ITAE difference | {_pct(tr['improvement_percent']['itae'])} | {P['to_rest']['itae_pct']} % | "
        f"{_pct(tc['improvement_percent']['itae'])} | {P['to_curled']['itae_pct']} % |",
        row("3 % settling open loop (s)", "open_loop", "settling_time_s", 1, "{:.2f}", "ts_open"),
        row("3 % settling closed loop (s)", "closed_loop", "settling_time_s", 1, "{:.2f}", "ts_closed"),
        f"| settling difference | {_pct(tr['improvement_percent']['settling_time'])} | {P['to_rest']['ts_pct']} % | "
        f"{_pct(tc['improvement_percent']['settling_time'])} | {P['to_curled']['ts_pct']} % |",
        "", f"Step sizes: {tr['step_m'] * 100:.1f} cm (to rest), {tc['step_m'] * 100:.1f} cm (to curled); pressures "
        f"saturated to [0, max_pressure] — saturated samples {100 * tr['saturated_fraction']:.0f} % / "
        f"{100 * tc['saturated_fraction']:.0f} %.", "",
    ]
    ok_r = _within(tr["open_loop"]["settling_time_s"], P["to_rest"]["ts_open"])
    ok_c = _within(tc["open_loop"]["settling_time_s"], P["to_curled"]["ts_open"])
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
    ]
    return lines


def _ff_text(c, model: str) -> str:
    if c.get("feedforward") == "dynamic":
        return (f"bounded inverse dynamics of the controller's ROM with the full-order static correction of {model} "
                "(`softjax.control.feedforward`)")
    if c.get("feedforward") == "iterated":
        hist = c.get("feedforward_model_error_history_m") or []
        tail = (" (model error per iteration " + " → ".join(f"{1e3 * e:.2f}" for e in hist) + " mm)") if hist else ""
        return (f"bounded inverse dynamics of the controller's ROM with the full-order static correction of {model}, "
                "iterated on the full-order nonlinear model (iterative learning on the model: each round shifts the "
                "targets by the model's own tracking error; `softjax.control.feedforward.iterated_feedforward`)"
                + tail)
    return f"inverse statics on {model}"


def _mismatch(m) -> list:
    """The scheduled controller on mismatched plants with marker noise (issue 17)."""
    mm = m.get("mismatch_study")
    if not mm:
        return []
    lines = [
        "## Robustness: plant off the controller's model", "",
        f"The scheduled controller (designed on the nominal model) on nonlinear plants whose Young's modulus and "
        f"Rayleigh damping (both α and β) are scaled as below, with {mm['noise_m'] * 1e3:.1f} mm marker noise "
        "seen by the controller. Targets come from the controller's model (the plant's own pose differs), the "
        "plant starts from its own equilibrium; the open loop applies the same pressures without feedback. The "
        f"pose tasks at {100 * mm.get('curl_fraction', 1.0):.0f} % of the curled pressures (at full max_pressure "
        "the 20 % softer arm has no equilibrium: a cavity balloons past its limit point).", "",
        "| plant E, damping | to rest ITAE / settling improvement | to curled ITAE / settling improvement | "
        "circle max error open → closed (cm) | better than open loop on every task |", "|---|---|---|---|---|",
    ]
    def pose(r):
        if "error" in r:
            return "failed: " + r["error"]
        fe = [r[k].get("final_error_m") for k in ("open_loop", "closed_loop")]
        end = f" (final error {fe[0] * 1e3:.1f} → {fe[1] * 1e3:.1f} mm)" if None not in fe else ""
        return f"{_pct(r['improvement_percent']['itae'])} / {_pct(r['improvement_percent']['settling_time'])}{end}"

    def circ(r):
        if "error" in r:
            return "failed: " + r["error"]
        return f"{r['open_loop']['max_error_m'] * 100:.2f} → {r['closed_loop']['max_error_m'] * 100:.2f}"

    for e in mm["corners"]:
        lines.append(f"| ×{e['E_factor']:.2f}, ×{e['damping_factor']:.2f} | {pose(e['to_rest'])} | "
                     f"{pose(e['to_curled'])} | {circ(e['circle'])} | "
                     f"{'yes' if all(e['better_than_open_loop'].values()) else 'no'} |")
    lines += ["", "Better = lower closed-loop ITAE (and, on the circle, lower max error) than the open loop.", ""]
    return lines


def _circle(m) -> list:
    """Circle tracking (Fig. 9): max error open vs closed loop against the paper's."""
    ci = m["circle"]
    return [
        "## Circle tracking (Fig. 9)", "",
        f"Horizontal circle of radius {ci['radius_m'] * 100:.1f} cm, centre {ci['center_offset_m'] * 100:.1f} cm from "
        f"the rest tip towards the curled side, period {ci['period_s']:.1f} s (one period of spiral-in from the rest "
        "tip, then tracking); feedforward: " + _ff_text(ci, "the linearization at rest") + " (open loop = "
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
    ]


def _scheduled(m) -> list:
    """The gain-scheduled controller beside the single-point one (issue 17)."""
    t1, ts, ci, cs = m["table1"], m["table1_scheduled"], m["circle"], m["circle_scheduled"]
    sc = m["scheduled_controller"]
    pts = sc["points"]
    rest = np.asarray(pts[0]["tip_m"])
    reach = [float(np.linalg.norm((np.asarray(p["tip_m"]) - rest)[:2])) for p in pts]

    def row(label, key, fn):
        return (f"| {label} | {fn(t1['to_rest'], key)} | {fn(ts['to_rest'], key)} | {fn(t1['to_curled'], key)} | "
                f"{fn(ts['to_curled'], key)} |")

    def pct(r, key):
        return _pct(r["improvement_percent"][key])

    def settle(r, key):
        return _fmt(r["closed_loop"]["settling_time_s"], "{:.2f}")

    def itae(r, key):
        return _fmt(r["closed_loop"]["itae"] * 1e3, "{:.4g}")

    lines = [
        "## Gain-scheduled control across the workspace (the paper's future work)", "",
        f"{sc['n_points']} scheduling points — rest, the way to the curled pose and points of the circle task (tips "
        + ", ".join(f"{100 * r:.1f}" for r in reach) + " cm from the rest tip, horizontally) — each with its own "
        "linearization (eq. 9), ROM on its 5 lowest modes"
        + (" plus its slow overdamped (creep) vectors (" + ", ".join(str(p.get("creep_vectors", 0)) for p in pts)
           + "; the linearizations keep the plant's constant Rayleigh D, docs/mismatch.md)"
           if any(p.get("creep_vectors") for p in pts) else "")
        + ", certified gain and observer (eqs. 17-20); frozen full-order rightmost eigenvalues " + ", ".join(f"{p['full_order_rightmost']:.2f}" for p in pts)
        + f" 1/s; synthesis {sc['seconds']:.0f} s. Every point's observer runs on the same measurements; the "
        "pressures are the blend of the points' control laws with inverse-distance weights of the measured tip "
        "(bumpless by construction); the circle's feedforward is the same blend of the points' "
        + ("bounded reduced inverse dynamics (each with its full-order static correction). "
           if cs.get("feedforward") == "dynamic" else
           "bounded reduced inverse dynamics (each with its full-order static correction), iterated on the "
           "full-order nominal model. " if cs.get("feedforward") == "iterated" else "inverse statics. ") +
        "Certified: each frozen loop; the scheduled loop on the nonlinear plant is checked by these runs only.", "",
        "| nonlinear plant | to rest, single point | to rest, scheduled | to curled, single point | "
        "to curled, scheduled |", "|---|---|---|---|---|",
        row("ITAE closed loop (mm s²)", None, itae),
        row("ITAE improvement over open loop", "itae", pct),
        row("3 % settling closed loop (s)", None, settle),
        row("settling improvement", "settling_time", pct), "",
        "| circle (max horizontal error after ramp-in, cm) | open loop | closed loop |", "|---|---|---|",
        f"| single point (feedforward on the rest linearization) | {ci['open_loop']['max_error_m'] * 100:.2f} | "
        f"{ci['closed_loop']['max_error_m'] * 100:.2f} |",
        f"| scheduled (blended local feedforward) | {cs['open_loop']['max_error_m'] * 100:.2f} | "
        f"{cs['closed_loop']['max_error_m'] * 100:.2f} |", "",
        "![to curled, scheduled](fig8_to_curled_scheduled.png)", "", "![circle, scheduled](fig9_circle_scheduled.png)",
        "",
    ]
    return lines


def _identification(m) -> list:
    """The identification demo: fitted against hidden parameters, and both controllers on the hidden arm."""
    idr = m["identification"]
    fit = idr["fit"]
    return [
        "## Identification demo", "",
        "A synthetic 120 Hz recording (0.2 mm noise, gaps) of an arm whose parameters are hidden from the fit, made "
        "by the full-order nonlinear model under the pressure schedule `softjax design-experiment` proposes for the "
        "nominal arm" + _design_clause(idr) + ", in a mocap frame rotated and shifted against the model's and with "
        "the pressure log's clock offset, as a real session. The motion is large (markers move by up to "
        + (f"{idr['recording']['max_marker_excursion_m'] * 1e3:.0f} mm" if "recording" in idr else "tens of mm")
        + "), where the linearization about rest is biased: the corrected fit (`--model corrected`: trust-region "
        "rounds on the nonlinear model, its derivative by tangent-linear sensitivities and secant updates between "
        "them, from the nominal TOML values) "
        "estimates alpha, beta and E together with the frame and the clock offset; its std is the nonlinear "
        "model's Fisher sigma.",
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
          f"{_fmt(r['closed_loop']['settling_time_s'], '{:.2f}')} | {_pct(r['improvement_percent']['itae'])} |"
          for k, r in idr["closed_loop"].items()],
        "", _controller_comparison_sentence(idr, m["controller"].get("input_weight")),
        "", "![fit](identification_fit.png)", "", "![identified](identified_to_rest.png)", "",
    ]


def _run_time(m) -> list:
    """Stage times (when computed, cached or not) and the files written."""
    return [
        "## Run time (2-core VM unless stated)", "",
        "| stage | s when computed | from cache in this run |", "|---|---|---|",
        *[f"| {k} | {v:.1f} | {m['cached'].get(k)} |" for k, v in m["timings_s"].items()],
        f"| sum of stages | {sum(m['timings_s'].values()):.1f} | |", f"| this run | {m['total_s']:.1f} | |", "",
        "Cached stages show the time they took when they were computed; a rerun with unchanged inputs takes seconds. "
        "The nonlinear closed-loop experiments dominate: every plant step is a Newton solve of the full-order model.",
        "",
        "Files: `metrics.json`, `lin.npz`, `rom.npz`, `ctrl.npz`, `ctrl_scheduled.npz`, `equilibrium_gravity.vtu`"
        + (", `vtu/<task>/series.pvd` (closed-loop runs, ParaView)." if m.get("vtu_series") else
           "; VTU series of the closed-loop runs with `softjax reproduce --vtu`."), "",
    ]


def report_markdown(m, mesh) -> str:
    """The report (``index.md``) of the metrics dict ``m`` of a run on arm_<mesh>."""
    lines = (_overview(m, mesh) + _regime(m) + _reduction_and_controller(m) + _table1(m) + _circle(m) + _scheduled(m)
             + _mismatch(m) + _identification(m) + _run_time(m))
    return "\n".join(lines)
