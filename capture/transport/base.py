"""The transport interface every link implements.

A transport moves bytes between the host and one camera and owns every timeout. It never
interprets PTP beyond what its link layer requires (USB: transfers and class requests;
PTP/IP: the init handshake). ``framing`` names the sans-IO framing of its byte streams:
:class:`capture.ptp.session.UsbFraming` (generic containers) or
:class:`capture.ptp.ptpip.PtpIpFraming`.

Methods
-------
write(buffers, timeout_s)      send buffers (bytes/memoryview) in order on the command pipe
read(timeout_s) -> bytes-like  the next bytes from the command/data pipe (never empty);
                               raises TransportTimeout or DisconnectedError
read_event(timeout_s)          the next bytes of the event pipe, or None after timeout_s
cancel(transaction_id)         ask the device to cancel a transaction (class request / packet)
reset()                        device reset where the link has one (USB class request 0x66)
close()                        release the link (idempotent)
"""

from __future__ import annotations

from abc import ABC, abstractmethod


class Transport(ABC):
    framing: type
    description: str = "transport"

    @abstractmethod
    def write(self, buffers, timeout_s: float) -> None: ...

    @abstractmethod
    def read(self, timeout_s: float): ...

    @abstractmethod
    def read_event(self, timeout_s: float): ...

    def cancel(self, transaction_id: int) -> None:  # pragma: no cover - link specific
        pass

    def reset(self) -> None:  # pragma: no cover - link specific
        pass

    @abstractmethod
    def close(self) -> None: ...
