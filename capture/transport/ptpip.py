"""PTP/IP transport: TCP to the camera's port (15740 by default), two connections.

1. Command/data connection: Init Command Request (our GUID, friendly name, version 1.0) →
   Init Command Ack (connection number, the camera's GUID and name) or Init Fail.
2. Event connection to the same port: Init Event Request (that connection number) →
   Init Event Ack. Events then arrive there as Event packets; Probe Request/Response keep it
   alive.

Framing is :class:`capture.ptp.ptpip.PtpIpFraming` (sans-IO). This module only moves bytes,
with a timeout on every read and write; ``recv_into`` a reusable 1 MiB buffer keeps large
downloads copy-light.

Each connection has one parser for its whole life (``parsers``: command, event): the
handshake is parsed with it, and the client takes both over, so bytes that arrive in the
same segment as an Init Ack (an event sent right behind it) are never lost.
"""

from __future__ import annotations

import select
import socket
import time
import uuid

from capture.errors import DisconnectedError, PtpProtocolError, TransportError, TransportTimeout
from capture.ptp.ptpip import (NEED_DATA, InitCommandAck, InitEventAck, InitFail, ProbeRequest,
                               ProbeResponse, PtpIpFraming, PtpIpParser)
from capture.transport.base import Transport

RECV_SIZE = 1 << 20
INIT_FAIL_REASONS = {0x2019: "device busy", 0x200F: "access denied (pairing refused)",
                     0x2002: "general error", 1: "rejected initiator", 2: "busy", 3: "unspecified"}


class PtpIpTransport(Transport):
    framing = PtpIpFraming

    def __init__(self, host: str, port: int = 15740, *, timeout_s: float = 5.0,
                 guid: bytes | None = None, name: str = "unlight"):
        self.description = f"ptpip://{host}:{port}"
        self.guid = guid or uuid.uuid4().bytes
        self.timeout_s = timeout_s
        self._bufs = [bytearray(RECV_SIZE), bytearray(RECV_SIZE)]
        self._which = 0
        self.parsers = (PtpIpParser(f"{self.description} command connection"),
                        PtpIpParser(f"{self.description} event connection"))
        self.cmd = self._connect(host, port, timeout_s)
        self.evt = None
        try:
            self.cmd.sendall(PtpIpFraming.init_command_request(self.guid, name))
            ack = self._handshake(self.cmd, self.parsers[0], "Init Command Ack")
            if isinstance(ack, InitFail):
                raise TransportError(f"{self.description}: camera refused the connection: "
                                     f"{INIT_FAIL_REASONS.get(ack.reason, 'reason 0x%X' % ack.reason)}")
            if not isinstance(ack, InitCommandAck):
                raise PtpProtocolError(f"{self.description}: expected Init Command Ack, got {type(ack).__name__}")
            self.connection_number = ack.connection_number
            self.camera_guid, self.camera_name = ack.guid, ack.name
            self.evt = self._connect(host, port, timeout_s)
            self.evt.sendall(PtpIpFraming.init_event_request(self.connection_number))
            ack = self._handshake(self.evt, self.parsers[1], "Init Event Ack")
            if isinstance(ack, InitFail):
                raise TransportError(f"{self.description}: camera refused the event connection "
                                     f"(reason 0x{ack.reason:X})")
            if not isinstance(ack, InitEventAck):
                raise PtpProtocolError(f"{self.description}: expected Init Event Ack, got {type(ack).__name__}")
        except BaseException:
            self.close()
            raise

    def _connect(self, host, port, timeout_s):
        try:
            s = socket.create_connection((host, port), timeout=timeout_s)
        except socket.timeout:
            raise TransportTimeout(f"{self.description}: no answer within {timeout_s:g} s") from None
        except OSError as exc:
            raise TransportError(f"{self.description}: cannot connect: {exc.strerror or exc}") from None
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        try:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        except OSError:
            pass
        return s

    def _handshake(self, sock, parser, what):
        """The connection's first packet, parsed by its own parser: what came behind it in
        the same segment stays there for the client."""
        deadline = time.monotonic() + self.timeout_s     # the whole packet, not each read: a trickle
        got = 0
        while True:             # a handshake packet is < 1 KiB (the parser's cap), the deadline bounds it
            ev = parser.next_event()
            if ev is not NEED_DATA:
                return ev
            left = deadline - time.monotonic()
            if left <= 0:
                break
            try:
                data = self._recv(sock, left, 4096)
            except TransportTimeout:
                break
            got += len(data)
            parser.receive_data(data)
        raise TransportTimeout(f"{self.description}: {what} not complete within {self.timeout_s:g} s "
                               f"({got} bytes received)")

    def _recv(self, sock, timeout_s, n=None):
        try:
            sock.settimeout(timeout_s)
            if n is not None:
                data = sock.recv(n)
            else:
                buf = self._bufs[self._which]
                self._which ^= 1
                k = sock.recv_into(buf)
                data = memoryview(buf)[:k]
        except socket.timeout:
            raise TransportTimeout(f"{self.description}: no data within {timeout_s:g} s") from None
        except OSError as exc:
            raise DisconnectedError(f"{self.description}: connection lost: {exc.strerror or exc}") from None
        if not len(data):
            raise DisconnectedError(f"{self.description}: camera closed the connection")
        return data

    # ---- Transport
    def write(self, buffers, timeout_s: float) -> None:
        if self.cmd is None:
            raise DisconnectedError(f"{self.description}: transport is closed")
        try:
            self.cmd.settimeout(timeout_s)
            small = [b for b in buffers]
            if sum(len(b) for b in small) <= 65536:
                self.cmd.sendall(b"".join(bytes(b) for b in small))
            else:
                for b in small:
                    self.cmd.sendall(b)
        except socket.timeout:
            raise TransportTimeout(f"{self.description}: write blocked for {timeout_s:g} s") from None
        except OSError as exc:
            raise DisconnectedError(f"{self.description}: connection lost: {exc.strerror or exc}") from None

    def read(self, timeout_s: float):
        if self.cmd is None:
            raise DisconnectedError(f"{self.description}: transport is closed")
        return self._recv(self.cmd, timeout_s)

    def read_event(self, timeout_s: float):
        if self.evt is None:
            raise DisconnectedError(f"{self.description}: transport is closed")
        try:
            r, _, _ = select.select([self.evt], [], [], max(0.0, timeout_s))
        except (OSError, ValueError) as exc:
            raise DisconnectedError(f"{self.description}: event connection lost: {exc}") from None
        if not r:
            return None
        return self._recv(self.evt, self.timeout_s, 4096)

    def probe(self) -> bool:
        """Probe Request on the event connection; True when a Probe Response came back.
        Events arriving meanwhile are put back into the connection's parser, in order, for
        the client's next poll (use between transactions)."""
        if self.evt is None:
            raise DisconnectedError(f"{self.description}: transport is closed")
        self.evt.sendall(PtpIpFraming.probe_request())
        parser = self.parsers[1]
        seen = []
        try:
            for _ in range(64):
                ev = parser.next_event()
                if ev is NEED_DATA:
                    parser.receive_data(self._recv(self.evt, self.timeout_s, 4096))
                    continue
                if isinstance(ev, ProbeResponse):
                    return True
                if isinstance(ev, ProbeRequest):
                    self.answer_probe()
                    continue
                seen.append(ev)
            return False
        finally:
            parser.unread(seen)

    def answer_probe(self) -> None:
        """Answer the camera's Probe Request (a keep-alive on the event connection)."""
        if self.evt is None:
            raise DisconnectedError(f"{self.description}: transport is closed")
        try:
            self.evt.settimeout(self.timeout_s)
            self.evt.sendall(PtpIpFraming.probe_response())
        except socket.timeout:
            raise TransportTimeout(f"{self.description}: Probe Response blocked for {self.timeout_s:g} s") from None
        except OSError as exc:
            raise DisconnectedError(f"{self.description}: event connection lost: {exc.strerror or exc}") from None

    def cancel(self, transaction_id: int) -> None:
        try:
            self.cmd.sendall(PtpIpFraming.cancel(transaction_id))
        except OSError:
            pass

    def close(self) -> None:
        for s in (self.cmd, self.evt):
            if s is not None:
                try:
                    s.close()
                except OSError:
                    pass
        self.cmd = self.evt = None
