"""Geometry and tetrahedral meshing of the ribbed pneumatic soft arm.

The arm is the 3-segment, 12-cavity soft manipulator of Katzschmann et al.,
"Dynamically closed-loop controlled soft robotic arm using a reduced order
finite element model with state observer" (RoboSoft 2019), paper Fig. 2:

* one solid silicone cylinder of radius ``R`` along the z axis, top face at
  ``z = 0`` (clamped to the wall), hanging down to ``z = -(h_base + 3 L_seg)``;
* a passive base of length ``h_base`` followed by three segments of length
  ``L_seg``;
* every segment holds four closed cavities at azimuths 0, 90, 180, 270 deg;
  each cavity is a stack of 16 annular-sector ribs joined by an axial channel.

All lengths are SI metres. gmsh (OpenCASCADE kernel) is imported lazily inside
the functions that need it, so ``import softjax.meshing`` works without gmsh;
:func:`tet_quality`, :func:`marker_positions`, :func:`write_robot_toml` and the
surface helpers only need numpy.

Command line::

    python -m softjax.meshing arm --preset coarse --out meshes/arm_coarse.msh

writes the mesh and, next to it, the robot TOML with the same stem.

The package: :mod:`._geometry` (dimensions, markers, faceted cross-sections; numpy only), :mod:`._presets`
(mesh presets, calibration), :mod:`._gmsh` (the OpenCASCADE model and gmsh options), :mod:`._generate`
(:func:`generate_arm_mesh`), :mod:`._quality` (mesh checks; numpy only), :mod:`._toml` (:func:`write_robot_toml`)
and :mod:`._cli` (the command line).
"""

from __future__ import annotations

from ._cli import main
from ._generate import generate_arm_mesh
from ._geometry import (
    ARM,
    ArmGeometry,
    faceted_cavity_volume,
    faceted_polygons,
    faceted_wall_thickness,
    marker_positions,
    polygon_area,
)
from ._presets import CALIBRATION, PRESETS, RANDOM_SEED, SHIPPED_GMSH_VERSION
from ._quality import is_closed_surface, surface_edge_counts, tet_quality, unoriented_enclosed_volume
from ._toml import write_robot_toml

__all__ = [
    "ArmGeometry",
    "ARM",
    "PRESETS",
    "CALIBRATION",
    "RANDOM_SEED",
    "SHIPPED_GMSH_VERSION",
    "generate_arm_mesh",
    "faceted_polygons",
    "faceted_cavity_volume",
    "faceted_wall_thickness",
    "polygon_area",
    "marker_positions",
    "write_robot_toml",
    "tet_quality",
    "surface_edge_counts",
    "is_closed_surface",
    "unoriented_enclosed_volume",
    "main",
]
