"""Make a virtual camera reachable over one of capture's transports.

Objects
-------
serve(camera, transport="memory"|"usb"|"ptpip")   context manager → ``(url, usb_backend)``
"""

from __future__ import annotations

import contextlib
import itertools
from typing import Any, Iterator

from capture.transport.memory import unregister_responder
from capture.transport.usb import list_devices
from sim.ptp_camera.device import VirtualPtpCamera
from sim.ptp_camera.usb import register
from sim.ptpip_server import PtpIpServer
from sim.usb_backend import VirtualUsbBackend

_names = itertools.count()


@contextlib.contextmanager
def serve(camera: VirtualPtpCamera, transport: str = "memory", *,
          name: str | None = None) -> Iterator[tuple[str, Any]]:
    """Make ``camera`` reachable over ``transport`` ("memory", "usb" or "ptpip"); yields
    ``(url, usb_backend)`` — pass both to ``PtpCamera.open(url, usb_backend=...)``."""
    if transport == "memory":
        name = name or f"vcam{next(_names)}"
        register(name, camera)
        try:
            yield f"virtual://{name}", None
        finally:
            unregister_responder(name)
    elif transport == "usb":
        backend = VirtualUsbBackend(camera)
        yield list_devices(backend)[0]["url"], backend
    elif transport == "ptpip":
        server = PtpIpServer(camera)
        host, port = server.start()
        try:
            yield f"ptpip://{host}:{port}", None
        finally:
            server.stop()
    else:
        raise ValueError(f"transport must be memory, usb or ptpip, got {transport!r}")
