"""The PTP initiator loop: drives the sans-IO :class:`~capture.ptp.session.Initiator` and a
framing's parser over a :class:`~capture.transport.base.Transport` (passed in — this module
opens nothing itself), with DeviceBusy retried under a deadline.

Objects
-------
PtpClient      ``transact``; standard operations (``get_device_info`` … ``get_partial_object``);
               ``poll_events``
EventQueue     a bounded FIFO of events that counts (and reports) what it drops
DATASET_MAX    the largest dataset accepted (16 MiB): bigger announced lengths are rejected

A hostile or broken camera cannot make the loop run forever or grow without bound: a poll
returns at most ``max_events_per_poll`` events (the rest wait in the socket or pipe: flow
control, nothing lost), queues hold at most ``max_queued_events`` (beyond that events are
dropped, counted in ``events_dropped`` and reported once per queue), and a transaction
whose bytes trickle in slower than ``min_rate_bps`` after its first ``timeout_s`` ends in
:class:`TransportTimeout`. An exception from a sink (a full disk) ends the transaction
cleanly: the rest of its data phase is read and discarded (up to ``max_drain_bytes``;
beyond, the transaction is cancelled and the session is in ERROR), the session stays
usable, and the sink's exception is re-raised.
"""

from __future__ import annotations

import threading
import time
import warnings
from collections import deque
from typing import Any, Callable, Iterable, Iterator, NoReturn, Protocol, Sequence, Union

from capture.errors import (DeviceBusyError, DisconnectedError, PtpLocalError, PtpProtocolError,
                            PtpRemoteError, TransportError, TransportTimeout)
from capture.ptp import codec
from capture.ptp.codes import OperationCode as OC, ResponseCode as RC, op_name
from capture.ptp.ptpip import ProbeRequest, ProbeResponse, PtpIpFraming
from capture.ptp.codec import Buffer
from capture.ptp.session import (IDLE, NEED_DATA, Command, DataChunk, DataEnd, DataStart, Event,
                                 Initiator, Response, UsbFraming)

DATASET_MAX = 16 << 20
#: defaults of :class:`PtpClient`'s flood and trickle limits
MAX_EVENTS_PER_POLL = 256
MAX_QUEUED_EVENTS = 1024
MIN_RATE_BPS = 64 << 10     # 64 KiB/s: WiFi cameras move MB/s; a trickle far below that is hostile
MAX_DRAIN_BYTES = 64 << 20  # > the 8 MiB GetPartialObject chunks downloads use: those stay usable

#: where a streamed data phase goes, chunk by chunk (a view valid during the call)
Sink = Callable[[memoryview], object]
_WIRE = (Command, DataStart, DataChunk, DataEnd, Response, Event)


class EventQueue:
    """A FIFO of at most ``limit`` events. Beyond it new events are dropped and counted
    (``dropped``, and ``on_drop(n)`` for a shared count); the first drop of each burst (until
    the queue is next emptied) is reported as one :class:`RuntimeWarning` naming ``what``:
    never silently.

    ``append``/``extend`` add, ``take(n)`` removes the oldest ``n``, ``drain()`` all."""

    def __init__(self, limit: int, what: str, on_drop: Callable[[int], None] | None = None):
        if limit < 1:
            raise PtpLocalError(f"event queue limit must be ≥ 1, got {limit}")
        self.limit = limit
        self.what = what
        self.dropped = 0
        self._q: deque[Event] = deque()
        self._on_drop = on_drop
        self._reported = False

    def append(self, ev: Event) -> None:
        if len(self._q) < self.limit:
            self._q.append(ev)
            return
        self.dropped += 1
        if self._on_drop is not None:
            self._on_drop(1)
        if not self._reported:
            self._reported = True
            warnings.warn(f"{self.what}: event flood: more than {self.limit} events queued; dropping "
                          f"further events (counted in events_dropped)", RuntimeWarning, stacklevel=3)

    def extend(self, evs: Iterable[Event]) -> None:
        for ev in evs:
            self.append(ev)

    def take(self, n: int) -> list[Event]:
        out = [self._q.popleft() for _ in range(min(n, len(self._q)))]
        if not self._q:
            self._reported = False      # the next flood is reported again
        return out

    def drain(self) -> list[Event]:
        return self.take(len(self._q))

    def __len__(self) -> int:
        return len(self._q)

    def __iter__(self) -> Iterator[Event]:
        return iter(self._q)


class PtpTransport(Protocol):
    """What the client needs of a :class:`~capture.transport.base.Transport`."""

    framing: Union[type[UsbFraming], type[PtpIpFraming]]
    description: str

    def write(self, buffers: Iterable[Buffer], timeout_s: float) -> None: ...

    def read(self, timeout_s: float) -> Buffer: ...

    def read_event(self, timeout_s: float) -> Buffer | None: ...

    def cancel(self, transaction_id: int) -> None: ...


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
    max_events_per_poll : int
        The most events one :meth:`poll_events` returns (the rest stay on the wire).
    max_queued_events : int
        The most events held between polls (events on the command pipe; ``event_queue()``
        queues); beyond it they are dropped and counted in ``events_dropped``.
    min_rate_bps : float
        After the first ``timeout_s`` of a transaction its bytes must have arrived at this
        average rate (bytes/s) at least, else :class:`TransportTimeout`.
    max_drain_bytes : int
        After a sink failed, at most this much of the data phase is read and discarded to
        keep the session usable; beyond it the transaction is cancelled and the session is
        in ERROR (reopen the camera).
    """

    def __init__(self, transport: PtpTransport, *, timeout_s: float = 5.0, busy_deadline_s: float = 10.0,
                 max_events_per_poll: int = MAX_EVENTS_PER_POLL, max_queued_events: int = MAX_QUEUED_EVENTS,
                 min_rate_bps: float = MIN_RATE_BPS, max_drain_bytes: int = MAX_DRAIN_BYTES):
        if max_events_per_poll < 1 or not min_rate_bps > 0:
            raise PtpLocalError(f"max_events_per_poll must be ≥ 1 and min_rate_bps > 0, got "
                                f"{max_events_per_poll}, {min_rate_bps}")
        self.transport = transport
        self.framing = transport.framing
        # one parser per connection for its whole life: a transport that parsed its
        # handshake hands its parsers over, with the bytes that came behind the handshake
        kept = getattr(transport, "parsers", None)
        if kept is not None:
            self.parser, self.event_parser = kept
        else:
            self.parser = self.framing.parser(f"{transport.description} command pipe")
            self.event_parser = self.framing.parser(f"{transport.description} event pipe")
        self.initiator = Initiator()
        self.timeout_s = timeout_s
        self.busy_deadline_s = busy_deadline_s
        self.max_events_per_poll = max_events_per_poll
        self.max_queued_events = max_queued_events
        self.min_rate_bps = min_rate_bps
        self.max_drain_bytes = max_drain_bytes
        self.events_dropped = 0
        self.events = self.event_queue()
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

    def event_queue(self) -> EventQueue:
        """A queue of ``max_queued_events`` whose drops count in :attr:`events_dropped`
        (the camera layer keeps the events it has not handed out yet in one)."""
        def count(n: int) -> None:
            self.events_dropped += n
        return EventQueue(self.max_queued_events, self.transport.description, count)

    def _once(self, code: int, params: Sequence[int], data_out: Buffer | None, sink: Sink | None,
              max_in: int, timeout_s: float) -> tuple[Response, bytes | None, int]:
        init = self.initiator
        tid = init.start(code, params, data_out=data_out is not None, max_data_in=max_in)
        buf = bytearray() if (sink is None and max_in) else None
        received = 0                        # data-phase bytes
        wire = [0]                          # every byte read for this transaction
        start = time.monotonic()
        sink_error: BaseException | None = None
        drained = 0
        try:
            self.transport.write([self.framing.command(code, tid, params, 2 if data_out is not None else 1)],
                                 timeout_s)
            if data_out is not None:
                init.send_data(data_out)
                self.transport.write(self.framing.data(code, tid, data_out), timeout_s)
            while True:
                ev = self.parser.next_event()
                if ev is NEED_DATA:
                    self.parser.receive_data(self._read(code, start, wire, timeout_s))
                    continue
                if not isinstance(ev, _WIRE):     # a PTP/IP handshake packet mid-session
                    raise PtpProtocolError(f"{self.transport.description}: unexpected {type(ev).__name__} "
                                           f"during {op_name(code)}")
                init.receive(ev)
                if isinstance(ev, DataChunk):
                    received += len(ev.data)
                    if sink_error is not None:  # the sink failed: read the phase to its end, discard it
                        drained += len(ev.data)
                        if drained > self.max_drain_bytes:
                            self._give_up(tid, code, sink_error)
                        continue
                    if sink is not None:
                        try:
                            sink(ev.data)
                        except Exception as exc:  # noqa: BLE001 - any sink failure: finish the transaction, re-raise
                            sink_error = exc
                    elif buf is not None:
                        buf += ev.data
                elif isinstance(ev, Event):
                    self.events.append(ev)
                elif isinstance(ev, Response):
                    resp = ev
                    break
        except DisconnectedError as exc:
            init.abort()
            if sink_error is not None:
                raise sink_error from exc
            raise DisconnectedError(f"{exc} (during {op_name(code)}, {received} of "
                                    f"{init.data_total if init.data_total is not None else '?'} data bytes received)",
                                    received=received, expected=init.data_total) from None
        except (TransportError, PtpProtocolError) as exc:
            init.abort()
            if sink_error is not None:
                raise sink_error from exc
            raise
        except BaseException:
            # anything else escaping mid-transaction (KeyboardInterrupt, a bug) must not leave
            # a half transaction behind ("a transaction is in progress" for ever)
            if init.state is not IDLE:
                init.abort()
            raise
        if sink_error is not None:      # the transaction ended cleanly: report the write error
            sink_error.add_note(f"{self.transport.description}: {op_name(code)} was read to its end and "
                                f"discarded after the write failed; the session stays usable")
            raise sink_error
        return resp, (bytes(buf) if buf is not None else None), received

    def _give_up(self, tid: int, code: int, sink_error: BaseException) -> NoReturn:
        """Too much left to discard after a sink failed: cancel the transaction, leave the
        session in ERROR (reopen the camera) and raise the sink's error."""
        self.initiator.abort()
        try:
            self.transport.cancel(tid)
        except (TransportError, OSError):
            pass        # the session is being given up anyway
        sink_error.add_note(f"{self.transport.description}: {op_name(code)} cancelled after the write failed "
                            f"(more than {self.max_drain_bytes} bytes left to discard): reopen the camera")
        raise sink_error

    def _read(self, code: int, start: float, wire: list[int], timeout_s: float) -> Buffer:
        """The next bytes of the command pipe, within the transaction's deadline: every
        read waits ``timeout_s`` at most, and after the first ``timeout_s`` the bytes must
        keep up ``min_rate_bps`` on average (a camera sending a byte every few seconds never
        trips a per-read timeout alone)."""
        if not wire[0]:                     # nothing yet: a silent camera is the per-read timeout's
            chunk = self.transport.read(timeout_s)
            wire[0] += len(chunk)
            return chunk
        left = timeout_s + wire[0] / self.min_rate_bps - (time.monotonic() - start)
        if left <= 0:
            raise self._too_slow(code, start, wire[0], timeout_s)
        try:
            chunk = self.transport.read(min(timeout_s, left))
        except TransportTimeout:
            if left < timeout_s:
                raise self._too_slow(code, start, wire[0], timeout_s) from None
            raise
        wire[0] += len(chunk)
        return chunk

    def _too_slow(self, code: int, start: float, n: int, timeout_s: float) -> TransportTimeout:
        return TransportTimeout(
            f"{self.transport.description}: {op_name(code)} too slow: {n} bytes in "
            f"{time.monotonic() - start:.1f} s (at least {self.min_rate_bps:g} B/s required after the "
            f"first {timeout_s:g} s)")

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
        cap = self.max_events_per_poll
        out = self.events.take(cap)
        deadline = time.monotonic() + timeout_s     # the whole poll: a trickle cannot stretch it
        while len(out) < cap:               # a flood stops here; the rest waits on the wire
            ev = self.event_parser.next_event()
            if ev is NEED_DATA:
                chunk = self.transport.read_event(0.0 if out else max(0.0, deadline - time.monotonic()))
                if chunk is None:
                    return out
                self.event_parser.receive_data(chunk)
                continue
            if isinstance(ev, Event):
                out.append(ev)
            elif isinstance(ev, ProbeRequest):  # PTP/IP keep-alive from the camera: answer it
                answer = getattr(self.transport, "answer_probe", None)
                if answer is not None:
                    answer()
            elif not isinstance(ev, ProbeResponse):     # the answer to our own probe: nothing to do
                raise PtpProtocolError(f"{self.transport.description}: unexpected {type(ev).__name__} "
                                       "on the event pipe")
        return out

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


__all__ = ["PtpClient", "PtpTransport", "EventQueue", "Sink", "DATASET_MAX", "MAX_EVENTS_PER_POLL",
           "MAX_QUEUED_EVENTS", "MIN_RATE_BPS", "MAX_DRAIN_BYTES"]
