"""``unlight calibrate …``: hdr and session (HDR merge code), lighting (probe code)."""

from __future__ import annotations

import importlib

OWNERS = ("calibrate.hdr_cli", "calibrate.lighting_cli", "calibrate.intrinsics_cli", "calibrate.colour_cli")


def register(sub):
    p = sub.add_parser("calibrate", help="RAW brackets to HDR; sky and sun from the probe",
                       description="Offline calibration: RAW brackets to linear HDR OpenEXR, and "
                       "the sky and sun from the probe spheres.")
    s = p.add_subparsers(dest="calibrate_command", metavar="SUBCOMMAND")
    s.required = True
    for name in OWNERS:
        importlib.import_module(name).register(s)
