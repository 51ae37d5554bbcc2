"""The session runner on the virtual rig, in process, with faults injected mid-run.

Every run goes through the real stack: PtpCamera over capture's memory transport (or
PTP/IP on loopback) to sim's VirtualPtpCamera, the real shutter-box client over a pty to the
virtual box, DNGs of the virtual world at the "test" quality. After every fault the
session must be complete and consistent (verify_session: every saved frame's file exists
with its sha256, no duplicates, no orphans) — after a resume where the fault stops the run.
"""

from __future__ import annotations

import json
import threading
from pathlib import Path

import jsonschema
import pytest

from capture.resume import prepare_resume, verify_session
from capture.runner import (BracketError, CameraLostError, CardFullError, RunOptions,
                            SessionRunner)
from rigs.model import parse_rig
from rigs.session import load_session
from sim.rig import SimHooks, SimulatedRig

ROOT = Path(__file__).resolve().parents[1]
SCHEMA = json.loads((ROOT / "docs" / "session.schema.json").read_text())


def rig_toml(transport_structure="memory", transport_probe="memory", *, delete_structure=False,
             structure_trigger="shutterbox:0", probe_trigger="shutterbox:1") -> str:
    text = (ROOT / "rigs" / "virtual.toml").read_text()
    text = text.replace('transport = "usb"', f'transport = "{transport_structure}"', 1)
    text = text.replace('transport = "ptpip"', f'transport = "{transport_probe}"', 1)
    text = text.replace('trigger = "shutterbox:0"', f'trigger = "{structure_trigger}"')
    text = text.replace('trigger = "shutterbox:1"', f'trigger = "{probe_trigger}"')
    if delete_structure:
        text = text.replace('id = "structure"\n', 'id = "structure"\ndelete_after_download = true\n')
    return text


def load(text: str):
    import tomllib

    return parse_rig(tomllib.loads(text), source="test-rig.toml")


class FaultHooks(SimHooks):
    """SimHooks plus actions run before given (shot, frame)s (first time only)."""

    def __init__(self, sim, actions):
        super().__init__(sim)
        self.actions = dict(actions)
        self.seen = []

    def before_frame(self, shot, frame, requested):
        super().before_frame(shot, frame, requested)
        self.seen.append((shot, frame, tuple(sorted(requested))))
        act = self.actions.pop((shot, frame), None)
        if act is not None:
            act(self.sim)


FAST = dict(hold_ms=5, object_timeout_s=5.0, reconnect_timeout_s=5.0, reconnect_poll_s=0.1)


def run(session_dir, text, *, shots=1, seed=3, actions=None, sim=None, display=None, **opts):
    rig = load(text)
    own = sim is None
    sim = sim or SimulatedRig(rig, seed=seed, quality="test")
    hooks = FaultHooks(sim, actions or {})
    runner = SessionRunner(session_dir, rig, rig_toml=text, plan=None, shots=shots,
                           connect=sim.connect, open_box=sim.open_box, hooks=hooks,
                           display=display, options=RunOptions(**{**FAST, **opts}),
                           header_extra={"simulate": True, "seed": seed, "quality": "test"})
    try:
        return runner.run(), sim, hooks
    finally:
        if own:
            sim.close()


def assert_complete(session_dir, frames=14):
    st = load_session(session_dir)
    assert st.complete
    assert verify_session(session_dir, st) == []
    assert len(st.saved()) == frames
    doc = json.loads((Path(session_dir) / "session.json").read_text())
    jsonschema.validate(doc, SCHEMA)
    files = [f["file"] for s in doc["shots"] for f in s["frames"]]
    assert len(files) == len(set(files)) == frames
    assert not list(Path(session_dir).rglob("*.part"))
    return st, doc


def hashes(session_dir):
    st = load_session(session_dir)
    return {f.file: f.sha256 for f in st.saved()}


# ---------------------------------------------------------------------------------------


def test_clean_run_records_everything(tmp_path):
    s, sim, hooks = run(tmp_path / "S", rig_toml())
    assert s.complete and s.frames_saved == 14 and s.reshoots == 0
    st, doc = assert_complete(tmp_path / "S")
    # frames 0-4 fire both cameras together, 5-8 the probe alone (its bracket is longer)
    assert [x[2] for x in hooks.seen] == [("probe", "structure")] * 5 + [("probe",)] * 4
    f = st.frames[(0, 2, "probe")]
    assert f.requested["exposure_s"] == "1/500" and f.requested["nd"] == 3.0
    assert f.reported == {"exposure_s": "1/500", "f_number": 16.0, "iso": 100}
    assert f.trigger["method"] == "shutterbox" and f.trigger["channel"] == 1
    both = st.frames[(0, 2, "structure")].trigger
    assert both["box_us"] == f.trigger["box_us"] and f.trigger["skew_us"] == 0
    assert f.trigger["host_send_ns"] <= f.trigger["host_reply_ns"]
    assert f.object["camera_time"] and f.object["event_time_ns"] > f.trigger["host_send_ns"] - 1
    assert f.file == "raw/probe/0000_02.dng" and f.object["filename"].startswith("DSC_")
    # the DNG is what the world would expose for that frame (deterministic) and rawpy reads it
    import rawpy

    with rawpy.imread(str(tmp_path / "S" / f.file)) as raw:
        assert raw.raw_image_visible.shape == (72, 96)
    shot0 = doc["shots"][0]
    assert set(shot0["cameras"]) == {"structure", "probe"} and shot0["lighting"] == "sunny-morning"
    assert set(doc["cameras"]) == {"structure", "probe"}
    assert doc["cameras"]["structure"]["identity"]["manufacturer"] == "Canon Inc."
    assert s.analysis["0/4/structure"]["clipped"] > s.analysis["0/0/structure"]["clipped"]


def test_same_seed_same_bytes_other_seed_other_bytes(tmp_path):
    run(tmp_path / "A", rig_toml(), seed=3)
    run(tmp_path / "B", rig_toml(), seed=3)
    run(tmp_path / "C", rig_toml(), seed=4)
    assert hashes(tmp_path / "A") == hashes(tmp_path / "B")
    assert hashes(tmp_path / "A") != hashes(tmp_path / "C")


def test_busy_bursts_are_ridden_out(tmp_path):
    def busy(sim):
        sim.cameras["structure"].faults.busy_burst = 3
        sim.cameras["probe"].faults.busy_burst = 2

    s, sim, _ = run(tmp_path / "S", rig_toml(), actions={(0, 1): busy, (0, 3): busy})
    assert s.complete and s.reshoots == 0
    assert any(code == 0x2019 for _, code in sim.cameras["structure"].log)
    assert_complete(tmp_path / "S")


@pytest.mark.parametrize("transport", ["memory", "usb", "ptpip"])
def test_disconnect_mid_download_downloads_again_not_reshoots(tmp_path, transport):
    def drop(sim):
        sim.cameras["structure"].faults.disconnect_at_byte = 3000

    ref = tmp_path / "ref"
    run(ref, rig_toml())
    s, sim, _ = run(tmp_path / "S", rig_toml(transport_structure=transport), actions={(0, 2): drop})
    st, _ = assert_complete(tmp_path / "S")
    f = st.frames[(0, 2, "structure")]
    assert f.attempts == 1 and not f.reshoot and s.reshoots == 0
    assert any("disconnected while downloading" in n.get("message", "") for n in st.notes)
    # GetPartialObject picks up where the link dropped: bytes already on disk are kept
    cont = [n["message"] for n in st.notes if "continuing the download" in n.get("message", "")]
    assert cont and " at byte 0 " not in cont[0], cont
    assert hashes(tmp_path / "S") == hashes(ref)


def test_card_full_stops_then_resume_completes(tmp_path):
    def full(sim):
        sim.cameras["probe"].faults.store_full = True

    S = tmp_path / "S"
    with pytest.raises(CardFullError, match=r"camera probe: the card is full \(shot 0 frame 6\)"):
        run(S, rig_toml(), actions={(0, 6): full})
    st = load_session(S)
    assert not st.complete and verify_session(S, st) == []
    assert st.frames[(0, 6, "probe")].state == "failed"
    assert (S / "session.json").exists()
    # a new card: resume from the journal
    info = prepare_resume(S)
    assert info.plan == "sunny" and info.shots == 1
    s, _, hooks = run(S, info.rig_toml)
    st, _ = assert_complete(S)
    assert st.frames[(0, 6, "probe")].reshoot and st.frames[(0, 6, "probe")].attempts == 2
    assert st.frames[(0, 5, "probe")].attempts == 1  # saved before the card filled: kept
    assert [x[:2] for x in hooks.seen] == [(0, 6), (0, 7), (0, 8)]
    assert hashes(S) == hashes(run(tmp_path / "ref", rig_toml())[0].session_dir)


def test_box_that_stops_answering_then_comes_back(tmp_path):
    from capture.display import QuietDisplay

    holder = {}

    class PlugBackIn(QuietDisplay):  # the operator sees the warning and fixes the cable
        def message(self, level, text):
            if "shutter box is not answering" in text:
                holder["sim"].box.mute = False

    def mute(sim):
        holder["sim"] = sim
        sim.box.mute = True

    s, sim, _ = run(tmp_path / "S", rig_toml(), actions={(0, 3): mute}, display=PlugBackIn())
    st, _ = assert_complete(tmp_path / "S")
    for cid in ("structure", "probe"):
        f = st.frames[(0, 3, cid)]
        assert f.reshoot and any("no answer to FIRE" in e for e in f.errors)
    assert any("shutter box is not answering" in n.get("message", "") for n in st.notes)


def test_box_that_never_comes_back_fails_clearly_and_resumes(tmp_path):
    S = tmp_path / "S"
    with pytest.raises(CameraLostError, match=r"no answer to HELLO .* did not come back within 1 s"):
        run(S, rig_toml(), actions={(0, 1): lambda sim: setattr(sim.box, "mute", True)},
            reconnect_timeout_s=1.0, reconnect_poll_s=0.2)
    assert verify_session(S) == []
    run(S, rig_toml())
    assert_complete(S)


def test_hostile_file_name_is_never_a_path(tmp_path):
    def hostile(sim):
        sim.cameras["structure"].faults.hostile_filename = "../../../evil\x00.dng"
        sim.cameras["probe"].faults.hostile_filename = "/etc/passwd"

    S = tmp_path / "S"
    run(S, rig_toml(), actions={(0, 0): hostile})
    st, _ = assert_complete(S)
    assert st.frames[(0, 0, "structure")].object["filename"] == "../../../evil\x00.dng"
    assert st.frames[(0, 0, "structure")].file == "raw/structure/0000_00.dng"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["S"]
    assert not list(tmp_path.rglob("evil*")) and not list(tmp_path.rglob("passwd"))


@pytest.mark.parametrize("transport", ["memory", "usb", "ptpip"])
def test_camera_unplugged_is_waited_for_and_reopened(tmp_path, transport):
    def unplug(sim):
        sim.unplug("probe")
        threading.Timer(0.7, sim.replug, args=("probe",)).start()

    s, sim, _ = run(tmp_path / "S", rig_toml(transport_probe=transport), actions={(0, 2): unplug})
    st, _ = assert_complete(tmp_path / "S")
    assert any("camera probe is not answering" in n.get("message", "") for n in st.notes)
    assert any(n.get("message") == "camera probe is back" for n in st.notes)
    assert st.frames[(0, 2, "probe")].reshoot  # the link died before the release


def test_camera_that_never_comes_back(tmp_path):
    with pytest.raises(CameraLostError, match=r"camera structure \(virtual://structure\) did not "
                       r"come back within 0.5 s"):
        run(tmp_path / "S", rig_toml(), actions={(0, 1): lambda sim: sim.unplug("structure")},
            reconnect_timeout_s=0.5)
    assert verify_session(tmp_path / "S") == []


def test_matched_frame_still_on_camera_is_downloaded_on_resume(tmp_path):
    """Cut the link mid-download and keep it cut: the run stops with the frame matched but
    not saved; resumed against the same camera (the object is still on its card), the frame
    is downloaded, not shot again."""
    S = tmp_path / "S"

    def cut(sim):
        sim.cameras["probe"].faults.disconnect_at_byte = 2000
        sim._unplugged.add("probe")  # reopening fails until the resume below

    rig = load(rig_toml())
    sim = SimulatedRig(rig, seed=3, quality="test")
    try:
        with pytest.raises(CameraLostError):
            run(S, rig_toml(), sim=sim, actions={(0, 4): cut}, reconnect_timeout_s=0.3)
        st = load_session(S)
        f = st.frames[(0, 4, "probe")]
        assert f.state == "matched" and f.handle is not None
        captures_before = sim.cameras["probe"].captures
        sim.replug("probe")
        s, _, hooks = run(S, rig_toml(), sim=sim)
        assert s.downloads_recovered == 1
        st, _ = assert_complete(S)
        f = st.frames[(0, 4, "probe")]
        assert f.attempts == 1 and not f.reshoot and f.state == "saved"
        # frames 5..8 were shot; frame 4 was not shot again
        assert sim.cameras["probe"].captures == captures_before + 4
    finally:
        sim.close()
    assert hashes(S) == hashes(run(tmp_path / "ref", rig_toml())[0].session_dir)


def test_delete_after_download_only_after_verification(tmp_path):
    S = tmp_path / "S"
    s, sim, _ = run(S, rig_toml(delete_structure=True), sim=None)
    st, _ = assert_complete(S)
    for fr in range(5):
        assert st.frames[(0, fr, "structure")].state == "deleted"
        assert st.frames[(0, fr, "probe")].state == "saved"  # the probe keeps its card


def test_delete_refused_when_file_differs(tmp_path):
    """A saved file that no longer matches its journaled sha256 is never deleted from the
    card (and resume refuses to touch such a session)."""
    S = tmp_path / "S"
    text = rig_toml(delete_structure=True)
    rig = load(text)
    sim = SimulatedRig(rig, seed=3, quality="test")

    def tamper(sim_):
        # frame 0 of the structure is saved and deleted by now; corrupt frame 0 of probe
        p = S / "raw" / "probe" / "0000_00.dng"
        p.write_bytes(b"x" + p.read_bytes()[1:])

    try:
        run(S, text, sim=sim, actions={(0, 1): tamper})
        problems = verify_session(S)
        assert problems == ["frame (0, 0, 'probe'): raw/probe/0000_00.dng sha256 differs from the journal"]
        from rigs.errors import SessionError

        with pytest.raises(SessionError, match="sha256 differs from the journal"):
            prepare_resume(S)
    finally:
        sim.close()


def test_ptp_triggered_cameras_fire_together(tmp_path):
    text = rig_toml(structure_trigger="ptp", probe_trigger="ptp")
    text = text.replace("[shutterbox]", "[unused_shutterbox]")
    text = "\n".join(ln for ln in text.splitlines() if not ln.startswith(("port =", "baud =", "channels =")))
    text = text.replace("[unused_shutterbox]\n", "")
    s, sim, _ = run(tmp_path / "S", text)
    assert sim.box is None
    st, _ = assert_complete(tmp_path / "S")
    t = st.frames[(0, 0, "structure")].trigger
    assert t["method"] == "ptp" and t["skew_us"] < 200_000
    assert s.trigger_skew_us and max(s.trigger_skew_us) < 200_000


def test_ptpip_transport(tmp_path):
    s, sim, _ = run(tmp_path / "S", rig_toml(transport_probe="ptpip"))
    assert sim.urls["probe"].startswith("ptpip://127.0.0.1:")
    st, _ = assert_complete(tmp_path / "S")
    assert hashes(tmp_path / "S") == hashes(run(tmp_path / "ref", rig_toml())[0].session_dir)


def test_no_object_is_a_reshoot_then_gives_up(tmp_path):
    """A camera that never reports its object: shot again, then a clear error."""
    def deaf(sim):
        sim.box.wire(1, type("NoCamera", (), {"external_release": lambda self: None})())

    with pytest.raises(BracketError, match=r"shot 0 frame 1: gave up after 2 attempts .*no new "
                       r"object"):
        run(tmp_path / "S", rig_toml(), actions={(0, 1): deaf}, max_attempts=2,
            object_timeout_s=0.3)
    st = load_session(tmp_path / "S")
    assert st.frames[(0, 1, "probe")].attempts == 2
    assert st.frames[(0, 1, "structure")].state == "saved"
    assert verify_session(tmp_path / "S", st) == []


def test_existing_session_of_another_plan_is_refused(tmp_path):
    from rigs.errors import SessionError

    run(tmp_path / "S", rig_toml())
    rig = load(rig_toml())
    with pytest.raises(SessionError, match="already a session of rig 'virtual' plan 'sunny'"):
        SessionRunner(tmp_path / "S", rig, rig_toml="", plan="cloudy", shots=1,
                      connect=lambda s: None, open_box=lambda: None).run()


def test_field_hooks_ask_for_nd_filter_changes(tmp_path):
    """A real rig: the operator is asked to put on / take off the ND filter when the probe's
    bracket changes density (the sunny plan: ND 3 for frames 0-2, none from frame 3)."""
    from capture.options import FieldHooks

    asked = []
    text = rig_toml()
    rig = load(text)
    sim = SimulatedRig(rig, seed=3, quality="test")

    class Both(FieldHooks):  # the real rig's hooks, with the virtual world moved along
        def shot_info(self, shot):
            return sim.hooks.shot_info(shot)

        def before_frame(self, shot, frame, requested):
            sim.hooks.before_frame(shot, frame, requested)

    try:
        runner = SessionRunner(tmp_path / "S", rig, rig_toml=text, plan="sunny", shots=2,
                               connect=sim.connect, open_box=sim.open_box,
                               hooks=Both(asked.append), options=RunOptions(**FAST))
        assert runner.run().complete
    finally:
        sim.close()
    assert asked == ["put the ND 3 filter on camera probe, then press Enter",
                     "remove the ND filter from camera probe, then press Enter"] * 2
