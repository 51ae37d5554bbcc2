"""``unlight capture …`` (placeholder until the capture stage is built)."""

from rigs.stub import not_built


def register(sub):
    p = sub.add_parser("capture", help="tether cameras and capture bracketed sessions")
    s = p.add_subparsers(dest="capture_command", metavar="SUBCOMMAND")
    s.required = True
    for name, h in (("devices", "list cameras and shutter boxes"), ("run", "run a capture session"),
                    ("resume", "resume an interrupted session"), ("shoot", "shoot one bracket with one camera")):
        s.add_parser(name, help=h).set_defaults(func=not_built(f"capture {name}"))
