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
Role, TxState, TRANSITIONS   who sends, the transaction states, the one transition table
DATA_OUT_OPERATIONS          operations whose data phase runs initiator → responder
Transaction                  one side of a link: checks what it sends and what it receives
Initiator, Responder         the two sides (the client and the virtual camera drive the table)

A transaction (PIMA 15740 9.3) is: Command → [Data (either direction)] → Response. Both
sides track the same states; :data:`TRANSITIONS` is keyed, as h11's table is, by
``(role that sends, state)`` and then by the event class::

    IDLE --Command--> SENT --DataStart (responder)--> DATA_IN --DataEnd--> AWAIT_RESPONSE
    IDLE --Command with data out--> SENT_DATA_OUT --DataStart (initiator)--> DATA_OUT
         --DataEnd--> AWAIT_RESPONSE
    SENT / DATA_IN / AWAIT_RESPONSE --Response--> IDLE
    any --the peer's violation--> ERROR (terminal: reopen the camera, never limp on)

An event that breaks the table is the fault of whoever sent it: :meth:`Transaction.send`
raises :class:`PtpLocalError` (our misuse; nothing was sent, the state stands) and
:meth:`Transaction.receive` raises :class:`PtpProtocolError` and moves to ``ERROR``.
"""

from __future__ import annotations

import struct
from collections import deque
from dataclasses import dataclass
from enum import Enum
from typing import NoReturn, Sequence, Union

from capture.errors import PtpLocalError, PtpProtocolError
from capture.ptp.codec import (CONTAINER_HEADER_SIZE, MAX_PARAMS, Buffer, container_header,
                               decode_header)
from capture.ptp.codes import CanonOperation, ContainerType, OperationCode, ResponseCode, op_name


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


WireEvent = Union[Command, DataStart, DataChunk, DataEnd, Response, Event]


class NeedData(Enum):
    # a one-member enum, so that ``ev is NEED_DATA`` narrows the type (PEP 484 singletons)
    NEED_DATA = "NEED_DATA"

    def __repr__(self) -> str:
        return "NEED_DATA"


NEED_DATA = NeedData.NEED_DATA


def as_view(data: Buffer) -> memoryview:
    """A flat byte view of ``data`` (no copy)."""
    return memoryview(data) if isinstance(data, bytes) else memoryview(data).cast("B")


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
        self._pending: deque[WireEvent] = deque()

    def receive_data(self, data: Buffer) -> None:
        if data:
            self._chunks.append(as_view(data))

    def next_event(self) -> WireEvent | NeedData:
        if self._pending:
            return self._pending.popleft()
        while True:
            if self._data_left:
                if not self._chunks:
                    return NEED_DATA
                take = self._chunks[0][:self._data_left]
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


class UsbFraming:
    """Encoders for the generic-container framing (USB bulk pipes, in-memory transport)."""

    name = "usb"

    @staticmethod
    def command(code: int, tid: int, params: Sequence[int] = (), data_phase: int | None = None) -> bytes:
        """A command container (``data_phase`` is not on the USB wire)."""
        check_params(params)
        body = struct.pack(f"<{len(params)}I", *params)
        return container_header(ContainerType.COMMAND, code, tid, len(body)) + body

    @staticmethod
    def data(code: int, tid: int, payload: Buffer) -> list[Buffer]:
        """Header and payload as separate buffers (the payload is not copied)."""
        return [container_header(ContainerType.DATA, code, tid, len(payload)), payload]

    @staticmethod
    def response(code: int, tid: int, params: Sequence[int] = ()) -> bytes:
        check_params(params)
        body = struct.pack(f"<{len(params)}I", *params)
        return container_header(ContainerType.RESPONSE, code, tid, len(body)) + body

    @staticmethod
    def event(code: int, tid: int, params: Sequence[int] = ()) -> bytes:
        check_params(params[:3])
        body = struct.pack(f"<{len(params)}I", *params)
        return container_header(ContainerType.EVENT, code, tid, len(body)) + body

    @staticmethod
    def parser(what: str = "USB container") -> ContainerParser:
        return ContainerParser(what)


def check_params(params: Sequence[int]) -> None:
    """At most five u32 parameters (PIMA 15740 9.3.1), or :class:`PtpLocalError`."""
    if len(params) > MAX_PARAMS:
        raise PtpLocalError(f"at most {MAX_PARAMS} parameters, got {len(params)}")
    for p in params:
        if not isinstance(p, int) or not 0 <= p <= 0xFFFFFFFF:
            raise PtpLocalError(f"parameter {p!r} is not a u32")


# --------------------------------------------------------------------------- state machine
class Role(Enum):
    INITIATOR = "initiator"     # the host: sends commands (and data out)
    RESPONDER = "responder"     # the camera: sends data in, responses and events

    # members compare by identity, so identity hashing agrees (and is C-fast: every wire
    # event looks its row up)
    __hash__ = object.__hash__


class TxState(Enum):
    IDLE = "idle"                       # no transaction (session open or not is tracked apart)
    SENT = "sent"                       # command sent; the responder's data or response next
    SENT_DATA_OUT = "sent_data_out"     # command sent; the initiator's data phase next
    DATA_OUT = "data_out"               # the initiator is sending the data phase
    DATA_IN = "data_in"                 # the responder is sending the data phase
    AWAIT_RESPONSE = "await_response"
    ERROR = "error"

    __hash__ = object.__hash__      # as Role's


IDLE = TxState.IDLE
INITIATOR, RESPONDER = Role.INITIATOR, Role.RESPONDER


class CommandWithDataOut:
    """Table key, not an event: a :class:`Command` whose data phase runs initiator →
    responder (h11 keys its protocol switches the same way). See :func:`event_key`."""


#: operations whose data phase goes from the initiator to the responder
DATA_OUT_OPERATIONS = frozenset({OperationCode.SetDevicePropValue, OperationCode.SendObjectInfo,
                                 OperationCode.SendObject, CanonOperation.SetDevicePropValueEx})

_ANY = (IDLE, TxState.SENT, TxState.SENT_DATA_OUT, TxState.DATA_OUT, TxState.DATA_IN,
        TxState.AWAIT_RESPONSE)

#: (role that sends, state) → {event class: next state}. The one place transitions live
#: (as h11 ``_state.py`` keys its table); events (the responder's) interleave in every live state.
TRANSITIONS: dict[tuple[Role, TxState], dict[type, TxState]] = {
    (INITIATOR, IDLE): {Command: TxState.SENT, CommandWithDataOut: TxState.SENT_DATA_OUT},
    (INITIATOR, TxState.SENT_DATA_OUT): {DataStart: TxState.DATA_OUT},
    (INITIATOR, TxState.DATA_OUT): {DataChunk: TxState.DATA_OUT, DataEnd: TxState.AWAIT_RESPONSE},
    **{(RESPONDER, s): {Event: s} for s in _ANY},
    (RESPONDER, TxState.SENT): {Event: TxState.SENT, DataStart: TxState.DATA_IN, Response: IDLE},
    (RESPONDER, TxState.DATA_IN): {Event: TxState.DATA_IN, DataChunk: TxState.DATA_IN,
                                   DataEnd: TxState.AWAIT_RESPONSE,
                                   Response: IDLE},     # PTP/IP: a response may end an unannounced phase
    (RESPONDER, TxState.AWAIT_RESPONSE): {Event: TxState.AWAIT_RESPONSE,
                                          DataEnd: TxState.AWAIT_RESPONSE,  # PTP/IP empty End Data
                                          Response: IDLE},
}


_NO_ROW: dict[type, TxState] = {}


def event_key(ev: WireEvent) -> type:
    """The :data:`TRANSITIONS` key of ``ev``: its class, or :class:`CommandWithDataOut`
    for a command announcing a data-out phase (PTP/IP phase 2, or an operation of
    :data:`DATA_OUT_OPERATIONS`: USB commands do not say)."""
    if isinstance(ev, Command) and (ev.data_phase == 2 or ev.code in DATA_OUT_OPERATIONS):
        return CommandWithDataOut
    return type(ev)


class Transaction:
    """One side of the PTP transactions of one link, checked against :data:`TRANSITIONS`.

    ``send(event)`` checks an event we are about to put on the wire (:class:`PtpLocalError`
    if it breaks the protocol); ``receive(event)`` checks one the peer sent, plus its
    transaction id and data lengths (any violation: ``ERROR`` and :class:`PtpProtocolError`;
    after that the side refuses further use, like h11's ``ERROR`` state). Both return the
    event. The session is tracked from OpenSession / CloseSession responses.

    Parameters
    ----------
    our_role : Role
    max_data_from_peer : int
        The largest data phase the peer may send (bytes); the initiator sets it per
        transaction (``max_data_in``), the responder once.
    """

    def __init__(self, our_role: Role, max_data_from_peer: int = 0):
        self.our_role = our_role
        self._peer = RESPONDER if our_role is INITIATOR else INITIATOR
        self._peer_name = "camera" if our_role is INITIATOR else "initiator"
        self.state = IDLE
        self.session_id: int | None = None
        self.tid = 0
        self.code = 0
        self.params: tuple[int, ...] = ()
        self.max_data_from_peer = max_data_from_peer
        self.data_total: int | None = None
        self.data_received = 0

    def send(self, ev: WireEvent) -> WireEvent:
        """Check one event of ours before it goes out; :class:`PtpLocalError` if it may not."""
        self._step(self.our_role, ev)
        return ev

    def receive(self, ev: WireEvent) -> WireEvent:
        """Check one event from the peer; :class:`PtpProtocolError` (and ``ERROR``) if wrong."""
        self._step(self._peer, ev)
        return ev

    # ---- transitions
    def _step(self, sender: Role, ev: WireEvent) -> None:
        local = sender is self.our_role
        if local and self.state is TxState.ERROR:
            raise PtpLocalError(f"cannot send {type(ev).__name__}: the PTP session is in ERROR after "
                                f"a protocol violation: reopen the camera")
        nxt = TRANSITIONS.get((sender, self.state), _NO_ROW).get(
            event_key(ev) if type(ev) is Command else type(ev))
        if nxt is None:
            kind = type(ev).__name__
            by = "" if local else f" (sent by the {self._peer_name})"
            self._violation(local, f"{kind} not allowed while {self.state.value} in {op_name(self.code)}{by}")
        if isinstance(ev, Event):
            return          # events (PTP/IP event channel, USB interrupt) belong to no transaction
        if isinstance(ev, Command):
            self.tid, self.code, self.params = ev.transaction_id, ev.code, ev.params
            self.data_total, self.data_received = None, 0
        else:
            self._check_data(local, ev)
        self.state = nxt
        if isinstance(ev, Response):
            self._track_session(ev)

    def _check_data(self, local: bool, ev: DataStart | DataChunk | DataEnd | Response) -> None:
        def fail(msg: str) -> NoReturn:     # the operation is named only when it fails
            self._violation(local, f"{op_name(self.code)}: {msg}")

        if ev.transaction_id != self.tid:
            fail(f"{type(ev).__name__} for transaction {ev.transaction_id}, expected {self.tid}")
        limit = None if local else self.max_data_from_peer
        if isinstance(ev, DataStart):
            if limit is not None and limit <= 0:
                fail(f"{self._peer_name} sent a data phase this operation does not have")
            if limit is not None and ev.total is not None and ev.total > limit:
                fail(f"data phase of {ev.total} bytes exceeds the {limit} bytes expected")
            self.data_total = ev.total
        elif isinstance(ev, DataChunk):
            self.data_received += len(ev.data)
            if (limit is not None and self.data_received > limit) or (
                    self.data_total is not None and self.data_received > self.data_total):
                fail(f"data phase overran: {self.data_received} bytes, announced {self.data_total}, "
                     f"limit {limit}")
        elif isinstance(ev, DataEnd) and self.state in (TxState.DATA_IN, TxState.DATA_OUT):
            if self.data_total is not None and self.data_received != self.data_total:
                fail(f"data phase ended after {self.data_received} of {self.data_total} announced bytes")

    def _track_session(self, resp: Response) -> None:
        if self.code == OperationCode.OpenSession and resp.code in (ResponseCode.OK,
                                                                    ResponseCode.SessionAlreadyOpened):
            self.session_id = self.params[0] if self.params else 1
        elif self.code == OperationCode.CloseSession and resp.code == ResponseCode.OK:
            self.session_id = None

    def _violation(self, local: bool, msg: str) -> NoReturn:
        if local:
            raise PtpLocalError(msg)
        self.state = TxState.ERROR
        raise PtpProtocolError(msg)

    def abort(self) -> None:
        """The transport failed mid-transaction: the session can no longer be trusted."""
        self.state = TxState.ERROR


class Initiator(Transaction):
    """The initiator's side: transaction ids, and ``start`` / ``send_data`` for the client.

    ``start(code, params, data_out=…, max_data_in=…)`` sends the command through the table
    and returns its transaction id (0 outside a session and for OpenSession, then 1, 2, …);
    ``send_data(payload)`` passes the data-out phase through it; every incoming wire event
    goes through :meth:`receive`.
    """

    def __init__(self) -> None:
        super().__init__(INITIATOR)
        self._next_tid = 1

    def start(self, code: int, params: Sequence[int] = (), *, data_out: bool = False,
              max_data_in: int = 0) -> int:
        if self.state is TxState.ERROR:
            raise PtpLocalError("PTP session is in ERROR after a protocol violation: reopen the camera")
        if self.state is not IDLE:
            raise PtpLocalError(f"cannot start {op_name(code)}: a transaction is in progress ({self.state.value})")
        if not data_out and code in DATA_OUT_OPERATIONS:
            raise PtpLocalError(f"{op_name(code)} has a data-out phase: pass its data")
        check_params(params)
        if self.session_id is None or code == OperationCode.OpenSession:
            tid = 0
        else:
            tid = self._next_tid
            self._next_tid = 1 if self._next_tid >= 0xFFFFFFFE else self._next_tid + 1
        self.max_data_from_peer = max_data_in
        self.send(Command(code, tid, tuple(params), 2 if data_out else 1))
        return tid

    def send_data(self, payload: Buffer) -> None:
        """Pass the data-out phase of the current transaction through the table."""
        mv = as_view(payload)
        for ev in (DataStart(self.code, self.tid, len(mv)), DataChunk(self.tid, mv), DataEnd(self.tid)):
            self.send(ev)

    def _track_session(self, resp: Response) -> None:
        super()._track_session(resp)
        if self.code == OperationCode.CloseSession and resp.code == ResponseCode.OK:
            self._next_tid = 1


class Responder(Transaction):
    """The responder's side (the virtual camera): each received command starts a
    transaction; the reply goes out through :meth:`send`. ``max_data_out`` caps the data
    phase an initiator may send (a bigger one is a protocol error, not an allocation)."""

    def __init__(self, max_data_out: int):
        super().__init__(RESPONDER, max_data_out)

    def cancel(self) -> None:
        """The initiator cancelled the transaction (USB class Cancel request, PTP/IP Cancel)."""
        if self.state is not TxState.ERROR:
            self.state = IDLE
