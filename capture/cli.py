"""``unlight capture …``: each sub-command is owned by its module (shoot/devices by the PTP
tethering code, run/resume by the session runner)."""

from __future__ import annotations

import importlib

# sub-command module → registers its parsers on the `capture` sub-parser set
OWNERS = ("capture.shoot_cli", "capture.session_cli")


def register(sub):
    p = sub.add_parser("capture", help="tether cameras and capture bracketed sessions",
                       description="Tether cameras over USB PTP or PTP/IP and capture sessions.")
    s = p.add_subparsers(dest="capture_command", metavar="SUBCOMMAND")
    s.required = True
    for name in OWNERS:
        importlib.import_module(name).register(s)
