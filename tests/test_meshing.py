"""Tests of the arm geometry / mesh generator and of the shipped meshes."""

import hashlib
import math
from pathlib import Path

import numpy as np
import pytest

gmsh = pytest.importorskip("gmsh")
meshio = pytest.importorskip("meshio")

from softjax import meshing  # noqa: E402

MESHES = Path(__file__).resolve().parents[1] / "meshes"
COARSE = MESHES / "arm_coarse.msh"
PAPER = MESHES / "arm_paper.msh"
GROUPS = ["base", "body"] + [f"cavity_{n}" for n in range(1, 13)]

same_gmsh = pytest.mark.skipif(
    gmsh.__version__ != meshing.SHIPPED_GMSH_VERSION,
    reason=f"shipped meshes were made with gmsh {meshing.SHIPPED_GMSH_VERSION}",
)


def _sha256(path):
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def coarse():
    return meshio.read(COARSE)


def _cavity_tris(mesh, name):
    return mesh.cells_dict["triangle"][mesh.cell_sets_dict[name]["triangle"]]


def test_shipped_coarse_mesh_loads(coarse):
    for g in GROUPS:
        assert g in coarse.cell_sets_dict, g
    assert set(coarse.cell_sets_dict["body"]) == {"tetra"}
    for g in GROUPS[:1] + GROUPS[2:]:
        assert set(coarse.cell_sets_dict[g]) == {"triangle"}, g
    n_tets = len(coarse.cells_dict["tetra"])
    # faceted geometry (the curved one cannot go below ~33k tets); 3k-8k was the
    # wish, but 192 ribs with their own vertices need ~12k tets (meshes/README.md)
    assert 10_000 <= n_tets <= 15_000
    assert len(np.unique(coarse.cells_dict["tetra"])) <= 3_500
    # base = top face z = 0
    base = coarse.cells_dict["triangle"][coarse.cell_sets_dict["base"]["triangle"]]
    assert np.allclose(coarse.points[np.unique(base), 2], 0.0)
    q = meshing.tet_quality(coarse.points, coarse.cells_dict["tetra"])
    assert q["volume_min"] > 0
    assert q["radius_ratio_min"] > 0.02


def test_regular_tet_quality():
    p = np.array([[1, 1, 1], [-1, 1, -1], [1, -1, -1], [-1, -1, 1]], float)  # positive
    q = meshing.tet_quality(p, [[0, 1, 2, 3]])
    assert q["radius_ratio_min"] == pytest.approx(1.0)
    assert q["radius_ratio_mean"] == pytest.approx(1.0)
    dih = math.degrees(math.acos(1 / 3))  # 70.528...
    assert q["dihedral_min_deg"] == pytest.approx(dih)
    assert q["dihedral_max_deg"] == pytest.approx(dih)
    assert q["volume_min"] == pytest.approx(8 / 3)
    # a flattened tet is poor
    flat = p.copy()
    flat[:, 2] *= 0.01
    assert meshing.tet_quality(flat, [[0, 1, 2, 3]])["radius_ratio_min"] < 0.05


def test_cavities_closed_and_equal(coarse):
    vols = []
    for n in range(1, 13):
        tris = _cavity_tris(coarse, f"cavity_{n}")
        assert meshing.is_closed_surface(tris), n
        vols.append(meshing.unoriented_enclosed_volume(coarse.points, tris))
    vols = np.array(vols)
    assert np.ptp(vols) / vols.mean() < 1e-9
    # planar faces: the mesh encloses exactly the faceted CAD volume
    kw = {k: meshing.PRESETS["coarse"][k] for k in ("n_sides", "rib_outer_chords", "channel_sides")}
    assert vols.mean() == pytest.approx(meshing.faceted_cavity_volume(**kw), rel=1e-9)
    assert vols.mean() == pytest.approx(meshing.ARM.cavity_volume, rel=0.2)
    # cavities are disjoint
    nodes = [set(np.unique(_cavity_tris(coarse, f"cavity_{n}")).tolist()) for n in range(1, 13)]
    assert sum(len(s) for s in nodes) == len(set().union(*nodes))


def test_markers_are_nodes(coarse):
    used = np.unique(coarse.cells_dict["tetra"])
    pts = coarse.points[used]
    markers = meshing.marker_positions()
    assert list(markers) == ["m1", "m2", "m3", "tip"]
    for name, xyz in markers.items():
        assert np.hypot(xyz[0], xyz[1]) == pytest.approx(meshing.ARM.radius)
        assert np.linalg.norm(pts - np.asarray(xyz), axis=1).min() < 1e-12, name
    assert markers["tip"][2] == pytest.approx(-0.34)


def test_robot_toml(tmp_path):
    tomllib = pytest.importorskip("tomllib")
    (tmp_path / "sub").mkdir()
    out = tmp_path / "sub" / "arm.toml"
    meshing.write_robot_toml(out, str(tmp_path / "sub" / "arm.msh"))
    d = tomllib.loads(out.read_text())
    assert d["mesh"] == {"file": "arm.msh", "units": "m"}
    assert d["boundary"]["fixed"] == "base"
    assert [a["surface"] for a in d["actuator"]] == [f"cavity_{n}" for n in range(1, 13)]
    assert all(a["max_pressure"] == 200e3 and "pressure_gain" not in a for a in d["actuator"])
    assert {m["name"]: tuple(m["position"]) for m in d["marker"]} == meshing.marker_positions()
    for stem in ("arm_coarse", "arm_paper"):
        shipped = (MESHES / f"{stem}.toml").read_text()
        assert tomllib.loads(shipped)["mesh"]["file"] == f"{stem}.msh"
        # the shipped TOMLs are what the generator writes with the calibration of their preset
        gen = tmp_path / f"{stem}.toml"
        meshing.write_robot_toml(gen, f"{stem}.msh", preset=stem.split("_")[1])
        assert gen.read_text() == shipped


def test_faceted_geometry():
    kw = {k: meshing.PRESETS["coarse"][k] for k in ("n_sides", "rib_outer_chords", "channel_sides")}
    p = meshing.faceted_polygons(meshing.ARM, **kw)
    # marker azimuth (90 deg) is a vertex of the outer polygon, circumradius R
    assert (0.0, meshing.ARM.radius) in p["body"]
    assert np.allclose(np.hypot(*np.asarray(p["body"]).T), meshing.ARM.radius)
    # channel keeps the area of the 3 mm circle
    assert meshing.polygon_area(p["channel"]) == pytest.approx(math.pi * meshing.ARM.channel_radius**2)
    assert meshing.faceted_wall_thickness(**kw) > 0.0019
    for n_sides, chords, ch in [(12, 2, 4), (12, 2, 0), (12, 1, 3)]:
        pp = meshing.faceted_polygons(meshing.ARM, n_sides, chords, ch)
        assert meshing.polygon_area(pp["channel"]) == pytest.approx(math.pi * 0.0015**2)
        assert meshing.polygon_area(pp["rib"]) > 0


@same_gmsh
def test_coarse_regenerates_identically(tmp_path):
    # ~5 s
    s = meshing.generate_arm_mesh(tmp_path / "arm_coarse.msh", preset="coarse")
    assert s["sha256"] == _sha256(COARSE)
    assert s["n_tets"] == len(meshio.read(COARSE).cells_dict["tetra"])


@pytest.mark.slow
@same_gmsh
def test_paper_regenerates_identically(tmp_path):
    s = meshing.generate_arm_mesh(tmp_path / "arm_paper.msh", preset="paper")
    assert s["sha256"] == _sha256(PAPER)
    assert 40_000 <= s["n_tets"] <= 50_000
    assert 11_000 <= s["n_nodes"] <= 13_000
    v = np.asarray(s["cavity_volumes"])
    assert np.ptp(v) / v.mean() < 0.02
    assert all(m["node_distance"] < 1e-12 for m in s["markers"].values())


@pytest.mark.slow
def test_coarse_curved_preset(tmp_path):
    s = meshing.generate_arm_mesh(tmp_path / "arm_cc.msh", preset="coarse-curved")
    assert 30_000 <= s["n_tets"] <= 40_000
    assert s["quality"]["radius_ratio_min"] > 0.05
    assert s["cavity_volume_faceted"] is None
