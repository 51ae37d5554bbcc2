"""``unlight scene build SESSION --mesh MESH --poses POSES/ [--gcp F] -o SCENE/``.

The command line of :func:`scene.build.build_scene` (docs/field-guide.md walks through it):
a calibrated session, a mesh with UVs and the photos' poses → ``SCENE/scene.json`` with
undistorted photos, per-photo lighting in the world frame and ``SCENE/build.json`` (the
alignment residuals, the probe yaws, what was refused). A bad option value is a
:class:`BuildUsageError` (exit 2); a bad input a one-line :class:`scene.build.BuildError`.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from rigs.errors import UsageError
from scene.mesh import add_mesh_options, mesh_options


class BuildUsageError(UsageError):
    """A bad command-line value for ``scene build`` (exit status 2)."""


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}")
    return v


def _finite_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return v


def _texture(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if not 2 <= v <= 16384:
        raise argparse.ArgumentTypeError(f"expected a size in [2, 16384], got {v}")
    return v


def register(sub) -> None:
    from scene.build import DEFAULT_MAX_REPROJECTION_PX

    p = sub.add_parser("build", help="calibrated session + mesh + poses → SCENE/scene.json",
                       description="Assemble the solver's scene.json from a calibrated session, a "
                       "mesh with UVs and the photos' poses: match the poses to the session's "
                       "structure photos, align them to the mesh (ground control points, ICP), "
                       "undistort the HDR photos to square-pixel pinhole cameras, put every env map "
                       "and sun in the world frame, and validate the result with the solver's "
                       "loader (docs/field-guide.md).")
    p.add_argument("session", metavar="SESSION", help="the capture session folder (session.json, journal.jsonl)")
    p.add_argument("--mesh", required=True, metavar="MESH", help="the mesh: PLY, OBJ or GLB with UVs "
                   "('scene unwrap' makes them); --units and --up say its frame")
    p.add_argument("--poses", required=True, metavar="DIR", help="the poses folder (POSES/<photo stem>.json, "
                   "poses.json, points.ply) from 'scene poses' or 'scene import'")
    p.add_argument("--gcp", metavar="F", help="ground control points, gcp.csv (name, X, Y, Z, then photo, u, v "
                   "picks): aligns poses in a reconstruction's frame to the mesh")
    p.add_argument("--gcp-units", choices=("m", "cm", "mm"), default=None,
                   help="the unit of the GCPs' X, Y, Z (default: the mesh's --units); they are in the "
                   "mesh file's frame (its --up axis)")
    p.add_argument("--icp", action="store_true", help="refine the GCP alignment by ICP of the sparse points "
                   "(POSES/points.ply) onto the mesh")
    p.add_argument("--texture", type=_texture, metavar="N", help="texture size N×N texels (default: from the "
                   "mesh's UV density and the photos' resolution on the surface)")
    p.add_argument("--texel-density", choices=("mesh", "keep", "footprint"), default="mesh",
                   help="mesh: use the mesh's UVs as they are (default); keep: repack its charts for the "
                   "texture with 1-texel gutters at that size, each chart's density kept; footprint: repack "
                   "with each chart's texels per metre from the photos' pixel footprint (docs/scene.md)")
    p.add_argument("--calibrated", metavar="DIR", help="the 'calibrate session' output (default SESSION/calibrated)")
    p.add_argument("--masks", metavar="DIR", help="masks as shot, DIR/<photo stem>.png (non-zero = use the pixel)")
    p.add_argument("--max-reprojection-px", type=_positive_float, default=DEFAULT_MAX_REPROJECTION_PX,
                   metavar="PX", help="refuse a photo whose GCP (or reconstruction) reprojection RMS is over "
                   f"PX pixels (default {DEFAULT_MAX_REPROJECTION_PX:g})")
    p.add_argument("--probe-yaw", type=_finite_float, metavar="DEG", help="the probe's heading about +Y, in "
                   "degrees, for shots whose probe pose is unknown (default: from the sun)")
    p.add_argument("-o", "--out", required=True, metavar="SCENE", help="output folder (scene.json, photos/, "
                   "cameras/, lighting/, build.json); replaced only once the new scene is valid")
    p.add_argument("--json", action="store_true", help="print build.json on stdout")
    add_mesh_options(p)
    p.set_defaults(func=cmd_build)


def cmd_build(args: argparse.Namespace) -> int:
    from rich.progress import Progress

    from rigs.jsonio import to_jsonable
    from scene.build import build_scene

    with Progress(transient=True, disable=args.json or not sys.stderr.isatty()) as bar:
        task = bar.add_task("scene build", total=None)

        def progress(label: str, done: int, total: int) -> None:
            bar.update(task, description=label, completed=done, total=total)

        rep = build_scene(args.session, mesh=args.mesh, poses=args.poses, out=args.out, gcp=args.gcp,
                          gcp_units=args.gcp_units or args.units, mesh_options=mesh_options(args),
                          icp=args.icp, texture=args.texture, texel_density=args.texel_density,
                          calibrated=args.calibrated, masks=args.masks,
                          max_reprojection_px=args.max_reprojection_px, probe_yaw_deg=args.probe_yaw,
                          progress=progress)
    if args.json:
        json.dump(to_jsonable(rep), sys.stdout, indent=2)
        sys.stdout.write("\n")
        return 0
    tw, th = rep["texture"]
    print(f"{Path(args.out) / 'scene.json'}: {rep['n_photos']} photos, texture {tw}x{th}, "
          f"mesh {rep['mesh_faces']} faces")
    tx = rep.get("texels")
    if tx:
        tm = tx["texel_m"]
        print(f"  charts: {tx['charts']} repacked ({tx['density']}), texel {1000 * tm['min']:.0f}–"
              f"{1000 * tm['max']:.0f} mm on the surface (median {1000 * tm['median']:.0f} mm)")
    al = rep.get("alignment")
    if al:
        worst = max(al["gcps"], key=lambda g: g["residual_m"])
        print(f"  alignment: {len(al['gcps'])} GCPs, RMS {1000 * al['rms_m']:.1f} mm (worst {worst['name']} "
              f"{1000 * worst['residual_m']:.1f} mm), scale {al['similarity']['scale']:.6g}")
        for s in al["skipped"]:
            print(f"  warning: {s}", file=sys.stderr)
    if rep.get("icp"):
        i = rep["icp"]
        print(f"  ICP: {i['kept']} of {i['points']} points, RMS distance {1000 * i['rms_before_m']:.1f} → "
              f"{1000 * i['rms_after_m']:.1f} mm in {i['iterations']} iterations")
    for shot, e in rep["lighting"].items():
        if e["mode"] != "pose":
            res = "" if e.get("residual_deg") is None else f", residual {e['residual_deg']:.2f}°"
            print(f"  lighting {shot}: probe yaw {e['yaw_deg']:.2f}° ({e['mode']}){res}")
    for stem, why in rep["refused"].items():
        print(f"  refused {stem}: {why}", file=sys.stderr)
    return 0
