"""PTP/IP framing (sans-IO): packets of ISO 15740:2013 Annex (CIPA DC-005).

Every packet is ``u32 length`` (including this 8-byte header) + ``u32 type`` + body. A
session uses two TCP connections to the same port (15740): the *command/data* connection
(Init Command Request/Ack, then Operation Request, Start Data / Data / End Data, Operation
Response) and the *event* connection (Init Event Request/Ack, then Event packets).

Objects
-------
PtpIpParser          a byte stream → wire events (streams Data/End Data payloads)
InitCommandRequest, InitCommandAck, InitEventRequest, InitEventAck, InitFail, Cancel,
ProbeRequest, ProbeResponse    handshake events (frozen)
PtpIpFraming         encoders (both roles); ``PROTOCOL_VERSION``
"""

from __future__ import annotations

import struct
from collections import deque
from dataclasses import dataclass
from typing import Sequence, Union

from capture.errors import PtpLocalError, PtpProtocolError
from capture.ptp.codes import PtpIpPacket as T
from capture.ptp.codec import Buffer
from capture.ptp.session import (NEED_DATA, Command, DataChunk, DataEnd, DataStart, Event,
                                 Response, WireEvent, NeedData, as_view, check_params)

PROTOCOL_VERSION = 0x00010000   # major 1, minor 0 (u16 minor then u16 major on the wire)
HEADER = struct.Struct("<II")
MAX_CONTROL_PACKET = 1024       # non-data packets: names ≤ ~500 UCS-2 units, params ≤ 5


@dataclass(frozen=True)
class InitCommandRequest:
    guid: bytes
    name: str
    version: int = PROTOCOL_VERSION


@dataclass(frozen=True)
class InitCommandAck:
    connection_number: int
    guid: bytes
    name: str
    version: int = PROTOCOL_VERSION


@dataclass(frozen=True)
class InitEventRequest:
    connection_number: int


@dataclass(frozen=True)
class InitEventAck:
    pass


@dataclass(frozen=True)
class InitFail:
    reason: int


@dataclass(frozen=True)
class Cancel:
    transaction_id: int


@dataclass(frozen=True)
class ProbeRequest:
    pass


@dataclass(frozen=True)
class ProbeResponse:
    pass


PtpIpEvent = Union[WireEvent, InitCommandRequest, InitCommandAck, InitEventRequest, InitEventAck,
                   InitFail, Cancel, ProbeRequest, ProbeResponse]


def _name(body: memoryview, off: int, what: str) -> tuple[str, int]:
    """A NUL-terminated UTF-16LE name starting at ``off`` → (text, offset after the NUL)."""
    end = off
    while True:
        if end + 2 > len(body):
            raise PtpProtocolError(f"PTP/IP {what}: friendly name is not NUL-terminated")
        if body[end] == 0 and body[end + 1] == 0:
            break
        end += 2
    try:
        return bytes(body[off:end]).decode("utf-16-le"), end + 2
    except UnicodeDecodeError:
        raise PtpProtocolError(f"PTP/IP {what}: friendly name is not valid UTF-16") from None


class PtpIpParser:
    """Turns PTP/IP bytes (one connection) into events; payloads stream (no allocation from a
    length field), control packets are capped at :data:`MAX_CONTROL_PACKET` bytes."""

    def __init__(self, what: str = "PTP/IP"):
        self.what = what
        self._hdr = bytearray()
        self._chunks: deque[memoryview] = deque()
        self._data_left = 0
        self._data_tid = 0
        self._data_end = False
        self._pending: deque[PtpIpEvent] = deque()

    def receive_data(self, data: Buffer) -> None:
        if data:
            self._chunks.append(as_view(data))

    def unread(self, events: Sequence[PtpIpEvent]) -> None:
        """Put events back, to come out of :meth:`next_event` first, in order (a transport
        that looked ahead on a connection — a probe — hands on what it saw)."""
        self._pending.extendleft(reversed(events))

    def _consume(self, n: int) -> None:
        mv = self._chunks[0]
        if n >= len(mv):
            self._chunks.popleft()
        else:
            self._chunks[0] = mv[n:]

    def next_event(self) -> PtpIpEvent | NeedData:
        if self._pending:
            return self._pending.popleft()
        while True:
            if self._data_left:
                if not self._chunks:
                    return NEED_DATA
                take = self._chunks[0][:self._data_left]
                self._consume(len(take))
                self._data_left -= len(take)
                if not self._data_left and self._data_end:
                    self._pending.append(DataEnd(self._data_tid))
                return DataChunk(self._data_tid, take)
            if len(self._hdr) >= 8:
                length, ptype = HEADER.unpack_from(self._hdr, 0)
                if length < 8:
                    raise PtpProtocolError(f"{self.what}: packet length {length} is shorter than its 8-byte header")
                if ptype in (T.Data, T.EndData):
                    if length < 12:
                        raise PtpProtocolError(f"{self.what}: {T(ptype).name} packet of {length} bytes "
                                               "has no transaction id")
                    if len(self._hdr) >= 12:
                        tid = struct.unpack_from("<I", self._hdr, 8)[0]
                        self._hdr.clear()
                        self._data_left = length - 12
                        self._data_tid = tid
                        self._data_end = ptype == T.EndData
                        if not self._data_left:
                            if self._data_end:
                                return DataEnd(tid)
                            continue
                        continue
                    need = 12 - len(self._hdr)
                else:
                    if length > MAX_CONTROL_PACKET:
                        raise PtpProtocolError(f"{self.what}: packet type {ptype} claims {length} bytes "
                                               f"(control packets are at most {MAX_CONTROL_PACKET})")
                    if len(self._hdr) == length:
                        body = memoryview(bytes(self._hdr))[8:]
                        self._hdr.clear()
                        return self._control(ptype, body)
                    need = length - len(self._hdr)
            else:
                need = 8 - len(self._hdr)
            if not self._chunks:
                return NEED_DATA
            take = self._chunks[0][:need]
            self._hdr += take
            self._consume(len(take))

    def _control(self, ptype: int, b: memoryview) -> PtpIpEvent:
        n = len(b)

        def need(k: int, name: str) -> None:
            if n < k:
                raise PtpProtocolError(f"{self.what}: {name} packet body of {n} bytes, need ≥ {k}")

        def params(off: int) -> tuple[int, ...]:
            if (n - off) % 4 or (n - off) > 20:
                raise PtpProtocolError(f"{self.what}: parameter block of {n - off} bytes is not 0..5 u32")
            return tuple(struct.unpack_from(f"<{(n - off) // 4}I", b, off))

        if ptype == T.OperationRequest:
            need(10, "Operation Request")
            phase, code, tid = struct.unpack_from("<IHI", b, 0)
            return Command(code, tid, params(10), phase)
        if ptype == T.OperationResponse:
            need(6, "Operation Response")
            code, tid = struct.unpack_from("<HI", b, 0)
            return Response(code, tid, params(6))
        if ptype == T.Event:
            need(6, "Event")
            code, tid = struct.unpack_from("<HI", b, 0)
            return Event(code, tid, params(6))
        if ptype == T.StartData:
            need(8, "Start Data")
            tid = struct.unpack_from("<I", b, 0)[0]
            total = struct.unpack_from("<Q", b, 4)[0] if n >= 12 else struct.unpack_from("<I", b, 4)[0]
            return DataStart(0, tid, total)
        if ptype == T.InitCommandRequest:
            need(16 + 2, "Init Command Request")
            name, off = _name(b, 16, "Init Command Request")
            version = struct.unpack_from("<I", b, off)[0] if n >= off + 4 else PROTOCOL_VERSION
            return InitCommandRequest(bytes(b[:16]), name, version)
        if ptype == T.InitCommandAck:
            need(4 + 16 + 2, "Init Command Ack")
            conn = struct.unpack_from("<I", b, 0)[0]
            name, off = _name(b, 20, "Init Command Ack")
            version = struct.unpack_from("<I", b, off)[0] if n >= off + 4 else PROTOCOL_VERSION
            return InitCommandAck(conn, bytes(b[4:20]), name, version)
        if ptype == T.InitEventRequest:
            need(4, "Init Event Request")
            return InitEventRequest(struct.unpack_from("<I", b, 0)[0])
        if ptype == T.InitEventAck:
            return InitEventAck()
        if ptype == T.InitFail:
            need(4, "Init Fail")
            return InitFail(struct.unpack_from("<I", b, 0)[0])
        if ptype == T.Cancel:
            need(4, "Cancel")
            return Cancel(struct.unpack_from("<I", b, 0)[0])
        if ptype == T.ProbeRequest:
            return ProbeRequest()
        if ptype == T.ProbeResponse:
            return ProbeResponse()
        raise PtpProtocolError(f"{self.what}: unknown packet type {ptype}")


def _pkt(ptype: int, body: bytes = b"") -> bytes:
    return HEADER.pack(8 + len(body), ptype) + body


def _encode_name(name: str) -> bytes:
    raw = name.encode("utf-16-le") + b"\x00\x00"
    if len(raw) > 512:
        raise PtpLocalError(f"PTP/IP friendly name too long ({len(name)} characters)")
    return raw


class PtpIpFraming:
    """PTP/IP encoders. Data going out is split into Data packets of ``chunk`` bytes and a
    final End Data packet (which may carry the last bytes, as libgphoto2 sends it)."""

    name = "ptpip"
    chunk = 1 << 20

    @staticmethod
    def init_command_request(guid: bytes, name: str, version: int = PROTOCOL_VERSION) -> bytes:
        if len(guid) != 16:
            raise PtpLocalError(f"PTP/IP GUID must be 16 bytes, got {len(guid)}")
        return _pkt(T.InitCommandRequest, guid + _encode_name(name) + struct.pack("<I", version))

    @staticmethod
    def init_command_ack(conn: int, guid: bytes, name: str, version: int = PROTOCOL_VERSION) -> bytes:
        return _pkt(T.InitCommandAck, struct.pack("<I", conn) + guid + _encode_name(name)
                    + struct.pack("<I", version))

    @staticmethod
    def init_event_request(conn: int) -> bytes:
        return _pkt(T.InitEventRequest, struct.pack("<I", conn))

    @staticmethod
    def init_event_ack() -> bytes:
        return _pkt(T.InitEventAck)

    @staticmethod
    def init_fail(reason: int) -> bytes:
        return _pkt(T.InitFail, struct.pack("<I", reason))

    @staticmethod
    def probe_request() -> bytes:
        return _pkt(T.ProbeRequest)

    @staticmethod
    def probe_response() -> bytes:
        return _pkt(T.ProbeResponse)

    @staticmethod
    def cancel(tid: int) -> bytes:
        return _pkt(T.Cancel, struct.pack("<I", tid))

    @staticmethod
    def command(code: int, tid: int, params: Sequence[int] = (), data_phase: int | None = 1) -> bytes:
        check_params(params)
        return _pkt(T.OperationRequest, struct.pack(f"<IHI{len(params)}I", data_phase or 1, code, tid, *params))

    @staticmethod
    def response(code: int, tid: int, params: Sequence[int] = ()) -> bytes:
        check_params(params)
        return _pkt(T.OperationResponse, struct.pack(f"<HI{len(params)}I", code, tid, *params))

    @staticmethod
    def event(code: int, tid: int, params: Sequence[int] = ()) -> bytes:
        check_params(params)
        return _pkt(T.Event, struct.pack(f"<HI{len(params)}I", code, tid, *params))

    @classmethod
    def data(cls, code: int, tid: int, payload: Buffer) -> list[Buffer]:
        """Start Data + Data… + End Data, payload slices not copied."""
        mv = memoryview(payload).cast("B") if not isinstance(payload, (bytes, bytearray)) else memoryview(payload)
        n = len(mv)
        out: list[Buffer] = [_pkt(T.StartData, struct.pack("<IQ", tid, n))]
        off = 0
        while n - off > cls.chunk:
            out.append(HEADER.pack(12 + cls.chunk, T.Data) + struct.pack("<I", tid))
            out.append(mv[off:off + cls.chunk])
            off += cls.chunk
        out.append(HEADER.pack(12 + n - off, T.EndData) + struct.pack("<I", tid))
        if n - off:
            out.append(mv[off:])
        return out

    @staticmethod
    def parser(what: str = "PTP/IP") -> PtpIpParser:
        return PtpIpParser(what)
