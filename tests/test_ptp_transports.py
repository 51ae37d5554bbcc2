"""Link-layer behaviour of each transport: USB class requests and device matching, the
PTP/IP handshake (GUID, friendly name, connection numbers, Init Fail, Probe), the in-memory
registry, DeviceInfoChanged."""

from __future__ import annotations

import socket

import pytest

from capture.camera import PtpCamera
from capture.errors import CameraUrlError, TransportError
from capture.ptp.ptpip import InitFail, PtpIpFraming, PtpIpParser
from capture.transport.memory import registered
from capture.transport.usb import UsbTransport, list_devices
from sim.ptp_camera import VirtualPtpCamera, serve
from sim.usb_backend import VirtualUsbBackend


def test_usb_class_requests():
    cam = VirtualPtpCamera("generic")
    be = VirtualUsbBackend(cam)
    with PtpCamera.open(list_devices(be)[0]["url"], usb_backend=be) as c:
        t = c.transport
        assert (t.ep_out.bEndpointAddress, t.ep_in.bEndpointAddress, t.ep_int.bEndpointAddress) == (0x01, 0x82, 0x83)
        assert t.device_status() == (0x2001, ())
        cam.faults.busy_burst = 1
        assert t.device_status()[0] == 0x2019
        cam.faults.busy_burst = 0
        t.cancel(5)
        c.handles()                        # still usable after a Cancel with nothing in flight
        t.reset()                          # Device Reset: the camera closes the session
        from capture.errors import PtpRemoteError
        with pytest.raises(PtpRemoteError, match="SessionNotOpen"):
            c.client.transact(0x1004, max_in=100)


def test_usb_device_matching_by_ids_and_serial():
    a, b = VirtualPtpCamera("canon", serial="AAA1"), VirtualPtpCamera("canon", serial="BBB2")
    be = VirtualUsbBackend(a, b)
    assert [d["serial"] for d in list_devices(be)] == ["AAA1", "BBB2"]
    with pytest.raises(TransportError, match="2 matching cameras: add the serial"):
        UsbTransport.find(0x04A9, 0x3199, backend=be)
    with PtpCamera.open("usb://04a9:3199/BBB2", usb_backend=be) as c:
        assert c.identity["serial"] == "BBB2"
    with pytest.raises(TransportError, match="no such USB PTP camera"):
        PtpCamera.open("usb://04a9:3199/CCC3", usb_backend=be)


def test_ptpip_handshake_guid_name_and_probe():
    cam = VirtualPtpCamera("nikon", serial="N0001", name="Virtual D700")
    with serve(cam, "ptpip") as (url, _), PtpCamera.open(url) as c:
        t = c.transport
        assert t.camera_guid == cam.guid and len(t.guid) == 16
        assert t.camera_name == "Virtual D700" and t.connection_number >= 1
        assert t.probe() is True
        assert c.identity["serial"] == "N0001"


def test_ptpip_event_connection_with_unknown_number_fails():
    cam = VirtualPtpCamera("generic")
    with serve(cam, "ptpip") as (url, _):
        port = int(url.rsplit(":", 1)[1])
        with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
            s.sendall(PtpIpFraming.init_event_request(999))
            p = PtpIpParser()
            p.receive_data(s.recv(64))
            assert isinstance(p.next_event(), InitFail)


def test_ptpip_refuses_nothing_listening():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(TransportError, match="cannot connect"):
        PtpCamera.open(f"ptpip://127.0.0.1:{port}", timeout_s=1)


def test_memory_registry():
    cam = VirtualPtpCamera("generic")
    with serve(cam, "memory", name="structure") as (url, _):
        assert url == "virtual://structure" and "structure" in registered()
        with PtpCamera.open(url) as c1, PtpCamera.open(url) as c2:   # two hosts, one camera
            assert c1.identity == c2.identity
    assert "structure" not in registered()
    with pytest.raises(CameraUrlError, match="no in-process camera"):
        PtpCamera.open(url)


@pytest.mark.parametrize("transport", ["memory", "usb", "ptpip"])
def test_device_info_changed_refreshes_identity(transport):
    cam = VirtualPtpCamera("generic")
    with serve(cam, transport) as (url, backend), PtpCamera.open(url, usb_backend=backend) as c:
        assert c.identity["device_version"] == "1.0-unlight"
        cam.update_firmware("2.0")
        import time
        deadline = time.monotonic() + 5
        while c.identity["device_version"] != "2.0" and time.monotonic() < deadline:
            events = c.drain_events()
        assert c.identity["device_version"] == "2.0"
        assert any(e.code == 0x4008 for e in events)
