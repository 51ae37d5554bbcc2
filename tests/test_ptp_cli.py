"""``unlight capture devices``, ``unlight capture shoot`` and ``unlight sim camera`` as a user
runs them (subprocesses, loopback only)."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
from fractions import Fraction

import exifread
import pytest
import rawpy

UNLIGHT = [sys.executable, "-m", "unlight_cli"]


def run(*args, timeout=60, cwd=None):
    return subprocess.run([*UNLIGHT, *args], capture_output=True, text=True, timeout=timeout, cwd=cwd)


def test_devices_json():
    r = run("capture", "devices", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["usb"] == [] or all("url" in d for d in out["usb"])


def test_devices_text_says_none_cleanly():
    r = run("capture", "devices")
    assert r.returncode == 0 and ("no USB PTP cameras found" in r.stdout or "usb://" in r.stdout
                                  or "cannot enumerate" in r.stdout)


@pytest.mark.parametrize("vendor", ["generic", "nikon"])
def test_shoot_against_sim_camera_over_ptpip(tmp_path, vendor):
    sim = subprocess.Popen([*UNLIGHT, "sim", "camera", "--ptpip", "127.0.0.1:0", "--vendor", vendor,
                            "--json", "--for-s", "60"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                           # started as a background job is: SIGINT ignored — Ctrl-C must still stop it
                           preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    try:
        info = json.loads(sim.stdout.readline())
        r = run("capture", "shoot", info["url"], "-o", str(tmp_path / "out"), "--exposure", "1/125",
                "--exposure", "1/30", "--exposure", "0.5", "--f-number", "8", "--iso", "100", "--json")
        assert r.returncode == 0, r.stderr
        summary = json.loads(r.stdout)
        assert [f["file"] for f in summary["frames"]] == ["0000_00.dng", "0000_01.dng", "0000_02.dng"]
        for f, t in zip(summary["frames"], [Fraction(1, 125), Fraction(1, 30), Fraction(1, 2)]):
            path = tmp_path / "out" / f["file"]
            with rawpy.imread(str(path)) as raw:
                assert raw.raw_image_visible.shape == (64, 96)
            with open(path, "rb") as fh:
                e = exifread.process_file(fh, details=False)["EXIF ExposureTime"].values[0]
            assert Fraction(e.num, e.den) == t
        # a second bracket goes to the next shot number
        r = run("capture", "shoot", info["url"], "-o", str(tmp_path / "out"), "--exposure", "1/60")
        assert r.returncode == 0, r.stderr
        assert (tmp_path / "out" / "0001_00.dng").exists() and "1 frame(s) written" in r.stdout
        sim.send_signal(signal.SIGINT)          # Ctrl-C: stops cleanly, exit 0
        assert sim.wait(timeout=10) == 0
    finally:
        if sim.poll() is None:
            sim.terminate()
            sim.wait(timeout=10)


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("args,match,status", [
    (["capture", "shoot", "camera1", "-o", "x"], "camera 'camera1': expected ptpip://HOST[:PORT]", 1),
    (["capture", "shoot", "virtual://nope", "-o", "x"], "no in-process camera of that name", 1),
    (["capture", "shoot", "ptpip://127.0.0.1:{port}", "-o", "x"], "cannot connect", 1),
    # a bad option value is a usage error: exit status 2
    (["capture", "shoot", "virtual://a", "-o", "x", "--exposure", "1/0"], "--exposure: exposure '1/0' divides by zero",
     2),
    (["capture", "shoot", "virtual://a", "-o", "x", "--f-number", "-8"], "--f-number: must be a finite number > 0", 2),
    (["capture", "shoot", "virtual://a", "-o", "x", "--iso", "0"], "--iso: must be a finite number > 0", 2),
    (["sim", "camera", "--ptpip", "10.0.0.1:15740"], "loopback only", 2),
    (["sim", "camera", "--ptpip", "nonsense"], "expected HOST:PORT", 2),
])
def test_errors_are_one_line(tmp_path, args, match, status):
    args = [a.format(port=_free_port()) for a in args]
    r = run(*args, cwd=tmp_path)
    assert r.returncode == status
    assert list(tmp_path.iterdir()) == []  # a failed command leaves nothing behind
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("unlight: error: ") and match in lines[0], r.stderr
