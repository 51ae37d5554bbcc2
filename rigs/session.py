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
- :func:`raw_path`, :func:`check_camera_id`, :func:`write_session_json`, :func:`load_session`
- :func:`validate_record` — the record schema of docs/session.md, checked on every record read
"""

from __future__ import annotations

import json
import os
import re
import stat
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


# a camera id: the rig's rule (rigs/validate.py) and docs/session.schema.json's "file" pattern;
# it becomes a directory name under raw/ and under calibrate's output, so nothing else may pass
CAMERA_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]{0,63}")
_SHA256 = re.compile(r"[0-9a-f]{64}")


def check_camera_id(camera: Any, where: str = "camera id") -> str:
    """``camera`` if it is a valid camera id (``[A-Za-z0-9][A-Za-z0-9_-]{0,63}``), else
    :class:`SessionError`: an id is used as a directory name, so ``..``, ``/x`` or ``a/b``
    would lead outside the session or the output folder."""
    if not isinstance(camera, str) or not CAMERA_ID.fullmatch(camera):
        raise SessionError(f"{where}: bad camera id {camera!r} (expected letters, digits, '_' "
                           f"or '-', starting with a letter or digit, at most 64)")
    return camera


def _index(value: Any, what: str, where: str) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or value < 0:
        raise SessionError(f"{where}: {what} must be an integer >= 0, got {value!r}")
    return value


def raw_path(camera: str, shot: int, frame: int, ext: str) -> str:
    """The relative path of a frame's file: ``raw/<camera>/<shot:04d>_<frame:02d>.<ext>``.

    ``ext`` is chosen by us from the object's format, never taken from a camera file name;
    it is lower-cased and must be 1-8 letters or digits. ``camera`` must pass
    :func:`check_camera_id`; ``shot`` and ``frame`` are integers >= 0.
    """
    if not isinstance(ext, str):
        raise SessionError(f"bad file extension {ext!r}")
    ext = ext.lower().lstrip(".")
    if not ext.isalnum() or not 1 <= len(ext) <= 8 or not ext.isascii():
        raise SessionError(f"bad file extension {ext!r}")
    check_camera_id(camera)
    _index(shot, "shot", "raw_path")
    _index(frame, "frame", "raw_path")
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
        self._count = 0
        self.path = Path(path)
        self._fd: int | None = None
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            records, good_bytes, _ = _scan(self.path) if self.path.exists() else ([], 0, False)
            self._count = len(records)
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise SessionError(f"{self.path}: cannot open the journal for writing: "
                               f"{exc.strerror or exc} (nothing was changed)") from None
        self._fd = fd
        try:
            size = os.fstat(fd).st_size
            if size > good_bytes:  # a crash tore the last record: drop the fragment
                os.ftruncate(fd, good_bytes)
                os.fsync(fd)
            os.lseek(fd, 0, os.SEEK_END)
            if size == 0:
                fsync_dir(self.path.parent)
        except OSError as exc:
            self.close()
            raise SessionError(f"{self.path}: cannot prepare the journal: {exc.strerror or exc} "
                               f"(its whole records are intact)") from None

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
        try:
            while view:
                n = os.write(self._fd, view)
                view = view[n:]
            os.fsync(self._fd)
        except OSError as exc:
            # a full disk (ENOSPC), a file-size limit (EFBIG), an I/O error: the records before
            # this one are whole and fsynced; a torn fragment of this one is cut off by the next
            # reader, as after a crash
            raise SessionError(f"{self.path}: cannot append to the journal: {exc.strerror or exc}; "
                               f"every record before this one is safe: free space, then "
                               f"`unlight capture resume {self.path.parent}`") from None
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
    try:
        if not stat.S_ISREG(os.stat(path).st_mode):  # a FIFO would block, a device never end
            raise SessionError(f"{path}: not a regular file")
        data = path.read_bytes()
    except OSError as exc:
        raise SessionError(f"{path}: cannot read the journal: {exc.strerror or exc}") from None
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
        except (ValueError, UnicodeDecodeError, RecursionError):  # RecursionError: [[[[…]]]]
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


# --- record schema (docs/session.md, docs/session.schema.json): the one place it is checked ---

def _is_num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and v == v and abs(v) != float("inf")


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


# a field check: (test, what the field must be)
_Check = tuple[Any, str]
_STR: _Check = (lambda v: isinstance(v, str), "a string")
_BOOL: _Check = (lambda v: isinstance(v, bool), "true or false")
_INT: _Check = (_is_int, "an integer")
_INT0: _Check = (lambda v: _is_int(v) and v >= 0, "an integer >= 0")
_NUM: _Check = (_is_num, "a finite number")
_POS: _Check = (lambda v: _is_num(v) and v > 0, "a finite number > 0")
_NUM0: _Check = (lambda v: _is_num(v) and v >= 0, "a finite number >= 0")
_OBJ: _Check = (lambda v: isinstance(v, dict), "an object")
_OBJ_NULL: _Check = (lambda v: v is None or isinstance(v, dict), "an object or null")
_INT_NULL: _Check = (lambda v: v is None or _is_int(v), "an integer or null")
_SHA: _Check = (lambda v: isinstance(v, str) and _SHA256.fullmatch(v) is not None, "64 lower-case hex digits")
_ANY: _Check = (lambda v: True, "anything")

_HEADER_FIELDS: dict[str, _Check] = {
    "version": _INT, "schema_version": _INT, "rig": _OBJ, "plan": _STR, "shots": _INT0,
    "simulate": _BOOL, "seed": _INT, "quick": _BOOL, "quality": _STR, "rig_toml": _STR,
    "rig_dir": _STR, "host": _STR, "unlight_version": _STR,
    "plan_frames": (lambda v: isinstance(v, dict) and all(
        CAMERA_ID.fullmatch(str(k)) and _is_int(n) and n >= 1 for k, n in v.items()),
        "an object of camera id → frames (integer >= 1)"),
}
_EXPOSURE_FIELDS: dict[str, _Check] = {
    "exposure_s": _STR, "f_number": _POS, "iso": _POS, "nd": _NUM0, "nd_transmittance": _POS,
}
_FIELDS: dict[str, dict[str, _Check]] = {
    "session": _HEADER_FIELDS,
    "camera": {"camera": _STR, "identity": _OBJ, "role": _STR},
    "shot": {"shot": _INT0, "plan": _STR, "started": _NUM, "time_utc": _STR, "lighting": _STR,
             "cameras": (lambda v: isinstance(v, dict) and all(
                 CAMERA_ID.fullmatch(str(k)) and isinstance(c, dict) for k, c in v.items()),
                 "an object of camera id → camera JSON object")},
    "note": {"message": _STR, "level": _STR}, "resume": {"message": _STR, "level": _STR},
    "complete": {"frames": _INT0},
    "planned": {"requested": _OBJ}, "exposure_set": {"reported": _OBJ_NULL},
    "fired": {"trigger": _OBJ_NULL}, "matched": {"handle": _INT_NULL, "object": _OBJ_NULL},
    "saved": {"file": _STR, "sha256": _SHA, "size": _INT0, "ext": _STR},
    "deleted": {}, "failed": {"error": _ANY},
}
_REQUIRED: dict[str, tuple[str, ...]] = {
    "camera": ("camera",), "shot": ("shot",), "saved": ("file", "sha256"),
}


def _check_fields(rec: dict[str, Any], checks: dict[str, _Check], where: str) -> None:
    for key, (test, what) in checks.items():
        if key in rec and not test(rec[key]):
            raise SessionError(f"{where}: {key!r} must be {what}, got {_short(rec[key])}")


def _short(v: Any) -> str:
    r = repr(v)
    return r if len(r) <= 60 else r[:57] + "..."


def validate_record(rec: Any, where: str = "journal") -> dict[str, Any]:
    """Check one journal record against the schema of docs/session.md (the record types, their
    fields and types; a ``saved`` record's ``file`` must be exactly :func:`raw_path` of its
    frame). Returns the record.

    Raises
    ------
    SessionError
        ``where: what is wrong`` (``where`` names the journal and line).
    """
    if not isinstance(rec, dict):
        raise SessionError(f"{where}: a record must be a JSON object, got {_short(rec)}")
    typ = rec.get("type")
    if not isinstance(typ, str) or typ not in _FIELDS:
        raise SessionError(f"{where}: unknown record type {_short(typ)} "
                           f"(expected one of {', '.join(_FIELDS)})")
    where = f"{where} ({typ})"
    for key in _REQUIRED.get(typ, ()):
        if key not in rec:
            raise SessionError(f"{where}: missing {key!r}")
    if "t" in rec and not _is_num(rec["t"]):
        raise SessionError(f"{where}: 't' must be a finite number, got {_short(rec['t'])}")
    _check_fields(rec, _FIELDS[typ], where)
    if typ == "camera":
        check_camera_id(rec["camera"], where)
    elif typ == "session" and isinstance(rec.get("rig"), dict) and "name" in rec["rig"] \
            and not isinstance(rec["rig"]["name"], str):
        raise SessionError(f"{where}: 'rig.name' must be a string, got {_short(rec['rig']['name'])}")
    elif typ in FRAME_RECORDS:
        for key in ("shot", "frame", "camera"):
            if key not in rec:
                raise SessionError(f"{where}: missing {key!r} (a frame record needs shot, frame and camera)")
        _index(rec["shot"], "'shot'", where)
        _index(rec["frame"], "'frame'", where)
        check_camera_id(rec["camera"], where)
        for key in ("requested", "reported"):
            if isinstance(rec.get(key), dict):
                _check_fields(rec[key], _EXPOSURE_FIELDS, f"{where}: {key!r}")
        if typ == "saved":
            _check_file(rec["file"], rec["camera"], rec["shot"], rec["frame"], rec.get("ext"), where)
    return rec


def _check_file(file: Any, camera: str, shot: int, frame: int, ext: Any, where: str) -> None:
    """A saved frame's file must be the path capture chose for it, nothing else (a record
    naming another file, inside the session or out of it, is refused)."""
    if not isinstance(file, str):
        raise SessionError(f"{where}: 'file' must be a string, got {_short(file)}")
    if ext is None:
        name = file.rpartition("/")[2]
        ext = name.rpartition(".")[2] if "." in name else ""
    try:
        expected = raw_path(camera, shot, frame, ext)
    except SessionError:  # the extension is not one capture writes
        expected = raw_path(camera, shot, frame, "EXT").replace(".ext", ".<ext>")
    if file != expected:
        raise SessionError(f"{where}: 'file' must be {expected!r} (the path capture gives this "
                           f"frame), got {_short(file)}")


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
        validate_record(rec, f"{source}: line {i}")
        typ = rec["type"]
        where = f"{source}: line {i} ({typ})"
        if typ == "session":
            if header is None:
                header = {k: v for k, v in rec.items() if k != "type"}
            continue
        if header is None:
            raise SessionError(f"{where}: the first record must be the 'session' header")
        if typ == "camera":
            cameras[rec["camera"]] = {k: v for k, v in rec.items() if k not in ("type", "camera")}
        elif typ == "shot":
            shots.setdefault(rec["shot"], {}).update(
                {k: v for k, v in rec.items() if k not in ("type", "shot", "t")})
        elif typ in ("note", "resume"):
            notes.append(rec)
        elif typ == "complete":
            complete = True
        else:  # a frame record (validate_record knows no other types)
            key = (rec["shot"], rec["frame"], rec["camera"])
            apply_frame_record(frames, typ, key, rec, where=where)
    if header is None:
        raise SessionError(f"{source}: empty journal (no 'session' header)")
    return SessionState(header, cameras, frames, shots, notes, complete)


def write_session_json(session_dir: str | os.PathLike[str], state: SessionState) -> Path:
    """Write ``S/session.json`` atomically from a rebuilt state."""
    p = Path(session_dir) / SESSION_JSON
    try:
        atomic_write_json(p, state.to_dict())
    except OSError as exc:  # the old snapshot (if any) is untouched: the write is atomic
        raise SessionError(f"{p}: cannot write the snapshot: {exc.strerror or exc} (the journal "
                           f"is the source of truth and is intact)") from None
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
    return _from_snapshot(doc, sj)


def _from_snapshot(doc: Any, sj: Path) -> SessionState:
    """A session from a ``session.json`` snapshot, each part checked like a journal record."""
    def need(cond: bool, where: str, what: str) -> None:
        if not cond:
            raise SessionError(f"{sj}: {where}: {what}")

    need(isinstance(doc, dict), "top level", "expected an object")
    header = doc.get("session", {})
    need(isinstance(header, dict), "'session'", "expected an object")
    validate_record({**header, "type": "session"}, f"{sj}: 'session'")
    cameras = doc.get("cameras", {})
    need(isinstance(cameras, dict) and all(isinstance(v, dict) for v in cameras.values()),
         "'cameras'", "expected an object of camera id → object")
    for cid in cameras:
        check_camera_id(cid, f"{sj}: 'cameras'")
    shot_list = doc.get("shots", [])
    need(isinstance(shot_list, list), "'shots'", "expected an array")
    notes = doc.get("notes", [])
    need(isinstance(notes, list), "'notes'", "expected an array")
    frames: dict[tuple[int, int, str], FrameState] = {}
    shots: dict[int, dict[str, Any]] = {}
    for i, shot in enumerate(shot_list):
        where = f"{sj}: shots[{i}]"
        need(isinstance(shot, dict) and isinstance(shot.get("frames", []), list), f"shots[{i}]",
             "expected an object with a 'frames' array")
        info = {k: v for k, v in shot.items() if k != "frames"}
        validate_record({**info, "type": "shot"}, where)
        shots[shot["shot"]] = {k: v for k, v in info.items() if k != "shot"}
        for j, f in enumerate(shot.get("frames", [])):
            fw = f"{where}.frames[{j}]"
            need(isinstance(f, dict), f"shots[{i}].frames[{j}]", "expected an object")
            state = _frame_state(f.get("state"), sj)
            rec = {k: v for k, v in f.items() if k != "state"}
            if state.on_disk:
                validate_record({**rec, "type": "saved"}, fw)
            else:
                validate_record({**{k: v for k, v in rec.items() if k not in ("file", "sha256", "size")},
                                 "type": "planned"}, fw)
            fs = FrameState(f["shot"], f["frame"], f["camera"])
            for k, v in f.items():
                if k == "state":
                    fs.state = state
                elif hasattr(fs, k) and k not in ("shot", "frame", "camera"):
                    setattr(fs, k, v)
            frames[fs.key] = fs
    return SessionState(header, cameras, frames, shots, notes, bool(doc.get("complete")))
