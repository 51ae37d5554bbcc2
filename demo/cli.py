"""``unlight demo``: the sub-command (its options; the work is :func:`demo.pipeline.run_demo`)."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="the whole pipeline on the virtual rig → DIR/report.html",
                       description="Run the whole method on the built-in virtual rig: a simulated "
                       "field session, HDR and lighting calibration, the albedo solve and a "
                       "relighting; write DIR/report.html with accuracies against the ground truth.")
    p.add_argument("-o", "--out", default="demo-out", metavar="DIR", help="output folder (default demo-out)")
    p.add_argument("--quick", action="store_true", help="small images and few samples (a few minutes)")
    p.add_argument("--seed", type=int, default=0, help="the virtual world's seed (default 0)")
    p.add_argument("--keep", action="store_true", help="keep an existing DIR/session instead of starting over")
    p.add_argument("--no-browser-check", action="store_true",
                   help="do not load the report in headless Chromium at the end")
    p.add_argument("--budget", action="store_true",
                   help="also solve the error budget's stages (true/recovered radiance × lighting) and report them")
    p.add_argument("--poses", choices=("true", "sfm"), default="true",
                   help="true: solve with the rig's known poses (default); sfm: also solve with poses from "
                   "structure-from-motion (pycolmap on the virtual photos, aligned by GCPs) and report both "
                   "albedo errors and the SfM pose errors")
    p.add_argument("--strict", action="store_true",
                   help="exit 1 when any accuracy target is not met (default: exit 0 whenever the pipeline ran)")
    p.set_defaults(func=cmd_demo)


def cmd_demo(args: argparse.Namespace) -> int:
    from demo.pipeline import run_demo

    summary = run_demo(Path(args.out), quick=args.quick, seed=args.seed, keep=args.keep,
                       browser_check=not args.no_browser_check, budget=args.budget,
                       poses=args.poses)
    if not summary.get("pipeline_ok", True):
        return 1
    return 1 if args.strict and not summary["ok"] else 0
