"""In-process transport: ``virtual://NAME`` reaches a responder registered under NAME.

``capture`` never imports ``sim``: the virtual camera registers itself here
(:func:`register_responder`), and :class:`MemoryTransport` moves real generic-container bytes
(:class:`~capture.ptp.session.UsbFraming`) to and from it — the same bytes a USB camera
puts on its bulk pipes.

A responder endpoint (device side) has::

    host_write(buffers)            the host's bytes (commands, data) in order
    host_read(timeout_s)           next device→host bytes (raises TransportTimeout/DisconnectedError)
    host_read_event(timeout_s)     next event bytes or None
    close()
"""

from __future__ import annotations

import threading
from collections.abc import Callable

from capture.errors import CameraUrlError, DisconnectedError
from capture.ptp.session import UsbFraming
from capture.transport.base import Transport

_REGISTRY: dict[str, Callable[[], object]] = {}
_LOCK = threading.Lock()


def register_responder(name: str, factory: Callable[[], object]) -> None:
    """Make ``virtual://name`` open ``factory()`` (an endpoint as described above)."""
    if not name or "/" in name:
        raise CameraUrlError(f"virtual camera name must be non-empty without '/', got {name!r}")
    with _LOCK:
        _REGISTRY[name] = factory


def unregister_responder(name: str) -> None:
    with _LOCK:
        _REGISTRY.pop(name, None)


def registered() -> list[str]:
    with _LOCK:
        return sorted(_REGISTRY)


class MemoryTransport(Transport):
    framing = UsbFraming

    def __init__(self, name: str):
        with _LOCK:
            factory = _REGISTRY.get(name)
        if factory is None:
            known = ", ".join(registered()) or "none registered"
            raise CameraUrlError(f"virtual://{name}: no in-process camera of that name ({known})")
        self.name = name
        self.description = f"virtual://{name}"
        self.endpoint = factory()
        self._closed = False

    def _check(self):
        if self._closed:
            raise DisconnectedError(f"{self.description}: transport is closed")

    def write(self, buffers, timeout_s: float) -> None:
        self._check()
        self.endpoint.host_write(buffers)

    def read(self, timeout_s: float):
        self._check()
        return self.endpoint.host_read(timeout_s)

    def read_event(self, timeout_s: float):
        self._check()
        return self.endpoint.host_read_event(timeout_s)

    def cancel(self, transaction_id: int) -> None:
        if hasattr(self.endpoint, "host_cancel"):
            self.endpoint.host_cancel(transaction_id)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self.endpoint.close()
