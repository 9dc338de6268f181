"""Output files: VTU of the deformed body (displacement, J, von Mises stress) for ParaView."""

from __future__ import annotations

from pathlib import Path

import jax.numpy as jnp
import numpy as np

from .fem import FEModel, Material, lame

__all__ = ["element_stress", "write_vtu", "write_vtu_series"]


def element_stress(model: FEModel, u, material: Material):
    """Deformation gradient F, J = det F and Cauchy stress of the neo-Hookean law per element (P1: (E, 3, 3), (E,),
    (E, 3, 3)) or per element and quadrature point (P2: (E, Q, 3, 3), (E, Q), (E, Q, 3, 3)).

    sigma = mu/J (F F^T - I) + lam ln(J)/J I.
    """
    F = np.asarray(model.deformation_gradients(jnp.asarray(u)))
    if F.shape[1] == 1:
        F = F[:, 0]
    J = np.linalg.det(F)
    mu, lam = lame(float(material.young_modulus), float(material.poisson_ratio))
    b = F @ np.swapaxes(F, -1, -2)
    eye = np.eye(3)
    with np.errstate(divide="ignore", invalid="ignore"):
        sigma = (mu / J)[..., None, None] * (b - eye) + (lam * np.log(J) / J)[..., None, None] * eye
    return F, J, sigma


def von_mises(sigma):
    s = sigma - np.trace(sigma, axis1=-2, axis2=-1)[..., None, None] * np.eye(3) / 3.0
    return np.sqrt(1.5 * np.einsum("...ij,...ij->...", s, s))


def write_vtu(path, model: FEModel, u, material: Material, *, extra_point_data=None) -> Path:
    """Write the deformed mesh (positions in m) with displacement (m), J and von Mises stress (Pa).

    P2 models are written as VTK quadratic tetrahedra (``tetra10``), cell values averaged over quadrature points."""
    import meshio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    q = model.deformed_points(u)
    disp = q - model.mesh.points
    _, J, sigma = element_stress(model, u, material)
    vm = von_mises(sigma)
    if J.ndim == 2:  # P2: one value per cell, the volume-weighted mean over its quadrature points
        w = model.quadrature_weights / model.quadrature_weights.sum(axis=1, keepdims=True)
        J, vm = (w * J).sum(axis=1), (w * vm).sum(axis=1)
    pdata = {"displacement": disp}
    if extra_point_data:
        pdata.update(extra_point_data)
    cell = "tetra" if model.mesh.order == 1 else "tetra10"  # VTK quadratic tetra: same node order as ours
    meshio.write(
        path,
        meshio.Mesh(q, [(cell, model.mesh.element_nodes)], point_data=pdata,
                    cell_data={"J": [J], "von_mises_Pa": [vm]}),
    )
    return path


def write_vtu_series(directory, model: FEModel, trajectory, material: Material) -> Path:
    """VTU file per stored state of a :class:`~softjax.dynamics.Trajectory` plus ``series.pvd`` for ParaView."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    if trajectory.states_u is None:
        raise ValueError("the trajectory stored no states (run with stride=k)")
    entries = []
    for i, (t, u) in enumerate(zip(trajectory.state_times, trajectory.states_u)):
        name = f"state_{i:05d}.vtu"
        write_vtu(directory / name, model, u, material)
        entries.append(f'    <DataSet timestep="{t:.9g}" group="" part="0" file="{name}"/>')
    pvd = directory / "series.pvd"
    pvd.write_text(
        '<?xml version="1.0"?>\n<VTKFile type="Collection" version="0.1">\n  <Collection>\n'
        + "\n".join(entries) + "\n  </Collection>\n</VTKFile>\n"
    )
    return pvd
