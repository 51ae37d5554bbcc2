"""``unlight calibrate lighting PROBE.exr --rig R.toml --camera CAM.json -o DIR``.

Recovers the sky env (sun removed) and the sun from one probe HDR image with
:func:`calibrate.lighting.recover_lighting` and writes ``DIR/env.exr``, ``DIR/sun.json``
(sunny only), ``DIR/lighting.json`` and preview PNGs. A bad option value is a
:class:`LightingCliError` (a :class:`rigs.errors.UsageError`: one line, exit 2). See
docs/lighting.md.
"""

from __future__ import annotations

import json
import sys
from datetime import datetime

from rigs.errors import RigError, UnlightError, UsageError


class LightingCliError(UsageError):
    """A bad command-line value for ``calibrate lighting`` (exit status 2)."""


def register(s):
    p = s.add_parser("lighting", help="sky env + sun from a probe HDR image",
                     description="Find the probe board's spheres in a probe HDR image, unwrap the "
                     "mirror sphere into the sky env (sun removed), measure the sun's direction "
                     "(black sphere) and irradiance (diffuse sphere) (docs/lighting.md).")
    p.add_argument("probe", metavar="PROBE.exr", help="the probe camera's HDR image (may carry a "
                   "'clipped' channel)")
    p.add_argument("--rig", required=True, metavar="R.toml", help="rig file with the [probe] board")
    p.add_argument("--camera", required=True, metavar="CAM.json", help="the probe camera (K, pose)")
    p.add_argument("-o", "--out", required=True, metavar="DIR", help="output directory")
    p.add_argument("--width", type=int, default=1024, help="env map width (height = width/2; default 1024)")
    p.add_argument("--time", metavar="ISO", help="shot time with UTC offset, e.g. "
                   "2004-06-15T16:30:00+03:00 (ephemeris cross-check with the rig's [site])")
    p.add_argument("--json", action="store_true", help="print lighting.json on stdout")
    p.set_defaults(func=cmd_lighting)


def cmd_lighting(args) -> int:
    import numpy as np

    from calibrate.exr import read_exr
    from calibrate.lighting import recover_lighting
    from rigs.camera import load_camera
    from rigs.model import load_rig

    when = None
    if args.time:
        try:
            when = datetime.fromisoformat(args.time)
        except ValueError:
            raise LightingCliError(f"--time: expected an ISO date-time, got {args.time!r}") from None
        if when.tzinfo is None:
            raise LightingCliError(f"--time: {args.time!r} needs a UTC offset (e.g. +03:00)")
    if args.width < 16 or args.width % 2:
        raise LightingCliError(f"--width: expected an even number >= 16, got {args.width}")
    rig = load_rig(args.rig)
    if rig.probe is None:
        raise RigError(f"{args.rig}: probe: the rig has no [probe] board")
    camera = load_camera(args.camera)
    rgb, meta = read_exr(args.probe)
    clipped = meta.get("channels", {}).get("clipped")
    try:
        res = recover_lighting(rgb, board=rig.probe, camera=camera, out_dir=args.out, env_width=args.width,
                               clipped_mask=None if clipped is None else np.asarray(clipped) > 0.5,
                               site=rig.site, time=when, hdr_attributes=meta)
    except UnlightError as exc:
        raise type(exc)(f"{args.probe}: {exc}") from None
    if args.json:
        json.dump(res.report, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        if res.sun is None:
            print(f"{args.out}: overcast (no sun found); sky env {args.width}×{args.width // 2}, "
                  f"diffuse residual {100 * float(np.mean(res.irradiance_fit.residual_rel)):.1f}%")
        else:
            irr = ", ".join(f"{v:.4g}" for v in res.sun.irradiance)
            print(f"{args.out}: sun at elevation {res.sun.elevation_deg:.2f}°, irradiance [{irr}], "
                  f"sun:sky {res.sun_sky_ratio:.2f}, diffuse residual "
                  f"{100 * float(np.mean(res.irradiance_fit.residual_rel)):.1f}%")
        for w in res.report["warnings"]:
            print(f"warning: {w}", file=sys.stderr)
    return 0
