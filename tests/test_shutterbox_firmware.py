"""The shutter-box firmware (rigs/shutterbox/) compiles for the ATmega328P and fits it.

Its protocol core is also run against the client on a pty in tests/test_shutterbox.py (the
``firmware`` parameter): that is where its behaviour is checked. Here: the AVR build itself,
with -Wall -Wextra -Werror, when avr-g++ is on the PATH (Debian: gcc-avr avr-libc).
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

FIRMWARE_DIR = Path(__file__).resolve().parents[1] / "rigs" / "shutterbox"

needs_avr = pytest.mark.skipif(shutil.which("avr-g++") is None or shutil.which("make") is None,
                               reason="avr-g++ not installed (apt-get install gcc-avr avr-libc)")


@needs_avr
@pytest.mark.parametrize("channels", [4, 1])
def test_firmware_compiles_for_atmega328p(tmp_path, channels):
    r = subprocess.run(["make", "-s", "-C", str(FIRMWARE_DIR), f"BUILD={tmp_path}",
                        f"CHANNELS={channels}"], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    hexfile = tmp_path / "shutterbox.hex"
    lines = hexfile.read_text().splitlines()
    assert lines and all(ln.startswith(":") for ln in lines) and lines[-1] == ":00000001FF"
    size = subprocess.run(["avr-size", str(tmp_path / "shutterbox.elf")], capture_output=True,
                          text=True, check=True).stdout.splitlines()[1].split()
    text, data, bss = (int(v) for v in size[:3])
    assert text + data < 32 * 1024 - 2 * 1024   # flash, leaving the 2 KiB bootloader
    assert data + bss < 2 * 1024 - 512         # RAM, leaving room for the stack


@needs_avr
def test_firmware_rejects_impossible_channel_count(tmp_path):
    r = subprocess.run(["make", "-s", "-C", str(FIRMWARE_DIR), f"BUILD={tmp_path}", "CHANNELS=6"],
                       capture_output=True, text=True)
    assert r.returncode != 0 and re.search(r"drives 1-4 channels", r.stderr)
