"""``unlight capture run`` and ``unlight capture resume`` (placeholder)."""

from rigs.stub import not_built


def register(s):
    s.add_parser("run", help="run a capture session from a rig").set_defaults(func=not_built("capture run"))
    s.add_parser("resume", help="resume an interrupted session").set_defaults(func=not_built("capture resume"))
