"""``unlight capture devices`` and ``unlight capture shoot`` (placeholder)."""

from rigs.stub import not_built


def register(s):
    s.add_parser("devices", help="list USB PTP cameras, PTP/IP cameras and shutter boxes").set_defaults(func=not_built("capture devices"))
    s.add_parser("shoot", help="one camera, one bracket, files downloaded").set_defaults(func=not_built("capture shoot"))
