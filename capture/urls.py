"""Camera addresses as URLs (docs/conventions.md, "The command line").

- ``ptpip://HOST[:PORT]``           PTP/IP over TCP (port 15740 by default)
- ``usb://VENDOR:PRODUCT[/SERIAL]`` USB Still Image device, ids in hex (``usb://04a9:3218``)
- ``virtual://NAME``                an in-process virtual camera (registered by ``sim``)

:func:`parse_camera_url` returns a :class:`CameraUrl` or raises :class:`CameraUrlError`
stating the expected form (as pyserial's ``serial_for_url`` does).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from capture.errors import CameraUrlError
from capture.ptp.codes import PTPIP_PORT

FORMS = "ptpip://HOST[:PORT], usb://VENDOR:PRODUCT[/SERIAL] (hex ids) or virtual://NAME"
_HOST = re.compile(r"^(?:\[([0-9A-Fa-f:.]+)\]|([A-Za-z0-9.\-]+))(?::(\d{1,5}))?$")
_USB = re.compile(r"^([0-9A-Fa-f]{1,4}):([0-9A-Fa-f]{1,4})(?:/([^/]+))?$")
_NAME = re.compile(r"^[A-Za-z0-9_.\-]+$")


@dataclass(frozen=True)
class CameraUrl:
    scheme: str                 # "ptpip" | "usb" | "virtual"
    host: str = ""
    port: int = PTPIP_PORT
    vendor_id: int = 0
    product_id: int = 0
    serial: str | None = None
    name: str = ""

    def __str__(self) -> str:
        if self.scheme == "ptpip":
            host = f"[{self.host}]" if ":" in self.host else self.host
            return f"ptpip://{host}:{self.port}"
        if self.scheme == "usb":
            return f"usb://{self.vendor_id:04x}:{self.product_id:04x}" + (f"/{self.serial}" if self.serial else "")
        return f"virtual://{self.name}"


def parse_camera_url(text: str) -> CameraUrl:
    """Parse a camera URL.

    Examples
    --------
    >>> parse_camera_url("ptpip://127.0.0.1").port
    15740
    >>> parse_camera_url("usb://04A9:3218/ABC").product_id == 0x3218
    True
    """
    if not isinstance(text, str) or "://" not in text:
        raise CameraUrlError(f"camera {text!r}: expected {FORMS}")
    scheme, rest = text.split("://", 1)
    scheme = scheme.lower()
    if scheme == "ptpip":
        m = _HOST.match(rest.rstrip("/"))
        if not m:
            raise CameraUrlError(f"camera {text!r}: expected ptpip://HOST[:PORT]")
        port = int(m.group(3)) if m.group(3) else PTPIP_PORT
        if not 0 < port < 65536:
            raise CameraUrlError(f"camera {text!r}: port {port} is not in 1..65535")
        return CameraUrl("ptpip", host=m.group(1) or m.group(2), port=port)
    if scheme == "usb":
        m = _USB.match(rest)
        if not m:
            raise CameraUrlError(f"camera {text!r}: expected usb://VENDOR:PRODUCT[/SERIAL] with hex ids, e.g. usb://04a9:3218")
        return CameraUrl("usb", vendor_id=int(m.group(1), 16), product_id=int(m.group(2), 16),
                         serial=m.group(3))
    if scheme == "virtual":
        if not _NAME.match(rest):
            raise CameraUrlError(f"camera {text!r}: expected virtual://NAME (letters, digits, '._-')")
        return CameraUrl("virtual", name=rest)
    raise CameraUrlError(f"camera {text!r}: unknown scheme {scheme!r}; expected {FORMS}")
