"""``unlight sim shutterbox`` (placeholder)."""

from rigs.stub import not_built


def register(s):
    s.add_parser("shutterbox", help="a virtual serial shutter box on a pty").set_defaults(func=not_built("sim shutterbox"))
