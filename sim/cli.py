"""``unlight sim …``: each sub-command is owned by its module."""

from __future__ import annotations

import importlib

OWNERS = ("sim.camera_cli", "sim.shutterbox_cli", "sim.bracket_cli", "sim.boards_cli", "sim.gcp_cli")


def register(sub):
    p = sub.add_parser("sim", help="the virtual world: cameras, shutter box, brackets",
                       description="Virtual devices and data of the virtual world (sim/).")
    s = p.add_subparsers(dest="sim_command", metavar="SUBCOMMAND")
    s.required = True
    for name in OWNERS:
        importlib.import_module(name).register(s)
