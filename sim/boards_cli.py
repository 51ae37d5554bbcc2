"""``unlight sim boards``: photos of a virtual calibration board with known intrinsics.

Writes into ``-o/--out``::

    view_00.dng … view_NN.dng   (or .png) the board at N random, realistic poses, through the
                                virtual structure camera's lens (distortion) and sensor
    truth.json                  K, dist, size, the board, and per view the board → camera pose

See :mod:`sim.boards` and docs/intrinsics.md ("A worked example on the virtual camera").
"""

from __future__ import annotations

import argparse
import json
import math
import re
from pathlib import Path

from rigs.errors import UsageError


class BoardsCliError(UsageError):
    """A bad command-line value for ``unlight sim boards`` (exit status 2)."""


def register(s):
    p = s.add_parser("boards", help="virtual photos of a calibration board (known K and distortion)",
                     description="Photograph a virtual chessboard or ChArUco board at random, realistic "
                     "poses through the virtual structure camera, with lens distortion, into DNG or PNG "
                     "files, and write the truth (docs/intrinsics.md).")
    p.add_argument("-o", "--out", required=True, metavar="DIR", help="output directory")
    p.add_argument("--board", default="chessboard:9x6:0.025", metavar="SPEC",
                   help="the board, as `calibrate intrinsics --board` takes it (default chessboard:9x6:0.025)")
    p.add_argument("--views", type=int, default=15, metavar="N", help="number of photos (1..200, default 15)")
    p.add_argument("--seed", type=int, default=0, help="seed of the poses, light and noise (default 0)")
    p.add_argument("--format", choices=("png", "dng"), default="dng",
                   help="DNG (the RAW sensor data) or PNG (demosaiced, 8-bit) (default dng)")
    p.add_argument("--dist", default=None, metavar="K1,K2,P1,P2,K3",
                   help="the lens's OpenCV distortion coefficients (default -0.1,0.05,0.0008,-0.0005,0; "
                   "write --dist=-0.1,... when the first is negative)")
    p.add_argument("--size", default="1536x1024", metavar="WxH",
                   help="image size, even numbers (default 1536x1024, the structure sensor)")
    p.add_argument("--json", action="store_true", help="print truth.json on stdout")
    p.set_defaults(func=run)


def _parse_dist(text: str) -> list[float]:
    parts = [t for t in re.split(r"[,\s]+", text.strip()) if t]
    try:
        vals = [float(t) for t in parts]
    except ValueError:
        raise BoardsCliError(f"--dist {text!r}: expected 5 numbers k1,k2,p1,p2,k3") from None
    if len(vals) != 5 or not all(math.isfinite(v) for v in vals):
        raise BoardsCliError(f"--dist {text!r}: expected 5 finite numbers k1,k2,p1,p2,k3, got {len(vals)}")
    return vals


def _parse_size(text: str) -> tuple[int, int]:
    m = re.fullmatch(r"\s*(\d+)\s*[xX×]\s*(\d+)\s*", text)
    if not m:
        raise BoardsCliError(f"--size {text!r}: expected WxH, e.g. 1536x1024")
    w, h = int(m.group(1)), int(m.group(2))
    if w < 64 or h < 64 or w % 2 or h % 2 or w > 16384 or h > 16384:
        raise BoardsCliError(f"--size {text!r}: width and height must be even, 64..16384")
    return w, h


def run(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

    from calibrate.intrinsics import parse_board
    from sim.boards import DEFAULT_DIST, write_boards

    board = parse_board(args.board)
    if not 1 <= args.views <= 200:
        raise BoardsCliError(f"--views: expected 1..200, got {args.views}")
    dist = _parse_dist(args.dist) if args.dist is not None else list(DEFAULT_DIST)
    size = _parse_size(args.size)
    out = Path(args.out)
    console = Console(stderr=True)
    with Progress(TextColumn("photographing the board"), BarColumn(), MofNCompleteColumn(),
                  console=console, transient=True) as prog:
        task = prog.add_task("views", total=args.views)
        truth = write_boards(out, board, views=args.views, seed=args.seed, fmt=args.format, dist=dist,
                             size=size, progress=lambda i: prog.update(task, advance=1))
    if args.json:
        print(json.dumps(truth, indent=2))
    else:
        console.print(f"{len(truth['views'])} {args.format.upper()} photos of {board.spec} "
                      f"({size[0]}×{size[1]}, fx {truth['K'][0][0]:.2f} px) → {out}", highlight=False)
    return 0
