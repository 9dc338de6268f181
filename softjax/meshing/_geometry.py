"""Dimensions of the arm and the numpy-only geometry derived from them: marker positions, the faceted variant's
cross-sections and its exact cavity volume and wall thickness."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["ArmGeometry", "ARM", "clean_float", "marker_positions", "faceted_polygons", "polygon_area",
           "faceted_cavity_volume", "faceted_wall_thickness"]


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
        return (clean_float(z_top - self.segment_length), clean_float(z_top))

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


def clean_float(v: float) -> float:
    """Round away float noise (e.g. cos(90 deg) = 6e-17) for readable output."""
    v = round(float(v), 12)
    return 0.0 if v == 0.0 else v


def marker_positions(geometry: ArmGeometry = ARM) -> dict[str, tuple[float, float, float]]:
    """Marker (output) points on the outer surface at ``marker_azimuth_deg``.

    ``m1`` .. ``m{n_segments}`` sit at the top of every segment (``m1`` is the
    base / segment-1 junction), ``tip`` on the bottom edge of the cylinder.
    """
    a = math.radians(geometry.marker_azimuth_deg)
    x, y = clean_float(geometry.radius * math.cos(a)), clean_float(geometry.radius * math.sin(a))
    out: dict[str, tuple[float, float, float]] = {}
    for k in range(geometry.n_segments):
        out[f"m{k + 1}"] = (x, y, geometry.segment_z_range(k)[1])
    out["tip"] = (x, y, clean_float(-geometry.length))
    return out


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
    clean = lambda pts: [(clean_float(x), clean_float(y)) for x, y in pts]  # noqa: E731
    return {"body": clean(body), "rib": clean(rib), "channel": clean(channel)}


def polygon_area(pts) -> float:
    """Signed area of a 2-D polygon (shoelace formula; positive for counter-clockwise vertices)."""
    p = np.asarray(pts, float)
    return 0.5 * float(np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1]))


def faceted_cavity_volume(g: ArmGeometry = ARM, **kw) -> float:
    """Exact volume of one faceted cavity (ribs + channel pieces in the gaps)."""
    p = faceted_polygons(g, **kw)
    return g.rib_count * polygon_area(p["rib"]) * g.rib_height + \
        (g.rib_count - 1) * polygon_area(p["channel"]) * g.rib_gap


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
