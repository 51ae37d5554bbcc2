"""The PTP initiator loop: drives the sans-IO :class:`~capture.ptp.session.Initiator` and a
framing's parser over a :class:`~capture.transport.base.Transport` (passed in — this module
opens nothing itself), with DeviceBusy retried under a deadline.

Objects
-------
PtpClient      ``transact``; standard operations (``get_device_info`` … ``get_partial_object``);
               ``poll_events``
DATASET_MAX    the largest dataset accepted (16 MiB): bigger announced lengths are rejected
"""

from __future__ import annotations

import threading
import time
from collections import deque
from typing import Any, Callable, Iterable, Protocol, Sequence, Union

from capture.errors import (DeviceBusyError, DisconnectedError, PtpLocalError, PtpProtocolError,
                            PtpRemoteError, TransportError)
from capture.ptp import codec
from capture.ptp.codes import OperationCode as OC, ResponseCode as RC, op_name
from capture.ptp.ptpip import PtpIpFraming
from capture.ptp.codec import Buffer
from capture.ptp.session import (NEED_DATA, Command, DataChunk, DataEnd, DataStart, Event,
                                 Initiator, Response, UsbFraming)

DATASET_MAX = 16 << 20

#: where a streamed data phase goes, chunk by chunk (a view valid during the call)
Sink = Callable[[memoryview], object]
_WIRE = (Command, DataStart, DataChunk, DataEnd, Response, Event)


class PtpTransport(Protocol):
    """What the client needs of a :class:`~capture.transport.base.Transport`."""

    framing: Union[type[UsbFraming], type[PtpIpFraming]]
    description: str

    def write(self, buffers: Iterable[Buffer], timeout_s: float) -> None: ...

    def read(self, timeout_s: float) -> Buffer: ...

    def read_event(self, timeout_s: float) -> Buffer | None: ...


class PtpClient:
    """One PTP session over one transport.

    Parameters
    ----------
    transport : Transport
    timeout_s : float
        Timeout of every single read (a silent camera raises TransportTimeout after it).
    busy_deadline_s : float
        How long DeviceBusy (0x2019) answers are retried, with exponential backoff from 10 ms
        to 200 ms, before :class:`DeviceBusyError` is raised.
    """

    def __init__(self, transport: PtpTransport, *, timeout_s: float = 5.0, busy_deadline_s: float = 10.0):
        self.transport = transport
        self.framing = transport.framing
        self.parser = self.framing.parser(f"{transport.description} command pipe")
        self.event_parser = self.framing.parser(f"{transport.description} event pipe")
        self.initiator = Initiator()
        self.timeout_s = timeout_s
        self.busy_deadline_s = busy_deadline_s
        self.events: deque[Event] = deque()
        self.busy_retries = 0
        # one transaction at a time: a runner thread may drain events while another downloads
        self.lock = threading.RLock()

    # ------------------------------------------------------------------ transactions
    def transact(self, code: int, params: Sequence[int] = (), data_out: Buffer | None = None, *,
                 sink: Sink | None = None, max_in: int = 0, timeout_s: float | None = None,
                 busy_retry: bool = True, check: bool = True) -> tuple[Response, bytes | None]:
        """Run one transaction; returns ``(response, data)`` (``data`` None when streamed to
        ``sink`` or absent). Non-OK responses raise :class:`PtpRemoteError` when ``check``."""
        deadline = time.monotonic() + self.busy_deadline_s
        delay = 0.01
        while True:
            with self.lock:
                resp, data, received = self._once(code, params, data_out, sink, max_in,
                                                  timeout_s or self.timeout_s)
            if resp.code == RC.DeviceBusy and busy_retry and received == 0:
                if time.monotonic() + delay < deadline:
                    self.busy_retries += 1
                    time.sleep(delay)
                    delay = min(delay * 2, 0.2)
                    continue
                raise DeviceBusyError.from_response(resp.code, code, resp.params)
            if check and resp.code != RC.OK:
                raise PtpRemoteError.from_response(resp.code, code, resp.params)
            return resp, data

    def _once(self, code: int, params: Sequence[int], data_out: Buffer | None, sink: Sink | None,
              max_in: int, timeout_s: float) -> tuple[Response, bytes | None, int]:
        init = self.initiator
        tid = init.start(code, params, data_out=data_out is not None, max_data_in=max_in)
        buf = bytearray() if (sink is None and max_in) else None
        received = 0
        try:
            self.transport.write([self.framing.command(code, tid, params, 2 if data_out is not None else 1)],
                                 timeout_s)
            if data_out is not None:
                init.send_data(data_out)
                self.transport.write(self.framing.data(code, tid, data_out), timeout_s)
            while True:
                ev = self.parser.next_event()
                if ev is NEED_DATA:
                    self.parser.receive_data(self.transport.read(timeout_s))
                    continue
                if not isinstance(ev, _WIRE):     # a PTP/IP handshake packet mid-session
                    raise PtpProtocolError(f"{self.transport.description}: unexpected {type(ev).__name__} "
                                           f"during {op_name(code)}")
                init.receive(ev)
                if isinstance(ev, DataChunk):
                    received += len(ev.data)
                    if sink is not None:
                        sink(ev.data)
                    elif buf is not None:
                        buf += ev.data
                elif isinstance(ev, Event):
                    self.events.append(ev)
                elif isinstance(ev, Response):
                    return ev, (bytes(buf) if buf is not None else None), received
        except DisconnectedError as exc:
            init.abort()
            raise DisconnectedError(f"{exc} (during {op_name(code)}, {received} of "
                                    f"{init.data_total if init.data_total is not None else '?'} data bytes received)",
                                    received=received, expected=init.data_total) from None
        except (TransportError, PtpProtocolError):
            init.abort()
            raise

    def _dataset(self, code: int, params: Sequence[int] = ()) -> bytes:
        """The data phase of a dataset-returning operation (at most :data:`DATASET_MAX`)."""
        _, data = self.transact(code, params, max_in=DATASET_MAX)
        return data if data is not None else b""

    # ------------------------------------------------------------------ events
    def poll_events(self, timeout_s: float = 0.0) -> list[Event]:
        """Events queued so far plus those arriving within ``timeout_s`` (first wait only)."""
        with self.lock:
            return self._poll_events(timeout_s)

    def _poll_events(self, timeout_s: float) -> list[Event]:
        out = list(self.events)
        self.events.clear()
        wait = 0.0 if out else timeout_s
        while True:
            ev = self.event_parser.next_event()
            if ev is NEED_DATA:
                chunk = self.transport.read_event(wait)
                if chunk is None:
                    return out
                self.event_parser.receive_data(chunk)
                continue
            if isinstance(ev, Event):
                out.append(ev)
                wait = 0.0
            else:
                raise PtpProtocolError(f"{self.transport.description}: unexpected {type(ev).__name__} "
                                       "on the event pipe")

    # ------------------------------------------------------------------ operations
    def get_device_info(self) -> codec.DeviceInfo:
        data = self._dataset(OC.GetDeviceInfo)
        return codec.DeviceInfo.from_bytes(data)

    def open_session(self, session_id: int = 1) -> None:
        resp, _ = self.transact(OC.OpenSession, (session_id,), check=False)
        if resp.code not in (RC.OK, RC.SessionAlreadyOpened):
            raise PtpRemoteError.from_response(resp.code, OC.OpenSession)

    def close_session(self) -> None:
        self.transact(OC.CloseSession)

    def get_storage_ids(self) -> list[int]:
        data = self._dataset(OC.GetStorageIDs)
        return codec.decode_u32_array(data, "StorageIDs")

    def get_storage_info(self, storage_id: int) -> codec.StorageInfo:
        data = self._dataset(OC.GetStorageInfo, (storage_id,))
        return codec.StorageInfo.from_bytes(data)

    def get_object_handles(self, storage_id: int = 0xFFFFFFFF, fmt: int = 0, parent: int = 0) -> list[int]:
        data = self._dataset(OC.GetObjectHandles, (storage_id, fmt, parent))
        return codec.decode_u32_array(data, "ObjectHandles")

    def get_object_info(self, handle: int) -> codec.ObjectInfo:
        data = self._dataset(OC.GetObjectInfo, (handle,))
        return codec.ObjectInfo.from_bytes(data)

    def get_object(self, handle: int, sink: Sink, max_size: int) -> int:
        n = [0]

        def count(mv: memoryview) -> None:
            n[0] += len(mv)
            sink(mv)
        self.transact(OC.GetObject, (handle,), sink=count, max_in=max_size)
        return n[0]

    def get_partial_object(self, handle: int, offset: int, size: int, sink: Sink, *,
                           op: int = OC.GetPartialObject) -> int:
        """GetPartialObject(handle, offset, max bytes) → bytes streamed to ``sink``; returns the
        count the camera reports (response param 1) and checks it against the bytes seen."""
        if not (0 <= offset <= 0xFFFFFFFF and 0 < size <= 0xFFFFFFFF):
            raise PtpLocalError(f"GetPartialObject offset {offset} / size {size} out of u32 range")
        n = [0]

        def count(mv: memoryview) -> None:
            n[0] += len(mv)
            sink(mv)
        resp, _ = self.transact(op, (handle, offset, size), sink=count, max_in=size)
        if resp.params and resp.params[0] != n[0] and op == OC.GetPartialObject:
            raise PtpProtocolError(f"GetPartialObject: camera reports {resp.params[0]} bytes, sent {n[0]}")
        return n[0]

    def get_thumb(self, handle: int) -> bytes:
        return self._dataset(OC.GetThumb, (handle,))

    def delete_object(self, handle: int) -> None:
        self.transact(OC.DeleteObject, (handle, 0))

    def initiate_capture(self, storage_id: int = 0, fmt: int = 0) -> None:
        self.transact(OC.InitiateCapture, (storage_id, fmt))

    def get_device_prop_desc(self, prop: int) -> codec.DevicePropDesc:
        data = self._dataset(OC.GetDevicePropDesc, (prop,))
        desc = codec.DevicePropDesc.from_bytes(data)
        if desc.code != prop:
            raise PtpProtocolError(f"GetDevicePropDesc(0x{prop:04X}) returned the descriptor of 0x{desc.code:04X}")
        return desc

    def get_device_prop_value(self, prop: int, datatype: int) -> Any:
        data = self._dataset(OC.GetDevicePropValue, (prop,))
        return codec.Reader(data, f"DevicePropValue 0x{prop:04X}").value(datatype)

    def set_device_prop_value(self, prop: int, datatype: int, value: Any) -> None:
        self.transact(OC.SetDevicePropValue, (prop,), codec.encode_value(datatype, value))


__all__ = ["PtpClient", "PtpTransport", "Sink", "DATASET_MAX"]
