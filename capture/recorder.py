"""The runner's bookkeeping: every step journaled (fsync) and mirrored in memory.

The journal is the only state of a session (:mod:`rigs.session`). :class:`Recorder` appends
to it and keeps a :class:`rigs.session.SessionState` in step with it through the same
:func:`rigs.session.apply_frame_record` that rebuilds a session from disk, under one lock
(cameras are collected in parallel threads).

Public objects
--------------
- :class:`Recorder` — ``open``, ``log``, ``frame``, ``note``, ``write_session_json``, ``close``
- :func:`session_header` — the journal's first record
- :func:`requested_exposure` — a frame's requested exposure, as journaled
"""

from __future__ import annotations

import datetime as _dt
import os
import platform
import threading
import time
from pathlib import Path
from typing import Any

from rigs.errors import SessionError
from rigs.exposure import format_exposure
from rigs.model import BracketPlan, Rig
from rigs.session import (JOURNAL, SCHEMA_VERSION, FrameState, FrameStatus, Journal,
                          SessionState, apply_frame_record, read_journal, rebuild,
                          write_session_json)

from capture.metrics import Metrics

Key = tuple[int, int, str]  # (shot, frame, camera)


def requested_exposure(plan: BracketPlan, frame: int) -> dict[str, Any]:
    """The exposure a frame asks for, as journaled (exact exposure string)."""
    return {
        "exposure_s": format_exposure(plan.exposures_s[frame]),
        "f_number": plan.f_number,
        "iso": plan.iso,
        "nd": plan.nd[frame],
        "nd_transmittance": plan.nd_transmittance(frame),
        "plan": plan.name,
    }


def session_header(rig: Rig, rig_toml: str, plan: str, shots: int, **extra: Any) -> dict[str, Any]:
    """The journal's first record: everything resume needs to carry on (the rig text too)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        unlight_version = version("unlight")
    except PackageNotFoundError:
        unlight_version = "unknown"
    return {
        "type": "session",
        "schema_version": SCHEMA_VERSION,
        "rig": rig.to_dict(),
        "rig_toml": rig_toml,
        "plan": plan,
        "plan_frames": {cid: b.frames for cid, b in rig.plan(plan).items()},
        "shots": shots,
        "host": platform.node(),
        "unlight_version": unlight_version,
        **extra,
    }


class Recorder:
    """The journal of the session in ``session_dir`` and its state in memory.

    Parameters
    ----------
    session_dir : path-like
    display : object
        Told every note (:class:`capture.display.QuietDisplay`'s interface).
    metrics : Metrics
        Journal fsync time is added to its ``"journal"`` step.
    """

    def __init__(self, session_dir: str | os.PathLike[str], display: Any, metrics: Metrics):
        self.dir = Path(session_dir)
        self.display = display
        self.metrics = metrics
        self.journal: Journal | None = None
        self.state: SessionState | None = None
        self.resumed = False   # the journal existed: this run continues it
        self.warnings: list[str] = []
        self._lock = threading.RLock()  # journal + in-memory state move together

    def open(self, rig: Rig, rig_toml: str, plan: str, shots: int,
             header_extra: dict[str, Any]) -> SessionState:
        """Continue the journal in the directory, or start one with :func:`session_header`.

        Raises
        ------
        SessionError
            The directory holds a session of another rig or plan.
        """
        jpath = self.dir / JOURNAL
        records = read_journal(jpath)[0] if jpath.exists() else []
        if records:  # (a journal torn before its header was whole counts as none)
            state = rebuild(records, source=str(jpath))
            h = state.header
            if h.get("rig", {}).get("name") != rig.name or h.get("plan") != plan:
                raise SessionError(
                    f"{self.dir}: already a session of rig {h.get('rig', {}).get('name')!r} plan "
                    f"{h.get('plan')!r}; use `unlight capture resume {self.dir}` or another --out")
            self.journal = Journal(jpath)
            self.resumed = True
        else:
            self.dir.mkdir(parents=True, exist_ok=True)
            self.journal = Journal(jpath)
            hdr = session_header(rig, rig_toml, plan, shots, **header_extra)
            self.journal.append(hdr)
            state = rebuild([hdr])
        self.state = state
        return state

    def log(self, rec: dict[str, Any]) -> None:
        """Append one record (fsync)."""
        with self.metrics.timed("journal"), self._lock:
            if self.journal is None:
                raise SessionError(f"{self.dir}: the journal is not open")
            self.journal.append(rec)

    def frame(self, status: FrameStatus, key: Key, **fields: Any) -> None:
        """Journal a frame's step and apply it to the state in memory."""
        shot, frame, cam = key
        with self._lock:
            self.log({"type": status.value, "shot": shot, "frame": frame, "camera": cam, **fields})
            apply_frame_record(self.frames, status, key, fields, where=f"{self.dir}: runner")

    def note(self, message: str, level: str = "info", **fields: Any) -> None:
        """Journal a note, show it; a warning also goes into the run's summary."""
        self.log({"type": "note", "level": level, "message": message, **fields})
        if level == "warning":
            self.warnings.append(message)
        self.display.message(level, message)

    @property
    def session(self) -> SessionState:
        """The state in memory (once :meth:`open` has run)."""
        if self.state is None:
            raise SessionError(f"{self.dir}: the journal is not open")
        return self.state

    @property
    def frames(self) -> dict[Key, FrameState]:
        return self.session.frames

    def status(self, key: Key) -> FrameStatus | None:
        """The frame's state (None: not planned yet)."""
        fs = self.frames.get(key)
        return fs.state if fs is not None else None

    def done(self, key: Key) -> bool:
        """The frame's file is saved."""
        st = self.status(key)
        return st is not None and st.on_disk

    def write_session_json(self) -> None:
        """Rewrite ``session.json`` from the journal on disk."""
        records, _ = read_journal(self.dir / JOURNAL)
        write_session_json(self.dir, rebuild(records, source=str(self.dir / JOURNAL)))

    def close(self) -> None:
        if self.journal is not None:
            self.journal.close()

    def shot_started(self, shot: int, plan: str, info: dict[str, Any]) -> None:
        """Journal the start of a shot (once; a resumed shot only refreshes ``info``)."""
        known = self.session.shots.get(shot, {})
        if "started" not in known:
            now = time.time()
            # started: the laptop's clock (seconds since the epoch); time_utc: the same as ISO
            # 8601 with its offset, what calibrate's ephemeris check reads (a simulated rig's
            # hooks give their virtual clock's instead)
            rec = {"type": "shot", "shot": shot, "plan": plan, "started": now,
                   "time_utc": _dt.datetime.fromtimestamp(now, _dt.timezone.utc).isoformat(), **info}
            self.log(rec)
            self.session.shots.setdefault(shot, {}).update(
                {k: v for k, v in rec.items() if k not in ("type", "shot")})
        elif info and "cameras" not in known:
            self.log({"type": "shot", "shot": shot, **info})
