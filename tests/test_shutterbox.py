"""The shutter box protocol (docs/shutterbox.md) through real wire bytes.

The same contract runs against every box implementation: the virtual box of sim/ on a pty,
and (tests/test_shutterbox_firmware.py adds it) the firmware's protocol core built for the
host. The client (capture/shutterbox.py) is exercised over ptys and pyserial's loop://.
"""

from __future__ import annotations

import os
import select
import shutil
import subprocess
import threading
import time
import tty
from pathlib import Path

import pytest
import serial
from hypothesis import given, settings
from hypothesis import strategies as st

from capture.shutterbox import (
    ShutterBox,
    ShutterBoxError,
    ShutterBoxProtocolError,
    ShutterBoxRemoteError,
    ShutterBoxTimeout,
    ShutterBoxVersionError,
    box_delta_us,
    channel_mask,
    encode_command,
    parse_reply,
)
from sim.shutterbox import BoxResponder, VirtualShutterBox

FIRMWARE_DIR = Path(__file__).resolve().parents[1] / "rigs" / "shutterbox"


# ---------------------------------------------------------------------------------------
# box implementations
# ---------------------------------------------------------------------------------------


class HostFirmware:
    """The firmware's protocol core built for the host, served on a pty."""

    def __init__(self, exe: Path, channels: int = 4):
        master, slave = os.openpty()
        tty.setraw(slave)
        self.proc = subprocess.Popen([str(exe), str(channels)], stdin=master, stdout=master,
                                     stderr=subprocess.DEVNULL)
        os.close(master)
        self._slave = slave
        self.path = os.ttyname(slave)

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        os.close(self._slave)


def build_host_firmware(out: Path) -> Path:
    if shutil.which("g++") is None or shutil.which("make") is None:
        pytest.skip("no host g++/make to build the firmware's protocol core")
    r = subprocess.run(["make", "-s", "-C", str(FIRMWARE_DIR), f"BUILD={out}", "host"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return out / "shutterbox-host"


@pytest.fixture(scope="module")
def host_firmware_exe(tmp_path_factory) -> Path:
    return build_host_firmware(tmp_path_factory.mktemp("sb-host"))


@pytest.fixture(params=["sim", "firmware"])
def box_path(request):
    """The device path of a box implementation (4 channels)."""
    if request.param == "sim":
        box = VirtualShutterBox(channels=4).start()
        yield box.path
        box.stop()
    else:
        fw = HostFirmware(request.getfixturevalue("host_firmware_exe"))
        yield fw.path
        fw.stop()


class Raw:
    """Raw bytes to and lines from a box (no client logic in between)."""

    def __init__(self, path: str):
        self.port = serial.serial_for_url(path, baudrate=115200, timeout=0.05)

    def send(self, data: bytes) -> None:
        self.port.write(data)
        self.port.flush()

    def lines(self, n: int, timeout_s: float = 2.0) -> list[str]:
        buf = b""
        out: list[str] = []
        deadline = time.monotonic() + timeout_s
        while len(out) < n and time.monotonic() < deadline:
            buf += self.port.read(256)
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                assert line.endswith(b"\r"), f"reply {line!r} not CR LF terminated"
                text = line[:-1].decode("ascii")
                if not text.startswith("#"):
                    out.append(text)
        return out

    def quiet(self, wait_s: float = 0.3) -> bytes:
        """Whatever non-comment bytes arrive within wait_s (expect none)."""
        time.sleep(wait_s)
        data = self.port.read(4096)
        return b"".join(ln for ln in data.splitlines(keepends=True) if not ln.startswith(b"#"))

    def close(self) -> None:
        self.port.close()


@pytest.fixture
def raw(box_path):
    r = Raw(box_path)
    yield r
    r.close()


# ---------------------------------------------------------------------------------------
# the wire contract, for every implementation
# ---------------------------------------------------------------------------------------

WIRE_CASES = [
    (b"HELLO\n", r"OK HELLO unlight-shutterbox 1 channels=4 clock=us fw="),
    (b"hello\r\n", r"OK HELLO unlight-shutterbox 1 channels=4"),
    (b"STATUS\n", "OK STATUS t="),
    (b"FOO\n", "ERR 1 unknown command"),
    (b"HEL\xffLO\n", "ERR 1 bad byte"),
    (b"HELLO\x01\n", "ERR 1 bad byte"),
    (b"HELLO X\n", "ERR 3"),
    (b"FIRE 1\n", "ERR 3"),
    (b"FIRE 1 2 3\n", "ERR 3"),
    (b"FIRE x 100\n", "ERR 3 not a number"),
    (b"FIRE 1 -5\n", "ERR 3 not a number"),
    (b"FIRE 4294967296 5\n", "ERR 3 not a number"),
    (b"FIRE 1 0\n", "ERR 3 hold_ms 1..10000"),
    (b"FIRE 1 10001\n", "ERR 3 hold_ms 1..10000"),
    (b"BULB 1 3600001\n", "ERR 3 duration_ms 1..3600000"),
    (b"FIRE 0 100\n", "ERR 4 bad mask"),
    (b"FIRE 16 100\n", "ERR 4 bad mask"),
    (b"A" * 65 + b"\n", "ERR 2 line too long"),
    (b"FIRE 1 5" + b" " * 200 + b"\n", "ERR 2 line too long"),
]


@pytest.mark.parametrize("data,expect", WIRE_CASES, ids=[repr(c[0][:20]) for c in WIRE_CASES])
def test_wire_replies(raw, data, expect):
    raw.send(data)
    lines = raw.lines(1)
    assert len(lines) == 1 and lines[0].startswith(expect), lines
    assert raw.quiet(0.1) == b""  # exactly one reply


def test_wire_64_bytes_is_not_too_long(raw):
    raw.send(b"HELLO" + b" " * 59 + b"\n")  # 64 bytes: the longest legal line
    assert raw.lines(1)[0].startswith("OK HELLO")


def test_wire_empty_lines_get_no_reply_and_resync(raw):
    raw.send(b"\n   \n\r\n")
    assert raw.quiet() == b""
    raw.send(b"FIR")          # a partial line (noise) ...
    raw.send(b"\n")           # ... ended by the host's resync LF
    raw.send(b"HELLO\n")
    lines = raw.lines(2)
    assert lines[0].startswith("ERR 1") and lines[1].startswith("OK HELLO")


def test_wire_byte_by_byte_and_hex_mask(raw):
    for b in b"FIRE 0x3 5\n":
        raw.send(bytes([b]))
    line = raw.lines(1)[0]
    parts = line.split()
    assert parts[:4] == ["OK", "FIRE", "3", "5"]
    stamps = dict(p.split("=") for p in parts[4:])
    assert set(stamps) == {"ch0", "ch1"} and stamps["ch0"] == stamps["ch1"]


def test_wire_overlong_sequence(box_path):
    r = Raw(box_path)
    try:
        r.send(b"X" * 1000 + b"\nHELLO\n")
        lines = r.lines(2)
        assert lines[0] == "ERR 2 line too long" and lines[1].startswith("OK HELLO"), lines
        assert r.quiet(0.1) == b""
    finally:
        r.close()


# ---------------------------------------------------------------------------------------
# the client against every implementation
# ---------------------------------------------------------------------------------------


def test_client_hello_fire_status(box_path):
    with ShutterBox.open(box_path) as box:
        assert box.info.version == 1 and box.info.channels == 4
        s0 = box.status()
        f = box.fire([0, 1], hold_ms=200)
        assert f.mask == 3 and set(f.box_us) == {0, 1}
        assert f.skew_us == 0  # one port write (firmware) / one clock read (sim)
        assert f.host_send_ns <= f.host_reply_ns
        st1 = box.status()
        assert st1.active_mask == 3 and st1.fires == s0.fires + 1
        # box clock advances like the host's (both µs), within scheduling slop
        dt_box = box_delta_us(s0.t_us, st1.t_us)
        dt_host = (st1.host_reply_ns - s0.host_send_ns) / 1000
        assert 0 < dt_box <= dt_host + 1000
        with pytest.raises(ShutterBoxRemoteError, match=r"ERR 5 busy ch0") as ei:
            box.fire([0], hold_ms=5)
        assert ei.value.code == 5
        box.fire([2], hold_ms=5)  # another channel is free
        time.sleep(0.3)
        assert box.status().active_mask == 0  # released after the hold
        b = box.bulb([3], duration_ms=60_000)
        assert box.status().active_mask == 8
        box.release()
        assert box.status().active_mask == 0 and b.hold_ms == 60_000


def test_client_refuses_channels_the_box_lacks(box_path):
    with ShutterBox.open(box_path) as box:
        with pytest.raises(ShutterBoxError, match="channels the box does not have"):
            box.fire([5])
        with pytest.raises(ShutterBoxError, match="out of range"):
            box.fire([0], hold_ms=0)


# ---------------------------------------------------------------------------------------
# the client's own failure modes
# ---------------------------------------------------------------------------------------


def test_client_no_answer():
    box = VirtualShutterBox().start()
    try:
        box.mute = True
        t0 = time.monotonic()
        with pytest.raises(ShutterBoxTimeout, match=r"no answer to HELLO within 0\.5 s"):
            ShutterBox.open(box.path, open_timeout_s=0.5)
        assert time.monotonic() - t0 < 2.0
        box.mute = False
        c = ShutterBox.open(box.path, timeout_s=0.3)
        box.mute = True
        with pytest.raises(ShutterBoxTimeout, match=r"no answer to FIRE within 0\.3 s"):
            c.fire([0])
        box.mute = False
        c.close()
    finally:
        box.stop()


def test_client_skips_late_reply_of_a_timed_out_command():
    box = VirtualShutterBox().start()
    try:
        c = ShutterBox.open(box.path, timeout_s=0.2)
        box.reply_delay_s = 0.35
        with pytest.raises(ShutterBoxTimeout):
            c.fire([0], hold_ms=1)
        box.reply_delay_s = 0.0
        time.sleep(0.3)
        st_ = c.status()  # the late "OK FIRE" is discarded, not taken for this answer
        assert st_.fires == 1
        c.close()
    finally:
        box.stop()


def test_client_loop_url_is_not_a_box():
    # loop:// echoes what we send: "HELLO" comes back, which is no reply at all
    with pytest.raises(ShutterBoxProtocolError, match="not a shutter-box reply: 'HELLO'"):
        ShutterBox.open("loop://", open_timeout_s=0.3)


def test_client_cannot_open():
    with pytest.raises(ShutterBoxError, match=r"shutter box /nonexistent/tty: cannot open"):
        ShutterBox.open("/nonexistent/tty")


class ScriptedPeer:
    """A pty whose far side answers every line with the next scripted reply."""

    def __init__(self, replies: list[bytes]):
        self.master, slave = os.openpty()
        tty.setraw(slave)
        self._slave = slave
        self.path = os.ttyname(slave)
        self.replies = list(replies)
        self._stop = threading.Event()
        self.t = threading.Thread(target=self._run, daemon=True)
        self.t.start()

    def _run(self):
        buf = b""
        while not self._stop.is_set():
            r, _, _ = select.select([self.master], [], [], 0.02)
            if not r:
                continue
            try:
                buf += os.read(self.master, 1024)
            except OSError:
                continue
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                if line.strip() and self.replies:
                    os.write(self.master, self.replies.pop(0))

    def stop(self):
        self._stop.set()
        self.t.join()
        os.close(self.master)
        os.close(self._slave)


@pytest.mark.parametrize("reply,exc,match", [
    (b"OK HELLO unlight-shutterbox 2 channels=4 clock=us\r\n", ShutterBoxVersionError,
     "speaks shutter-box protocol 2, this unlight speaks 1"),
    (b"OK HELLO acme-trigger 1 channels=4\r\n", ShutterBoxProtocolError, "not an unlight shutter box"),
    (b"OK HELLO unlight-shutterbox 1\r\n", ShutterBoxProtocolError, "lacks channels="),
    (b"OK HELLO unlight-shutterbox\r\n", ShutterBoxProtocolError, "no protocol version"),
    (b"ERR 1 unknown command\r\n", ShutterBoxRemoteError, "refused HELLO: ERR 1"),
    (b"\xff\xfe\r\n", ShutterBoxProtocolError, "not ASCII"),
    (b"BANANA\r\n", ShutterBoxProtocolError, "not a shutter-box reply"),
])
def test_client_hello_errors(reply, exc, match):
    peer = ScriptedPeer([b"# booting\r\n" + reply])
    try:
        with pytest.raises(exc, match=match):
            ShutterBox.open(peer.path, open_timeout_s=0.5)
    finally:
        peer.stop()


def test_client_fire_reply_missing_channel_is_protocol_error():
    peer = ScriptedPeer([b"OK HELLO unlight-shutterbox 1 channels=4\r\n",
                         b"OK FIRE 3 100 ch0=5\r\n"])
    try:
        with ShutterBox.open(peer.path) as box:
            with pytest.raises(ShutterBoxProtocolError, match="lacks ch1="):
                box.fire([0, 1])
    finally:
        peer.stop()


# ---------------------------------------------------------------------------------------
# sans-IO pieces
# ---------------------------------------------------------------------------------------


def test_encode_and_parse():
    assert encode_command("FIRE", 3, 100) == b"FIRE 3 100\n"
    assert channel_mask([0, 2]) == 5 and channel_mask(8) == 8
    with pytest.raises(ShutterBoxError):
        channel_mask([])
    r = parse_reply(b"OK FIRE 3 100 ch0=1 ch1=2\r\n")
    assert r.ok and r.verb == "FIRE" and r.args == ("3", "100") and r.fields == {"ch0": "1", "ch1": "2"}
    e = parse_reply("ERR 5 busy ch1")
    assert not e.ok and e.code == 5 and e.message == "busy ch1"
    assert box_delta_us(2**32 - 10, 5) == 15 and box_delta_us(5, 2**32 - 10) == -15


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=300))
def test_responder_fuzz_one_reply_per_line_and_recovers(data):
    """Arbitrary bytes: at most one reply per LF, every reply a valid OK/ERR line, and a
    HELLO after a resync LF always works."""
    fired = []
    r = BoxResponder(channels=4, clock_us=lambda: 1234)
    out, f = r.receive(data)
    fired += f
    lines = out.split(b"\r\n")
    assert lines[-1] == b""
    assert len(lines) - 1 <= data.count(b"\n")
    for line in lines[:-1]:
        rep = parse_reply(line)
        assert rep.ok or 1 <= rep.code <= 5
    out2, _ = r.receive(b"\nHELLO\n")
    assert out2.split(b"\r\n")[-2].startswith(b"OK HELLO unlight-shutterbox 1")


@settings(max_examples=100, deadline=None)
@given(st.binary(max_size=200))
def test_parse_reply_fuzz(data):
    try:
        parse_reply(data)
    except ShutterBoxProtocolError:
        pass


def test_virtual_box_releases_wired_cameras():
    class Recorder:  # the camera side of the release jack: records presses
        def __init__(self):
            self.presses = []

        def external_release(self):
            self.presses.append(time.monotonic_ns())

    a, b, c = Recorder(), Recorder(), Recorder()
    box = VirtualShutterBox(channels=4).start()
    box.wire(0, a)
    box.wire(1, b)
    box.wire(2, c)
    try:
        with ShutterBox.open(box.path) as client:
            client.fire([0, 1], hold_ms=5)
            deadline = time.monotonic() + 2
            while (not a.presses or not b.presses) and time.monotonic() < deadline:
                time.sleep(0.01)
        assert len(a.presses) == 1 and len(b.presses) == 1 and c.presses == []
        assert abs(a.presses[0] - b.presses[0]) < 50_000_000
        assert box.fired[0].mask == 3
    finally:
        box.stop()


def test_cli_sim_shutterbox_serves_until_terminated():
    import json
    import signal
    import sys

    proc = subprocess.Popen([sys.executable, "-m", "unlight_cli", "sim", "shutterbox", "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=Path(__file__).resolve().parents[1],
                            # as a background job: SIGINT ignored — Ctrl-C must still stop it
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    try:
        path = json.loads(proc.stdout.readline())["path"]
        assert path.startswith("/dev/")
        with ShutterBox.open(path) as box:
            box.fire([1], hold_ms=3)
        fire = json.loads(proc.stdout.readline())
        assert fire["verb"] == "FIRE" and fire["mask"] == 2 and "1" in fire["box_us"]
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_find_shutterboxes_probes_only_what_answers():
    from capture.shutterbox import find_shutterboxes

    box = VirtualShutterBox(channels=3).start()
    try:
        found = find_shutterboxes([box.path, "loop://", "/nonexistent/tty"], open_timeout_s=0.3)
        assert [(p, i.channels) for p, i in found] == [(box.path, 3)]
    finally:
        box.stop()


def test_wire_random_garbage_never_confuses_the_box(box_path):
    """Random bytes (seeded): at most one reply per LF, every reply a valid line, and the
    box answers HELLO after a resync LF — for the firmware's C++ parser too."""
    import numpy as np

    rng = np.random.default_rng(1234)
    r = Raw(box_path)
    try:
        for _ in range(25):
            n = int(rng.integers(0, 200))
            data = bytes(rng.integers(0, 256, n, dtype=np.uint8))
            if rng.random() < 0.5:  # sprinkle newlines so short garbage lines happen
                data = data.replace(bytes([int(rng.integers(0, 256))]), b"\n")
            r.send(data + b"\nHELLO\n")
            want = data.count(b"\n") + 2
            lines = []
            deadline = time.monotonic() + 3
            while time.monotonic() < deadline and not (lines and lines[-1].startswith("OK HELLO")):
                lines += r.lines(1, timeout_s=0.5)
            assert lines and lines[-1].startswith("OK HELLO unlight-shutterbox 1"), lines
            assert len(lines) <= want
            for line in lines:
                rep = parse_reply(line)
                assert rep.ok or 1 <= rep.code <= 5
    finally:
        r.close()
