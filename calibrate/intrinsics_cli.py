"""``unlight calibrate intrinsics``: camera intrinsics from photos of a chessboard or ChArUco board.

``unlight calibrate intrinsics IMG... --board chessboard:9x6:0.025 -o camera.json`` finds the
board in every photo, fits K and the 5 distortion coefficients with OpenCV
(:mod:`calibrate.intrinsics`) and writes the camera JSON of docs/conventions.md with the
per-view errors and the rejected photos (docs/intrinsics.md). A bad ``--board`` or option
value exits 2; a photo that cannot be read, photos of different sizes, no board anywhere or
fewer than 3 usable views exit 1 with one line, and nothing is written.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from rigs.errors import UsageError


class IntrinsicsCliError(UsageError):
    """A bad command-line value for ``calibrate intrinsics`` (exit status 2)."""


def register(s):
    p = s.add_parser("intrinsics", help="camera intrinsics (K, distortion) from board photos",
                     description="Find a chessboard or ChArUco board in each photo and fit the camera's "
                     "intrinsics and lens distortion with OpenCV (docs/intrinsics.md).")
    p.add_argument("images", nargs="+", metavar="IMG",
                   help="photos of the board: JPEG, PNG, TIFF or RAW/DNG, one camera, one size")
    p.add_argument("--board", required=True, metavar="SPEC",
                   help="chessboard:COLSxROWS:SQUARE_M (inner corners, e.g. chessboard:9x6:0.025) or "
                   "charuco:NXxNY:SQUARE_M:MARKER_M:DICT (squares, marker side, ArUco dictionary; e.g. "
                   "charuco:5x7:0.04:0.02:DICT_6X6_250)")
    p.add_argument("-o", "--out", required=True, metavar="CAM.json", help="camera JSON to write")
    p.add_argument("--fix-aspect", action="store_true",
                   help="fit one focal length (fx = fy, OpenCV CALIB_FIX_ASPECT_RATIO)")
    p.add_argument("--max-view-rms", type=float, default=1.0, metavar="PX",
                   help="drop views whose own RMS reprojection error is above PX pixels, worst first, "
                   "and refit (> 0, default 1.0)")
    p.add_argument("--max-edge-px", type=float, default=4.0, metavar="PX",
                   help="refuse a view as blurred when the board's edges rise over more than PX pixels "
                   "(10-90 %%; > 0, default 4)")
    p.add_argument("--json", action="store_true", help="print the camera JSON on stdout")
    p.set_defaults(func=run)


def _check(option: str, value: float) -> None:
    if not math.isfinite(value) or value <= 0:
        raise IntrinsicsCliError(f"{option}: expected a finite number > 0, got {value!r}")


def run(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from calibrate.intrinsics import calibrate_images, parse_board
    from rigs.atomic import atomic_write_json

    board = parse_board(args.board)
    _check("--max-view-rms", args.max_view_rms)
    _check("--max-edge-px", args.max_edge_px)
    out = Path(args.out)
    if out.is_dir():
        raise IntrinsicsCliError(f"-o/--out {out}: is a directory (expected a camera JSON file name)")
    console = Console(stderr=True)
    with Progress(TextColumn("finding the board"), BarColumn(), MofNCompleteColumn(),
                  TextColumn("{task.fields[name]}"), TimeRemainingColumn(),
                  console=console, transient=True) as prog:
        task = prog.add_task("board", total=len(args.images), name="")
        result = calibrate_images(args.images, board, fix_aspect=args.fix_aspect,
                                  max_view_rms=args.max_view_rms, max_edge_px=args.max_edge_px,
                                  progress=lambda name: prog.update(task, advance=1, name=Path(name).name))
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out, result)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        K = result["K"]
        console.print(f"{len(result['views'])} views used, {len(result['rejected'])} rejected; "
                      f"RMS {result['rms_px']:.3f} px; fx {K[0][0]:.2f} fy {K[1][1]:.2f} "
                      f"cx {K[0][2]:.2f} cy {K[1][2]:.2f} px → {out}", highlight=False)
        for r in result["rejected"]:
            console.print(f"  rejected {r['image']}: {r['reason']}", highlight=False)
    return 0
