"""``python -m softjax.meshing arm ...``: write the arm's mesh and its robot TOML, print a summary."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from ._generate import generate_arm_mesh
from ._presets import PRESETS
from ._toml import write_robot_toml

__all__ = ["main"]


def main(argv=None) -> int:
    description = sys.modules[__package__].__doc__.split("\n")[0]  # the package docstring's first line
    ap = argparse.ArgumentParser(prog="python -m softjax.meshing", description=description)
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
