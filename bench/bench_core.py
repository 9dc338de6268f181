"""Core benchmarks (issue 2): FEM kernels and equilibrium on arm_paper; cantilever vs scikit-fem.

    python bench/bench_core.py [--mesh paper|coarse] [--skip-skfem] [--repeat 5]

Prints medians and the speed-up over scikit-fem on the same cantilever mesh and tolerance.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

import softjax as sj  # noqa: E402,I001  (before jax: softjax's default for closed-over arrays)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from softjax import fem  # noqa: E402
from softjax.linalg import SparseSolver  # noqa: E402


def median_time(fn, repeat):
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        jax.block_until_ready(out)
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def bench_arm(mesh: str, repeat: int, element: str = "P1", pressure_gain: float | None = None) -> dict:
    import dataclasses

    robot = dataclasses.replace(sj.load_robot(ROOT / "meshes" / f"arm_{mesh}.toml"), element=element)
    if pressure_gain is not None:
        robot = dataclasses.replace(robot, actuators=tuple(dataclasses.replace(a, pressure_gain=pressure_gain)
                                                           for a in robot.actuators))
    t = time.perf_counter()
    model = sj.FEModel.from_robot(robot)
    setup = time.perf_counter() - t
    mat = sj.Material(robot.young_modulus, robot.poisson_ratio, robot.density)
    z = jnp.zeros(model.m)
    g = jnp.asarray(robot.gravity)
    u = jnp.zeros(model.n)
    res = {"mesh": mesh, "element": element, "nodes": model.mesh.n_nodes, "tets": model.mesh.n_tets, "free_dofs": model.n,
           "nnz": model.pattern.nnz, "model_setup_s": setup}

    # compile times (first call) of every kernel used by Newton
    t = time.perf_counter()
    jax.block_until_ready(model.residual(u, mat, z, g))
    jax.block_until_ready(model.energy(u, mat, z, g))
    jax.block_until_ready(model.tangent_values(u, mat, z))
    jax.block_until_ready(model.element_jacobians(u))
    jax.block_until_ready(model.actuation_matrix(u))
    jax.block_until_ready(model.gravity_force(mat, g))
    res["jit_compile_s"] = time.perf_counter() - t

    # kernels timed at the (physical) equilibrium under gravity; the first solve compiles the Newton program
    t = time.perf_counter()
    u = jnp.asarray(sj.solve_equilibrium(model).u)
    res["first_equilibrium_s"] = time.perf_counter() - t
    cells = model.mesh.element_nodes
    hess = lambda: model.element_hessians(u, mat)  # noqa: E731 - the model's own kernel (P1 or P2 layout)
    hess().block_until_ready()
    res["force_s"] = median_time(lambda: model.residual(u, mat, z, g), repeat)
    res["element_hessians_s"] = median_time(hess, repeat)
    he = hess().reshape(-1)
    scatter = jnp.asarray(model.pattern.tet_scatter)
    nnz = model.pattern.nnz
    assemble = jax.jit(lambda v: jax.ops.segment_sum(v, scatter, num_segments=nnz + 1)[:nnz])
    assemble(he).block_until_ready()
    res["assembly_s"] = median_time(lambda: assemble(he), repeat)
    res["tangent_total_s"] = median_time(lambda: model.tangent_values(u, mat, z), repeat)
    K = model.pattern.symmetric_csc(model.tangent_values(u, mat, z))
    solver = SparseSolver()
    solver.factorize(K)
    res["factorization_method"] = solver.method
    res["factorization_s"] = median_time(lambda: solver.factorize(K), repeat)
    f = solver.factorize(K)
    b = np.asarray(model.residual(u, mat, z, g))
    res["solve_s"] = median_time(lambda: f.solve(b), repeat)

    def newton_iteration():
        r = model.residual(u, mat, z, g)
        A = model.pattern.symmetric_csc(model.tangent_values(u, mat, z))
        du = solver.factorize(A, positive_definite=True).solve(np.asarray(r))
        cand = u - jnp.asarray(du)
        model.element_jacobians(cand).block_until_ready()
        return model.energy(cand, mat, z, g)

    res["newton_iteration_s"] = median_time(newton_iteration, repeat)
    ts, its = [], None
    for _ in range(max(1, repeat // 2)):
        t = time.perf_counter()
        eq = sj.solve_equilibrium(model)
        ts.append(time.perf_counter() - t)
        its = eq.iterations
    res["equilibrium_gravity_s"] = statistics.median(ts)
    res["equilibrium_gravity_iterations"] = its
    if cells.shape[1] in fem._SOA_NODES:  # baseline in the same run: P1 with the per-element (vmap) kernels, same mesh and state
        fem._SOA_NODES, keep = (), fem._SOA_NODES
        try:
            base = sj.FEModel.from_robot(robot)
        finally:
            fem._SOA_NODES = keep
        jax.block_until_ready(base.energy_and_residual(u, mat, z, g))
        jax.block_until_ready(base.tangent_values(u, mat, z))
        for key, fn in (("energy_and_force", lambda m: m.energy_and_residual(u, mat, z, g)),
                        ("tangent_total", lambda m: m.tangent_values(u, mat, z))):
            for _ in range(2):  # alternate the two (this VM's speed drifts within minutes)
                for tag, m in (("per_element", base), ("soa", model)):
                    res.setdefault(f"{key}_{tag}_s", []).append(median_time(lambda: fn(m), repeat))
        for k in [k for k in res if k.endswith(("_per_element_s", "_soa_s"))]:
            res[k] = min(res[k])
    return res


def bench_cantilever(skip_skfem: bool, nx: int = 57, ny: int = 7, nz: int = 7) -> dict:
    import skfem

    m = skfem.MeshTet.init_tensor(np.linspace(0, 0.1, nx), np.linspace(0, 0.01, ny), np.linspace(0, 0.01, nz))
    pts, tets = m.p.T.copy(), m.t.T.copy()
    neg = sj.mesh.signed_volumes(pts, tets) < 0
    tets[neg] = tets[neg][:, [0, 2, 1, 3]]
    mesh = sj.MeshTet(pts, tets, source="cantilever")
    fixed = np.where(pts[:, 0] < 1e-12)[0]
    mat = sj.Material(1e5, 0.45, 1070.0)
    G = np.array([0.0, 0.0, -9.81])
    tip = pts[:, 0] > 0.1 - 1e-9
    out = {"tets": len(tets), "dofs": 3 * (len(pts) - len(fixed)), "rtol": 1e-10, "load_steps": 10}
    # softjax: cold (includes model setup + jit compile) and warm
    t = time.perf_counter()
    model = sj.FEModel(mesh, fixed_nodes=fixed)
    r = sj.solve_equilibrium(model, mat, None, G, rtol=1e-10)
    out["softjax_cold_s"] = time.perf_counter() - t
    t = time.perf_counter()
    r = sj.solve_equilibrium(model, mat, None, G, rtol=1e-10)
    out["softjax_s"] = time.perf_counter() - t
    out["softjax_iterations"] = r.iterations
    U = model.deformed_points(r.u) - pts
    out["softjax_tip_z"] = float(U[tip, 2].mean())
    if not skip_skfem:
        from skfem_reference import solve_cantilever_skfem

        Us, its, secs = solve_cantilever_skfem(pts, tets, fixed, *mat, G, load_steps=10, rtol=1e-10)
        out.update(skfem_s=secs, skfem_iterations=its, skfem_tip_z=float(Us[tip, 2].mean()),
                   max_abs_diff_m=float(np.abs(U - Us).max()))
        out["speedup_warm"] = secs / out["softjax_s"]
        out["speedup_cold"] = secs / out["softjax_cold_s"]
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--mesh", default="paper")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--skip-skfem", action="store_true")
    ap.add_argument("--json", default=None, help="also write results to this file")
    a = ap.parse_args()
    import scipy

    info = {"machine": f"{platform.node()} {platform.machine()} {os.cpu_count()} cores",
            "python": platform.python_version(), "jax": jax.__version__, "numpy": np.__version__,
            "scipy": scipy.__version__, "cholmod": sj.HAVE_CHOLMOD, "devices": str(jax.devices())}
    arm = bench_arm(a.mesh, a.repeat)
    cant = bench_cantilever(a.skip_skfem)
    result = {"info": info, "arm": arm, "cantilever": cant}
    print(json.dumps(result, indent=1))
    print()
    print(f"arm_{a.mesh}: {arm['tets']} tets, {arm['free_dofs']} free DOFs")
    for k in ("force_s", "element_hessians_s", "assembly_s", "tangent_total_s", "factorization_s", "solve_s", "newton_iteration_s",
              "equilibrium_gravity_s", "jit_compile_s", "energy_and_force_per_element_s", "energy_and_force_soa_s",
              "tangent_total_per_element_s", "tangent_total_soa_s"):
        if k in arm:
            print(f"  {k:32s} {arm[k]:9.4f}")
    if "skfem_s" in cant:
        print(f"cantilever {cant['tets']} tets: softjax {cant['softjax_s']:.2f} s (cold {cant['softjax_cold_s']:.2f} s), "
              f"scikit-fem {cant['skfem_s']:.2f} s -> {cant['speedup_warm']:.1f}x warm, {cant['speedup_cold']:.1f}x cold; "
              f"tip z {cant['softjax_tip_z']:.10f} vs {cant['skfem_tip_z']:.10f}")
    if a.json:
        Path(a.json).write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
