"""``unlight solve`` and ``unlight relight`` (placeholder until the solve stage is built)."""

from rigs.stub import not_built


def register(sub):
    sub.add_parser("solve", help="recover the albedo texture").set_defaults(func=not_built("solve"))
    sub.add_parser("relight", help="render the building under new light").set_defaults(func=not_built("relight"))
