"""Output files: VTU of the deformed body (displacement, J, von Mises stress) for ParaView."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .fem import FEModel, Material, lame

__all__ = ["element_stress", "write_vtu", "write_vtu_series"]


def element_stress(model: FEModel, u, material: Material):
    """Per-tet deformation gradient F, J = det F and Cauchy stress of the neo-Hookean law.

    sigma = mu/J (F F^T - I) + lam ln(J)/J I.
    """
    x = model.deformed_points(u)[model.mesh.tets]
    ds = np.transpose(x[:, 1:] - x[:, :1], (0, 2, 1))
    F = ds @ model.dm_inv
    J = np.linalg.det(F)
    mu, lam = lame(float(material.young_modulus), float(material.poisson_ratio))
    b = F @ np.transpose(F, (0, 2, 1))
    eye = np.eye(3)[None]
    with np.errstate(divide="ignore", invalid="ignore"):
        sigma = (mu / J)[:, None, None] * (b - eye) + (lam * np.log(J) / J)[:, None, None] * eye
    return F, J, sigma


def von_mises(sigma):
    s = sigma - np.trace(sigma, axis1=1, axis2=2)[:, None, None] * np.eye(3)[None] / 3.0
    return np.sqrt(1.5 * np.einsum("eij,eij->e", s, s))


def write_vtu(path, model: FEModel, u, material: Material, *, extra_point_data=None) -> Path:
    """Write the deformed mesh (positions in m) with displacement (m), J and von Mises stress (Pa)."""
    import meshio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    q = model.deformed_points(u)
    disp = q - model.mesh.points
    _, J, sigma = element_stress(model, u, material)
    pdata = {"displacement": disp}
    if extra_point_data:
        pdata.update(extra_point_data)
    meshio.write(
        path,
        meshio.Mesh(q, [("tetra", model.mesh.tets)], point_data=pdata,
                    cell_data={"J": [J], "von_mises_Pa": [von_mises(sigma)]}),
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
