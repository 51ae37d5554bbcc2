"""``unlight calibrate …`` (placeholder until the calibrate stage is built)."""

from rigs.stub import not_built


def register(sub):
    p = sub.add_parser("calibrate", help="RAW brackets to HDR; sky and sun from the probe")
    s = p.add_subparsers(dest="calibrate_command", metavar="SUBCOMMAND")
    s.required = True
    for name, h in (("hdr", "merge one bracket into an HDR EXR"), ("session", "calibrate a whole session"),
                    ("lighting", "recover sky and sun from a probe image")):
        s.add_parser(name, help=h).set_defaults(func=not_built(f"calibrate {name}"))
