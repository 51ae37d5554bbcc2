"""The full ``shoot`` flow against the virtual camera, over every transport (in-memory,
pyusb backend, PTP/IP on loopback) and every vendor personality; rawpy decodes what was
downloaded and its EXIF exposure is the one asked for."""

from __future__ import annotations

import hashlib
import io
from fractions import Fraction

import exifread
import pytest
import rawpy

from capture.camera import PtpCamera
from capture.shoot_cli import shoot
from sim.ptp_camera import VirtualPtpCamera, serve

TRANSPORTS = ("memory", "usb", "ptpip")
VENDORS = ("generic", "canon", "nikon")
BRACKET = [Fraction(1, 125), Fraction(1, 30), Fraction(1, 8)]


def _exif(path):
    with open(path, "rb") as f:
        tags = exifread.process_file(f, details=False)
    t = tags["EXIF ExposureTime"].values[0]
    return Fraction(t.num, t.den), float(tags["EXIF FNumber"].values[0]), int(str(tags["EXIF ISOSpeedRatings"]))


@pytest.mark.parametrize("transport", TRANSPORTS)
@pytest.mark.parametrize("vendor", VENDORS)
def test_shoot_bracket(tmp_path, transport, vendor):
    cam = VirtualPtpCamera(vendor)
    with serve(cam, transport) as (url, backend):
        out = tmp_path / "out"
        summary = shoot(url, out, BRACKET, f_number=5.6, iso=200, usb_backend=backend, timeout_s=10)
    assert summary["identity"]["vendor"] == vendor
    assert sorted(p.name for p in out.iterdir()) == ["0000_00.dng", "0000_01.dng", "0000_02.dng"]
    for frame, t in zip(summary["frames"], BRACKET):
        path = out / frame["file"]
        data = path.read_bytes()
        assert len(data) == frame["bytes"] == len(cam.objects[frame["handle"]].data)
        assert hashlib.sha256(data).hexdigest() == frame["sha256"]
        assert data == cam.objects[frame["handle"]].data
        with rawpy.imread(str(path)) as raw:
            assert raw.raw_image_visible.shape == (64, 96)
        assert _exif(path) == (t, 5.6, 200)
        assert frame["reported"] == {"exposure_s": f"{t.numerator}/{t.denominator}", "f_number": 5.6, "iso": 200}


@pytest.mark.parametrize("vendor", VENDORS)
def test_exposure_is_snapped_and_reported(vendor):
    cam = VirtualPtpCamera(vendor)
    with serve(cam, "memory") as (url, _), PtpCamera.open(url) as c:
        # 1/100.5 s, f/5.4, ISO 180 are not on any dial: the nearest allowed values are set
        e = c.set_exposure(exposure_s=Fraction(2, 201), f_number=5.4, iso=180)
        assert (e.exposure_s, e.f_number, e.iso) == (Fraction(1, 100), 5.6, 200)
        assert c.get_exposure() == e
        s = cam.settings()
        assert (s["exposure_s"], s["f_number"], s["iso"]) == (Fraction(1, 100), 5.6, 200)
        # beyond the dial: clamped to the end of the enumeration
        assert c.set_exposure(exposure_s=Fraction(1, 20000)).exposure_s in (Fraction(1, 8000), Fraction(1, 10000))
        assert c.set_exposure(exposure_s=Fraction(60)).exposure_s == 30


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_wait_object_matches_by_handle_and_resumes(transport):
    cam = VirtualPtpCamera("generic")
    old = cam.add_object(b"x" * 100, filename="IMG_0001.DNG")
    with serve(cam, transport) as (url, backend), PtpCamera.open(url, usb_backend=backend) as c:
        known = set(c.handles())
        assert known == {old}
        cam.external_release()                 # e.g. the shutter box fired this camera
        obj = c.wait_object(timeout_s=5, known_handles=known)
        assert obj.handle != old and obj.info.filename == "UNL_0001.DNG"
        data = cam.objects[obj.handle].data
        f = io.BytesIO()
        assert c.download(obj.handle, f, chunk_size=1000) == len(data)
        assert f.getvalue() == data
        g = io.BytesIO()
        progress = []
        assert c.download(obj.handle, g, offset=5000, chunk_size=512 - 12,   # 512-byte transfers: ZLPs on USB
                          progress=lambda d, n: progress.append(d)) == len(data)
        assert g.getvalue() == data[5000:] and progress[-1] == len(data)
        c.delete(obj.handle)
        assert obj.handle not in c.handles()
        assert c.camera_time() and len(c.camera_time()) == 15
        codes = {e.code for e in c.drain_events()}
        assert 0x4003 in codes          # ObjectRemoved


def test_thumb_and_storage_info():
    cam = VirtualPtpCamera("generic")
    h = cam.add_object(b"abc")
    with serve(cam, "memory") as (url, _), PtpCamera.open(url) as c:
        sid = c.client.get_storage_ids()
        info = c.client.get_storage_info(sid[0])
        assert info.description == "Virtual CF card" and info.max_capacity > 0
        from capture.errors import PtpRemoteError
        with pytest.raises(PtpRemoteError, match="NoThumbnailPresent"):
            c.client.get_thumb(h)
        with pytest.raises(PtpRemoteError, match="InvalidObjectHandle"):
            c.object_info(0xDEAD)


def test_canon_release_on_off_bodies(tmp_path):
    cam = VirtualPtpCamera("canon", canon_release_on_off=True)
    with serve(cam, "usb") as (url, backend):
        summary = shoot(url, tmp_path, [Fraction(1, 500)], usb_backend=backend, timeout_s=5)
    assert _exif(tmp_path / summary["frames"][0]["file"])[0] == Fraction(1, 500)
    assert ("0x9128", 0x2001) in cam.log and not any(op == "0x910f" for op, _ in cam.log)


@pytest.mark.slow
@pytest.mark.parametrize("vendor,role", [("canon", "structure"), ("nikon", "probe")])
def test_shoot_the_virtual_world(tmp_path, vendor, role, mitsuba_variant):
    """The virtual world's frames (a Mitsuba render through the sensor model) over PTP/IP."""
    from sim.world import VirtualWorld

    world = VirtualWorld("test", seed=1)
    cam = VirtualPtpCamera(vendor, world.frame_source(role))
    with serve(cam, "ptpip") as (url, _):
        summary = shoot(url, tmp_path, [Fraction(1, 1000), Fraction(1, 60)], f_number=8, iso=100, timeout_s=120)
    for f, t in zip(summary["frames"], [Fraction(1, 1000), Fraction(1, 60)]):
        assert _exif(tmp_path / f["file"]) == (t, 8.0, 100)
        with rawpy.imread(str(tmp_path / f["file"])) as raw:
            assert raw.raw_image_visible.size > 1000


def test_shoot_delete_and_next_shot(tmp_path):
    cam = VirtualPtpCamera("nikon")
    with serve(cam, "memory") as (url, _):
        shoot(url, tmp_path, [Fraction(1, 60)], delete=True)
        assert cam.objects == {}
        s2 = shoot(url, tmp_path, [Fraction(1, 60), Fraction(1, 30)])
    assert s2["shot"] == 1 and len(cam.objects) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["0000_00.dng", "0001_00.dng", "0001_01.dng"]
