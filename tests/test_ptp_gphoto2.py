"""Interoperability of the virtual camera's PTP/IP server with an independent initiator:
libgphoto2 through the ``gphoto2`` command line (skipped when it is not installed;
tools/setup-system.sh installs it).

libgphoto2 addresses PTP/IP as ``ptpip:HOST:PORT[:EVENTPORT]`` and connects the event
connection to 15740 unless EVENTPORT is given, so the port is given twice. It sends its own
random GUID (kept in ~/.gphoto/settings) and its host name; it needs Init Command Ack with a
connection number, then Init Event Ack, then plain PIMA 15740 operations.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from fractions import Fraction

import exifread
import pytest
import rawpy

from sim.ptp_camera import VirtualPtpCamera, serve

pytestmark = pytest.mark.skipif(shutil.which("gphoto2") is None, reason="gphoto2 not installed")


def gp(port, *args, cwd, timeout=30):
    env = dict(os.environ, LANG="C", HOME=str(cwd))
    r = subprocess.run(["gphoto2", "--port", f"ptpip:127.0.0.1:{port}:{port}", *args], cwd=cwd,
                       capture_output=True, text=True, timeout=timeout, env=env)
    assert r.returncode == 0, r.stdout + r.stderr
    return r.stdout


@pytest.mark.parametrize("vendor", ["generic", "canon", "nikon"])
def test_gphoto2_against_virtual_camera(tmp_path, vendor):
    cam = VirtualPtpCamera(vendor, serial="GP0001")
    with serve(cam, "ptpip") as (url, _):
        port = int(url.rsplit(":", 1)[1])
        summary = gp(port, "--summary", cwd=tmp_path)
        assert "Serial Number: GP0001" in summary and cam.device_info().model in summary

        # capture with events, then download (libgphoto2 waits for ObjectAdded)
        out = gp(port, "--capture-image-and-download", "--filename", "cap.%C", cwd=tmp_path)
        assert "Saving file as" in out
        cap = next(p for p in tmp_path.iterdir() if p.name.startswith("cap."))
        with rawpy.imread(str(cap)) as raw:
            assert raw.raw_image_visible.size > 0
        if vendor == "generic":
            gp(port, "--set-config-index", "/main/other/500d=22", cwd=tmp_path)   # 1/30 s (333 units)
            assert "Current: 333" in gp(port, "--get-config", "/main/other/500d", cwd=tmp_path)
            assert cam.settings()["exposure_s"] == Fraction(1, 30)
            gp(port, "--set-config-value", "/main/capturesettings/f-number=f/5.6", cwd=tmp_path)
            assert "Current: f/5.6" in gp(port, "--get-config", "/main/capturesettings/f-number", cwd=tmp_path)

            gp(port, "--capture-image", cwd=tmp_path)
            listing = gp(port, "--list-files", cwd=tmp_path)
            assert "UNL_0002.DNG" in listing
            gp(port, "--get-file", "1", "--filename", "got.dng", cwd=tmp_path)
            data = (tmp_path / "got.dng").read_bytes()
            assert data == next(o.data for o in cam.objects.values() if o.info.filename == "UNL_0002.DNG")
            with open(tmp_path / "got.dng", "rb") as f:
                t = exifread.process_file(f, details=False)["EXIF ExposureTime"].values[0]
            assert Fraction(t.num, t.den) == Fraction(1, 30)
