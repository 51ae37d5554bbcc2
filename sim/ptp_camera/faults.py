"""Fault knobs of the virtual camera, and how they bend the bytes of a reply.

Objects
-------
Faults    the knobs (all off by default; one-shot knobs clear when they fire) and
          :meth:`Faults.bend_data`, which applies the wire-level ones to a data phase
"""

from __future__ import annotations

import dataclasses
import mmap
import struct
from dataclasses import dataclass, field
from typing import Any, Protocol


class _Framing(Protocol):
    name: str


@dataclass
class Faults:
    """Fault-injection knobs (all off by default). One-shot knobs clear when they fire."""

    busy_burst: int = 0                 # the next N operations (not Open/CloseSession, GetDeviceInfo) answer DeviceBusy
    slow_response_s: float = 0.0        # sleep before every response
    disconnect_at_byte: int | None = None   # drop the link after N bytes of object data (one-shot)
    store_full: bool = False            # captures fail with StoreFull (+ StoreFull event)
    corrupt_length: str | None = None   # "huge" | "short": next data phase announces a wrong length (one-shot)
    hostile_filename: str | None = None  # file name new objects get (e.g. "../../x", "/etc/passwd", "a\0b")
    event_flood: int = 0                # the next operation is followed by N DevicePropChanged events (one-shot)
    trickle_s: float = 0.0              # PTP/IP: replies go out one byte every trickle_s seconds
    object_size: int | None = None      # the ObjectCompressedSize new objects announce (0xFFFFFFFF: "unknown")
    object_bytes: int | None = None     # new objects hold this many zero bytes instead of the frame (0: empty)
    #: object-data bytes sent since ``disconnect_at_byte`` was last armed (all links together)
    object_bytes_sent: int = field(default=0, repr=False)

    def bend_object(self, info: Any, data: Any) -> tuple[Any, Any]:
        """A new object's (ObjectInfo, data) as the knobs ``object_bytes``/``object_size``
        make them (a large zero object is an anonymous mmap: no memory until read)."""
        if self.object_bytes is not None:
            data = mmap.mmap(-1, self.object_bytes) if self.object_bytes else b""
            info = dataclasses.replace(info, compressed_size=min(self.object_bytes, 0xFFFFFFFF))
        if self.object_size is not None:
            info = dataclasses.replace(info, compressed_size=self.object_size)
        return info, data

    def bend_data(self, framing: _Framing, bufs: list[Any], n: int,
                  object_data: bool) -> tuple[list[Any], bool]:
        """Apply the wire faults to the buffers of one data phase of ``n`` payload bytes.

        Returns ``(buffers, disconnect)``: on a disconnect the buffers end mid-transfer and
        the link must be dropped after sending them.
        """
        if self.corrupt_length:
            kind, self.corrupt_length = self.corrupt_length, None
            bufs = _corrupt(framing, bufs, kind, n)
        if object_data and self.disconnect_at_byte is not None:
            left = self.disconnect_at_byte - self.object_bytes_sent
            if left < n:
                self.disconnect_at_byte = None
                self.object_bytes_sent = 0
                return _truncate_payload(bufs, max(0, left)), True
            self.object_bytes_sent += n
        return bufs, False


def _corrupt(framing: _Framing, bufs: list[Any], kind: str, n: int) -> list[Any]:
    hdr = bytearray(bufs[0])
    if framing.name == "usb":
        struct.pack_into("<I", hdr, 0, 0xFFFFFFF0 if kind == "huge" else 4)
    else:   # PTP/IP Start Data: total length
        struct.pack_into("<Q", hdr, 12, (1 << 40) if kind == "huge" else max(0, n - 1))
    return [bytes(hdr)] + list(bufs[1:])


def _truncate_payload(bufs: list[Any], keep: int) -> list[Any]:
    """Keep the headers and only ``keep`` payload bytes (large buffers are payload)."""
    out = []
    for b in bufs:
        if isinstance(b, memoryview) or len(b) > 32:
            take = min(keep, len(b))
            if take:
                out.append(b[:take])
            keep -= take
            if keep <= 0:
                break
        else:
            out.append(b)
    return out
