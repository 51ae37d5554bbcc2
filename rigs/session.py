"""The session directory: what capture writes and calibrate reads.

Layout (docs/session.md)::

    S/session.json                 snapshot rebuilt from the journal (schema: docs/session.schema.json)
    S/journal.jsonl                append-only, fsynced after every record: the source of truth
    S/raw/<camera>/<shot:04d>_<frame:02d>.<ext>

The journal is a sequence of JSON records, one per line, each with a ``"type"``. A crash can
cut the last line short; :func:`read_journal` drops such a tail (and :class:`Journal` trims
it before appending), so the journal is valid up to its last whole record. A corrupt line in
the *middle* is an error (it never happens by crashing; someone edited the file).

Each frame (one camera, one shot, one bracket position) walks one state machine: its states
are the members of :class:`FrameStatus` (a ``str`` enum whose values are the journal's record types
and ``session.json``'s ``"state"`` strings), its transitions :data:`FRAME_TRANSITIONS`::

    planned → exposure_set → fired → matched → saved [→ deleted]
    any state before saved → failed → (re-planned as a reshoot) planned …

Public objects
--------------
- :class:`Journal` — append records (fsync), read them back
- :func:`read_journal`, :func:`rebuild`, :func:`apply_frame_record`, :class:`SessionState`,
  :class:`FrameState`, :class:`FrameStatus` (the frame states)
- :func:`raw_path`, :func:`write_session_json`, :func:`load_session`
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

from rigs.atomic import atomic_write_json, fsync_dir
from rigs.errors import SessionError
from rigs.jsonio import read_json

SCHEMA_VERSION = 1
SESSION_JSON = "session.json"
JOURNAL = "journal.jsonl"



class FrameStatus(StrEnum):
    """The states of a frame, in the order a frame walks them; each value is also the type of
    the journal record that puts a frame in that state: ``FrameStatus("saved") is
    FrameStatus.SAVED``, and ``session.json`` holds ``"saved"``."""

    PLANNED = "planned"
    EXPOSURE_SET = "exposure_set"
    FIRED = "fired"
    MATCHED = "matched"
    SAVED = "saved"
    DELETED = "deleted"
    FAILED = "failed"

    @property
    def on_disk(self) -> bool:
        """The frame's file is saved (and maybe deleted from the card since)."""
        return self in (FrameStatus.SAVED, FrameStatus.DELETED)


# record type → the frame states it may follow (None: the frame does not exist yet)
FRAME_TRANSITIONS: dict[FrameStatus, tuple[FrameStatus | None, ...]] = {
    FrameStatus.PLANNED: (None, FrameStatus.FAILED),
    FrameStatus.EXPOSURE_SET: (FrameStatus.PLANNED, FrameStatus.EXPOSURE_SET),
    FrameStatus.FIRED: (FrameStatus.PLANNED, FrameStatus.EXPOSURE_SET),
    FrameStatus.MATCHED: (FrameStatus.FIRED,),
    FrameStatus.SAVED: (FrameStatus.MATCHED,),
    FrameStatus.DELETED: (FrameStatus.SAVED,),
    FrameStatus.FAILED: (FrameStatus.PLANNED, FrameStatus.EXPOSURE_SET, FrameStatus.FIRED,
                         FrameStatus.MATCHED),
}
FRAME_RECORDS = frozenset(str(f) for f in FrameStatus)


def raw_path(camera: str, shot: int, frame: int, ext: str) -> str:
    """The relative path of a frame's file: ``raw/<camera>/<shot:04d>_<frame:02d>.<ext>``.

    ``ext`` is chosen by us from the object's format, never taken from a camera file name;
    it is lower-cased and must be 1-8 letters or digits.
    """
    ext = ext.lower().lstrip(".")
    if not ext.isalnum() or not 1 <= len(ext) <= 8 or not ext.isascii():
        raise SessionError(f"bad file extension {ext!r}")
    if "/" in camera or camera in ("", ".", "..") or "\x00" in camera:
        raise SessionError(f"bad camera id {camera!r}")
    return f"raw/{camera}/{shot:04d}_{frame:02d}.{ext}"


class Journal:
    """An append-only JSON-lines journal, fsynced after every record.

    Parameters
    ----------
    path : path-like
        ``S/journal.jsonl``; created if missing. A torn last line left by a crash is cut
        off before the first append so that new records start on a line of their own.
    """

    def __init__(self, path: str | os.PathLike[str]):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        records, good_bytes, _ = _scan(self.path) if self.path.exists() else ([], 0, False)
        self._count = len(records)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        size = os.fstat(fd).st_size
        if size > good_bytes:  # a crash tore the last record: drop the fragment
            os.ftruncate(fd, good_bytes)
            os.fsync(fd)
        os.lseek(fd, 0, os.SEEK_END)
        self._fd: int | None = fd
        if size == 0:
            fsync_dir(self.path.parent)

    def append(self, record: dict[str, Any]) -> None:
        """Write one record and fsync it; adds ``"t"`` (host time, seconds) when missing."""
        if self._fd is None:
            raise SessionError(f"{self.path}: journal is closed")
        if "type" not in record:
            raise ValueError("journal record needs a 'type'")
        rec = dict(record)
        rec.setdefault("t", time.time())
        line = json.dumps(rec, separators=(",", ":"), allow_nan=False) + "\n"
        data = line.encode("utf-8")
        view = memoryview(data)
        while view:
            n = os.write(self._fd, view)
            view = view[n:]
        os.fsync(self._fd)
        self._count += 1

    def __len__(self) -> int:
        return self._count

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> "Journal":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:  # pragma: no cover - best effort
        try:
            self.close()
        except Exception:  # noqa: BLE001 - a destructor never raises
            pass


def _scan(path: Path) -> tuple[list[dict[str, Any]], int, bool]:
    """Records, the byte length of the whole-record prefix, and whether a tail was torn."""
    data = path.read_bytes()
    records: list[dict[str, Any]] = []
    pos = 0
    lineno = 0
    while pos < len(data):
        nl = data.find(b"\n", pos)
        lineno += 1
        if nl < 0:  # no newline: a record cut short by a crash
            return records, pos, True
        line = data[pos:nl]
        try:
            rec = json.loads(line.decode("utf-8"))
            if not isinstance(rec, dict) or "type" not in rec:
                raise ValueError("not a record")
        except (ValueError, UnicodeDecodeError):
            if data.find(b"\n", nl + 1) < 0 and not data[nl + 1:].strip():
                # the last line is garbage (torn write of a fragment then newline): drop it
                return records, pos, True
            raise SessionError(f"{path}: line {lineno}: corrupt journal record") from None
        records.append(rec)
        pos = nl + 1
    return records, pos, False


def read_journal(path: str | os.PathLike[str]) -> tuple[list[dict[str, Any]], bool]:
    """Read a journal: (records up to the last whole one, whether a torn tail was dropped)."""
    p = Path(path)
    if not p.exists():
        raise SessionError(f"{p}: no journal (is this a session directory?)")
    records, _, torn = _scan(p)
    return records, torn


@dataclass
class FrameState:
    """What the journal says about one (shot, frame, camera)."""

    shot: int
    frame: int
    camera: str
    state: FrameStatus = FrameStatus.PLANNED
    requested: dict[str, Any] = field(default_factory=dict)
    reported: dict[str, Any] | None = None
    trigger: dict[str, Any] | None = None
    handle: int | None = None
    object: dict[str, Any] | None = None
    file: str | None = None
    sha256: str | None = None
    size: int | None = None
    attempts: int = 1
    reshoot: bool = False
    errors: list[str] = field(default_factory=list)
    deleted_from_camera: bool = False

    @property
    def key(self) -> tuple[int, int, str]:
        return (self.shot, self.frame, self.camera)

    def to_dict(self) -> dict[str, Any]:
        return {
            "shot": self.shot, "frame": self.frame, "camera": self.camera,
            "state": self.state.value,
            "requested": self.requested, "reported": self.reported, "trigger": self.trigger,
            "handle": self.handle, "object": self.object, "file": self.file,
            "sha256": self.sha256, "size": self.size, "attempts": self.attempts,
            "reshoot": self.reshoot, "errors": self.errors,
            "deleted_from_camera": self.deleted_from_camera,
        }


@dataclass
class SessionState:
    """A session rebuilt from its journal alone."""

    header: dict[str, Any]
    cameras: dict[str, dict[str, Any]]
    frames: dict[tuple[int, int, str], FrameState]
    shots: dict[int, dict[str, Any]]
    notes: list[dict[str, Any]]
    complete: bool
    torn_tail: bool = False

    @property
    def rig(self) -> dict[str, Any]:
        rig = self.header.get("rig")
        return rig if isinstance(rig, dict) else {}

    def frames_of(self, camera: str, shot: int) -> list[FrameState]:
        return sorted((f for f in self.frames.values() if f.camera == camera and f.shot == shot),
                      key=lambda f: f.frame)

    def saved(self) -> list[FrameState]:
        return [f for f in self.frames.values() if f.state.on_disk]

    def to_dict(self) -> dict[str, Any]:
        shots = []
        for s in sorted({k[0] for k in self.frames} | set(self.shots)):
            frames = sorted((f for f in self.frames.values() if f.shot == s),
                            key=lambda f: (f.frame, f.camera))
            shots.append({"shot": s, **self.shots.get(s, {}),
                          "frames": [f.to_dict() for f in frames]})
        return {
            "schema_version": SCHEMA_VERSION,
            "session": self.header,
            "cameras": self.cameras,
            "shots": shots,
            "notes": self.notes,
            "complete": self.complete,
        }


def apply_frame_record(frames: dict[tuple[int, int, str], FrameState], typ: str | FrameStatus,
                       key: tuple[int, int, str], fields: dict[str, Any], *,
                       where: str = "journal") -> FrameState:
    """Apply one frame record to ``frames`` (the one implementation of the frame state
    machine: :func:`rebuild` and the capture runner's in-memory state both use it).

    Raises
    ------
    SessionError
        A transition :data:`FRAME_TRANSITIONS` does not allow.
    """
    to = FrameStatus(typ)
    fs = frames.get(key)
    prev = fs.state if fs else None
    if prev not in FRAME_TRANSITIONS[to]:
        raise SessionError(f"{where}: frame {key} cannot go from {prev} to {to}")
    if fs is None:  # only a first "planned" gets here
        fs = frames[key] = FrameState(*key)
    elif to is FrameStatus.PLANNED:  # a reshoot after a failure
        fs.attempts += 1
        fs.reshoot = True
        fs.reported = fs.trigger = fs.handle = fs.object = None
    if to is FrameStatus.PLANNED:
        fs.requested = fields.get("requested", {})
    elif to is FrameStatus.EXPOSURE_SET:
        fs.reported = fields.get("reported")
    elif to is FrameStatus.FIRED:
        fs.trigger = fields.get("trigger")
    elif to is FrameStatus.MATCHED:
        fs.handle = fields.get("handle")
        fs.object = fields.get("object")
    elif to is FrameStatus.SAVED:
        fs.file, fs.sha256, fs.size = fields["file"], fields["sha256"], fields.get("size")
    elif to is FrameStatus.DELETED:
        fs.deleted_from_camera = True
    elif to is FrameStatus.FAILED:
        fs.errors.append(str(fields.get("error", "")))
    fs.state = to
    return fs


def _frame_state(value: Any, where: Path) -> FrameStatus:
    try:
        return FrameStatus(value)
    except ValueError:
        raise SessionError(f"{where}: unknown frame state {value!r} "
                           f"(expected one of {', '.join(f.value for f in FrameStatus)})") from None


def rebuild(records: list[dict[str, Any]], *, source: str = "journal") -> SessionState:
    """Rebuild the session state from journal records, checking every frame transition.

    Raises
    ------
    SessionError
        A record out of order (e.g. ``saved`` for a frame never ``matched``), a missing
        ``session`` header, or an unknown record type.
    """
    header: dict[str, Any] | None = None
    cameras: dict[str, dict[str, Any]] = {}
    frames: dict[tuple[int, int, str], FrameState] = {}
    shots: dict[int, dict[str, Any]] = {}
    notes: list[dict[str, Any]] = []
    complete = False
    for i, rec in enumerate(records, 1):
        typ = rec.get("type")
        where = f"{source}: record {i} ({typ})"
        if typ == "session":
            if header is None:
                header = {k: v for k, v in rec.items() if k != "type"}
            continue
        if header is None:
            raise SessionError(f"{where}: the first record must be the 'session' header")
        if typ == "camera":
            cameras[str(rec["camera"])] = {k: v for k, v in rec.items() if k not in ("type", "camera")}
        elif typ == "shot":
            shots.setdefault(int(rec["shot"]), {}).update(
                {k: v for k, v in rec.items() if k not in ("type", "shot", "t")})
        elif typ in ("note", "resume"):
            notes.append(rec)
        elif typ == "complete":
            complete = True
        elif typ in FRAME_RECORDS:
            try:
                key = (int(rec["shot"]), int(rec["frame"]), str(rec["camera"]))
            except (KeyError, TypeError, ValueError):
                raise SessionError(f"{where}: needs shot, frame and camera") from None
            apply_frame_record(frames, typ, key, rec, where=where)
        else:
            raise SessionError(f"{where}: unknown record type")
    if header is None:
        raise SessionError(f"{source}: empty journal (no 'session' header)")
    return SessionState(header, cameras, frames, shots, notes, complete)


def write_session_json(session_dir: str | os.PathLike[str], state: SessionState) -> Path:
    """Write ``S/session.json`` atomically from a rebuilt state."""
    p = Path(session_dir) / SESSION_JSON
    atomic_write_json(p, state.to_dict())
    return p


def load_session(session_dir: str | os.PathLike[str]) -> SessionState:
    """Rebuild a session from ``S/journal.jsonl`` (the source of truth; session.json is a
    snapshot and is only read when the journal is missing)."""
    d = Path(session_dir)
    if not d.is_dir():
        raise SessionError(f"{d}: not a session directory")
    j = d / JOURNAL
    if j.exists():
        records, torn = read_journal(j)
        state = rebuild(records, source=str(j))
        state.torn_tail = torn
        return state
    sj = d / SESSION_JSON
    if not sj.exists():
        raise SessionError(f"{d}: neither {JOURNAL} nor {SESSION_JSON} found")
    doc = read_json(sj, error=SessionError, what=SESSION_JSON)
    frames = {}
    for shot in doc.get("shots", []):
        for f in shot.get("frames", []):
            fs = FrameState(int(f["shot"]), int(f["frame"]), str(f["camera"]))
            for k, v in f.items():
                if k == "state":
                    fs.state = _frame_state(v, sj)
                elif hasattr(fs, k) and k not in ("shot", "frame", "camera"):
                    setattr(fs, k, v)
            frames[fs.key] = fs
    return SessionState(doc.get("session", {}), doc.get("cameras", {}), frames,
                        {s["shot"]: {k: v for k, v in s.items() if k not in ("shot", "frames")}
                         for s in doc.get("shots", [])},
                        doc.get("notes", []), bool(doc.get("complete")))
