"""A PTP/IP responder for the virtual camera (loopback TCP, threads, bounded loops).

Both connections of a PTP/IP session come to the same port: the first packet says which
(Init Command Request → a command/data connection with a fresh connection number and the
camera's GUID and friendly name; Init Event Request with that number → its event
connection; Probe Request → Probe Response). Interoperates with libgphoto2's initiator
(``gphoto2 --port ptpip:127.0.0.1:PORT``) and with :mod:`capture.transport.ptpip`.

Each command connection is one link of the camera (``camera.open_link(PtpIpFraming)``): the
responder's side of capture's transaction table; a host that breaks it loses the
connection, and the reason lands in ``errors``. The server imports nothing from
:mod:`sim.ptp_camera`: it serves the camera it is given.

Objects
-------
PtpIpServer(camera, host="127.0.0.1", port=0)  — ``start() -> (host, port)``, ``stop()``,
                                                 context manager
"""

from __future__ import annotations

import socket
import threading
from typing import TYPE_CHECKING

from capture.errors import UnlightError
from capture.ptp.ptpip import (NEED_DATA, Cancel, InitCommandRequest, InitEventRequest, ProbeRequest,
                               PtpIpFraming, PtpIpParser)
from capture.ptp.session import Command, DataChunk, DataEnd, DataStart, Event, Response

if TYPE_CHECKING:   # the camera is passed in: the server serves any responder with its methods
    from sim.ptp_camera.device import Connection, VirtualPtpCamera
    from sim.ptp_camera.link import Link, Transfers

_TRANSACTION = (Command, DataStart, DataChunk, DataEnd, Response, Event)


class PtpIpServer:
    def __init__(self, camera: VirtualPtpCamera, host: str = "127.0.0.1", port: int = 0):
        self.camera = camera
        self.host, self.port = host, port
        self._sock: socket.socket | None = None
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._pending: dict[int, Connection] = {}
        self._next_conn = 1
        self._lock = threading.Lock()
        self._clients: list[socket.socket] = []
        self.errors: list[str] = []

    def start(self) -> tuple[str, int]:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind((self.host, self.port))
        s.listen(8)
        s.settimeout(0.2)
        self._sock = s
        self.port = s.getsockname()[1]
        t = threading.Thread(target=self._accept_loop, name="ptpip-accept", daemon=True)
        t.start()
        self._threads.append(t)
        return self.host, self.port

    def stop(self) -> None:
        self._stop.set()
        with self._lock:
            for c in self._clients:
                try:
                    c.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
                c.close()
        if self._sock:
            self._sock.close()
        for t in self._threads:
            t.join(timeout=2)

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.stop()

    # ------------------------------------------------------------------ connections
    def _accept_loop(self):
        while not self._stop.is_set():
            try:
                c, _ = self._sock.accept()
            except socket.timeout:
                continue
            except OSError:
                return
            c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self._lock:
                self._clients.append(c)
            t = threading.Thread(target=self._serve, args=(c,), name="ptpip-conn", daemon=True)
            t.start()
            self._threads = [x for x in self._threads if x.is_alive()] + [t]
            with self._lock:
                self._clients = [k for k in self._clients if k.fileno() != -1]

    def _recv(self, c: socket.socket) -> bytes | None:
        """Next bytes, or None when the peer closed / the server stops (1 s ticks)."""
        while not self._stop.is_set():
            try:
                c.settimeout(1.0)
                data = c.recv(1 << 20)
            except socket.timeout:
                continue
            except OSError:
                return None
            return data or None
        return None

    def _serve(self, c: socket.socket) -> None:
        parser = PtpIpParser("PTP/IP initiator")
        try:
            while True:
                ev = parser.next_event()
                if ev is NEED_DATA:
                    data = self._recv(c)
                    if data is None:
                        return
                    parser.receive_data(data)
                    continue
                if isinstance(ev, InitCommandRequest):
                    with self._lock:
                        number = self._next_conn
                        self._next_conn += 1
                        link = self.camera.open_link(PtpIpFraming)
                        self._pending[number] = link.conn
                    c.sendall(PtpIpFraming.init_command_ack(number, self.camera.guid, self.camera.name))
                    self._serve_commands(c, parser, link)
                    return
                if isinstance(ev, InitEventRequest):
                    with self._lock:
                        conn = self._pending.pop(ev.connection_number, None)
                    if conn is None:
                        c.sendall(PtpIpFraming.init_fail(1))
                        return
                    c.sendall(PtpIpFraming.init_event_ack())
                    self._serve_events(c, parser, conn)
                    return
                if isinstance(ev, ProbeRequest):
                    c.sendall(PtpIpFraming.probe_response())
                    continue
                c.sendall(PtpIpFraming.init_fail(1))
                return
        except (UnlightError, OSError) as exc:
            self.errors.append(str(exc))
        finally:
            try:
                c.close()
            except OSError:
                pass

    def _serve_commands(self, c: socket.socket, parser: PtpIpParser, link: Link) -> None:
        """Operation Requests and data in, the link's transfers out; a host that breaks the
        transaction table (PtpProtocolError) ends the connection."""
        try:
            while True:
                ev = parser.next_event()
                if ev is NEED_DATA:
                    chunk = self._recv(c)
                    if chunk is None:
                        return
                    parser.receive_data(chunk)
                    continue
                if isinstance(ev, Cancel):
                    link.cancel()
                elif isinstance(ev, _TRANSACTION):
                    answer = link.receive(ev)
                    if answer is not None and not self._send(c, answer):
                        return
        finally:
            link.close()

    def _send(self, c: socket.socket, answer: Transfers) -> bool:
        transfers, drop = answer
        trickle = float(getattr(getattr(self.camera, "faults", None), "trickle_s", 0.0) or 0.0)
        if trickle:     # fault knob: a camera that sends a byte every trickle_s seconds
            wire = b"".join(bytes(b) for bufs in transfers for b in bufs)
            for i in range(len(wire)):
                if self._stop.wait(trickle):
                    return False
                c.sendall(wire[i:i + 1])
            transfers = []
        for bufs in transfers:
            small = sum(len(b) for b in bufs)
            if small <= 65536:
                c.sendall(b"".join(bytes(b) for b in bufs))
            else:
                for b in bufs:
                    c.sendall(b)
        if drop:
            try:
                c.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            return False
        return True

    def _serve_events(self, c, parser, conn) -> None:
        c.setblocking(True)
        try:
            while not self._stop.is_set() and not conn.closed:
                ev = conn.wait_event(0.1)
                if ev is not None:
                    c.sendall(PtpIpFraming.event(ev.code, ev.transaction_id, ev.params[:3]))
                # answer Probe Requests without blocking the event flow
                c.settimeout(0.0)
                try:
                    data = c.recv(4096)
                except (BlockingIOError, socket.timeout):
                    data = b""
                else:
                    if not data:
                        return
                finally:
                    c.settimeout(None)
                if data:
                    parser.receive_data(data)
                    while (pe := parser.next_event()) is not NEED_DATA:
                        if isinstance(pe, ProbeRequest):
                            c.sendall(PtpIpFraming.probe_response())
        except OSError:
            return
