"""``unlight calibrate lighting`` (placeholder)."""

from rigs.stub import not_built


def register(s):
    s.add_parser("lighting", help="sky env + sun from a probe HDR image").set_defaults(func=not_built("calibrate lighting"))
