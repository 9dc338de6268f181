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
"""

from __future__ import annotations

import argparse
import hashlib
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = [
    "ArmGeometry",
    "ARM",
    "PRESETS",
    "SHIPPED_GMSH_VERSION",
    "generate_arm_mesh",
    "faceted_polygons",
    "faceted_cavity_volume",
    "faceted_wall_thickness",
    "marker_positions",
    "write_robot_toml",
    "tet_quality",
    "surface_edge_counts",
    "is_closed_surface",
    "enclosed_volume",
    "main",
]


# --------------------------------------------------------------------------
# geometry
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class ArmGeometry:
    """Every dimension of the arm (SI metres, angles in degrees)."""

    radius: float = 0.0225  # outer radius R (diameter 4.5 cm)
    base_length: float = 0.01  # passive base, z in [-base_length, 0]
    segment_length: float = 0.11
    n_segments: int = 3
    cavities_per_segment: int = 4  # at azimuths j * 360 / cavities_per_segment
    rib_count: int = 16
    rib_height: float = 0.0031
    rib_gap: float = 0.003
    rib_angle_deg: float = 60.0  # angular width of one rib, centred on the cavity azimuth
    rib_r_inner: float = 0.005
    rib_r_outer: float = 0.0205  # 2 mm wall to the outer surface
    channel_radius: float = 0.0015
    channel_r: float = 0.012  # radial position of the channel axis
    marker_azimuth_deg: float = 90.0  # markers on the arm's back (+y)

    @property
    def length(self) -> float:
        """Total arm length (base + segments)."""
        return self.base_length + self.n_segments * self.segment_length

    @property
    def stack_height(self) -> float:
        """Height of one rib stack (= one cavity)."""
        return self.rib_count * self.rib_height + (self.rib_count - 1) * self.rib_gap

    @property
    def cavity_volume(self) -> float:
        """Exact (CAD) volume of one cavity: ribs + channel pieces in the gaps."""
        rib = math.radians(self.rib_angle_deg) / 2 * (self.rib_r_outer**2 - self.rib_r_inner**2) * self.rib_height
        gap = math.pi * self.channel_radius**2 * self.rib_gap
        return self.rib_count * rib + (self.rib_count - 1) * gap

    @property
    def n_cavities(self) -> int:
        return self.n_segments * self.cavities_per_segment

    def segment_z_range(self, k: int) -> tuple[float, float]:
        """(z_bottom, z_top) of segment ``k`` (0 = top segment)."""
        z_top = -self.base_length - self.segment_length * k
        return (_clean(z_top - self.segment_length), _clean(z_top))

    def cavity_azimuth_deg(self, j: int) -> float:
        return 360.0 * j / self.cavities_per_segment

    def cavity_number(self, k: int, j: int) -> int:
        """1-based, segment-major cavity number (cavity_1..4 = top segment)."""
        return self.cavities_per_segment * k + j + 1

    def rib_z_ranges(self, k: int) -> list[tuple[float, float]]:
        """(z_bottom, z_top) of every rib of segment ``k``, bottom to top."""
        zb, zt = self.segment_z_range(k)
        z0 = 0.5 * (zb + zt) - 0.5 * self.stack_height
        pitch = self.rib_height + self.rib_gap
        return [(z0 + i * pitch, z0 + i * pitch + self.rib_height) for i in range(self.rib_count)]

    def validate(self) -> None:
        if not (0 < self.rib_r_inner < self.rib_r_outer < self.radius):
            raise ValueError("need 0 < rib_r_inner < rib_r_outer < radius")
        if not (self.rib_r_inner <= self.channel_r - self.channel_radius
                and self.channel_r + self.channel_radius <= self.rib_r_outer):
            raise ValueError("channel must lie inside the radial extent of the ribs")
        if self.stack_height >= self.segment_length:
            raise ValueError("rib stack taller than the segment")
        if self.rib_angle_deg * self.cavities_per_segment >= 360.0:
            raise ValueError("neighbouring cavities overlap")


ARM = ArmGeometry()


def _clean(v: float) -> float:
    """Round away float noise (e.g. cos(90 deg) = 6e-17) for readable output."""
    v = round(float(v), 12)
    return 0.0 if v == 0.0 else v


def marker_positions(geometry: ArmGeometry = ARM) -> dict[str, tuple[float, float, float]]:
    """Marker (output) points on the outer surface at ``marker_azimuth_deg``.

    ``m1`` .. ``m{n_segments}`` sit at the top of every segment (``m1`` is the
    base / segment-1 junction), ``tip`` on the bottom edge of the cylinder.
    """
    a = math.radians(geometry.marker_azimuth_deg)
    x, y = _clean(geometry.radius * math.cos(a)), _clean(geometry.radius * math.sin(a))
    out: dict[str, tuple[float, float, float]] = {}
    for k in range(geometry.n_segments):
        out[f"m{k + 1}"] = (x, y, geometry.segment_z_range(k)[1])
    out["tip"] = (x, y, _clean(-geometry.length))
    return out


# --------------------------------------------------------------------------
# mesh presets
# --------------------------------------------------------------------------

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
# _build_arm_faceted): ~12.5k tets. "paper" (curved) reproduces the paper's
# mesh size (45,116 tets / 11,810 nodes).
PRESETS: dict[str, dict] = {
    # faceted geometry (see _build_arm_faceted): planar faces only. 12-gon body,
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


def _set_options(gmsh, settings: dict, verbose: bool) -> None:
    so = gmsh.option.setNumber
    so("General.Terminal", 1 if verbose else 0)
    so("General.Verbosity", 5 if verbose else 2)
    # determinism: single thread everywhere, sequential Delaunay 3D, fixed seed
    so("General.NumThreads", 1)
    so("Mesh.MaxNumThreads1D", 1)
    so("Mesh.MaxNumThreads2D", 1)
    so("Mesh.MaxNumThreads3D", 1)
    so("Mesh.RandomSeed", RANDOM_SEED)
    so("Mesh.RandomFactor", 1e-9)  # gmsh default, set explicitly
    so("Mesh.RandomFactor3D", 1e-12)  # gmsh default, set explicitly
    so("Mesh.Algorithm", settings["algorithm_2d"])
    so("Mesh.Algorithm3D", 1)  # Delaunay (not HXT)
    # sizing (the radial background field is added in _add_mesh_constraints)
    so("Mesh.MeshSizeMax", max(settings["size_core"], settings["size_wall"]))
    so("Mesh.MeshSizeMin", 0.0)
    so("Mesh.MeshSizeFactor", 1.0)
    so("Mesh.MeshSizeFromPoints", 1)
    so("Mesh.MeshSizeFromCurvature", 0)
    so("Mesh.MeshSizeExtendFromBoundary", 1)
    so("Mesh.MinimumCirclePoints", settings["circle_points"])
    so("Mesh.MinimumCurvePoints", 2)
    # optimisation
    so("Mesh.Optimize", 1)
    so("Mesh.OptimizeNetgen", settings["netgen"])
    so("Mesh.OptimizeThreshold", 0.3)
    so("Mesh.Smoothing", 1)
    so("Mesh.ElementOrder", 1)
    # output: MSH 4.1 ASCII, physical entities only
    so("Mesh.MshFileVersion", 4.1)
    so("Mesh.Binary", 0)
    so("Mesh.SaveAll", 0)
    so("Mesh.SaveParametric", 0)


def _add_mesh_constraints(gmsh, g: ArmGeometry, info: dict, settings: dict) -> int:
    """Radial size field + transfinite rib side faces; returns #transfinite faces."""
    mesh = gmsh.model.mesh
    sc, sw = float(settings["size_core"]), float(settings["size_wall"])
    f = mesh.field.add("MathEval")
    mesh.field.setString(f, "F", f"{sc!r} + ({sw!r} - {sc!r}) * Sqrt(x*x + y*y) / {g.radius!r}")
    mesh.field.setAsBackgroundMesh(f)

    surfs = [s for n in sorted(info["cavities"]) for s in sorted(info["cavities"][n])]
    curves = sorted({abs(c) for _, c in gmsh.model.getBoundary(
        [(2, s) for s in surfs], combined=False, oriented=False)})
    tol = 1e-7
    segments = {"vertical": settings["vertical"], "radial": settings["radial"],
                "arc_outer": settings["arc_outer"], "arc_inner": settings["arc_inner"]}
    kind = {}
    for c in curves:
        lo, hi = gmsh.model.getParametrizationBounds(1, c)
        p = np.asarray(gmsh.model.getValue(1, c, list(np.linspace(lo[0], hi[0], 5)))).reshape(-1, 3)
        r = np.hypot(p[:, 0], p[:, 1])
        ctype = gmsh.model.getType(1, c)
        k = "other"
        if np.ptp(r) < tol and ctype == "Line" and np.ptp(p[:, 2]) > tol:
            k = "vertical"  # rib edges (and channel seams): constant radius, along z
        elif ctype == "Line" and np.ptp(p[:, 2]) < tol:
            k = "radial"
        elif ctype == "Circle" and np.ptp(r) < tol and abs(r[0] - g.rib_r_outer) < tol:
            k = "arc_outer"
        elif ctype == "Circle" and np.ptp(r) < tol and abs(r[0] - g.rib_r_inner) < tol:
            k = "arc_inner"
        kind[c] = k
        if k != "other":
            mesh.setTransfiniteCurve(c, int(segments[k]) + 1)
    n_tf = 0
    for s in surfs:
        cs = [abs(c) for _, c in gmsh.model.getBoundary([(2, s)], combined=False, oriented=False)]
        if len(cs) == 4 and all(kind[c] != "other" for c in cs) and any(kind[c] == "vertical" for c in cs):
            mesh.setTransfiniteSurface(s)
            n_tf += 1
    return n_tf


def _build_arm(gmsh, g: ArmGeometry) -> dict:
    """Create the OCC model; return the volume tag and the surface classes."""
    occ = gmsh.model.occ
    L = g.length
    body = occ.addCylinder(0.0, 0.0, -L, 0.0, 0.0, L, g.radius)
    width = math.radians(g.rib_angle_deg)
    # one cavity template (segment 0, azimuth 0), then copies of it: much
    # faster than redoing the booleans for every cavity
    ribs_z = g.rib_z_ranges(0)
    z_lo, z_hi = ribs_z[0][0], ribs_z[-1][1]
    h = g.rib_height
    outer = occ.addCylinder(0, 0, z_lo, 0, 0, h, g.rib_r_outer, angle=width)
    inner = occ.addCylinder(0, 0, z_lo, 0, 0, h, g.rib_r_inner, angle=width)
    rib, _ = occ.cut([(3, outer)], [(3, inner)])
    # sectors start at azimuth 0: centre the rib on azimuth 0, as the channel
    occ.rotate(rib, 0, 0, 0, 0, 0, 1, -0.5 * width)
    ribs = list(rib)
    for zb, _zt in ribs_z[1:]:
        c = occ.copy(rib)
        occ.translate(c, 0, 0, zb - z_lo)
        ribs += c
    channel = occ.addCylinder(g.channel_r, 0, z_lo, 0, 0, z_hi - z_lo, g.channel_radius)
    template, _ = occ.fuse([(3, channel)], ribs)
    if len(template) != 1:
        raise RuntimeError("cavity template is not one connected solid")
    tools = []
    for k in range(g.n_segments):
        dz = g.rib_z_ranges(k)[0][0] - z_lo
        for j in range(g.cavities_per_segment):
            c = template if (k, j) == (0, 0) else occ.copy(template)
            occ.rotate(c, 0, 0, 0, 0, 0, 1, math.radians(g.cavity_azimuth_deg(j)))
            occ.translate(c, 0, 0, dz)
            tools += c
    solid, _ = occ.cut([(3, body)], tools)
    if len(solid) != 1:
        raise RuntimeError("boolean cut did not produce one volume")
    # marker points: embedded in the lateral surface / splitting the bottom circle
    pts = [occ.addPoint(*p) for p in marker_positions(g).values()]
    frag, _ = occ.fragment(solid, [(0, p) for p in pts])
    occ.synchronize()
    vols = [t for d, t in frag if d == 3]
    if len(vols) != 1:
        raise RuntimeError("fragmenting with marker points changed the volume")
    vol = vols[0]

    # classify the boundary surfaces
    tol = 1e-6  # OCC bounding boxes are padded by 1e-7
    top, bottom, outer = [], [], []
    cav: dict[int, list[int]] = {n: [] for n in range(1, g.n_cavities + 1)}
    for _, s in gmsh.model.getBoundary([(3, vol)], oriented=False, combined=False):
        xmin, ymin, zmin, xmax, ymax, zmax = gmsh.model.getBoundingBox(2, s)
        if zmax - zmin < tol and abs(zmax) < tol and xmax > g.radius - 1e-6:
            top.append(s)
        elif zmax - zmin < tol and abs(zmin + L) < tol and xmax > g.radius - 1e-6:
            bottom.append(s)
        elif xmax - xmin > 1.9 * g.radius and zmax - zmin > L - tol:
            outer.append(s)
        else:
            cx, cy, cz = occ.getCenterOfMass(2, s)
            k = int(math.floor((-g.base_length - cz) / g.segment_length))
            az = math.degrees(math.atan2(cy, cx)) % 360.0
            j = int(round(az / (360.0 / g.cavities_per_segment))) % g.cavities_per_segment
            if not 0 <= k < g.n_segments:
                raise RuntimeError(f"unclassified surface {s}")
            cav[g.cavity_number(k, j)].append(s)
    if len(top) != 1 or len(bottom) != 1 or len(outer) != 1:
        raise RuntimeError(f"outer boundary classification failed: {top} {bottom} {outer}")
    n_faces = {n: len(v) for n, v in cav.items()}
    if len(set(n_faces.values())) != 1:
        raise RuntimeError(f"cavities have different numbers of faces: {n_faces}")
    return dict(volume=vol, top=top[0], bottom=bottom[0], outer=outer[0], cavities=cav)


# --------------------------------------------------------------------------
# faceted geometry (planar faces only; used by the "coarse" preset)
# --------------------------------------------------------------------------
#
# The curved design needs ~13.6k boundary triangles (every curved rib face and
# the cylinder need several triangles per arc), i.e. >30k tets. The faceted
# variant keeps the topology and every axial dimension (3 segments x 4
# cavities x 16 ribs of 3.1 mm with 3 mm gaps, base, channel, markers) but
# replaces each curved surface by planes, so that a planar face can be meshed
# with a handful of triangles:
#
# * body: regular ``n_sides``-gon prism with circumradius R (a vertex at the
#   marker azimuth, so the markers (0, R, z) lie on vertical edges);
# * rib: prism over the polygon whose vertices lie on the original arcs:
#   ``rib_outer_chords`` chords replace the outer 60 deg arc (r = rib_r_outer),
#   one chord the inner arc (r = rib_r_inner). The rib corners at +-30 deg face
#   12-gon vertices: wall (R - r_o) cos 15 deg = 1.93 mm there (with 2 chords
#   the outer rib faces are parallel to the body faces, 1.93 mm everywhere;
#   with 1 chord, the "coarse" choice, the wall grows to 4.6 mm mid-rib);
# * channel, same cross-section area as the circle of channel_radius:
#   ``channel_sides`` = 3: triangle on the inner rib chord ("notch", adds one
#   vertex per rib face; used by "coarse"), 4: square centred at
#   r = channel_r, 0: strip along the inner rib face ("spine").
# Each extra CAD vertex per rib level costs 384 mesh nodes, hence the choices;
# with 192 ribs even the faceted arm does not go below ~12k tets with
# acceptable quality (every rib level needs its own boundary vertices).


def faceted_polygons(g: ArmGeometry, n_sides: int = 12, rib_outer_chords: int = 2,
                     channel_sides: int = 4) -> dict:
    """2-D cross-sections (counter-clockwise, metres) of the faceted arm.

    ``body``: the outer polygon; ``rib`` / ``channel``: the cavity at azimuth 0.
    """
    a0 = math.radians(g.marker_azimuth_deg)
    body = [(g.radius * math.cos(a0 + 2 * math.pi * i / n_sides),
             g.radius * math.sin(a0 + 2 * math.pi * i / n_sides)) for i in range(n_sides)]
    half = 0.5 * math.radians(g.rib_angle_deg)
    rib = [(g.rib_r_outer * math.cos(a), g.rib_r_outer * math.sin(a))
           for a in np.linspace(-half, half, rib_outer_chords + 1)]
    rib += [(g.rib_r_inner * math.cos(half), g.rib_r_inner * math.sin(half)),
            (g.rib_r_inner * math.cos(half), -g.rib_r_inner * math.sin(half))]
    area = math.pi * g.channel_radius**2
    if channel_sides == 0:
        # "spine": a strip along the inner rib face, bounded by the inner-face and
        # the two side-face planes, so it adds no vertices between the ribs
        t = math.tan(half)
        x0 = g.rib_r_inner * math.cos(half)
        x1 = math.sqrt(x0 * x0 + area / t)  # tan(half) * (x1^2 - x0^2) = area
        channel = [(x0, -x0 * t), (x1, -x1 * t), (x1, x1 * t), (x0, x0 * t)]
    elif channel_sides == 3:
        # "notch": triangle on the inner rib chord (shares its two vertices)
        x0 = g.rib_r_inner * math.cos(half)
        y0 = g.rib_r_inner * math.sin(half)
        channel = [(x0, -y0), (x0 + area / y0, 0.0), (x0, y0)]  # 0.5 * 2 y0 * h = area
    elif channel_sides == 4:
        s = 0.5 * math.sqrt(area)
        channel = [(g.channel_r - s, -s), (g.channel_r + s, -s), (g.channel_r + s, s), (g.channel_r - s, s)]
    clean = lambda pts: [(_clean(x), _clean(y)) for x, y in pts]  # noqa: E731
    return {"body": clean(body), "rib": clean(rib), "channel": clean(channel)}


def _polygon_area(pts) -> float:
    p = np.asarray(pts, float)
    return 0.5 * float(np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1]))


def faceted_cavity_volume(g: ArmGeometry = ARM, **kw) -> float:
    """Exact volume of one faceted cavity (ribs + channel pieces in the gaps)."""
    p = faceted_polygons(g, **kw)
    return g.rib_count * _polygon_area(p["rib"]) * g.rib_height + \
        (g.rib_count - 1) * _polygon_area(p["channel"]) * g.rib_gap


def faceted_wall_thickness(g: ArmGeometry = ARM, **kw) -> float:
    """Smallest distance from a rib vertex (any cavity) to the body's side planes."""
    p = faceted_polygons(g, **kw)
    body = np.asarray(p["body"])
    best = np.inf
    for j in range(g.cavities_per_segment):
        a = math.radians(g.cavity_azimuth_deg(j))
        rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
        rib = np.asarray(p["rib"]) @ rot.T
        for i in range(len(body)):
            e = body[(i + 1) % len(body)] - body[i]
            n = np.array([e[1], -e[0]]) / np.linalg.norm(e)  # outward (ccw polygon)
            best = min(best, float(np.min((body[i] - rib) @ n)))
    return best


def _prism(occ, pts, z0: float, h: float):
    tags = [occ.addPoint(x, y, z0) for x, y in pts]
    lines = [occ.addLine(tags[i], tags[(i + 1) % len(tags)]) for i in range(len(tags))]
    face = occ.addPlaneSurface([occ.addCurveLoop(lines)])
    return [(d, t) for d, t in occ.extrude([(2, face)], 0, 0, h) if d == 3]


def _build_arm_faceted(gmsh, g: ArmGeometry, settings: dict) -> dict:
    """OCC model of the faceted arm; same return value as :func:`_build_arm`."""
    occ = gmsh.model.occ
    L = g.length
    poly = faceted_polygons(g, settings["n_sides"], settings["rib_outer_chords"], settings["channel_sides"])
    if faceted_wall_thickness(g, n_sides=settings["n_sides"], rib_outer_chords=settings["rib_outer_chords"],
                              channel_sides=settings["channel_sides"]) <= 0.0:
        raise ValueError("faceted ribs cut through the outer polygon")
    body = _prism(occ, poly["body"], -L, L)
    ribs_z = g.rib_z_ranges(0)
    z_lo, z_hi = ribs_z[0][0], ribs_z[-1][1]
    rib = _prism(occ, poly["rib"], z_lo, g.rib_height)
    ribs = list(rib)
    for zb, _zt in ribs_z[1:]:
        c = occ.copy(rib)
        occ.translate(c, 0, 0, zb - z_lo)
        ribs += c
    channel = _prism(occ, poly["channel"], z_lo, z_hi - z_lo)
    template, _ = occ.fuse(channel, ribs)
    if len(template) != 1:
        raise RuntimeError("cavity template is not one connected solid")
    tools = []
    for k in range(g.n_segments):
        dz = g.rib_z_ranges(k)[0][0] - z_lo
        for j in range(g.cavities_per_segment):
            c = template if (k, j) == (0, 0) else occ.copy(template)
            occ.rotate(c, 0, 0, 0, 0, 0, 1, math.radians(g.cavity_azimuth_deg(j)))
            occ.translate(c, 0, 0, dz)
            tools += c
    solid, _ = occ.cut(body, tools)
    if len(solid) != 1:
        raise RuntimeError("boolean cut did not produce one volume")
    pts = [occ.addPoint(*p) for p in marker_positions(g).values()]
    frag, _ = occ.fragment(solid, [(0, p) for p in pts])
    occ.synchronize()
    vols = [t for d, t in frag if d == 3]
    if len(vols) != 1:
        raise RuntimeError("fragmenting with marker points changed the volume")
    vol = vols[0]

    tol = 1e-6
    top, bottom, outer = [], [], []
    cav: dict[int, list[int]] = {n: [] for n in range(1, g.n_cavities + 1)}
    for _, s in gmsh.model.getBoundary([(3, vol)], oriented=False, combined=False):
        xmin, ymin, zmin, xmax, ymax, zmax = gmsh.model.getBoundingBox(2, s)
        if zmax - zmin < tol and abs(zmax) < tol:
            top.append(s)
        elif zmax - zmin < tol and abs(zmin + L) < tol:
            bottom.append(s)
        elif zmax - zmin > L - tol:
            outer.append(s)
        else:
            cx, cy, cz = occ.getCenterOfMass(2, s)
            k = int(math.floor((-g.base_length - cz) / g.segment_length))
            az = math.degrees(math.atan2(cy, cx)) % 360.0
            j = int(round(az / (360.0 / g.cavities_per_segment))) % g.cavities_per_segment
            if not 0 <= k < g.n_segments:
                raise RuntimeError(f"unclassified surface {s}")
            cav[g.cavity_number(k, j)].append(s)
    if len(top) != 1 or len(bottom) != 1 or len(outer) != settings["n_sides"]:
        raise RuntimeError(f"outer boundary classification failed: {top} {bottom} {outer}")
    n_faces = {n: len(v) for n, v in cav.items()}
    if len(set(n_faces.values())) != 1:
        raise RuntimeError(f"cavities have different numbers of faces: {n_faces}")
    return dict(volume=vol, top=top[0], bottom=bottom[0], outer=outer, cavities=cav)


def _add_mesh_constraints_faceted(gmsh, info: dict, settings: dict) -> None:
    """Transfinite cavity edges: ceil(length / cavity_edge) segments each."""
    if settings.get("size_field"):
        f = gmsh.model.mesh.field.add("MathEval")
        gmsh.model.mesh.field.setString(f, "F", repr(float(settings["size_field"])))
        gmsh.model.mesh.field.setAsBackgroundMesh(f)
    h = settings.get("cavity_edge")
    if not h:
        return
    surfs = [s for n in sorted(info["cavities"]) for s in sorted(info["cavities"][n])]
    curves = sorted({abs(c) for _, c in gmsh.model.getBoundary(
        [(2, s) for s in surfs], combined=False, oriented=False)})
    for c in curves:
        n = max(1, math.ceil(gmsh.model.occ.getMass(1, c) / h - 1e-9))
        gmsh.model.mesh.setTransfiniteCurve(c, n + 1)


def _set_options_faceted(gmsh, settings: dict, verbose: bool) -> None:
    so = gmsh.option.setNumber
    so("General.Terminal", 1 if verbose else 0)
    so("General.Verbosity", 5 if verbose else 2)
    so("General.NumThreads", 1)
    so("Mesh.MaxNumThreads1D", 1)
    so("Mesh.MaxNumThreads2D", 1)
    so("Mesh.MaxNumThreads3D", 1)
    so("Mesh.RandomSeed", RANDOM_SEED)
    so("Mesh.RandomFactor", 1e-9)
    so("Mesh.RandomFactor3D", 1e-12)
    so("Mesh.Algorithm", settings["algorithm_2d"])
    so("Mesh.Algorithm3D", 1)
    so("Mesh.MeshSizeMax", settings["size_max"])
    so("Mesh.MeshSizeMin", settings["size_min"])
    so("Mesh.MeshSizeFactor", 1.0)
    so("Mesh.MeshSizeFromPoints", 1)
    so("Mesh.MeshSizeFromCurvature", 0)
    so("Mesh.MeshSizeExtendFromBoundary", settings.get("extend_from_boundary", 1))
    so("Mesh.MinimumCurvePoints", 2)
    so("Mesh.Optimize", 1)
    so("Mesh.OptimizeNetgen", settings["netgen"])
    so("Mesh.OptimizeThreshold", settings["optimize_threshold"])
    so("Mesh.Smoothing", 1)
    so("Mesh.ElementOrder", 1)
    so("Mesh.MshFileVersion", 4.1)
    so("Mesh.Binary", 0)
    so("Mesh.SaveAll", 0)
    so("Mesh.SaveParametric", 0)


# --------------------------------------------------------------------------
# quality / surface helpers (numpy only)
# --------------------------------------------------------------------------


def tet_quality(points, tets) -> dict:
    """Quality of linear tetrahedra.

    Returns ``radius_ratio_min/mean`` (3 r_in / r_circ, 1 for the regular
    tetrahedron, 0 for a degenerate one), ``dihedral_min_deg/max_deg`` and
    ``volume_min`` (signed: negative means an inverted element) plus
    ``n_tets`` and ``n_radius_ratio_below_0.1``.
    """
    p = np.asarray(points, dtype=float)
    t = np.asarray(tets, dtype=np.int64)
    x0, x1, x2, x3 = (p[t[:, i]] for i in range(4))
    a, b, c = x1 - x0, x2 - x0, x3 - x0
    det = np.einsum("ij,ij->i", a, np.cross(b, c))
    vol = det / 6.0
    # circumradius
    num = (np.einsum("ij,ij->i", a, a)[:, None] * np.cross(b, c)
           + np.einsum("ij,ij->i", b, b)[:, None] * np.cross(c, a)
           + np.einsum("ij,ij->i", c, c)[:, None] * np.cross(a, b))
    with np.errstate(divide="ignore", invalid="ignore"):
        r_circ = np.linalg.norm(num, axis=1) / (2.0 * np.abs(det))
    # face normals (opposite vertex i) and areas
    faces = ((1, 2, 3), (0, 3, 2), (0, 1, 3), (0, 2, 1))
    xs = (x0, x1, x2, x3)
    normals = []
    area = np.zeros(len(t))
    for f in faces:
        n = np.cross(xs[f[1]] - xs[f[0]], xs[f[2]] - xs[f[0]])
        nn = np.linalg.norm(n, axis=1)
        area += 0.5 * nn
        with np.errstate(divide="ignore", invalid="ignore"):
            normals.append(n / nn[:, None])
    with np.errstate(divide="ignore", invalid="ignore"):
        r_in = 3.0 * np.abs(vol) / area
        rr = np.nan_to_num(3.0 * r_in / r_circ, nan=0.0, posinf=0.0)
    # dihedral angle along the edge shared by faces i and j: pi - angle(n_i, n_j)
    # (normals are consistently outward for positive, inward for negative volume)
    dih = []
    for i in range(4):
        for j in range(i + 1, 4):
            cosang = np.clip(np.einsum("ij,ij->i", normals[i], normals[j]), -1.0, 1.0)
            dih.append(180.0 - np.degrees(np.arccos(cosang)))
    dih = np.nan_to_num(np.stack(dih, axis=1), nan=0.0)
    return {
        "n_tets": int(len(t)),
        "radius_ratio_min": float(rr.min()),
        "radius_ratio_mean": float(rr.mean()),
        "n_radius_ratio_below_0.1": int((rr < 0.1).sum()),
        "dihedral_min_deg": float(dih.min()),
        "dihedral_max_deg": float(dih.max()),
        "volume_min": float(vol.min()),
    }


def surface_edge_counts(tris) -> np.ndarray:
    """How many triangles share each distinct (undirected) edge."""
    t = np.asarray(tris, dtype=np.int64)
    e = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    e.sort(axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    return counts


def is_closed_surface(tris) -> bool:
    """True when every triangle edge is shared by exactly two triangles."""
    return bool(np.all(surface_edge_counts(tris) == 2))


def _orient_consistently(tris) -> np.ndarray:
    """Flip triangles so that neighbours traverse shared edges oppositely."""
    t = np.array(tris, dtype=np.int64)
    n = len(t)
    edge_map: dict[tuple[int, int], list[int]] = {}
    for i, (a, b, c) in enumerate(t.tolist()):
        for u, v in ((a, b), (b, c), (c, a)):
            edge_map.setdefault((min(u, v), max(u, v)), []).append(i)
    done = np.zeros(n, dtype=bool)
    for seed in range(n):
        if done[seed]:
            continue
        done[seed] = True
        stack = [seed]
        while stack:
            i = stack.pop()
            tri = t[i].tolist()
            directed = {(tri[0], tri[1]), (tri[1], tri[2]), (tri[2], tri[0])}
            for u, v in directed:
                for nb in edge_map[(min(u, v), max(u, v))]:
                    if nb == i or done[nb]:
                        continue
                    a, b, c = t[nb].tolist()
                    if (u, v) in {(a, b), (b, c), (c, a)}:  # same direction: flip
                        t[nb, [1, 2]] = t[nb, [2, 1]]
                    done[nb] = True
                    stack.append(nb)
    return t


def enclosed_volume(points, tris) -> float:
    """Volume enclosed by a closed triangle surface (divergence theorem, abs).

    Triangle orientations need not be consistent on input; they are made
    consistent per connected component first.
    """
    p = np.asarray(points, dtype=float)
    t = _orient_consistently(tris)
    x0, x1, x2 = p[t[:, 0]], p[t[:, 1]], p[t[:, 2]]
    return float(abs(np.einsum("ij,ij->i", x0, np.cross(x1, x2)).sum() / 6.0))


# --------------------------------------------------------------------------
# mesh generation
# --------------------------------------------------------------------------


def _sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def generate_arm_mesh(
    path,
    *,
    preset: str = "coarse",
    size: float | None = None,
    geometry: ArmGeometry = ARM,
    verbose: bool = False,
    overrides: dict | None = None,
) -> dict:
    """Mesh the arm with gmsh and write ``path`` (MSH 4.1 ASCII, metres).

    Physical groups: ``base`` (top face z = 0, triangles), ``cavity_1`` ..
    ``cavity_12`` (closed cavity surfaces, triangles), ``body`` (tets). The
    four marker points are mesh nodes. ``size`` (m) overrides the preset's
    element size on the outer surface (``size_wall``, or ``size_max`` for the
    faceted presets, see :data:`PRESETS`); ``overrides`` updates the preset's
    settings dict (for experiments). The output is deterministic (single-threaded,
    fixed seed): rerunning with the same arguments and gmsh version gives a
    byte-identical file.

    Returns a summary dict: ``n_nodes``, ``n_tets``, ``n_triangles``,
    ``quality`` (see :func:`tet_quality`), ``cavity_volumes`` (m^3, list in
    cavity order, from the cavity triangles), ``cavity_volume_exact`` (CAD
    value of the curved design), ``cavity_volume_faceted`` (exact value of
    the faceted design, ``None`` for curved presets), ``body_volume``, ``markers``, ``sha256``, ``seconds``,
    ``gmsh_version``, ``settings``.
    """
    import gmsh

    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose from {sorted(PRESETS)}")
    geometry.validate()
    settings = dict(PRESETS[preset])
    settings.update(overrides or {})
    if size is not None:
        if settings.get("faceted"):
            settings["size_max"] = float(size)
        else:
            settings["size_wall"] = float(size)
            settings["size_core"] = max(settings["size_core"], float(size))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)

    t0 = time.perf_counter()
    owns = not gmsh.isInitialized()
    if owns:
        gmsh.initialize([], readConfigFiles=False, run=False, interruptible=False)
    model_name = "softjax_arm"
    try:
        gmsh.model.add(model_name)
        if settings.get("faceted"):
            _set_options_faceted(gmsh, settings, verbose)
            info = _build_arm_faceted(gmsh, geometry, settings)
            _add_mesh_constraints_faceted(gmsh, info, settings)
        else:
            _set_options(gmsh, settings, verbose)
            info = _build_arm(gmsh, geometry)
            _add_mesh_constraints(gmsh, geometry, info, settings)
        vol = info["volume"]
        g = gmsh.model
        g.addPhysicalGroup(2, [info["top"]], 1, name="base")
        for n, surfs in info["cavities"].items():
            g.addPhysicalGroup(2, sorted(surfs), 1 + n, name=f"cavity_{n}")
        g.addPhysicalGroup(3, [vol], 2 + geometry.n_cavities, name="body")

        g.mesh.generate(3)
        gmsh.write(str(path))

        # ---- summary from the in-memory mesh
        tags, coords, _ = g.mesh.getNodes()
        order = np.argsort(tags)
        tags, pts = tags[order], coords.reshape(-1, 3)[order]

        def idx(node_tags):
            return np.searchsorted(tags, node_tags)

        et, _, en = g.mesh.getElements(3, vol)
        tets = [idx(n.reshape(-1, 4)) for ty, n in zip(et, en) if ty == 4]
        tets = np.concatenate(tets)
        used = np.unique(tets)
        cav_vols = []
        n_tri = 0
        for n, surfs in info["cavities"].items():
            tris = []
            for s in surfs:
                st, _, sn = g.mesh.getElements(2, s)
                tris += [idx(x.reshape(-1, 3)) for ty, x in zip(st, sn) if ty == 2]
            tris = np.concatenate(tris)
            n_tri += len(tris)
            cav_vols.append(enclosed_volume(pts, tris))
        st, _, sn = g.mesh.getElements(2, info["top"])
        n_tri += sum(len(x) // 3 for ty, x in zip(st, sn) if ty == 2)
        quality = tet_quality(pts, tets)
        if quality["volume_min"] <= 0.0:
            raise RuntimeError(f"mesh has degenerate/inverted tets: {quality}")
        p0, p1, p2, p3 = (pts[tets[:, i]] for i in range(4))
        body_volume = float(np.einsum("ij,ij->i", p1 - p0, np.cross(p2 - p0, p3 - p0)).sum() / 6.0)
        markers = {}
        for name, xyz in marker_positions(geometry).items():
            d = np.linalg.norm(pts[used] - np.asarray(xyz), axis=1)
            markers[name] = {"position": xyz, "node_distance": float(d.min())}
        version = gmsh.__version__
    finally:
        gmsh.model.remove()
        if owns:
            gmsh.finalize()
    return {
        "path": str(path),
        "preset": preset,
        "settings": settings,
        "n_nodes": int(len(used)),
        "n_tets": int(len(tets)),
        "n_triangles": int(n_tri),
        "quality": quality,
        "cavity_volumes": cav_vols,
        "cavity_volume_exact": geometry.cavity_volume,
        "cavity_volume_faceted": (faceted_cavity_volume(
            geometry, n_sides=settings["n_sides"], rib_outer_chords=settings["rib_outer_chords"],
            channel_sides=settings["channel_sides"]) if settings.get("faceted") else None),
        "body_volume": body_volume,
        "markers": markers,
        "sha256": _sha256(path),
        "seconds": time.perf_counter() - t0,
        "gmsh_version": version,
    }


# --------------------------------------------------------------------------
# robot description
# --------------------------------------------------------------------------


def _f(x: float) -> str:
    return repr(float(x))


#: material, damping and actuation of the shipped arm (meshes/README.md, docs/calibration/): Dragon Skin 30,
#: max_pressure 200 kPa; Rayleigh damping calibrated to the paper's open-loop settling times on each mesh; the
#: faceted coarse mesh's pressure_gain calibrated to arm_paper's single-cavity response (scripts/calibrate_arm.py)
CALIBRATION = {
    "paper": {"young_modulus": 983000.0, "poisson_ratio": 0.45, "density": 1080.0, "rayleigh_alpha": 0.228,
              "rayleigh_beta": 0.001125, "max_pressure": 200e3, "pressure_gain": 1.0},
    "coarse": {"young_modulus": 983000.0, "poisson_ratio": 0.45, "density": 1080.0, "rayleigh_alpha": 0.063,
               "rayleigh_beta": 0.00163, "max_pressure": 200e3, "pressure_gain": 2.28},
}


def write_robot_toml(path, mesh_file: str, geometry: ArmGeometry = ARM, *, preset: str = "paper") -> None:
    """Write the softjax robot TOML for the arm, with the calibrated values of ``preset`` (:data:`CALIBRATION`;
    a preset without its own calibration gets arm_paper's: calibrate its damping and pressure_gain with
    scripts/calibrate_arm.py before trusting its numbers).

    ``mesh_file`` is written relative to the TOML's directory: a bare file
    name is taken as already relative to it; a path with a directory part (or
    an absolute path) is interpreted from the current directory and rewritten
    relative to the TOML.
    """
    cal = CALIBRATION.get(preset, CALIBRATION["paper"])
    path = Path(path)
    mf = Path(mesh_file)
    if mf.is_absolute() or mf.parent != Path("."):
        mesh_rel = Path(os.path.relpath(mf.resolve(), path.resolve().parent)).as_posix()
    else:
        mesh_rel = mf.as_posix()
    lines = [
        "# softjax robot description — 3-segment ribbed pneumatic arm (Katzschmann et al. 2019). SI units.",
        f"# {geometry.n_segments} segments x {geometry.cavities_per_segment} cavities, "
        f"R = {_f(geometry.radius)} m, length = {_f(_clean(geometry.length))} m; "
        "generated by softjax.meshing.",
        "",
        "[mesh]",
        f'file = "{mesh_rel}"',
        'units = "m"',
        "",
        "[material]",
        'model = "neo-hookean"',
        "# Dragon Skin 30 (Smooth-On datasheet: 100 % modulus 86 psi = 0.593 MPa, specific gravity 1.08);",
        "# neo-Hookean fit of that point: mu = 0.593 MPa / (2 - 1/2^2) = 0.339 MPa, E = 2 mu (1 + nu) (meshes/README.md)",
        f"young_modulus = {_f(cal['young_modulus'])}  # Pa",
        f"poisson_ratio = {_f(cal['poisson_ratio'])}",
        f"density = {_f(cal['density'])}  # kg/m^3",
        'mass = "consistent"',
        "",
        "[damping]",
        f"rayleigh_alpha = {_f(cal['rayleigh_alpha'])}  # 1/s: open-loop settling of Table I "
        "(scripts/calibrate_arm.py damping)",
        f"rayleigh_beta = {_f(cal['rayleigh_beta'])}  # s",
        "",
        "[gravity]",
        f"vector = [{_f(0.0)}, {_f(0.0)}, {_f(-9.81)}]  # m/s^2",
        "",
        "[boundary]",
        'fixed = "base"',
        "",
    ]
    for k in range(geometry.n_segments):
        for j in range(geometry.cavities_per_segment):
            n = geometry.cavity_number(k, j)
            lines += [
                f"[[actuator]]  # segment {k + 1}, azimuth {geometry.cavity_azimuth_deg(j):g} deg",
                f'name = "cavity_{n}"',
                f'surface = "cavity_{n}"',
                f"max_pressure = {_f(cal['max_pressure'])}  # Pa",
            ]
            if cal["pressure_gain"] != 1.0:
                lines.append(f"pressure_gain = {_f(cal['pressure_gain'])}  # faceted cavities: calibrated to "
                             "arm_paper (meshes/README.md)")
            lines.append("")
    for name, (x, y, z) in marker_positions(geometry).items():
        lines += [
            "[[marker]]",
            f'name = "{name}"',
            f"position = [{_f(x)}, {_f(y)}, {_f(z)}]  # m",
            "",
        ]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines).rstrip("\n") + "\n", encoding="utf-8")


# --------------------------------------------------------------------------
# command line
# --------------------------------------------------------------------------


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m softjax.meshing", description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="what", required=True)
    arm = sub.add_parser("arm", help="mesh the 3-segment ribbed pneumatic arm")
    arm.add_argument("--preset", choices=sorted(PRESETS), default="coarse")
    arm.add_argument("--size", type=float, default=None, help="override Mesh.MeshSizeMax (m)")
    arm.add_argument("--out", required=True, help="output .msh; the .toml is written next to it")
    arm.add_argument("--no-toml", action="store_true", help="do not write the robot TOML")
    arm.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args(argv)

    out = Path(args.out)
    s = generate_arm_mesh(out, preset=args.preset, size=args.size, verbose=args.verbose)
    if not args.no_toml:
        write_robot_toml(out.with_suffix(".toml"), out.name, preset=args.preset)
    q = s["quality"]
    v = np.asarray(s["cavity_volumes"])
    ve = s["cavity_volume_exact"]
    print(f"wrote {out}: {s['n_nodes']} nodes, {s['n_tets']} tets, {s['n_triangles']} triangles "
          f"in {s['seconds']:.1f} s (gmsh {s['gmsh_version']})")
    print(f"  radius ratio min {q['radius_ratio_min']:.3f} mean {q['radius_ratio_mean']:.3f}, "
          f"dihedral {q['dihedral_min_deg']:.2f}..{q['dihedral_max_deg']:.2f} deg, "
          f"{q['n_radius_ratio_below_0.1']} tets with radius ratio < 0.1")
    print(f"  cavity volumes {v.min():.4e}..{v.max():.4e} m^3 "
          f"(spread {(v.max() - v.min()) / v.mean() * 100:.2f} %, exact curved {ve:.4e}"
          + (f", exact faceted {s['cavity_volume_faceted']:.4e}" if s["cavity_volume_faceted"] else "")
          + "), "
          f"body {s['body_volume']:.4e} m^3")
    print(f"  sha256 {s['sha256']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
