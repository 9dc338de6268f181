"""Shared fixtures. softjax enables x64 on import; tests also use strict dtype promotion. softjax is imported
before JAX, as a user's script would, so that its default for closed-over arrays (passed to compiled programs as
arguments) is the one tested."""

from pathlib import Path

import softjax as sj  # noqa: I001  (before jax: see the docstring)

import jax
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")

ROOT = Path(__file__).resolve().parents[1]
MESHES = ROOT / "meshes"


def box_mesh(nx=11, ny=3, nz=3, size=(0.1, 0.01, 0.01)) -> sj.MeshTet:
    """Structured tet mesh of a box (scikit-fem's init_tensor), positively oriented."""
    skfem = pytest.importorskip("skfem")
    m = skfem.MeshTet.init_tensor(
        np.linspace(0, size[0], nx), np.linspace(0, size[1], ny), np.linspace(0, size[2], nz)
    )
    pts, tets = m.p.T.copy(), m.t.T.copy()
    neg = sj.mesh.signed_volumes(pts, tets) < 0
    tets[neg] = tets[neg][:, [0, 2, 1, 3]]
    return sj.MeshTet(pts, tets, source="box")


def hollow_cube(n=4, h=0.01) -> sj.MeshTet:
    """Cube of n^3 cells with the central 2x2x2 (n=4) block of cells removed: one closed cavity 'cavity'."""
    skfem = pytest.importorskip("skfem")
    xs = np.linspace(0, n * h, n + 1)
    m = skfem.MeshTet.init_tensor(xs, xs, xs)
    pts, tets = m.p.T.copy(), m.t.T.copy()
    c = pts[tets].mean(axis=1)
    lo, hi = h * (n // 2 - 1), h * (n // 2 + 1)
    inside = np.all((c > lo) & (c < hi), axis=1)
    tets = tets[~inside]
    neg = sj.mesh.signed_volumes(pts, tets) < 0
    tets[neg] = tets[neg][:, [0, 2, 1, 3]]
    used = np.unique(tets)
    remap = -np.ones(len(pts), int)
    remap[used] = np.arange(len(used))
    pts, tets = pts[used], remap[tets]
    tmp = sj.MeshTet(pts, tets)
    faces = tmp.boundary_faces()
    fc = pts[faces].mean(axis=1)
    on_cavity = np.all((fc > lo - 1e-12) & (fc < hi + 1e-12), axis=1)
    # reverse orientation on purpose: the loader must not trust it
    tri = faces[on_cavity][:, ::-1]
    bottom = faces[np.abs(fc[:, 2]) < 1e-12]
    return sj.MeshTet(pts, tets, triangles={"cavity": tri, "bottom": bottom}, source="hollow_cube")


def write_gmsh(path, points, blocks):
    """gmsh 2.2 file with physical groups: blocks = [(cell type, connectivity, group name)], as a mesher writes."""
    import meshio

    cells, phys, field = [], [], {}
    for k, (kind, data, name) in enumerate(blocks):
        cells.append((kind, data))
        phys.append(np.full(len(data), k + 1))
        field[name] = np.array([k + 1, 3 if kind.startswith("tetra") else 2])
    m = meshio.Mesh(points, cells, cell_data={"gmsh:physical": phys, "gmsh:geometrical": phys}, field_data=field)
    meshio.write(path, m, file_format="gmsh22", binary=False)
    return path


def write_cube_robot(directory, element: str = "P1", extra: str = "", *, young_modulus: float = 1e5,
                     max_pressure: float = 5e3) -> Path:
    """The hollow cube (mm, gmsh file) as a robot: base "bottom" fixed, one actuator "c" on the cavity, a marker
    "tip" on the top face; ``extra`` TOML appended (more markers, damping, gravity). Returns the TOML's path."""
    mesh = hollow_cube()
    directory = Path(directory)
    write_gmsh(directory / "cube.msh", mesh.points * 1e3, [("tetra", mesh.tets, "body")]
               + [("triangle", t, name) for name, t in mesh.triangles.items()])
    path = directory / "cube.toml"
    path.write_text(
        f'[mesh]\nfile = "cube.msh"\nunits = "mm"\nelement = "{element}"\n'
        f'[material]\nyoung_modulus = {young_modulus!r}\npoisson_ratio = 0.4\ndensity = 1070.0\n'
        '[boundary]\nfixed = "bottom"\n'
        f'[[actuator]]\nname = "c"\nsurface = "cavity"\nmax_pressure = {max_pressure!r}\n'
        '[[marker]]\nname = "tip"\nposition = [0.02, 0.02, 0.04]\n' + extra)
    return path


@pytest.fixture(scope="session")
def arm_robot():
    path = MESHES / "arm_coarse.toml"
    if not path.exists():
        pytest.skip("meshes/arm_coarse.toml not generated")
    return sj.load_robot(path)


@pytest.fixture(scope="session")
def arm_model(arm_robot):
    return sj.FEModel.from_robot(arm_robot)


@pytest.fixture(scope="session")
def arm_gravity(arm_model):
    return sj.solve_equilibrium(arm_model)


@pytest.fixture(scope="session")
def arm_ctrl(arm_robot, arm_model, arm_gravity):
    """Linearization at rest, the ROM on the 5 lowest modes and its certified controller (arm_coarse)."""
    from softjax import control as C
    from softjax.rom import reduce_linearization

    lin = sj.linearize(arm_model, arm_gravity.u)
    _, V = sj.lowest_modes(lin.K, lin.M, k=5)
    rom = reduce_linearization(lin, V, 10)
    ctrl = C.synthesize(lin, rom, z_max=arm_robot.max_pressures, verbose=False)
    return lin, rom, ctrl
