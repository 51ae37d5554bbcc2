"""Every fault knob of the virtual camera, over the real transports: nothing is ever written
half, nothing outside the target folder, and each failure is the typed error it should be."""

from __future__ import annotations

import io
import os
from fractions import Fraction

import pytest

from capture.camera import PtpCamera
from capture.errors import (DeviceBusyError, DisconnectedError, PtpProtocolError, StoreFullError,
                            TransportTimeout)
from capture.shoot_cli import shoot
from rigs.atomic import atomic_open
from sim.ptp_camera import VirtualPtpCamera, serve

TRANSPORTS = ("memory", "usb", "ptpip")


def _tree(root):
    return sorted(os.path.relpath(os.path.join(d, f), root) for d, _, fs in os.walk(root) for f in fs)


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_device_busy_burst_is_retried(tmp_path, transport):
    cam = VirtualPtpCamera("generic")
    with serve(cam, transport) as (url, backend), PtpCamera.open(url, usb_backend=backend) as c:
        cam.faults.busy_burst = 4
        e = c.set_exposure(exposure_s=Fraction(1, 60))
        assert e.exposure_s == Fraction(1, 60)
        assert c.client.busy_retries == 4
        assert [code for _, code in cam.log].count(0x2019) == 4


def test_device_busy_past_deadline_raises():
    cam = VirtualPtpCamera("generic")
    with serve(cam, "memory") as (url, _), PtpCamera.open(url) as c:
        c.client.busy_deadline_s = 0.2
        cam.faults.busy_burst = 10 ** 6
        with pytest.raises(DeviceBusyError, match="DeviceBusy") as ei:
            c.handles()
        assert ei.value.code == 0x2019


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_slow_responses_within_timeout(transport):
    cam = VirtualPtpCamera("nikon")
    cam.faults.slow_response_s = 0.02
    with serve(cam, transport) as (url, backend), PtpCamera.open(url, usb_backend=backend) as c:
        assert c.set_exposure(iso=400).iso == 400


def test_slow_response_past_timeout_is_a_timeout():
    cam = VirtualPtpCamera("generic")
    with serve(cam, "ptpip") as (url, _):
        c = PtpCamera.open(url, timeout_s=0.3)
        cam.faults.slow_response_s = 1.0
        try:
            with pytest.raises(TransportTimeout, match="no data within 0.3 s"):
                c.handles()
            with pytest.raises(Exception, match="ERROR|reopen"):
                c.handles()                   # the session is not trusted after that
        finally:
            cam.faults.slow_response_s = 0.0
            c.close()


@pytest.mark.parametrize("transport", TRANSPORTS)
@pytest.mark.parametrize("vendor", ("generic", "canon"))
def test_disconnect_mid_transfer_resumes(tmp_path, transport, vendor):
    cam = VirtualPtpCamera(vendor)
    cam.faults.disconnect_at_byte = 5000
    out = tmp_path / "out"
    with serve(cam, transport) as (url, backend):
        summary = shoot(url, out, [Fraction(1, 250)], usb_backend=backend, timeout_s=10)
    frame = summary["frames"][0]
    assert (out / frame["file"]).read_bytes() == cam.objects[frame["handle"]].data
    assert cam.faults.disconnect_at_byte is None          # it fired
    assert _tree(tmp_path) == ["out/0000_00.dng"]


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_disconnect_reports_bytes_received(tmp_path, transport):
    cam = VirtualPtpCamera("generic")
    h = cam.add_object(bytes(range(256)) * 100)
    with serve(cam, transport) as (url, backend):
        c = PtpCamera.open(url, usb_backend=backend)
        cam.faults.disconnect_at_byte = 3000
        with pytest.raises(DisconnectedError) as ei, atomic_open(tmp_path / "x.dng") as f:
            c.download(h, f, chunk_size=10000)
        c.close()
        assert ei.value.received == 3000 and ei.value.expected == 10000
        assert _tree(tmp_path) == []                       # nothing written half
        with PtpCamera.open(url, usb_backend=backend) as c2:
            f = io.BytesIO()
            c2.download(h, f, offset=3000)
            assert f.getvalue() == cam.objects[h].data[3000:]


@pytest.mark.parametrize("transport", TRANSPORTS)
@pytest.mark.parametrize("vendor", ("generic", "canon", "nikon"))
def test_store_full(tmp_path, transport, vendor):
    cam = VirtualPtpCamera(vendor)
    cam.faults.store_full = True
    with serve(cam, transport) as (url, backend):
        with pytest.raises(StoreFullError, match="StoreFull"):
            shoot(url, tmp_path / "out", [Fraction(1, 60)], usb_backend=backend, timeout_s=5)
    assert _tree(tmp_path) == []


def test_store_full_event_while_waiting():
    cam = VirtualPtpCamera("generic")
    with serve(cam, "memory") as (url, _), PtpCamera.open(url) as c:
        cam.faults.store_full = True
        cam.external_release()
        with pytest.raises(StoreFullError, match="storage is full"):
            c.wait_object(timeout_s=2, known_handles=set(c.handles()))


@pytest.mark.parametrize("transport", TRANSPORTS)
@pytest.mark.parametrize("kind", ("huge", "short"))
def test_corrupt_length_field(tmp_path, transport, kind):
    cam = VirtualPtpCamera("generic")
    h = cam.add_object(b"\x01" * 20000)
    with serve(cam, transport) as (url, backend):
        c = PtpCamera.open(url, usb_backend=backend)
        size = c.object_info(h).compressed_size
        cam.faults.corrupt_length = kind
        with pytest.raises(PtpProtocolError, match="exceeds|shorter|overran|ended after|length"):
            with atomic_open(tmp_path / "x.dng") as f:
                c.download(h, f, size=size)
        c.close()
        # the whole shoot: corrupt GetDeviceInfo → protocol error, nothing written
        cam.faults.corrupt_length = kind
        with pytest.raises(PtpProtocolError):
            shoot(url, tmp_path / "out", [Fraction(1, 60)], usb_backend=backend, timeout_s=5)
    assert [p for p in _tree(tmp_path) if not p.startswith("out/")] == [] and _tree(tmp_path / "out") == []


@pytest.mark.parametrize("transport", TRANSPORTS)
@pytest.mark.parametrize("name", ["../../x", "/etc/passwd", "a\0b.dng", "..\\..\\evil.DNG", "CON", ""])
def test_hostile_filename_never_used(tmp_path, transport, name):
    cam = VirtualPtpCamera("canon" if transport == "usb" else "generic")
    cam.faults.hostile_filename = name
    target = tmp_path / "a" / "b" / "out"
    with serve(cam, transport) as (url, backend):
        summary = shoot(url, target, [Fraction(1, 60), Fraction(1, 15)], usb_backend=backend, timeout_s=5)
    assert _tree(tmp_path) == ["a/b/out/0000_00.dng", "a/b/out/0000_01.dng"]
    assert summary["frames"][0]["camera_filename"] == repr(name)


# ------------------------------------------------------------------ a hostile responder
from hypothesis import HealthCheck, given, settings, strategies as st  # noqa: E402

from capture.errors import PtpRemoteError, TransportError  # noqa: E402
from capture.ptp.client import PtpClient  # noqa: E402
from capture.ptp.session import UsbFraming  # noqa: E402
from capture.transport.memory import MemoryTransport, register_responder, unregister_responder  # noqa: E402


class _Garbage:
    """A 'camera' that answers anything with the given bytes, then silence."""

    def __init__(self, pieces):
        self.pieces = list(pieces)

    def host_write(self, buffers):
        pass

    def host_read(self, timeout_s):
        if not self.pieces:
            raise TransportTimeout("garbage camera: silent")
        return self.pieces.pop(0)

    def host_read_event(self, timeout_s):
        return self.pieces.pop(0) if self.pieces else None

    def close(self):
        pass


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.binary(max_size=64), max_size=6), st.booleans())
def test_client_against_garbage_never_hangs(pieces, plausible):
    if plausible:   # a valid-looking header first, then garbage
        pieces = [UsbFraming.data(0x1001, 0, b"")[0]] + pieces
    register_responder("garbage", lambda: _Garbage(pieces))
    try:
        client = PtpClient(MemoryTransport("garbage"), timeout_s=0.01, busy_deadline_s=0.05)
        try:
            client.get_device_info()
        except (PtpRemoteError, TransportError):   # PtpProtocolError is a PtpRemoteError
            pass
        try:
            client.poll_events(0.0)
        except (PtpRemoteError, TransportError):
            pass
    finally:
        unregister_responder("garbage")
