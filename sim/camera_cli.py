"""``unlight sim camera`` (placeholder)."""

from rigs.stub import not_built


def register(s):
    s.add_parser("camera", help="a virtual PTP camera (PTP/IP server)").set_defaults(func=not_built("sim camera"))
