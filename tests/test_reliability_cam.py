"""Issue 17, hostile camera (items 5, 6, 8, 9, 10): a scripted hostile PTP/IP peer on a
loopback socket (real handshake, real packets) and the virtual camera with bent properties.
Every case ends in one typed error, or the right behaviour; assertions are on behaviour
(queue lengths, errors, bytes), never on wall time."""

from __future__ import annotations

import io
import socket
import threading
import time
from fractions import Fraction
from typing import Callable

import pytest

from capture.camera import PtpCamera
from capture.errors import PtpProtocolError, PtpRemoteError, TransportTimeout
from capture.ptp.client import PtpClient
from capture.ptp.codec import FORM_ENUM, DeviceInfo, DevicePropDesc, encode_u32_array
from capture.ptp.codes import DataType, DevicePropCode as P, EventCode as EC, OperationCode as OC
from capture.ptp.codes import ResponseCode as RC
from capture.ptp.ptpip import (NEED_DATA, InitCommandRequest, InitEventRequest, PtpIpFraming,
                               PtpIpParser)
from capture.ptp.session import Command, TxState
from capture.transport.ptpip import PtpIpTransport
from sim.ptp_camera import VirtualPtpCamera, serve

F = PtpIpFraming
INFO = DeviceInfo(operations_supported=(OC.GetDeviceInfo, OC.OpenSession, OC.CloseSession, OC.GetObject,
                                        OC.GetObjectHandles), manufacturer="hostile", model="Hostile 1")

Handler = Callable[["Hostile", Command], None]


class Hostile:
    """A PTP/IP 'camera' that handshakes for real and answers each Operation Request with
    ``handlers[code](self, cmd)`` (default: OK, DeviceInfo for GetDeviceInfo). ``cmd_sock``
    and ``evt_sock`` are the two connections; ``after_cmd_ack`` / ``after_evt_ack`` are bytes
    sent in the same segment as the Init Acks."""

    def __init__(self, handlers: dict[int, Handler] | None = None, *, after_cmd_ack: bytes = b"",
                 after_evt_ack: bytes = b""):
        self.handlers = handlers or {}
        self.after_cmd_ack, self.after_evt_ack = after_cmd_ack, after_evt_ack
        self.srv = socket.create_server(("127.0.0.1", 0))
        self.port = self.srv.getsockname()[1]
        self.url = f"ptpip://127.0.0.1:{self.port}"
        self.cmd_sock: socket.socket | None = None
        self.evt_sock: socket.socket | None = None
        self.stop = threading.Event()
        self.evt_ready = threading.Event()
        self.errors: list[BaseException] = []
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _first(self, s: socket.socket, parser: PtpIpParser):
        while (ev := parser.next_event()) is NEED_DATA:
            parser.receive_data(s.recv(4096))
        return ev

    def _run(self) -> None:
        try:
            self.srv.settimeout(10)
            c, _ = self.srv.accept()
            self.cmd_sock = c
            cp = PtpIpParser("hostile: host command connection")
            assert isinstance(self._first(c, cp), InitCommandRequest)
            c.sendall(F.init_command_ack(1, b"H" * 16, "hostile") + self.after_cmd_ack)
            e, _ = self.srv.accept()
            self.evt_sock = e
            assert isinstance(self._first(e, PtpIpParser("hostile: host event connection")), InitEventRequest)
            e.sendall(F.init_event_ack() + self.after_evt_ack)
            self.evt_ready.set()
            c.settimeout(0.2)
            while not self.stop.is_set():
                ev = cp.next_event()
                if ev is NEED_DATA:
                    try:
                        data = c.recv(1 << 16)
                    except socket.timeout:
                        continue
                    if not data:
                        return
                    cp.receive_data(data)
                    continue
                if isinstance(ev, Command):
                    self.handlers.get(ev.code, Hostile.ok)(self, ev)
        except OSError:
            return
        except BaseException as exc:   # noqa: BLE001 - surfaced by close()
            self.errors.append(exc)

    # ---- replies
    def ok(self, cmd: Command) -> None:
        if cmd.code == OC.GetDeviceInfo:
            self.send(*F.data(cmd.code, cmd.transaction_id, INFO.to_bytes()))
        elif cmd.code == OC.GetObjectHandles:
            self.send(*F.data(cmd.code, cmd.transaction_id, encode_u32_array([])))
        self.send(F.response(RC.OK, cmd.transaction_id))

    def send(self, *bufs) -> None:
        assert self.cmd_sock is not None
        self.cmd_sock.sendall(b"".join(bytes(b) for b in bufs))

    def close(self) -> None:
        self.stop.set()
        for s in (self.cmd_sock, self.evt_sock, self.srv):
            if s is not None:
                try:
                    s.close()
                except OSError:
                    pass
        self.thread.join(5)

    def __enter__(self) -> "Hostile":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
        assert not self.errors, self.errors     # the script itself went as planned


def _client(h: Hostile, timeout_s: float = 2.0, **kw) -> PtpClient:
    return PtpClient(PtpIpTransport("127.0.0.1", h.port, timeout_s=timeout_s), timeout_s=timeout_s, **kw)


def _flood(h: Hostile, stop: threading.Event) -> threading.Thread:
    """DevicePropChanged events on the event connection as fast as the socket takes them."""
    def run():
        h.evt_ready.wait(10)
        burst = F.event(EC.DevicePropChanged, 0, (P.BatteryLevel,)) * 512
        try:
            while not stop.is_set():
                h.evt_sock.sendall(burst)
        except OSError:
            pass
    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t


# ------------------------------------------------------------------ 5. event flood
def test_event_flood_polls_are_bounded():
    stop = threading.Event()
    with Hostile() as h:
        client = _client(h, max_events_per_poll=100)
        t = _flood(h, stop)
        try:
            sizes = [len(client.poll_events(1.0)) for _ in range(20)]
        finally:
            stop.set()
            client.transport.close()
            t.join(5)
    assert max(sizes) == 100 and min(sizes) > 0     # every poll returns, none beyond the cap
    assert client.events_dropped == 0               # the rest waited on the wire: nothing lost


def test_event_flood_camera_queue_is_bounded_and_drops_are_counted():
    stop = threading.Event()
    with Hostile() as h:
        cam = PtpCamera.open(h.url, timeout_s=2)
        cam.client.max_events_per_poll = 50
        cam._events.limit = 200
        t = _flood(h, stop)
        try:
            known = set(cam.handles())
            with pytest.warns(RuntimeWarning, match="event flood: more than 200 events queued"):
                with pytest.raises(TransportTimeout, match="no new object"):
                    cam.wait_object(timeout_s=1.0, known_handles=known)
            assert len(cam._events) == 200 and cam.client.events_dropped > 0
            drained = cam.drain_events()
            assert len(drained) <= 200 + 50 and len(cam._events) == 0
        finally:
            stop.set()
            cam.close()
            t.join(5)


def test_events_on_the_command_connection_are_capped():
    def flood_then_ok(h: Hostile, cmd: Command) -> None:
        h.send(F.event(EC.DevicePropChanged, 0, (1,)) * 5000, F.response(RC.OK, cmd.transaction_id))

    with Hostile({OC.OpenSession: flood_then_ok}) as h:
        client = _client(h, max_queued_events=64)
        with pytest.warns(RuntimeWarning, match="event flood"):
            client.open_session()
        assert len(client.events) == 64 and client.events_dropped == 5000 - 64
        assert client.initiator.state is TxState.IDLE
        client.transport.close()


# ------------------------------------------------------------------ 6. a trickling camera
def test_trickle_trips_the_minimum_throughput():
    def trickle(h: Hostile, cmd: Command) -> None:
        payload = bytes(1000)
        wire = b"".join(bytes(b) for b in F.data(cmd.code, cmd.transaction_id, payload))
        for i in range(len(wire)):      # one byte every 50 ms: each read gets data in time
            if h.stop.wait(0.05):
                return
            try:
                h.send(wire[i:i + 1])
            except OSError:
                return

    with Hostile({OC.GetObject: trickle}) as h:
        client = _client(h, timeout_s=0.3, min_rate_bps=100)
        client.open_session()
        with pytest.raises(TransportTimeout, match=r"ptpip://127\.0\.0\.1:\d+: GetObject too slow: "
                                                   r"\d+ bytes in [\d.]+ s \(at least 100 B/s"):
            client.get_object(0x10001, lambda mv: None, max_size=1000)
        assert client.initiator.state is TxState.ERROR      # reopen, never limp on
        client.transport.close()


def test_fast_enough_transfer_passes_the_minimum_throughput():
    def chunks(h: Hostile, cmd: Command) -> None:
        wire = b"".join(bytes(b) for b in F.data(cmd.code, cmd.transaction_id, bytes(range(256)) * 40))
        for i in range(0, len(wire), 2000):
            h.send(wire[i:i + 2000])
        h.send(F.response(RC.OK, cmd.transaction_id))

    with Hostile({OC.GetObject: chunks}) as h:
        client = _client(h, timeout_s=2.0, min_rate_bps=1)
        client.open_session()
        out = bytearray()
        assert client.get_object(0x10001, out.extend, max_size=10240) == 10240
        assert bytes(out) == bytes(range(256)) * 40
        client.transport.close()


# ------------------------------------------------------------------ 8. handshake packets, typed properties
@pytest.mark.parametrize("packet", [F.probe_request(), F.init_command_request(b"G" * 16, "x"),
                                    F.init_event_request(1), F.init_event_ack(), F.cancel(1)],
                         ids=["probe", "init-command", "init-event", "init-event-ack", "cancel"])
def test_handshake_packet_on_the_command_connection(packet):
    def odd(h: Hostile, cmd: Command) -> None:
        h.send(packet)

    with Hostile({OC.GetObjectHandles: odd}) as h:
        cam = PtpCamera.open(h.url, timeout_s=2)
        with pytest.raises(PtpProtocolError, match=r"ptpip://127\.0\.0\.1:\d+: unexpected \w+ during "
                                                   r"GetObjectHandles"):
            cam.handles()
        cam.close()


def test_probe_request_on_the_event_connection_is_answered():
    with Hostile(after_evt_ack=F.probe_request() + F.event(EC.ObjectAdded, 0, (7,))) as h:
        client = _client(h)
        events = client.poll_events(2.0)
        assert [(e.code, e.params) for e in events] == [(EC.ObjectAdded, (7,))]
        h.evt_sock.settimeout(2)
        answer = PtpIpParser()
        answer.receive_data(h.evt_sock.recv(64))
        assert type(answer.next_event()).__name__ == "ProbeResponse"
        client.transport.close()


@pytest.mark.parametrize("vendor", ["generic", "nikon"])
@pytest.mark.parametrize("dtype, current, enum", [
    (DataType.STR, "1/125", ("1/125", "1/60")),
    (DataType.AUINT16, [1, 2], ([1, 2], [3, 4])),
])
def test_exposure_property_of_the_wrong_type(vendor, dtype, current, enum):
    cam = VirtualPtpCamera(vendor)
    for prop in (P.ExposureTime, 0xD100):
        if prop in cam.props:
            cam.props[prop] = DevicePropDesc(prop, dtype, 1, current, current, FORM_ENUM, (), enum)
    with serve(cam, "ptpip") as (url, _), PtpCamera.open(url) as c:
        with pytest.raises(PtpProtocolError, match=r"DevicePropDesc of ExposureTime \(0x(500D|D100)\) is typed "
                                                   f"{dtype.name}, expected an integer"):
            c.set_exposure(exposure_s=Fraction(1, 60))
        with pytest.raises(PtpProtocolError, match="expected an integer"):
            c.get_exposure()


def test_mode_property_of_the_wrong_type_at_open():
    cam = VirtualPtpCamera("generic")
    cam.props[P.ExposureProgramMode] = DevicePropDesc(P.ExposureProgramMode, DataType.STR, 1, "M", "P",
                                                      FORM_ENUM, (), ("M", "P"))
    with serve(cam, "ptpip") as (url, _):
        with pytest.raises(PtpProtocolError, match=r"ExposureProgramMode \(0x500E\) is typed STR"):
            PtpCamera.open(url)


# ------------------------------------------------------------------ 9. bytes behind the Init Ack
def test_event_in_the_same_segment_as_the_init_event_ack_is_kept():
    with Hostile(after_evt_ack=F.event(EC.ObjectAdded, 0, (0x10001,))) as h:
        client = _client(h)
        events = client.poll_events(2.0)
        assert [(e.code, e.params) for e in events] == [(EC.ObjectAdded, (0x10001,))]
        client.transport.close()


def test_bytes_behind_the_init_command_ack_reach_the_client():
    # a camera that answers early (here: an event packet on the command connection)
    with Hostile(after_cmd_ack=F.event(EC.StoreFull, 0, (1,))) as h:
        client = _client(h)
        client.open_session()
        assert [(e.code, e.params) for e in client.events] == [(EC.StoreFull, (1,))]
        client.transport.close()


def test_probe_keeps_events_that_arrive_meanwhile():
    cam = VirtualPtpCamera("generic")
    with serve(cam, "ptpip") as (url, _), PtpCamera.open(url) as c:
        cam.external_release()
        time.sleep(0.3)     # the event reaches the socket before the probe's answer (either way: kept)
        assert c.transport.probe() is True
        codes = [e.code for e in c.drain_events()]
        assert EC.ObjectAdded in codes


# ------------------------------------------------------------------ 10. a failing sink
def test_sink_write_error_resets_the_transaction():
    cam = VirtualPtpCamera("generic")
    h = cam.add_object(bytes(range(256)) * 400)
    for transport in ("memory", "usb", "ptpip"):
        with serve(cam, transport) as (url, backend), PtpCamera.open(url, usb_backend=backend) as c:
            class Full(io.RawIOBase):
                def write(self, b):
                    raise OSError(28, "No space left on device")

            with pytest.raises(OSError, match="No space left") as ei:
                c.download(h, Full(), chunk_size=50000)
            assert ei.value.errno == 28
            assert any("the session stays usable" in n for n in getattr(ei.value, "__notes__", []))
            assert c.client.initiator.state is TxState.IDLE, transport
            f = io.BytesIO()                        # the same connection goes on
            assert c.download(h, f) == len(cam.objects[h].data)
            assert f.getvalue() == cam.objects[h].data


def test_sink_error_then_link_loss_reports_the_write_error():
    def half(h: Hostile, cmd: Command) -> None:
        bufs = F.data(cmd.code, cmd.transaction_id, bytes(5000))
        wire = b"".join(bytes(b) for b in bufs)
        h.send(wire[:3000])
        h.cmd_sock.shutdown(socket.SHUT_RDWR)

    with Hostile({OC.GetObject: half}) as h:
        client = _client(h)
        client.open_session()

        def full(mv):
            raise OSError(28, "No space left on device")
        with pytest.raises(OSError, match="No space left"):
            client.get_object(0x10001, full, max_size=5000)
        assert client.initiator.state is TxState.ERROR      # the link is gone: reopen
        with pytest.raises(Exception, match="reopen"):
            client.open_session()
        client.transport.close()


def test_interrupt_mid_transaction_leaves_no_half_transaction():
    with Hostile({OC.GetObject: lambda h, cmd: h.send(*F.data(cmd.code, cmd.transaction_id, bytes(100)),
                                                       F.response(RC.OK, cmd.transaction_id))}) as h:
        client = _client(h)
        client.open_session()

        def stop(mv):
            raise KeyboardInterrupt
        with pytest.raises(KeyboardInterrupt):
            client.get_object(0x10001, stop, max_size=100)
        with pytest.raises(Exception, match="ERROR|reopen"):
            client.open_session()
        client.transport.close()


def test_remote_error_is_still_a_remote_error():
    # the sink path must not swallow ordinary non-OK answers
    with Hostile({OC.GetObject: lambda h, cmd: h.send(F.response(RC.InvalidObjectHandle, cmd.transaction_id))}) as h:
        client = _client(h)
        client.open_session()
        with pytest.raises(PtpRemoteError, match="InvalidObjectHandle"):
            client.get_object(0x10001, lambda mv: None, max_size=100)
        assert client.initiator.state is TxState.IDLE
        client.transport.close()


# ------------------------------------------------------------------ the virtual camera's knobs
@pytest.mark.parametrize("transport", ["memory", "usb", "ptpip"])
def test_event_flood_knob_is_drained_in_bounded_polls(transport):
    cam = VirtualPtpCamera("generic")
    with serve(cam, transport) as (url, backend), PtpCamera.open(url, usb_backend=backend) as c:
        c.client.max_events_per_poll = 64
        cam.faults.event_flood = 1000
        c.handles()
        got, deadline = 0, time.monotonic() + 30
        while got < 1000 and time.monotonic() < deadline:
            events = c.drain_events()
            assert len(events) <= 64
            got += sum(e.code == EC.DevicePropChanged and e.params == (P.BatteryLevel,) for e in events)
        assert got == 1000 and c.client.events_dropped == 0    # nothing lost: flow control
        assert cam.faults.event_flood == 0


def test_trickle_knob_trips_the_minimum_throughput():
    cam = VirtualPtpCamera("generic")
    with serve(cam, "ptpip") as (url, _):
        c = PtpCamera.open(url, timeout_s=0.5)
        c.client.min_rate_bps = 100
        cam.faults.trickle_s = 0.05   # 20 B/s
        try:
            with pytest.raises(TransportTimeout, match=r"GetObjectHandles too slow: \d+ bytes in"):
                c.handles()
        finally:
            cam.faults.trickle_s = 0.0
            c.close()
        with PtpCamera.open(url) as c2:        # a fresh connection works
            assert c2.handles() == []


def test_trickle_on_the_event_connection_cannot_stretch_a_poll():
    packet = F.event(EC.ObjectAdded, 0, (0x10001,))

    def trickle():
        h.evt_ready.wait(10)
        for i in range(len(packet)):
            if h.stop.wait(0.1):
                return
            h.evt_sock.sendall(packet[i:i + 1])

    with Hostile() as h:
        client = _client(h)
        t = threading.Thread(target=trickle, daemon=True)
        t.start()
        first = client.poll_events(0.3)     # the packet is not complete yet: the poll ends anyway
        events = list(first)
        deadline = time.monotonic() + 30
        while not events and time.monotonic() < deadline:
            events = client.poll_events(0.3)
        t.join(10)
        client.transport.close()
    assert first == [] and [(e.code, e.params) for e in events] == [(EC.ObjectAdded, (0x10001,))]


@pytest.mark.parametrize("transport", ["usb", "ptpip"])     # (memory hands the phase over in one piece)
def test_sink_error_with_too_much_left_cancels_and_reopens(transport):
    cam = VirtualPtpCamera("generic")
    size = 3 << 20                                  # several reads of 1 MiB at most
    h = cam.add_object(bytes(range(256)) * (size // 256))

    def full(mv):
        raise OSError(28, "No space left on device")

    with serve(cam, transport) as (url, backend):
        c = PtpCamera.open(url, usb_backend=backend)
        c.client.max_drain_bytes = 1000
        with pytest.raises(OSError, match="No space left") as ei:
            c.client.get_object(h, full, max_size=size)
        assert any("reopen the camera" in n for n in ei.value.__notes__)
        assert c.client.initiator.state is TxState.ERROR
        with pytest.raises(Exception, match="ERROR|reopen"):
            c.handles()
        c.close()
        with PtpCamera.open(url, usb_backend=backend) as c2:     # closed cleanly: reopenable
            f = io.BytesIO()
            assert c2.download(h, f) == size and f.getvalue() == cam.objects[h].data


def test_trickled_init_ack_is_a_timeout():
    srv = socket.create_server(("127.0.0.1", 0))
    port = srv.getsockname()[1]
    stop = threading.Event()

    def run():
        c, _ = srv.accept()
        p = PtpIpParser()
        while p.next_event() is NEED_DATA:
            p.receive_data(c.recv(4096))
        ack = F.init_command_ack(1, b"H" * 16, "slow camera")
        for i in range(len(ack)):
            if stop.wait(0.05):
                break
            try:
                c.sendall(ack[i:i + 1])
            except OSError:
                break
        c.close()

    t = threading.Thread(target=run, daemon=True)
    t.start()
    try:
        with pytest.raises(TransportTimeout, match=r"Init Command Ack not complete within 0.5 s \(\d+ bytes"):
            PtpIpTransport("127.0.0.1", port, timeout_s=0.5)
    finally:
        stop.set()
        t.join(5)
        srv.close()
