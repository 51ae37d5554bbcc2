"""Issue 17, the "box" slice: a hostile camera or shutter box, a full disk — each ends in one
line (or the right behaviour), the session stays resumable, nothing half-written is left.

Everything runs through the real interfaces: the virtual PTP camera over PTP/IP on loopback
(``capture shoot`` through ``unlight_cli.main`` or a subprocess), ``capture run --simulate`` /
``capture resume`` in subprocesses, the session runner on the simulated rig, the virtual
shutter box on a real pty. A full disk is a real file-size limit (``RLIMIT_FSIZE`` →
``EFBIG`` in a subprocess) and a free-space margin set above the disk's free space.
"""

from __future__ import annotations

import json
import resource
import shutil
import struct
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest

import unlight_cli
from capture.links import CameraFailedError
from capture.options import RunOptions
from capture.resume import verify_session
from capture.runner import SessionRunner
from capture.shutterbox import ShutterBox, ShutterBoxTimeout
from rigs.model import parse_rig
from rigs.session import FrameStatus, load_session
from sim.ptp_camera import VirtualPtpCamera, serve
from sim.rig import SimHooks, SimulatedRig
from sim.shutterbox import VirtualShutterBox

ROOT = Path(__file__).resolve().parents[1]
MiB = 1 << 20


def shoot(url, out, *extra):
    return unlight_cli.main(["capture", "shoot", url, "-o", str(out), "--exposure", "1/125",
                             "--timeout", "10", "--json", *map(str, extra)])


def one_error_line(err: str) -> str:
    """The one error line (``--json`` sends the progress log to stderr too)."""
    errs = [ln for ln in err.splitlines() if ln.startswith("unlight: error: ")]
    assert len(errs) == 1 and "Traceback" not in err, err
    return errs[0]


def memory_rig(tmp_path: Path) -> Path:
    text = (ROOT / "rigs" / "virtual.toml").read_text()
    p = tmp_path / "rig.toml"
    p.write_text(text.replace('transport = "usb"', 'transport = "memory"'))
    return p


def unlight(*args, limit_bytes=None, timeout=120):
    def limit():  # a real file-size limit: writes past it fail with EFBIG (SIGXFSZ is ignored)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))

    return subprocess.run([sys.executable, "-m", "unlight_cli", *map(str, args)], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout,
                          preexec_fn=limit if limit_bytes else None)


def run_args(rig, out, *extra):
    return ["capture", "run", "--rig", rig, "--out", out, "--simulate", "--seed", 3,
            "--quality", "test", "--shots", 1, "--hold-ms", 5, "--quiet", *extra]


def content(session_dir):
    return {f.file: f.sha256 for f in load_session(session_dir).saved()}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    d = tmp_path_factory.mktemp("ref")
    rig = memory_rig(d)
    r = unlight(*run_args(rig, d / "S"))
    assert r.returncode == 0, r.stderr
    return rig, content(d / "S")


def assert_resumes_to_reference(session_dir, reference):
    r = unlight("capture", "resume", session_dir, "--hold-ms", 5, "--quiet")
    assert r.returncode == 0, r.stderr
    st = load_session(session_dir)
    assert st.complete and verify_session(session_dir, st) == []
    assert content(session_dir) == reference[1]
    assert not list(Path(session_dir).rglob("*.part"))


# ---------------------------------------------------------------------------------------
# (7) size "unknown", a size cap, free space, ENOSPC/EFBIG
# ---------------------------------------------------------------------------------------


def test_unknown_size_object_stops_at_the_cap(tmp_path, capsys):
    cam = VirtualPtpCamera("generic")
    # ObjectInfo says "unknown" and the camera answers every chunk in full: it would send 4 GiB
    cam.faults.object_size, cam.faults.object_bytes = 0xFFFFFFFF, 64 * MiB
    with serve(cam, "ptpip") as (url, _):
        assert shoot(url, tmp_path / "out", "--max-object-mb", 4) == 1
    line = one_error_line(capsys.readouterr().err)
    assert "of unknown size sent more than the 4194304 bytes" in line
    assert list((tmp_path / "out").iterdir()) == []


def test_unknown_size_object_ending_in_a_short_chunk_is_kept(tmp_path, capsys):
    cam = VirtualPtpCamera("generic")
    cam.faults.object_size = 0xFFFFFFFF          # a real frame, its size not announced
    with serve(cam, "ptpip") as (url, _):
        assert shoot(url, tmp_path / "out") == 0
    summary = json.loads(capsys.readouterr().out)
    (frame,) = summary["frames"]
    data = (tmp_path / "out" / frame["file"]).read_bytes()
    assert data == cam.objects[frame["handle"]].data and len(data) > 1000


def test_object_announcing_more_than_the_cap_is_refused_before_download(tmp_path, capsys):
    cam = VirtualPtpCamera("generic")
    cam.faults.object_size = 3 << 30
    with serve(cam, "ptpip") as (url, _):
        assert shoot(url, tmp_path / "out") == 1
    line = one_error_line(capsys.readouterr().err)
    assert f"announces {3 << 30} bytes, more than the {2 << 30} accepted (--max-object-mb)" in line
    assert list((tmp_path / "out").iterdir()) == []


def test_free_space_margin_above_the_free_space_refuses_the_download(tmp_path, capsys):
    free_mb = shutil.disk_usage(tmp_path).free / MiB
    cam = VirtualPtpCamera("generic")
    with serve(cam, "ptpip") as (url, _):
        assert shoot(url, tmp_path / "out", "--min-free-mb", int(free_mb + 1024)) == 1
    line = one_error_line(capsys.readouterr().err)
    assert "free; the download needs" in line and "(--min-free-mb)" in line
    assert list((tmp_path / "out").iterdir()) == []


@pytest.mark.parametrize("bad", ["-1", "nan", "0"])
def test_size_options_are_usage_errors(tmp_path, capsys, bad):
    opt = "--max-object-mb" if bad == "0" else "--min-free-mb"
    assert unlight_cli.main(["capture", "shoot", "virtual://none", "-o", str(tmp_path / "o"),
                             opt, bad]) == 2
    assert opt in one_error_line(capsys.readouterr().err)


def test_shoot_file_size_limit_is_one_line_and_leaves_nothing(tmp_path):
    cam = VirtualPtpCamera("generic")
    with serve(cam, "ptpip") as (url, _):
        r = unlight("capture", "shoot", url, "-o", tmp_path / "out", "--exposure", "1/125",
                    "--json", limit_bytes=4096)
    assert r.returncode == 1, r.stderr
    line = one_error_line(r.stderr)
    assert "File too large" in line and "EFBIG" in line and "partial download was removed" in line
    assert list((tmp_path / "out").iterdir()) == []


def test_run_hitting_a_file_size_limit_stops_resumable(tmp_path, reference):
    # 14000 bytes: the journal (~8 kB here) and the structure camera's frames (6880 B) fit, the probe's
    # frames (14560 B) do not — a disk that fills in the middle of a frame
    S = tmp_path / "S"
    r = unlight(*run_args(reference[0], S), limit_bytes=14000)
    assert r.returncode == 1
    line = one_error_line(r.stderr)
    assert "raw/probe/0000_00.dng: File too large" in line and "capture resume" in line
    st = load_session(S)
    assert st.frames[(0, 0, "probe")].state is FrameStatus.MATCHED   # resume downloads it
    assert not (S / "raw" / "probe" / "0000_00.dng").exists()
    assert not list(S.rglob("*.part"))
    assert verify_session(S, st) == []
    assert_resumes_to_reference(S, reference)


def test_run_free_space_precheck_stops_resumable(tmp_path, reference):
    S = tmp_path / "S"
    free_mb = shutil.disk_usage(tmp_path).free / MiB
    r = unlight(*run_args(reference[0], S, "--min-free-mb", int(free_mb + 1024)))
    assert r.returncode == 1
    line = one_error_line(r.stderr)
    assert "free; the download needs" in line and "capture resume" in line
    assert not list((S / "raw").rglob("*.dng")) if (S / "raw").exists() else True
    assert_resumes_to_reference(S, reference)


# ---------------------------------------------------------------------------------------
# (12) an empty object is no frame
# ---------------------------------------------------------------------------------------


def test_shoot_refuses_an_empty_object(tmp_path, capsys):
    cam = VirtualPtpCamera("generic")
    cam.faults.object_bytes = 0
    with serve(cam, "ptpip") as (url, _):
        assert shoot(url, tmp_path / "out") == 1
    line = one_error_line(capsys.readouterr().err)
    assert "0000_00.dng: object" in line and "is empty (0 bytes): not a frame" in line
    assert list((tmp_path / "out").iterdir()) == []


def _rig_text():
    return (ROOT / "rigs" / "virtual.toml").read_text().replace('transport = "usb"', 'transport = "memory"')


class FaultOnce(SimHooks):
    """Before the first attempt at ``(shot, frame)`` call ``arm(faults, True)`` on the probe's
    fault knobs; before every later attempt (the reshoot) ``arm(faults, False)``."""

    def __init__(self, sim, at, arm):
        super().__init__(sim)
        self.at, self.arm, self.calls = at, arm, 0

    def before_frame(self, shot, frame, requested):
        super().before_frame(shot, frame, requested)
        if (shot, frame) == self.at:
            self.calls += 1
            self.arm(self.sim.cameras["probe"].faults, self.calls == 1)


def _empty_once(sim):
    """The probe's first object of shot 0 frame 1 is empty; its reshoot is a real frame."""
    return FaultOnce(sim, (0, 1), lambda f, first: setattr(f, "object_bytes", 0 if first else None))


def test_runner_reshoots_an_empty_object(tmp_path):
    text = _rig_text()
    rig = parse_rig(tomllib.loads(text), source="rig.toml")
    sim = SimulatedRig(rig, seed=3, quality="test")
    try:
        runner = SessionRunner(tmp_path / "S", rig, rig_toml=text, plan=None, shots=1,
                               connect=sim.connect, open_box=sim.open_box, hooks=_empty_once(sim),
                               options=RunOptions(hold_ms=5, object_timeout_s=5.0,
                                                  reconnect_timeout_s=5.0, reconnect_poll_s=0.1),
                               header_extra={"simulate": True, "seed": 3, "quality": "test"})
        summary = runner.run()
    finally:
        sim.close()
    assert summary.complete and summary.reshoots == 1
    st = load_session(tmp_path / "S")
    fs = st.frames[(0, 1, "probe")]
    assert fs.state is FrameStatus.SAVED and fs.size > 1000
    assert any("is empty (0 bytes)" in e for e in fs.errors)
    assert verify_session(tmp_path / "S", st) == []


# ---------------------------------------------------------------------------------------
# (8) the open path: any failure of a camera is one line naming it
# ---------------------------------------------------------------------------------------


def test_open_failure_of_any_type_is_one_line_naming_the_camera(tmp_path):
    """A hostile camera that breaks the protocol code (here: the virtual camera opened for
    real, then its identity read through a struct that does not fit, as a parser bug would)
    stops the run with a CaptureError naming the camera and the exception type."""
    text = _rig_text()
    rig = parse_rig(tomllib.loads(text), source="rig.toml")
    sim = SimulatedRig(rig, seed=3, quality="test")

    def connect(spec):
        cam = sim.connect(spec)
        if spec.id == "probe":
            cam.close()
            struct.unpack("<I", cam.device_info.serial_number.encode()[:2])  # struct.error
        return cam

    try:
        runner = SessionRunner(tmp_path / "S", rig, rig_toml=text, plan=None, shots=1,
                               connect=connect, open_box=sim.open_box,
                               options=RunOptions(reconnect_timeout_s=5.0, reconnect_poll_s=0.1))
        with pytest.raises(CameraFailedError) as ei:
            runner.run()
    finally:
        sim.close()
    msg = str(ei.value)
    assert msg.startswith("camera probe (") and "opening it failed: error: unpack requires" in msg
    assert "capture resume" in msg and "\n" not in msg


def test_shoot_open_on_a_hostile_ptpip_camera_is_one_line(tmp_path, capsys):
    """A PTP/IP peer that completes the handshake, then answers GetDeviceInfo with a Probe
    Request on the command connection."""
    import socket
    import threading

    from capture.ptp.ptpip import PtpIpFraming as F

    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(2)

    def hostile():
        c, _ = srv.accept()
        c.recv(4096)
        c.sendall(F.init_command_ack(1, bytes(16), "hostile"))
        e, _ = srv.accept()
        e.recv(4096)
        e.sendall(F.init_event_ack())
        c.recv(4096)
        c.sendall(F.probe_request())
        c.recv(4096)
        c.close()
        e.close()

    t = threading.Thread(target=hostile, daemon=True)
    t.start()
    url = f"ptpip://127.0.0.1:{srv.getsockname()[1]}"
    try:
        rc = shoot(url, tmp_path / "out", "--timeout", "2")
    finally:
        srv.close()
    assert rc == 1
    assert url in one_error_line(capsys.readouterr().err)
    assert not (tmp_path / "out").exists()   # nothing is created for a camera that failed


# ---------------------------------------------------------------------------------------
# (11) a late OK FIRE is never the answer to the next FIRE
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("second", [[0], [1]], ids=["same-mask", "other-mask"])
def test_late_fire_reply_is_not_taken_for_the_next_fire(second):
    box = VirtualShutterBox().start()
    try:
        c = ShutterBox.open(box.path, timeout_s=0.2)
        box.late_reply_s = 0.6          # the first FIRE fires at once; its reply comes late
        with pytest.raises(ShutterBoxTimeout, match="no answer to FIRE"):
            c.fire([0], hold_ms=1)
        time.sleep(0.8)                 # the late reply is in the port's buffer now
        res = c.fire(second, hold_ms=1)
        assert len(box.fired) == 2
        assert res.box_us == box.fired[1].box_us != box.fired[0].box_us
        assert any(line.startswith("OK FIRE 1 1 ch0=") for line in c.discarded)
        c.close()
    finally:
        box.stop()


def test_fire_reply_with_another_mask_or_hold_is_not_the_answer():
    """A box (or line noise) echoing another mask/hold: never taken for this FIRE's times."""
    import os
    import threading
    import tty

    master, slave = os.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)

    def peer():
        buf = b""
        while b"FIRE" not in buf:
            buf += os.read(master, 1024)
            if b"HELLO" in buf:
                os.write(master, b"OK HELLO unlight-shutterbox 1 channels=4 clock=us fw=x\r\n")
                buf = b""
        os.write(master, b"OK FIRE 1 50 ch0=111\r\nOK FIRE 1 100 ch0=222\r\n")

    t = threading.Thread(target=peer, daemon=True)
    t.start()
    try:
        with ShutterBox.open(path, timeout_s=1.0) as c:
            res = c.fire([0], hold_ms=100)
            assert res.box_us == {0: 222} and c.discarded == ["OK FIRE 1 50 ch0=111"]
    finally:
        t.join(timeout=2)
        os.close(master)
        os.close(slave)


class LateBoxOnce(SimHooks):
    """Before shot 0 frame 1 (first time): the box's next reply comes after the client's
    1 s timeout (the contacts close at once)."""

    def __init__(self, sim):
        super().__init__(sim)
        self.done = False

    def before_frame(self, shot, frame, requested):
        super().before_frame(shot, frame, requested)
        if (shot, frame) == (0, 1) and not self.done:
            self.done = True
            self.sim.box.late_reply_s = 1.6


def test_runner_journals_the_box_times_of_the_fire_that_took_the_frame(tmp_path):
    text = _rig_text()
    rig = parse_rig(tomllib.loads(text), source="rig.toml")
    sim = SimulatedRig(rig, seed=3, quality="test")
    try:
        runner = SessionRunner(tmp_path / "S", rig, rig_toml=text, plan=None, shots=1,
                               connect=sim.connect, open_box=sim.open_box, hooks=LateBoxOnce(sim),
                               options=RunOptions(hold_ms=5, object_timeout_s=5.0,
                                                  reconnect_timeout_s=10.0, reconnect_poll_s=0.1),
                               header_extra={"simulate": True, "seed": 3, "quality": "test"})
        summary = runner.run()
        fired = list(sim.box.fired)
    finally:
        sim.close()
    assert summary.complete and summary.reshoots >= 1
    st = load_session(tmp_path / "S")
    late = fired[1]   # frame 0 was fired first; frame 1's first FIRE was answered late
    for fs in st.saved():
        t = fs.trigger
        assert t["method"] == "shutterbox"
        # the frame's times are those of a FIRE the box executed, never the late one's
        assert any(f.box_us.get(t["channel"]) == t["box_us"] for f in fired)
        assert t["box_us"] != late.box_us.get(t["channel"])
    assert verify_session(tmp_path / "S", st) == []


def _huge_once(sim):
    """The probe's first object of shot 0 frame 2 says "size unknown" and sends 64 MiB."""

    def arm(f, first):
        f.object_size, f.object_bytes = (0xFFFFFFFF, 64 * MiB) if first else (None, None)
    return FaultOnce(sim, (0, 2), arm)


def test_runner_refuses_an_endless_object_and_reshoots_on_a_fresh_session(tmp_path):
    text = _rig_text()
    rig = parse_rig(tomllib.loads(text), source="rig.toml")
    sim = SimulatedRig(rig, seed=3, quality="test")
    try:
        runner = SessionRunner(tmp_path / "S", rig, rig_toml=text, plan=None, shots=1,
                               connect=sim.connect, open_box=sim.open_box, hooks=_huge_once(sim),
                               options=RunOptions(hold_ms=5, object_timeout_s=5.0,
                                                  reconnect_timeout_s=5.0, reconnect_poll_s=0.1,
                                                  max_object_bytes=4 * MiB),
                               header_extra={"simulate": True, "seed": 3, "quality": "test"})
        summary = runner.run()
    finally:
        sim.close()
    assert summary.complete and summary.reshoots == 1
    st = load_session(tmp_path / "S")
    fs = st.frames[(0, 2, "probe")]
    assert fs.state is FrameStatus.SAVED and fs.size < MiB
    assert any("of unknown size sent more than the 4194304 bytes" in e for e in fs.errors)
    assert verify_session(tmp_path / "S", st) == []
