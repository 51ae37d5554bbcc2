"""The virtual camera behind generic-container pipes (USB bulk, in-memory): what capture's
memory transport and :mod:`sim.usb_backend` talk to.

Objects
-------
UsbEndpoint        host writes in, device→host transfers and interrupt events out
register(name, camera)   make ``virtual://name`` reach the camera (capture's memory
                         transport registry; ``capture`` never imports ``sim``)
"""

from __future__ import annotations

from collections import deque
from typing import TYPE_CHECKING, Any, Iterable

from capture.errors import DisconnectedError, PtpProtocolError, TransportTimeout
from capture.ptp.codec import Buffer
from capture.ptp.session import NEED_DATA, ContainerParser, UsbFraming
from sim.ptp_camera.link import Link

if TYPE_CHECKING:
    from sim.ptp_camera.device import VirtualPtpCamera


class UsbEndpoint:
    """The camera behind generic-container pipes. ``out`` holds the device→host *transfers*
    (each a list of buffers: one data container, or one response container; ``None`` marks
    where the link drops); ``host_read_event`` serves the interrupt pipe."""

    def __init__(self, camera: VirtualPtpCamera):
        self.camera = camera
        self.link = Link(camera, UsbFraming)
        self.conn = self.link.conn      # its session and event queues (a rig's unplug drops it)
        self.parser = ContainerParser("host→camera container")
        self.out: deque[list[Any] | None] = deque()
        self.dead = False

    def host_write(self, buffers: Iterable[Buffer]) -> None:
        if self.dead:
            raise DisconnectedError("virtual camera: link is down")
        for b in buffers:
            self.parser.receive_data(b)
        while True:
            ev = self.parser.next_event()
            if ev is NEED_DATA:
                return
            try:
                answer = self.link.receive(ev)
            except PtpProtocolError:        # the host broke the protocol: a camera drops the link
                self._fail_link()
                return
            if answer is not None:
                transfers, drop = answer
                self.out.extend(transfers)
                if drop:
                    self.out.append(None)   # marker: the link drops here

    def _fail_link(self) -> None:
        self.dead = True
        self.link.close()

    def next_transfer(self) -> list[Any] | None:
        """The next device→host transfer (list of buffers); raises at a dropped link."""
        if not self.out:
            if self.dead:
                raise DisconnectedError("virtual camera: link dropped")
            return None
        t = self.out.popleft()
        if t is None:
            self._fail_link()
            raise DisconnectedError("virtual camera: link dropped mid-transfer")
        return t

    # memory-transport interface: buffers one by one
    def host_read(self, timeout_s: float) -> Any:
        while True:
            head = self.out[0] if self.out else None
            if head is not None and not head:
                self.out.popleft()
                continue
            if not self.out:
                if self.dead:
                    raise DisconnectedError("virtual camera: link dropped")
                raise TransportTimeout(f"virtual camera: nothing to read (waited {timeout_s:g} s)")
            if head is None:
                self.out.popleft()
                self._fail_link()
                raise DisconnectedError("virtual camera: link dropped mid-transfer")
            return head.pop(0)

    def host_read_event(self, timeout_s: float) -> bytes | None:
        if self.dead:
            raise DisconnectedError("virtual camera: link dropped")
        ev = self.conn.wait_event(timeout_s)
        return None if ev is None else UsbFraming.event(ev.code, ev.transaction_id, ev.params)

    def host_cancel(self, tid: int) -> None:
        self.out.clear()
        self.link.cancel()

    def close(self) -> None:
        self.link.close()


def register(name: str, camera: VirtualPtpCamera) -> VirtualPtpCamera:
    """Make ``virtual://name`` reach ``camera`` through capture's memory transport."""
    from capture.transport.memory import register_responder

    register_responder(name, lambda: UsbEndpoint(camera))
    return camera
