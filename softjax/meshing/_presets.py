"""Mesh presets (gmsh settings per preset), the determinism seed, the gmsh version of the shipped meshes and the
calibrated material/damping/actuation of the shipped arm's robot TOMLs."""

from __future__ import annotations

__all__ = ["PRESETS", "RANDOM_SEED", "SHIPPED_GMSH_VERSION", "CALIBRATION"]

# Mesh presets.
#
# The element size is a radial ramp (gmsh MathEval background field)
#     h(r) = size_core + (size_wall - size_core) * r / R,
# i.e. ``size_wall`` on the outer surface, where the 2 mm wall between the
# ribs and the skin needs the smallest elements, and up to ``size_core`` on
# the axis. The side faces of every rib (outer / inner arc faces and the two
# radial end faces) are meshed transfinitely (structured, no interior nodes)
# with ``arc_outer`` / ``arc_inner`` / ``radial`` / ``vertical`` segments on
# their edges: unstructured triangulations of those thin curved faces
# produced flat boundary slivers (radius ratio ~0.03). ``algorithm_2d`` is
# gmsh's Mesh.Algorithm (1 = MeshAdapt gave the best count/quality trade-off),
# ``netgen`` Mesh.OptimizeNetgen.
#
# The full curved 192-rib geometry has ~1,300 boundary faces; about 33k tets
# is the least that keeps the radius ratio above ~0.05 ("coarse-curved").
# "coarse" therefore meshes the faceted variant (planar faces, see
# build_arm_faceted): ~12.5k tets. "paper" (curved) reproduces the paper's
# mesh size (45,116 tets / 11,810 nodes).
PRESETS: dict[str, dict] = {
    # faceted geometry (see build_arm_faceted): planar faces only. 12-gon body,
    # trapezoid ribs (1 outer chord), triangular channel notch on the inner chord.
    # MeshAdapt 2D, no Netgen pass (it added nodes and made slivers here),
    # every cavity edge one segment (cavity_edge > longest rib edge).
    "coarse": dict(faceted=True, n_sides=12, rib_outer_chords=1, channel_sides=3,
                   size_max=0.015, size_min=0.0, extend_from_boundary=0, cavity_edge=0.02,
                   algorithm_2d=1, netgen=0, optimize_threshold=0.3),
    # curved (exact CAD) geometry
    "coarse-curved": dict(size_core=0.04, size_wall=0.008, arc_outer=3, arc_inner=1, radial=2,
                          vertical=1, circle_points=3, algorithm_2d=1, netgen=1),
    "paper": dict(size_core=0.04, size_wall=0.007, arc_outer=4, arc_inner=1, radial=3,
                  vertical=1, circle_points=3, algorithm_2d=1, netgen=1),
}

RANDOM_SEED = 1234

#: gmsh version that produced the shipped ``meshes/arm_*.msh`` (byte-identical
#: regeneration is only guaranteed with the same gmsh build).
SHIPPED_GMSH_VERSION = "4.15.2"

#: material, damping and actuation of the shipped arm (meshes/README.md, docs/calibration/): Dragon Skin 30,
#: max_pressure 200 kPa; Rayleigh damping calibrated to the paper's open-loop settling times on each mesh; the
#: faceted coarse mesh's pressure_gain calibrated to arm_paper's single-cavity response (scripts/calibrate_arm.py)
CALIBRATION = {
    "paper": {"young_modulus": 983000.0, "poisson_ratio": 0.45, "density": 1080.0, "rayleigh_alpha": 0.228,
              "rayleigh_beta": 0.001125, "max_pressure": 200e3, "pressure_gain": 1.0},
    "coarse": {"young_modulus": 983000.0, "poisson_ratio": 0.45, "density": 1080.0, "rayleigh_alpha": 0.063,
               "rayleigh_beta": 0.00163, "max_pressure": 200e3, "pressure_gain": 2.28},
}
