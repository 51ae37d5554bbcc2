"""``unlight sim …`` (placeholder until the sim stage is built)."""

from rigs.stub import not_built


def register(sub):
    p = sub.add_parser("sim", help="the virtual world: cameras, shutter box, brackets")
    s = p.add_subparsers(dest="sim_command", metavar="SUBCOMMAND")
    s.required = True
    for name, h in (("camera", "a virtual PTP camera"), ("shutterbox", "a virtual shutter box on a pty"),
                    ("bracket", "a DNG bracket of the virtual world")):
        s.add_parser(name, help=h).set_defaults(func=not_built(f"sim {name}"))
