"""``unlight calibrate hdr`` and ``unlight calibrate session`` (placeholder)."""

from rigs.stub import not_built


def register(s):
    s.add_parser("hdr", help="merge one RAW bracket into a linear HDR EXR").set_defaults(func=not_built("calibrate hdr"))
    s.add_parser("session", help="every shot of a session → HDR + lighting").set_defaults(func=not_built("calibrate session"))
