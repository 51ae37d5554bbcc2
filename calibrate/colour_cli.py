"""``unlight calibrate colour``: a ColorChecker photograph → colour.json (+ a PNG of the chart).

Prints one line per result (ΔE2000 before/after, mean and max) or the whole result with
``--json``; a bad input (no chart, a clipped chart, an unreadable file) is one line and exit 1,
with nothing written; a bad option value is exit 2. See docs/colour.md.
"""

from __future__ import annotations

import sys

from rigs.errors import UsageError


class ColourCliError(UsageError):
    """A bad command-line value for ``calibrate colour`` (exit status 2)."""


def register(s):
    from calibrate.colour import DEFAULT_REFERENCE, REFERENCES

    p = s.add_parser("colour", help="colour correction from a ColorChecker photo (ΔE2000)",
                     description="Find a ColorChecker Classic 24 in a linear HDR EXR, a RAW/DNG (one "
                     "frame, or the RAW files of one bracket, merged first) or an sRGB JPEG/PNG, "
                     "sample its patches in the linear data and fit camera RGB → linear Rec.709 "
                     "with colour-science; write colour.json and a PNG of the chart with each "
                     "patch's ΔE2000 (docs/colour.md).")
    p.add_argument("images", nargs="+", metavar="IMAGE",
                   help="the chart photo: one EXR, one JPEG/PNG/TIFF, or the RAW files of one bracket")
    p.add_argument("-o", "--out", required=True, metavar="colour.json",
                   help="output colour.json (the PNG is written beside it, same stem)")
    p.add_argument("--reference", default=DEFAULT_REFERENCE, choices=REFERENCES, metavar="NAME",
                   help=f"the chart's reference values (colour-science): {' | '.join(REFERENCES)} "
                   f"(default {DEFAULT_REFERENCE!r})")
    p.add_argument("--method", default="cheung", choices=("cheung", "finlayson"),
                   help="cheung: 3×3 least squares (Cheung 2004, default); finlayson: "
                   "root-polynomial (Finlayson 2015)")
    p.add_argument("--degree", type=int, default=2, choices=(1, 2, 3),
                   help="root-polynomial degree for --method finlayson (default 2)")
    p.add_argument("--fit", default="de2000", choices=("de2000", "ls"),
                   help="de2000: minimise ΔE2000 itself, started from the least-squares fit (default); "
                   "ls: linear least squares only")
    p.add_argument("--adaptation", default="spectral", choices=("spectral", "cat"),
                   help="how the reference is put under the chart's light: spectral (the patches' "
                   "spectra under the light's spectrum, see --light; default) or "
                   "cat (Bradford from the reference's D50)")
    p.add_argument("--light", default="auto", choices=("auto", "daylight", "planckian"),
                   help="the light's spectrum below 4000 K for --adaptation spectral: daylight (the "
                   "CIE daylight basis at the measured white: a low sun), planckian (a blackbody: "
                   "tungsten) or auto (both fitted, the one that explains the chart better kept; "
                   "default); CIE daylight of the CCT above 4000 K")
    p.add_argument("--leave-one-out", action="store_true",
                   help="also refit 24 times without one patch and grade that patch (ΔE2000 of "
                   "colours the fit did not see; 24× the fitting time)")
    p.add_argument("--absolute", action="store_true",
                   help="let the grey patches fix the exposure scale from their known reflectance "
                   "(a white diffuser lit like the chart then reads 1; scale recorded)")
    p.add_argument("--white-balance", action="store_true",
                   help="map the scene white to D65 (a white-balanced rendering) instead of keeping "
                   "the light's colour (colorimetric, the project's convention)")
    p.add_argument("--match", metavar="OTHER.json",
                   help="another camera's colour.json of the same chart in the same light: fold the "
                   "gain that puts this camera in the other's radiance units into the matrix "
                   "(one radiance scale across cameras; agreement reported in %%)")
    p.add_argument("--no-png", action="store_true", help="do not write the chart PNG")
    p.add_argument("--json", action="store_true", help="print the result as JSON on stdout")
    p.set_defaults(func=cmd_colour)


def cmd_colour(args) -> int:
    from calibrate.colour import calibrate_colour, dumps

    if args.degree != 2 and args.method != "finlayson":
        raise ColourCliError("--degree: only with --method finlayson")
    from rich.console import Console

    console = Console(stderr=True)
    with console.status("calibrate colour", spinner="dots") if console.is_terminal else _Quiet() as st:
        res = calibrate_colour(args.images, args.out, reference=args.reference, method=args.method,
                               degree=args.degree, absolute=args.absolute, fit=args.fit,
                               adaptation=args.adaptation, leave_one_out=args.leave_one_out,
                               white_balance=args.white_balance, png=not args.no_png, match=args.match,
                               light=args.light,
                               progress=lambda what: st.update(f"calibrate colour: {what}"))
    if args.json:
        print(dumps(res))
        return 0
    d = res["delta_e"]
    print(f"{args.out}: ColorChecker found ({res['detector']['name']}), {res['method_name']}; "
          f"ΔE2000 before {d['before']['mean']:.2f} mean / {d['before']['max']:.2f} max, after "
          f"{d['after']['mean']:.2f} / {d['after']['max']:.2f}"
          + (f", leave-one-out {d['leave_one_out']['mean']:.2f} / {d['leave_one_out']['max']:.2f}"
             if "leave_one_out" in d else "")
          + (f"; scale {res['scale']:.6g}" if "scale" in res else ""))
    if "radiometry" in res:
        r = res["radiometry"]
        print(f"  gain {r['gain']:.4f} to {r['match_camera'] or r['match']}: the cameras agree to "
              f"{r['agreement_before_pct']:.2f}% before, {r['agreement_after_pct']:.2f}% after")
    for n in res["notes"]:
        print(f"  note: {n}", file=sys.stderr)
    return 0


class _Quiet:
    """A stand-in for rich's status when stderr is not a terminal."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def update(self, *_a, **_k) -> None:
        pass
