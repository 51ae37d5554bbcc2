"""The PTP transaction state machine and the USB generic-container framing (sans-IO).

Like h11 (``h11/_connection.py``, ``h11/_state.py``) nothing here does I/O: bytes go in
through ``receive_data``, events (or :data:`NEED_DATA`) come out of ``next_event``, and
encoders return the bytes a transport must write.

Objects
-------
Command, DataStart, DataChunk, DataEnd, Response, Event     wire events (frozen)
NEED_DATA                    sentinel: feed more bytes
ContainerParser              USB / in-memory framing: a byte stream → wire events
UsbFraming                   encoders for the same framing
TxState, TRANSITIONS         the initiator's transaction states and its one transition table
Initiator                    transaction ids, session id, phase checking

A transaction (PIMA 15740 9.3) is: Command → [Data (either direction)] → Response.
The initiator-side states::

    IDLE --send command--> SENT --data start--> DATA_IN --data end--> AWAIT_RESPONSE
    IDLE --send command + data out--> AWAIT_RESPONSE     SENT/AWAIT_RESPONSE --response--> IDLE
    any --protocol violation--> ERROR (terminal: reopen the camera, never limp on)
"""

from __future__ import annotations

import struct
from collections import deque
from dataclasses import dataclass
from enum import Enum

from capture.errors import PtpLocalError, PtpProtocolError
from capture.ptp.codec import CONTAINER_HEADER_SIZE, MAX_PARAMS, container_header, decode_header
from capture.ptp.codes import ContainerType, OperationCode, op_name


# --------------------------------------------------------------------------- wire events
@dataclass(frozen=True)
class Command:
    code: int
    transaction_id: int
    params: tuple[int, ...] = ()
    #: PTP/IP only: 1 = no data or data in, 2 = data out, 3 = unknown; USB: None
    data_phase: int | None = None


@dataclass(frozen=True)
class DataStart:
    code: int               # operation code (USB); 0 where the framing has none (PTP/IP)
    transaction_id: int
    total: int | None       # announced payload length; None = unknown


@dataclass(frozen=True, eq=False)
class DataChunk:
    transaction_id: int
    data: memoryview        # valid until the next receive_data call: copy or consume now


@dataclass(frozen=True)
class DataEnd:
    transaction_id: int


@dataclass(frozen=True)
class Response:
    code: int
    transaction_id: int
    params: tuple[int, ...] = ()


@dataclass(frozen=True)
class Event:
    code: int
    transaction_id: int
    params: tuple[int, ...] = ()


class _NeedData:
    def __repr__(self):
        return "NEED_DATA"


NEED_DATA = _NeedData()


# --------------------------------------------------------------------------- USB framing
class ContainerParser:
    """Turns a stream of generic-container bytes into wire events.

    Data payloads are *streamed*: a data container's announced length is never used to
    allocate; ``DataChunk`` views into the bytes given to ``receive_data`` come out as they
    arrive, and ``DataEnd`` when the announced length has been seen. Non-data containers
    are at most 32 bytes (checked in :func:`~capture.ptp.codec.decode_header`).
    """

    def __init__(self, what: str = "USB container"):
        self.what = what
        self._hdr = bytearray()
        self._chunks: deque[memoryview] = deque()
        self._data_left = 0         # payload bytes still expected in the current data container
        self._data_tid = 0
        self._pending: deque = deque()
        self.closed = False

    def receive_data(self, data) -> None:
        if data:
            self._chunks.append(memoryview(data).cast("B") if not isinstance(data, bytes) else memoryview(data))

    @property
    def in_data(self) -> bool:
        return self._data_left > 0

    def next_event(self):
        if self._pending:
            return self._pending.popleft()
        while True:
            if self._data_left:
                if not self._chunks:
                    return NEED_DATA
                mv = self._chunks[0]
                take = mv[:self._data_left]
                self._consume(len(take))
                self._data_left -= len(take)
                if not self._data_left:
                    self._pending.append(DataEnd(self._data_tid))
                return DataChunk(self._data_tid, take)
            if len(self._hdr) >= CONTAINER_HEADER_SIZE:
                length, ctype, code, tid = decode_header(self._hdr, self.what)
                if ctype == ContainerType.DATA:
                    self._hdr.clear()
                    self._data_left = length - CONTAINER_HEADER_SIZE
                    self._data_tid = tid
                    if not self._data_left:
                        self._pending.append(DataEnd(tid))
                    return DataStart(code, tid, length - CONTAINER_HEADER_SIZE)
                if len(self._hdr) == length:
                    params = tuple(struct.unpack_from(f"<{(length - 12) // 4}I", self._hdr, 12))
                    self._hdr.clear()
                    if ctype == ContainerType.COMMAND:
                        return Command(code, tid, params)
                    if ctype == ContainerType.RESPONSE:
                        return Response(code, tid, params)
                    return Event(code, tid, params)
                need = length - len(self._hdr)
            else:
                need = CONTAINER_HEADER_SIZE - len(self._hdr)
            if not self._chunks:
                return NEED_DATA
            take = self._chunks[0][:need]
            self._hdr += take
            self._consume(len(take))

    def _consume(self, n: int) -> None:
        mv = self._chunks[0]
        if n >= len(mv):
            self._chunks.popleft()
        else:
            self._chunks[0] = mv[n:]

    @property
    def buffered(self) -> int:
        return len(self._hdr) + sum(len(c) for c in self._chunks)


class UsbFraming:
    """Encoders for the generic-container framing (USB bulk pipes, in-memory transport)."""

    name = "usb"

    @staticmethod
    def command(code: int, tid: int, params=(), data_phase: int | None = None) -> bytes:
        _check_params(params)
        body = struct.pack(f"<{len(params)}I", *params)
        return container_header(ContainerType.COMMAND, code, tid, len(body)) + body

    @staticmethod
    def data(code: int, tid: int, payload) -> list:
        """Header and payload as separate buffers (the payload is not copied)."""
        return [container_header(ContainerType.DATA, code, tid, len(payload)), payload]

    @staticmethod
    def response(code: int, tid: int, params=()) -> bytes:
        _check_params(params)
        body = struct.pack(f"<{len(params)}I", *params)
        return container_header(ContainerType.RESPONSE, code, tid, len(body)) + body

    @staticmethod
    def event(code: int, tid: int, params=()) -> bytes:
        _check_params(params[:3])
        body = struct.pack(f"<{len(params)}I", *params)
        return container_header(ContainerType.EVENT, code, tid, len(body)) + body

    @staticmethod
    def parser(what: str = "USB container") -> ContainerParser:
        return ContainerParser(what)


def _check_params(params) -> None:
    if len(params) > MAX_PARAMS:
        raise PtpLocalError(f"at most {MAX_PARAMS} parameters, got {len(params)}")
    for p in params:
        if not isinstance(p, int) or not 0 <= p <= 0xFFFFFFFF:
            raise PtpLocalError(f"parameter {p!r} is not a u32")


# --------------------------------------------------------------------------- state machine
class TxState(Enum):
    NO_SESSION_IDLE = "idle"        # idle (session open or not is tracked separately)
    SENT = "sent"                   # command sent; data in or response next
    DATA_IN = "data_in"             # receiving the data phase
    AWAIT_RESPONSE = "await_response"
    ERROR = "error"


IDLE = TxState.NO_SESSION_IDLE

#: (state, input) → next state. The one place transitions live (STYLE.md, h11 _state.py).
TRANSITIONS: dict[tuple[TxState, str], TxState] = {
    (IDLE, "send_command"): TxState.SENT,
    (IDLE, "send_command_data_out"): TxState.AWAIT_RESPONSE,
    (TxState.SENT, "DataStart"): TxState.DATA_IN,
    (TxState.SENT, "Response"): IDLE,
    (TxState.DATA_IN, "DataChunk"): TxState.DATA_IN,
    (TxState.DATA_IN, "DataEnd"): TxState.AWAIT_RESPONSE,
    (TxState.DATA_IN, "Response"): IDLE,            # PTP/IP: response may close an unannounced-length phase
    (TxState.AWAIT_RESPONSE, "DataEnd"): TxState.AWAIT_RESPONSE,  # PTP/IP empty EndData after Data packets
    (TxState.AWAIT_RESPONSE, "Response"): IDLE,
}


class Initiator:
    """Initiator side of PTP transactions: ids, session, and phase checking.

    ``start(code, params, data_out=…, max_data_in=…)`` begins a transaction and returns its
    transaction id; every incoming wire event goes through ``receive(event)``, which checks it
    against :data:`TRANSITIONS`, the transaction id and the data length limits, and returns it.
    Any violation moves to ``ERROR`` and raises :class:`PtpProtocolError`; after that the
    initiator refuses further use (like h11's ``ERROR`` state).
    """

    def __init__(self):
        self.state = IDLE
        self.session_id: int | None = None
        self._next_tid = 1
        self.tid = 0
        self.code = 0
        self.max_data_in = 0
        self.data_total: int | None = None
        self.data_received = 0

    # ---- transitions
    def _go(self, what: str) -> None:
        nxt = TRANSITIONS.get((self.state, what))
        if nxt is None:
            self._fail(f"{what} not allowed while {self.state.value} in {op_name(self.code)}")
        self.state = nxt

    def _fail(self, msg: str):
        self.state = TxState.ERROR
        raise PtpProtocolError(msg)

    def start(self, code: int, params=(), *, data_out: bool = False, max_data_in: int = 0) -> int:
        if self.state is TxState.ERROR:
            raise PtpLocalError("PTP session is in ERROR after a protocol violation: reopen the camera")
        if self.state is not IDLE:
            raise PtpLocalError(f"cannot start {op_name(code)}: a transaction is in progress ({self.state.value})")
        _check_params(params)
        if code == OperationCode.OpenSession or (self.session_id is None and code == OperationCode.GetDeviceInfo):
            tid = 0
        elif self.session_id is None:
            tid = 0
        else:
            tid = self._next_tid
            self._next_tid = 1 if self._next_tid >= 0xFFFFFFFE else self._next_tid + 1
        self.tid, self.code, self.max_data_in = tid, code, max_data_in
        self.data_total, self.data_received = None, 0
        self._go("send_command_data_out" if data_out else "send_command")
        return tid

    def receive(self, ev):
        kind = type(ev).__name__
        if kind == "Event":
            return ev   # events may interleave anywhere (PTP/IP event channel, USB interrupt)
        tid = ev.transaction_id
        if tid != self.tid:
            self._fail(f"{op_name(self.code)}: {kind} for transaction {tid}, expected {self.tid}")
        if kind == "DataStart":
            if self.max_data_in <= 0:
                self._fail(f"{op_name(self.code)}: camera sent a data phase this operation does not have")
            if ev.total is not None and ev.total > self.max_data_in:
                self._fail(f"{op_name(self.code)}: data phase of {ev.total} bytes exceeds the "
                           f"{self.max_data_in} bytes expected")
            self.data_total = ev.total
        elif kind == "DataChunk":
            self.data_received += len(ev.data)
            if self.data_received > self.max_data_in or (
                    self.data_total is not None and self.data_received > self.data_total):
                self._fail(f"{op_name(self.code)}: data phase overran: {self.data_received} bytes, "
                           f"announced {self.data_total}, limit {self.max_data_in}")
        elif kind == "DataEnd" and self.state is TxState.DATA_IN:
            if self.data_total is not None and self.data_received != self.data_total:
                self._fail(f"{op_name(self.code)}: data phase ended after {self.data_received} of "
                           f"{self.data_total} announced bytes")
        self._go(kind)
        if kind == "Response":
            if self.code == OperationCode.OpenSession and ev.code in (0x2001, 0x201E):
                self.session_id = 1
            if self.code == OperationCode.CloseSession and ev.code == 0x2001:
                self.session_id = None
                self._next_tid = 1
        return ev

    def open_session_params(self, session_id: int = 1) -> tuple[int]:
        return (session_id,)

    def abort(self) -> None:
        """The transport failed mid-transaction: the session can no longer be trusted."""
        self.state = TxState.ERROR

    def reset(self) -> None:
        """Forget everything (after a transport reconnect)."""
        self.__init__()
