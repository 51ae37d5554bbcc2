"""Session journal: round trip, crash safety (torn tails), state-machine checks, atomic writes."""

from __future__ import annotations

import json
import os

import jsonschema
import pytest

from rigs.atomic import atomic_open, atomic_write_bytes
from rigs.errors import SessionError
from rigs.model import load_rig, preset_path
from rigs.session import (Journal, load_session, raw_path, read_journal, rebuild,
                          write_session_json)

SCHEMA = os.path.join(os.path.dirname(__file__), "..", "docs", "session.schema.json")


def _records(rig):
    yield {"type": "session", "version": 1, "rig": rig.to_dict(), "plan": "sunny", "shots": 1}
    yield {"type": "camera", "camera": "structure", "identity": {"model": "Virtual EOS"}}
    for f in range(2):
        base = {"shot": 0, "frame": f, "camera": "structure"}
        yield {"type": "planned", **base, "requested": {"exposure_s": "1/125", "f_number": 8, "iso": 100, "nd": 0}}
        yield {"type": "exposure_set", **base, "reported": {"exposure_s": "1/125", "f_number": 8, "iso": 100}}
        yield {"type": "fired", **base, "trigger": {"host_ns": 1, "box_us": 2}}
        yield {"type": "matched", **base, "handle": 10 + f, "object": {"size": 4}}
        yield {"type": "saved", **base, "file": raw_path("structure", 0, f, "dng"), "sha256": "ab" * 32, "size": 4}


def test_round_trip_and_schema(tmp_path):
    rig = load_rig(preset_path("virtual"))
    with Journal(tmp_path / "journal.jsonl") as j:
        for r in _records(rig):
            j.append(r)
        j.append({"type": "complete"})
    state = load_session(tmp_path)
    assert state.complete
    assert [f.state for f in state.frames_of("structure", 0)] == ["saved", "saved"]
    assert state.frames[(0, 1, "structure")].file == "raw/structure/0000_01.dng"
    p = write_session_json(tmp_path, state)
    doc = json.loads(p.read_text())
    with open(SCHEMA) as fh:
        jsonschema.validate(doc, json.load(fh))
    # session.json alone (no journal) reads back the same frames
    os.rename(tmp_path / "journal.jsonl", tmp_path / "journal.bak")
    again = load_session(tmp_path)
    assert again.frames[(0, 1, "structure")].sha256 == "ab" * 32


@pytest.mark.parametrize("cut", [1, 7, 30, -1])
def test_torn_tail_recovered(tmp_path, cut):
    rig = load_rig(preset_path("virtual"))
    path = tmp_path / "journal.jsonl"
    recs = list(_records(rig))
    with Journal(path) as j:
        for r in recs:
            j.append(r)
    data = path.read_bytes()
    last_start = data.rstrip(b"\n").rfind(b"\n") + 1
    torn = data[: last_start + (cut if cut > 0 else len(data) - last_start - 1)]
    path.write_bytes(torn)
    got, was_torn = read_journal(path)
    assert was_torn
    assert len(got) == len(recs) - 1
    # appending after a crash starts on a clean line and keeps every whole record
    with Journal(path) as j:
        j.append({"type": "note", "text": "resumed"})
    got, was_torn = read_journal(path)
    assert not was_torn and got[-1]["type"] == "note" and len(got) == len(recs)


def test_corrupt_middle_is_an_error(tmp_path):
    path = tmp_path / "journal.jsonl"
    path.write_text('{"type":"session"}\nnot json\n{"type":"complete"}\n')
    with pytest.raises(SessionError, match=r"line 2: corrupt journal record"):
        read_journal(path)


def test_transitions_checked():
    with pytest.raises(SessionError, match=r"cannot go from None to saved"):
        rebuild([{"type": "session"}, {"type": "saved", "shot": 0, "frame": 0, "camera": "a",
                                       "file": "raw/a/0000_00.dng", "sha256": "ab" * 32}])
    with pytest.raises(SessionError, match="first record must be the 'session' header"):
        rebuild([{"type": "camera", "camera": "a"}])


def test_reshoot_after_failure():
    recs = [{"type": "session"},
            {"type": "planned", "shot": 0, "frame": 0, "camera": "a", "requested": {}},
            {"type": "fired", "shot": 0, "frame": 0, "camera": "a", "trigger": {}},
            {"type": "failed", "shot": 0, "frame": 0, "camera": "a", "error": "disconnected"},
            {"type": "planned", "shot": 0, "frame": 0, "camera": "a", "requested": {}}]
    fs = rebuild(recs).frames[(0, 0, "a")]
    assert fs.reshoot and fs.attempts == 2 and fs.state == "planned" and fs.errors == ["disconnected"]


@pytest.mark.parametrize("camera,ext", [("../x", "dng"), ("a", "../dng"), ("a", "d n g"), ("", "dng")])
def test_raw_path_rejects_unsafe(camera, ext):
    with pytest.raises(SessionError):
        raw_path(camera, 0, 0, ext)


def test_atomic_write_leaves_old_file_on_error(tmp_path):
    target = tmp_path / "f.bin"
    atomic_write_bytes(target, b"old")
    with pytest.raises(RuntimeError):
        with atomic_open(target) as f:
            f.write(b"new, half")
            raise RuntimeError("crash")
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["f.bin"]


def test_atomic_files_have_ordinary_permissions(tmp_path):
    atomic_write_bytes(tmp_path / "g.bin", b"x")
    assert (tmp_path / "g.bin").stat().st_mode & 0o777 == 0o644


def test_frame_states_are_an_enum_with_the_journal_strings(tmp_path):
    from rigs.session import FRAME_RECORDS, FRAME_TRANSITIONS, FrameStatus

    assert [s.value for s in FrameStatus] == ["planned", "exposure_set", "fired", "matched",
                                              "saved", "deleted", "failed"]
    assert FRAME_RECORDS == {s.value for s in FrameStatus} == set(FRAME_TRANSITIONS)
    rig = load_rig(preset_path("virtual"))
    state = rebuild(list(_records(rig)))
    fs = state.frames[(0, 0, "structure")]
    assert fs.state is FrameStatus.SAVED and fs.state.on_disk
    write_session_json(tmp_path, state)
    doc = json.loads((tmp_path / "session.json").read_text())
    assert [f["state"] for f in doc["shots"][0]["frames"]] == ["saved", "saved"]
    # a session read back from session.json alone has enum states again
    back = load_session(tmp_path)
    assert all(f.state is FrameStatus.SAVED for f in back.frames.values())
    doc["shots"][0]["frames"][0]["state"] = "half-saved"
    (tmp_path / "session.json").write_text(json.dumps(doc))
    with pytest.raises(SessionError, match="unknown frame state 'half-saved'"):
        load_session(tmp_path)
