"""``unlight scene poses`` (structure-from-motion) and ``unlight scene import`` (an existing reconstruction).

Both write a poses folder (:mod:`scene.poses`): ``POSES/<photo stem>.json`` per photo
(docs/conventions.md camera JSON, ``reprojection_px`` as information), ``POSES/points.ply``
and ``POSES/poses.json`` (frame ``"sfm"``: an arbitrary similarity of the world until
``scene build`` aligns it). A bad input is one line and a non-zero exit, with nothing
written; a bad option value exits 2. See docs/poses.md.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Any

from rigs.errors import UsageError


class PosesCliError(UsageError):
    """A bad command-line value for ``scene poses`` / ``scene import`` (exit status 2)."""


def register(s) -> None:
    p = s.add_parser("poses", help="structure-from-motion (pycolmap) → POSES/<stem>.json",
                     description="Structure-from-motion with pycolmap (SIFT features, matching, "
                     "incremental mapping) on photos taken with one calibrated camera; writes one camera "
                     "JSON per registered photo, the sparse points and a report (docs/poses.md).")
    p.add_argument("photos", nargs="+", metavar="PHOTO",
                   help="photos: JPEG, PNG, TIFF, RAW/DNG (8-bit preview) or EXR (tonemapped)")
    p.add_argument("--camera", required=True, metavar="CAM.json",
                   help="camera JSON with the intrinsics (from `unlight calibrate intrinsics`)")
    p.add_argument("-o", "--out", required=True, metavar="POSES", help="output poses folder")
    p.add_argument("--refine-intrinsics", action="store_true",
                   help="let bundle adjustment refine the focal length(s) and distortion; the principal "
                   "point stays (default: keep the camera JSON's intrinsics fixed)")
    p.add_argument("--max-reprojection-px", type=float, metavar="PX",
                   help="refuse (by name) a photo whose mean reprojection error exceeds PX pixels")
    p.add_argument("--matcher", choices=("exhaustive", "sequential"), default="exhaustive",
                   help="which photo pairs are matched: every pair (default) or each photo with its "
                   "next --overlap photos in the order given (long walks, symmetric buildings)")
    p.add_argument("--overlap", type=int, default=10, metavar="N",
                   help="with --matcher sequential: how many following photos each is matched with (default 10)")
    p.add_argument("--max-features", type=int, default=8192, metavar="N",
                   help="SIFT features per photo (default 8192; more for textureless stone)")
    p.add_argument("--threads", type=int, default=-1, metavar="N", help="CPU threads (default: all)")
    p.add_argument("--json", action="store_true", help="print the report as JSON on stdout")
    p.set_defaults(func=cmd_poses)

    q = s.add_parser("import", help="COLMAP / OpenSfM / Metashape → POSES/<stem>.json",
                     description="Import an existing reconstruction (COLMAP text or binary model folder, "
                     "OpenSfM reconstruction.json, Metashape cameras XML; the format is detected) and "
                     "convert every camera to unlight's conventions (docs/poses.md).")
    q.add_argument("reconstruction", metavar="RECONSTRUCTION", help="model folder or file")
    q.add_argument("-o", "--out", required=True, metavar="POSES", help="output poses folder")
    q.add_argument("--json", action="store_true", help="print the report as JSON on stdout")
    q.set_defaults(func=cmd_import)


def _progress():
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    console = Console(stderr=True)
    return Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                    TimeElapsedColumn(), console=console, transient=True, disable=not console.is_terminal)


def _check_out(out: str) -> Path:
    from scene.poses import PosesError

    p = Path(out)
    if p.exists() and not p.is_dir():
        raise PosesError(f"{p}: the output exists and is not a folder")
    return p


def _clear_stale(out: Path, keep: set[str]) -> list[str]:
    """Remove camera files a previous run of ours wrote (listed in the old poses.json) that
    this run does not write; other files are left alone."""
    from scene.poses import read_report

    try:
        old = read_report(out) if out.is_dir() else {}
    except Exception:  # noqa: BLE001 - an unreadable old report only means nothing to clear
        return []
    gone = []
    for stem in (old.get("photos") or {}):
        f = out / f"{stem}.json"
        if isinstance(stem, str) and stem not in keep and f.is_file() and "/" not in stem:
            f.unlink()
            gone.append(stem)
    return gone


def _write(out: Path, cameras, info, points, colors, report: dict[str, Any]) -> None:
    from scene.poses import write_poses

    gone = _clear_stale(out, set(cameras))
    if gone:
        report.setdefault("notes", []).append(f"removed {len(gone)} camera file(s) of an earlier run: "
                                              + ", ".join(sorted(gone)))
    write_poses(out, cameras, points=points, colors=colors, report=report, info=info)


def cmd_poses(args) -> int:
    from rigs.camera import load_camera
    from scene.sfm import run_sfm

    if args.max_reprojection_px is not None and not (math.isfinite(args.max_reprojection_px)
                                                     and args.max_reprojection_px > 0):
        raise PosesCliError(f"--max-reprojection-px: expected a finite number > 0, got {args.max_reprojection_px!r}")
    if args.max_features < 100:
        raise PosesCliError(f"--max-features: expected at least 100, got {args.max_features}")
    if args.overlap < 1:
        raise PosesCliError(f"--overlap: expected at least 1, got {args.overlap}")
    if args.threads == 0 or args.threads < -1:
        raise PosesCliError(f"--threads: expected a positive number or -1 (all), got {args.threads}")
    out = _check_out(args.out)
    camera = load_camera(args.camera)
    stages = ("photos", "features", "matching", "mapping")
    with _progress() as prog:
        tasks: dict[str, Any] = {}

        def cb(stage: str, done: int, total: int) -> None:
            if stage not in tasks:
                tasks[stage] = prog.add_task(f"{stages.index(stage) + 1}/4 {stage}", total=total)
            prog.update(tasks[stage], completed=done, total=total)

        res = run_sfm(args.photos, camera, refine_intrinsics=args.refine_intrinsics,
                      max_reprojection_px=args.max_reprojection_px, matcher=args.matcher,
                      max_features=args.max_features, threads=args.threads, overlap=args.overlap,
                      progress=cb)
    from scene.sfm import SfmError

    if not res.cameras:
        raise SfmError(f"structure-from-motion: no photo accepted ({len(res.unregistered)} unregistered, "
                       f"{len(res.refused)} refused: " + "; ".join(f"{k}: {v}" for k, v in res.refused.items())
                       + ")")
    report: dict[str, Any] = {
        "source": "unlight scene poses", "frame": "sfm", "camera": str(args.camera),
        "matcher": args.matcher, "overlap": args.overlap if args.matcher == "sequential" else None,
        "refine_intrinsics": bool(args.refine_intrinsics),
        "registered": sorted(res.info[s]["image"] for s in res.cameras),
        "unregistered": res.unregistered, "refused": res.refused,
        "mean_reprojection_px": res.mean_reprojection_px,
        "max_reprojection_px": args.max_reprojection_px,
        "points": 0 if res.points is None else int(len(res.points)),
        "timings_s": res.timings, "notes": res.notes,
    }
    _write(out, res.cameras, res.info, res.points, res.colors, report)
    n = len(args.photos)
    if args.json:
        print(json.dumps({**report, "out": str(out), "photos": res.info}, indent=2, default=str))
    else:
        mr = res.mean_reprojection_px
        print(f"{out}: {len(res.cameras)}/{n} photos posed, {report['points']} points, mean reprojection "
              f"{mr:.3f} px" if mr is not None else f"{out}: {len(res.cameras)}/{n} photos posed")
    for name in res.unregistered:
        print(f"  not registered: {name} (the mapper could not place it: too few matches)", file=sys.stderr)
    for name, why in res.refused.items():
        print(f"  refused: {name}: {why}", file=sys.stderr)
    return 0


def cmd_import(args) -> int:
    from scene.reconstruction import read_reconstruction

    out = _check_out(args.out)
    rec = read_reconstruction(args.reconstruction)
    errs = [v["reprojection_px"] for v in rec.info.values() if "reprojection_px" in v]
    nonsquare = sorted(s for s, c in rec.cameras.items() if abs(c.fx - c.fy) > 1e-9 * c.fx)
    notes = list(rec.notes)
    if nonsquare:
        notes.append(f"{len(nonsquare)} camera(s) have non-square pixels (fx ≠ fy), kept exactly: "
                     "`scene build` resamples those photos for the solver")
    report: dict[str, Any] = {
        "source": f"unlight scene import ({rec.format})", "frame": "sfm", "format": rec.format,
        "reconstruction": rec.path, "registered": sorted(rec.info[s]["image"] for s in rec.cameras),
        "skipped": rec.skipped, "mean_reprojection_px": float(sum(errs) / len(errs)) if errs else None,
        "points": 0 if rec.points is None else int(len(rec.points)), "notes": notes,
    }
    _write(out, rec.cameras, rec.info, rec.points, rec.colors, report)
    if args.json:
        print(json.dumps({**report, "out": str(out), "photos": rec.info}, indent=2, default=str))
    else:
        print(f"{out}: {len(rec.cameras)} cameras from {rec.format} {rec.path}, {report['points']} points")
    for n in notes:
        print(f"  note: {n}", file=sys.stderr)
    return 0
