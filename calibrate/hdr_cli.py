"""``unlight calibrate hdr`` (one bracket → one EXR) and ``unlight calibrate session``.

Both print one clear line and exit 1 on a bad input (corrupt/truncated RAW, mixed cameras,
missing exposure time, no usable photosite) and exit 2 on a bad option value
(:class:`HdrCliError`, a :class:`rigs.errors.UsageError`); progress bars are drawn with rich
on stderr. Repeated values (``--exposure``, ``--nd``, ``--flat``) may be given either as one
list (``--exposure 1/125 1/30``) or by repeating the option (``--exposure 1/125 --exposure
1/30``), as ``capture shoot`` takes them. JPEG/TIFF/PNG brackets are detected from the
files and go to :mod:`calibrate.ldr` (``--response``, ``--response-method``,
``--save-response``, ``--align``); RAW and LDR frames mixed are one error line. See docs/hdr.md.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from rigs.errors import UsageError


class HdrCliError(UsageError):
    """A bad command-line value for the HDR commands (exit status 2)."""


def _check_number(option: str, value: float | None, *, low: float, strict: bool) -> None:
    """Raise :class:`HdrCliError` unless ``value`` is None or a finite number above ``low``.

    ``strict`` excludes ``low`` itself (``> low``); otherwise ``>= low``.
    """
    if value is None:
        return
    if not math.isfinite(value) or value < low or (strict and value == low):
        rel = ">" if strict else ">="
        raise HdrCliError(f"{option}: expected a finite number {rel} {low:g}, got {value!r}")


def register(s):
    p = s.add_parser("hdr", help="merge one RAW or JPEG/TIFF bracket into a linear HDR EXR",
                     description="Merge one exposure bracket of RAW files, or of JPEG/TIFF frames "
                     "(camera response recovered or given), in any order, into a linear, "
                     "scene-referred Rec.709 OpenEXR in HDR units (docs/hdr.md).")
    p.add_argument("raw", nargs="+", metavar="RAW", help="files of one bracket: RAW (DNG, CR2, NEF, …) "
                   "or LDR (JPEG, 8/16-bit TIFF, PNG), detected from the files")
    p.add_argument("-o", "--out", required=True, metavar="OUT.exr", help="output EXR")
    p.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    p.add_argument("--half", action="store_true", help="write half floats (previews only)")
    _compression_option(p)
    _demosaic_option(p)
    p.add_argument("--exposure", nargs="+", action="extend", metavar="T",
                   help="exposure times overriding EXIF, one per RAW in order (e.g. 1/125), or one "
                   "for all; repeat the option or list the values")
    p.add_argument("--f-number", type=float, metavar="N", help="f-number overriding EXIF (> 0)")
    p.add_argument("--iso", type=float, metavar="N", help="ISO overriding EXIF (> 0)")
    p.add_argument("--nd", nargs="+", action="extend", type=float, metavar="D",
                   help="ND optical density per RAW (one value for all; repeat the option or list "
                   "the values), default 0")
    p.add_argument("--gain", type=float, default=1.0, help="the rig's camera gain (> 0, default 1)")
    p.add_argument("--ratio-tolerance", type=float, default=0.02, metavar="R",
                   help="replace a frame's exposure by the measured one when they differ by more "
                   "than this relative amount (>= 0, default 0.02)")
    p.add_argument("--no-ratio-check", action="store_true", help="trust the metadata exposures")
    p.add_argument("--flat", nargs="+", action="extend", metavar="FLAT",
                   help="RAW frames of a flat field (vignetting correction; repeat the option or "
                   "list the files)")
    p.add_argument("--camera", metavar="CAM.json", help="camera JSON with 'dist': remove lens distortion")
    p.add_argument("--colour", metavar="colour.json", help="apply this ColorChecker colour correction "
                   "(from `unlight calibrate colour`, docs/colour.md); recorded in the EXR header")
    p.add_argument("--response", metavar="sRGB|linear|FILE.json",
                   help="LDR frames: the camera's inverse response (sRGB decoding, linear, or a "
                   "file from --save-response) instead of recovering it from the bracket")
    p.add_argument("--response-method", choices=("debevec", "robertson"), default="debevec",
                   help="LDR frames: how the response is recovered: Debevec-Malik 1997 (default) "
                   "or Robertson 2003")
    p.add_argument("--save-response", metavar="F.json",
                   help="LDR frames: write the response used (e.g. the recovered one) for reuse")
    p.add_argument("--align", action=argparse.BooleanOptionalAction, default=None,
                   help="LDR frames: align hand-held frames with median-threshold bitmaps "
                   "(default: on for LDR; RAW brackets are not aligned)")
    p.set_defaults(func=cmd_hdr)

    q = s.add_parser("session", help="every shot of a session → HDR + lighting",
                     description="Merge every saved bracket of a capture session into "
                     "DIR/hdr/<camera>/<shot>.exr and recover the lighting of each shot from "
                     "the probe camera (DIR/lighting/<shot>/); summary in DIR/calibration.json.")
    q.add_argument("session", metavar="S", help="session directory")
    q.add_argument("-o", "--out", metavar="DIR", help="output directory (default S/calibrated)")
    q.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    q.add_argument("--half", action="store_true", help="write half floats (previews only)")
    q.add_argument("--no-lighting", action="store_true", help="HDR only, skip the lighting step")
    q.add_argument("--ratio-tolerance", type=float, default=0.02, metavar="R",
                   help="replace a frame's exposure by the measured one when they differ by more "
                   "than this relative amount (>= 0, default 0.02)")
    q.add_argument("--colour", nargs="+", action="extend", metavar="colour.json",
                   help="colour corrections, each applied to the camera it was fitted for (default: "
                   "S/colour.json and S/colour/*.json when present; docs/colour.md)")
    _compression_option(q)
    _demosaic_option(q)
    where = q.add_mutually_exclusive_group()
    where.add_argument("--workers", type=int, metavar="N",
                       help="merge brackets in parallel on a Dask LocalCluster of N worker processes "
                       "(default: one bracket after the other in this process, each using every core)")
    where.add_argument("--scheduler", metavar="tcp://HOST:8786",
                       help="merge brackets on a running Dask cluster (`dask scheduler` + `dask worker`); "
                       "every worker must see the session and DIR at the same paths")
    q.set_defaults(func=cmd_session)


def _compression_option(p) -> None:
    from calibrate.hdr import HDR_COMPRESSION

    p.add_argument("--compression", choices=("none", "zip", "piz", "zips", "rle"),
                   help=f"RAW brackets: the EXR codec, all lossless (default {HDR_COMPRESSION}: a noisy float32 "
                   "HDR barely compresses; zip saves ~20%% of the file for ~8x the write time, docs/hdr.md)")


def _demosaic_option(p) -> None:
    from calibrate.demosaic import CHUNKED, DEFAULT_METHOD

    p.add_argument("--demosaic", choices=CHUNKED, help=f"RAW brackets: the demosaicing method (default "
                   f"{DEFAULT_METHOD}; menon-log: Menon 2007 in the log domain, more accurate on fine texture, "
                   "about 2x the CPU; mlri-log: menon-log's green, R and B by residual interpolation, the "
                   "most accurate without an optical low-pass filter, about 1.6x menon-log's CPU; docs/hdr.md)")


def _per_frame(values, n: int, what: str):
    if values is None:
        return [None] * n
    if len(values) == 1:
        return list(values) * n
    if len(values) != n:
        raise HdrCliError(f"--{what}: give one value or one per RAW ({n}), got {len(values)}")
    return list(values)


def _progress():
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    console = Console(stderr=True)
    return Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                    TimeElapsedColumn(), console=console, transient=True,
                    disable=not console.is_terminal)


def cmd_hdr(args) -> int:
    from calibrate.hdr import flat_field_from_files, hdr_from_files
    from rigs.exposure import parse_exposure

    _check_number("--f-number", args.f_number, low=0, strict=True)
    _check_number("--iso", args.iso, low=0, strict=True)
    _check_number("--gain", args.gain, low=0, strict=True)
    _check_number("--ratio-tolerance", args.ratio_tolerance, low=0, strict=False)
    n = len(args.raw)
    exps = _per_frame(args.exposure, n, "exposure")
    nds = _per_frame(args.nd, n, "nd")
    overrides = []
    for e, d in zip(exps, nds):
        ov = {"gain": args.gain}
        if e is not None:
            try:
                ov["exposure_s"] = parse_exposure(e)
            except ValueError as exc:
                raise HdrCliError(f"--exposure {e}: {exc}") from None
        if args.f_number is not None:
            ov["f_number"] = args.f_number
        if args.iso is not None:
            ov["iso"] = args.iso
        if d is not None:
            if not math.isfinite(d) or d < 0:
                raise HdrCliError(f"--nd {d}: optical density must be a finite number ≥ 0")
            ov["nd_transmittance"] = 10.0 ** (-d)
        overrides.append(ov)
    kw = {"ratio_tolerance": args.ratio_tolerance, "check_ratios": not args.no_ratio_check}
    if args.demosaic is not None:
        kw["demosaic"] = args.demosaic
    if _bracket_kind(args.raw) == "ldr":
        return _cmd_hdr_ldr(args, overrides, kw)
    if args.compression is None:
        from calibrate.hdr import HDR_COMPRESSION

        args.compression = HDR_COMPRESSION
    for opt, val in (("--response", args.response), ("--save-response", args.save_response),
                     ("--align", args.align)):
        if val is not None:
            raise HdrCliError(f"{opt}: only for LDR (JPEG/TIFF) brackets; these are RAW files")
    if args.flat:
        kw["flat"] = flat_field_from_files(args.flat)
    if args.camera:
        from rigs.camera import load_camera

        kw["camera"] = load_camera(args.camera)
    if args.colour:
        from calibrate.colour import load_correction

        kw["colour"] = load_correction(args.colour)
    with _progress() as prog:
        task = prog.add_task("decoding", total=n)
        res = hdr_from_files(args.raw, args.out, overrides=overrides, half=args.half,
                             compression=args.compression, progress=lambda k: prog.advance(task, k), **kw)
    if args.json:
        print(json.dumps(res, indent=2, default=str))
    else:
        r = res["exposure_ratios"]
        corr = [i for i, c in enumerate(r["corrected"])] if r else []
        corr = [i for i in corr if r["corrected"][i]]
        print(f"{res['output']}: {res['width']}×{res['height']}, {n} frames, "
              f"clipped {res['clipped_fraction'] * 100:.3f}%"
              + (f", exposure corrected for frame(s) {corr}" if corr else ""))
        for note in res["notes"]:
            print(f"  note: {note}", file=sys.stderr)
        for w in res.get("warnings", []):
            print(f"  warning: {w}", file=sys.stderr)
    return 0


def _bracket_kind(paths) -> str:
    """"ldr" or "raw" for the whole bracket; one line when RAW and LDR frames are mixed."""
    from calibrate.ldr import LdrError, is_ldr_file

    kinds = [is_ldr_file(p) for p in paths]
    if all(kinds):
        return "ldr"
    if any(kinds):
        a = next(p for p, k in zip(paths, kinds) if k)
        b = next(p for p, k in zip(paths, kinds) if not k)
        raise LdrError(f"mixed RAW and LDR frames in one bracket: {a} is a JPEG/TIFF/PNG, {b} is not "
                       f"(merge RAW and JPEG brackets separately)")
    return "raw"


def _cmd_hdr_ldr(args, overrides: list[dict], kw: dict) -> int:
    from calibrate.ldr import ldr_hdr_from_files

    if args.flat:
        raise HdrCliError("--flat: only for RAW brackets (the flat field is a RAW mosaic)")
    if args.compression is not None:
        raise HdrCliError("--compression: only for RAW brackets (LDR brackets are written uncompressed)")
    if args.demosaic is not None:
        raise HdrCliError("--demosaic: only for RAW brackets (JPEG frames are demosaiced by the camera)")
    if args.camera:
        from rigs.camera import load_camera

        kw["camera"] = load_camera(args.camera)
    if args.colour:
        from calibrate.colour import load_correction

        kw["colour"] = load_correction(args.colour)
    kw["align"] = True if args.align is None else bool(args.align)
    kw["method"] = args.response_method
    n = len(args.raw)
    with _progress() as prog:
        task = prog.add_task("reading", total=n)
        res = ldr_hdr_from_files(args.raw, args.out, overrides=overrides, half=args.half,
                                 response=args.response, save_response=args.save_response,
                                 progress=lambda k: prog.advance(task, k), **kw)
    if args.json:
        print(json.dumps(res, indent=2, default=str))
        return 0
    r = res["response"]
    print(f"{res['output']}: {res['width']}×{res['height']}, {n} {res['format']} frames, "
          f"clipped {res['clipped_fraction'] * 100:.3f}%; response: {r['name']} ({r['source']})"
          + (f", saved to {r['saved']}" if r["saved"] else ""))
    for note in res["notes"]:
        print(f"  warning: {note}", file=sys.stderr)
    for w in res["warnings"]:
        if w not in res["notes"]:
            print(f"  warning: {w}", file=sys.stderr)
    return 0


def cmd_session(args) -> int:
    from calibrate.hdr import HDR_COMPRESSION
    from calibrate.session import calibrate_session

    _check_number("--ratio-tolerance", args.ratio_tolerance, low=0, strict=False)
    if args.workers is not None and args.workers < 1:
        raise HdrCliError(f"--workers {args.workers}: must be at least 1")
    if args.scheduler is not None:
        from calibrate.cluster import scheduler_address

        args.scheduler = scheduler_address(args.scheduler)  # UsageError: one line, exit 2
    with _progress() as prog:
        task = prog.add_task("brackets", total=None)

        def cb(label, done, total):
            prog.update(task, total=total, completed=done, description=label)

        res = calibrate_session(args.session, args.out, half=args.half,
                                lighting=not args.no_lighting, progress=cb,
                                ratio_tolerance=args.ratio_tolerance, colour=args.colour,
                                compression=args.compression or HDR_COMPRESSION, workers=args.workers,
                                scheduler=args.scheduler,
                                **({"demosaic": args.demosaic} if args.demosaic else {}))
    if args.json:
        print(json.dumps(res, indent=2, default=str))
    else:
        n_ok = sum(1 for cams in res["shots"].values() for e in cams.values() if e.get("ok"))
        n_all = sum(len(c) for c in res["shots"].values())
        print(f"{res['output']}: {n_ok}/{n_all} brackets merged, "
              f"{sum(1 for v in res['lighting'].values() if v.get('ok'))} lighting recovered; "
              f"{Path(res['output']) / 'calibration.json'}")
        for f in res["failures"]:
            print(f"  failed: shot {f['shot']} {f['camera']}: {f['error']}", file=sys.stderr)
        for w in res.get("warnings", []):
            print(f"  warning: shot {w['shot']} {w['camera']}: {w['warning']}", file=sys.stderr)
        for k, v in res["lighting"].items():
            if v.get("skipped"):
                print(f"  lighting {k}: skipped ({v['skipped']})", file=sys.stderr)
    return 1 if res["failures"] and not any(
        e.get("ok") for c in res["shots"].values() for e in c.values()) else 0
