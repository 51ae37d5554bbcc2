"""``unlight sim gcp SESSION -o gcp.csv``: the virtual temple's ground control points, picked.

Stands in, for a virtual session, for what a field team does by hand (docs/field-guide.md):
the surveyed targets (:func:`sim.gcp.temple_gcps`) and their picks in the session's structure
photos (the true cameras of the shot records, visible targets only, 0.3 px of click noise),
written as ``gcp.csv`` with each photo named by its shot's HDR stem (``0004``). With
``--mesh-out`` it also writes the temple mesh the session photographed (PLY with UVs, world
frame); with ``--poses-out`` a poses folder as a structure-from-motion tool would give it —
the true cameras moved by an arbitrary similarity (``poses.json`` frame ``"sfm"``) and sparse
surface points (``points.ply``, 5 mm of noise) — so that ``unlight scene build --gcp --icp``
can be tried end to end without running SfM.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from rigs.errors import SimError


def register(sub) -> None:
    p = sub.add_parser("gcp", help="the virtual temple's ground control points, picked in a session's photos",
                       description="Write gcp.csv for a virtual session: the temple's surveyed targets and "
                       "their picks (with click noise) in the session's structure photos; optionally the "
                       "temple mesh and a poses folder in an arbitrary SfM frame.")
    p.add_argument("session", metavar="SESSION", help="a session captured with --simulate (its shot records "
                   "hold the true cameras)")
    p.add_argument("-o", "--out", required=True, metavar="GCP.csv", help="the gcp.csv to write")
    p.add_argument("--mesh-out", metavar="MESH.ply", help="also write the temple mesh (PLY with UVs, world frame)")
    p.add_argument("--poses-out", metavar="DIR", help="also write the true poses moved into an arbitrary SfM "
                   "frame, with sparse points (what 'scene poses' would give)")
    p.add_argument("--noise-px", type=float, default=0.3, help="Gaussian noise of a pick, pixels (default 0.3)")
    p.add_argument("--seed", type=int, default=0, help="noise and SfM-frame seed (default 0)")
    p.set_defaults(func=cmd_gcp)


def cmd_gcp(args: argparse.Namespace) -> int:
    import math
    import shutil

    import numpy as np

    from rigs.camera import camera_from_dict
    from rigs.session import load_session
    from scene.similarity import Similarity
    from sim.gcp import write_temple_gcp_csv
    from sim.world import VirtualWorld

    if not (math.isfinite(args.noise_px) and args.noise_px >= 0):
        raise SimError(f"--noise-px: expected a number >= 0, got {args.noise_px}")
    state = load_session(args.session)
    cams = {}
    for shot, rec in sorted(state.shots.items()):
        c = (rec.get("cameras") or {}).get("structure")
        if c is not None:
            cams[f"{shot:04d}"] = camera_from_dict(c, f"{args.session}: shot {shot} structure camera")
    if not cams:
        raise SimError(f"{args.session}: no shot records a structure camera (not a --simulate session?)")
    world = VirtualWorld(state.header.get("quality") or "default", seed=int(state.header.get("seed", 0) or 0))
    mesh = world.mesh
    out = write_temple_gcp_csv(args.out, mesh, cams, noise_px=args.noise_px, seed=args.seed)
    print(f"{out}: targets picked in {len(cams)} photos ({args.noise_px:g} px noise)")
    if args.mesh_out:
        shutil.copyfile(world.mesh_path, args.mesh_out)
        print(f"{args.mesh_out}: the temple, {mesh.n_triangles} triangles")
    if args.poses_out:
        from scene.align import surface_samples
        from scene.poses import write_poses

        rng = np.random.default_rng(args.seed)
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        w, x, y, z = q
        R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                      [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                      [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
        to_sfm = Similarity(float(rng.uniform(0.2, 5.0)), R, rng.normal(0, 10, 3))
        pts = surface_samples(mesh.vertices, mesh.faces, 20000, seed=args.seed)
        pts = pts[pts[:, 1] > 0.05][:5000] + rng.normal(0, 0.005, (min(5000, int((pts[:, 1] > 0.05).sum())), 3))
        write_poses(Path(args.poses_out), {k: to_sfm.apply_camera(c) for k, c in cams.items()},
                    points=to_sfm.apply(pts),
                    report={"frame": "sfm", "source": "sim gcp: the true poses in an arbitrary similarity frame"})
        print(f"{args.poses_out}: {len(cams)} cameras and {len(pts)} points in an SfM frame")
    return 0
