"""``unlight sim bracket`` (placeholder)."""

from rigs.stub import not_built


def register(s):
    s.add_parser("bracket", help="a DNG bracket of the virtual world").set_defaults(func=not_built("sim bracket"))
