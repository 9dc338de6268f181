"""Bad input gives a clear error naming the problem (mesh, TOML, CLI)."""

import json
import textwrap

import meshio
import numpy as np
import pytest

import softjax as sj
from softjax.cli import main, parse_pressure

from conftest import box_mesh, hollow_cube


def write(mesh: sj.MeshTet, path):
    """Write a gmsh 2.2 file with physical groups (meshio), as a user's mesher would."""
    path = path.with_suffix(".msh")
    cells, phys, field = [("tetra", mesh.tets)], [np.full(len(mesh.tets), 1)], {"body": np.array([1, 3])}
    for k, (name, tri) in enumerate(mesh.triangles.items()):
        cells.append(("triangle", tri))
        phys.append(np.full(len(tri), k + 2))
        field[name] = np.array([k + 2, 2])
    m = meshio.Mesh(mesh.points, cells, cell_data={"gmsh:physical": phys, "gmsh:geometrical": phys}, field_data=field)
    meshio.write(path, m, file_format="gmsh22", binary=False)
    return path


def test_roundtrip_through_meshio_keeps_groups(tmp_path):
    m = hollow_cube()
    p = write(m, tmp_path / "c.vtu")
    m2 = sj.load_mesh(p)
    assert m2.n_tets == m.n_tets and set(m2.triangles) == {"cavity", "bottom"}
    assert set(m2.tet_groups) == {"body"}
    mm = sj.load_mesh(write(sj.MeshTet(m.points * 1e3, m.tets, m.triangles), tmp_path / "mm.vtu"), units="mm")
    np.testing.assert_allclose(mm.points, m.points)


def test_inverted_tet_is_reported(tmp_path):
    m = box_mesh(4, 3, 3)
    tets = m.tets.copy()
    tets[7] = tets[7][[1, 0, 2, 3]]
    with pytest.raises(sj.MeshError, match=r"1 inverted tets .*\[7\]"):
        sj.load_mesh(write(sj.MeshTet(m.points, tets), tmp_path / "inv.vtu"))


def test_degenerate_tet_is_reported(tmp_path):
    m = box_mesh(4, 3, 3)
    pts = m.points.copy()
    a, b, c, d = m.tets[3]
    pts[d] = (pts[a] + pts[b] + pts[c]) / 3  # flat tet (and others around it)
    with pytest.raises(sj.MeshError, match="degenerate|inverted"):
        sj.load_mesh(write(sj.MeshTet(pts, m.tets), tmp_path / "deg.vtu"))


def test_isolated_node_duplicate_and_nonmanifold(tmp_path):
    m = box_mesh(4, 3, 3)
    pts = np.vstack([m.points, [[1.0, 1.0, 1.0]]])
    with pytest.raises(sj.MeshError, match="isolated nodes"):
        sj.load_mesh(write(sj.MeshTet(pts, m.tets), tmp_path / "iso.vtu"))
    with pytest.raises(sj.MeshError, match="duplicated tetrahedra"):
        sj.MeshTet(m.points, np.vstack([m.tets, m.tets[:1]])).validate()
    # a face shared by three tets: add a tet on top of an interior face
    faces, counts, owner, _ = sj.mesh._face_table(m.tets)
    f = faces[np.where(counts == 2)[0][0]]
    apex = len(m.points)
    p2 = np.vstack([m.points, [[0.5, 0.5, 0.5]]])
    t = np.array([f[0], f[1], f[2], apex])
    if sj.mesh.signed_volumes(p2, t[None])[0] < 0:
        t = t[[1, 0, 2, 3]]
    with pytest.raises(sj.MeshError, match="non-manifold"):
        sj.MeshTet(p2, np.vstack([m.tets, t])).validate()


def test_malformed_quadratic_tets_rejected(tmp_path):
    """10-node tets are read (tests/test_p2.py); ones whose edge nodes are other tets' vertices are an error."""
    m = box_mesh(3, 2, 2)
    t10 = np.hstack([m.tets, m.tets, m.tets[:, :2]])
    p = tmp_path / "q.vtu"
    meshio.write(p, meshio.Mesh(m.points, [("tetra10", t10)]))
    with pytest.raises(sj.MeshError, match="both a tet vertex and an edge node"):
        sj.load_mesh(p)


def test_cavity_checks():
    m = hollow_cube()
    # open surface: drop one triangle
    bad = sj.MeshTet(m.points, m.tets, {"cavity": m.triangles["cavity"][1:]})
    with pytest.raises(sj.MeshError, match="not closed"):
        sj.oriented_cavity_surface(bad, "cavity")
    dup = sj.MeshTet(m.points, m.tets, {"cavity": np.vstack([m.triangles["cavity"], m.triangles["cavity"][:1]])})
    with pytest.raises(sj.MeshError, match="duplicated"):
        sj.oriented_cavity_surface(dup, "cavity")
    with pytest.raises(sj.MeshError, match="'nope' not found"):
        sj.oriented_cavity_surface(m, "nope")
    # the outer boundary encloses material, not a void
    outer = sj.MeshTet(m.points, m.tets, {"outer": box_outer(m)})
    with pytest.raises(sj.MeshError, match="encloses material"):
        sj.oriented_cavity_surface(outer, "outer")


def box_outer(m):
    faces = m.boundary_faces()
    fc = m.points[faces].mean(axis=1)
    lo, hi = m.points.min(0), m.points.max(0)
    on = np.any((np.abs(fc - lo) < 1e-12) | (np.abs(fc - hi) < 1e-12), axis=1)
    return faces[on]


def test_marker_outside_mesh():
    m = box_mesh(4, 3, 3)
    with pytest.raises(sj.MeshError, match="marker 'tip' .* outside the mesh"):
        sj.FEModel(m, markers={"tip": (0.2, 0.0, 0.0)})
    # in millimetres by mistake -> outside as well, and the message says metres
    with pytest.raises(sj.MeshError, match="metres"):
        sj.FEModel(m, markers={"m1": (50.0, 5.0, 5.0)})
    model = sj.FEModel(m, markers={"mid": (0.05, 0.005, 0.005)})
    np.testing.assert_allclose(model.marker_rest[0], [0.05, 0.005, 0.005], atol=1e-15)


ROBOT = """
[mesh]
file = "{mesh}"
units = "m"
[material]
young_modulus = {E}
poisson_ratio = 0.45
density = 1070.0
[damping]
rayleigh_alpha = 0.1
rayleigh_beta = 0.01
[boundary]
fixed = "{fixed}"
[[actuator]]
name = "c"
surface = "{surface}"
max_pressure = 20e3
[[marker]]
name = "top"
position = [0.02, 0.02, 0.04]
"""


def robot_file(tmp_path, **kw):
    m = hollow_cube()
    write(m, tmp_path / "cube.msh")
    vals = dict(mesh="cube.msh", E=1e5, fixed="bottom", surface="cavity")
    vals.update(kw)
    p = tmp_path / "robot.toml"
    p.write_text(ROBOT.format(**vals))
    return p


def test_robot_toml_errors(tmp_path):
    r = sj.load_robot(robot_file(tmp_path))
    model = sj.FEModel.from_robot(r)
    assert model.m == 1 and model.marker_names == ["top"]
    with pytest.raises(sj.RobotConfigError, match="young_modulus .* implausible"):
        sj.load_robot(robot_file(tmp_path, E=0.1))  # MPa by mistake
    with pytest.raises(sj.MeshError, match="group 'base' not found"):
        sj.FEModel.from_robot(sj.load_robot(robot_file(tmp_path, fixed="base")))
    with pytest.raises(sj.MeshError, match="surface group 'cav', which is not in the mesh"):
        sj.FEModel.from_robot(sj.load_robot(robot_file(tmp_path, surface="cav")))
    with pytest.raises(sj.MeshError, match="not found"):
        sj.FEModel.from_robot(sj.load_robot(robot_file(tmp_path, mesh="missing.msh")))
    p = tmp_path / "bad.toml"
    p.write_text("[mesh]\nfile = 'x.msh'\n")
    with pytest.raises(sj.RobotConfigError, match=r"missing \[material\]"):
        sj.load_robot(p)
    with pytest.raises(sj.RobotConfigError, match="unknown actuator 'cavity_99'"):
        r.pressure_vector({"cavity_99": 1e3})
    assert r.actuators[0].pressure_gain == 1.0  # default: a geometrically faithful mesh
    text = robot_file(tmp_path).read_text()
    p.write_text(text.replace("max_pressure = 20e3", "max_pressure = 20e3\npressure_gain = 0"))
    with pytest.raises(sj.RobotConfigError, match=r"pressure_gain must be in \(0, 100\)"):
        sj.load_robot(p)
    p.write_text(text.replace("units = ", "element = 'P2'\nunits = ") if "units = " in text else
                 text.replace("[mesh]\n", "[mesh]\nelement = 'P2'\n"))
    assert sj.load_robot(p).element == "P2" and sj.load_robot(robot_file(tmp_path)).element == "P1"
    p.write_text(text.replace("[mesh]\n", "[mesh]\nelement = 'Q1'\n"))
    with pytest.raises(sj.RobotConfigError, match=r"element must be 'P1' or 'P2'"):
        sj.load_robot(p)


def test_cli_errors_are_one_line(tmp_path, capsys):
    p = robot_file(tmp_path, fixed="base")
    assert main(["equilibrium", str(p), "--json"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "group 'base' not found" in err[0]
    assert parse_pressure("c=30kPa") == ("c", 30e3)
    assert parse_pressure("c=300mbar") == ("c", 3e4)
    assert main(["equilibrium", str(robot_file(tmp_path)), "--pressure", "c=3psi"]) == 2
    assert "unknown unit" in capsys.readouterr().err


def test_cli_equilibrium_json(tmp_path, capsys):
    p = robot_file(tmp_path)
    assert main(["equilibrium", str(p), "--pressure", "c=10kPa", "--json", "--out", str(tmp_path / "q.vtu")]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["converged"] and set(out["markers"]) == {"top"} and out["cavity_volumes"]["c"] > 8e-6
    assert (tmp_path / "q.vtu").exists()


def _one_line_error(capsys, *needles):
    err = capsys.readouterr().err
    lines = err.splitlines()
    assert err and not err.startswith("\n") and len(lines) == 1, err
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


def test_cli_checks_arguments_before_loading_anything(tmp_path, capsys):
    """Bad numbers and missing input files fail in well under a second (before the mesh is read), one line each."""
    import time

    p = robot_file(tmp_path)
    sched = tmp_path / "s.csv"
    sched.write_text("time_s,c\n0,0\n0.1,10\n")
    cases = [
        (["modes", str(p), "-n", "0"], ["-n must be > 0"]),
        (["simulate", str(p), "--schedule", str(sched), "--duration", "-1", "--dt", "0.01", "--out", "o.csv"],
         ["--duration must be > 0, got -1"]),
        (["simulate", str(p), "--schedule", str(tmp_path / "none.csv"), "--duration", "1", "--dt", "0.01",
          "--out", "o.csv"], ["schedule not found", "none.csv"]),
        (["simulate", str(p), "--schedule", str(sched), "--duration", "0.1", "--dt", "1", "--out", "o.csv"],
         ["--dt 1 s is longer than --duration 0.1 s"]),
        (["equilibrium", str(tmp_path / "nope.toml")], ["robot TOML not found"]),
        (["equilibrium", str(p), "--pressure", "c"], ["NAME=VALUE"]),
        (["record", str(p), "--schedule", str(sched), "--duration", "1", "--out", "r.csv", "--dropout", "1.5"],
         ["--dropout"]),
        (["experiment", str(p), "--controller", str(tmp_path / "c.npz"), "--task", "to-rest"],
         ["controller file not found"]),
        (["design-experiment", str(p), "--duration", "4", "--out", "d.csv", "--valve-bandwidth", "0"],
         ["--valve-bandwidth must be > 0"]),
    ]
    for argv, needles in cases:
        t0 = time.perf_counter()
        assert main(argv) == 2, argv
        assert time.perf_counter() - t0 < 1.0, argv
        line = _one_line_error(capsys, *needles)
        assert line.startswith(f"softjax {argv[0]}: error: "), line


def test_cli_warns_on_pressure_units_and_limits(tmp_path, capsys):
    """kPa numbers read as Pa warn and name the option; values above max_pressure name the limit and say that they
    were clipped, the same in equilibrium and simulate."""
    p = robot_file(tmp_path)  # max_pressure 20 kPa
    assert main(["equilibrium", str(p), "--pressure", "c=15", "--json"]) == 0
    err = capsys.readouterr().err
    assert "warning: --pressure: the largest pressure is 15 Pa" in err and "write e.g. c=15kPa" in err
    assert main(["equilibrium", str(p), "--pressure", "c=90kPa", "--json"]) == 0
    captured = capsys.readouterr()
    assert "c up to 90 kPa > max_pressure 20 kPa: clipped to max_pressure" in captured.err
    clipped = json.loads(captured.out)["cavity_volumes"]["c"]
    assert main(["equilibrium", str(p), "--pressure", "c=20kPa", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["cavity_volumes"]["c"] == pytest.approx(clipped, rel=1e-12)

    sched = tmp_path / "kpa.csv"
    sched.write_text("time_s,c\n0,0\n0.02,15\n")  # kPa numbers in a file read as Pa
    base = ["simulate", str(p), "--schedule", str(sched), "--duration", "0.04", "--dt", "0.01", "--model", "linear",
            "--quiet", "--out", str(tmp_path / "m.csv")]
    assert main(base) == 0
    err = capsys.readouterr().err
    assert "warning:" in err and "15 Pa" in err and "--pressure-units kPa" in err
    assert main(base + ["--pressure-units", "kPa"]) == 0
    assert "warning" not in capsys.readouterr().err
    sched.write_text("time_s,c\n0,0\n0.02,30\n")
    assert main(base + ["--pressure-units", "kPa"]) == 0
    assert "c up to 30 kPa > max_pressure 20 kPa: clipped to max_pressure" in capsys.readouterr().err
