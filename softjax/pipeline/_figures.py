"""Figures of the reproduce report (PNG, matplotlib with the Agg backend, imported when a figure is drawn)."""

from __future__ import annotations

import numpy as np

__all__ = ["render_arm", "plot_open_loop", "plot_circle", "plot_workspace", "plot_singular_values"]


def render_arm(model, states, path, titles, scale: float = 1.0):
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


def plot_open_loop(results, path):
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


def plot_circle(res, path):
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


def plot_workspace(st, exps, model, path):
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


def plot_singular_values(sv, k, path):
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

