"""The session runner: synchronized, bracketed capture that loses no frame.

For every shot and every bracket position (frame) the runner sets each camera's exposure,
fires the cameras together (:mod:`capture.release`), waits for each camera's new object,
downloads, verifies and saves it (:mod:`capture.collect`, :mod:`capture.download`) and
journals every step with an fsync (:mod:`capture.recorder`). Cameras and the shutter box that
go away are waited for and reopened (:mod:`capture.links`). Then the next frame.

Each frame walks the state machine of :mod:`rigs.session` (:class:`rigs.session.FrameStatus`)::

    planned → exposure_set → fired → matched → saved [→ deleted]
    any state before saved → failed → planned (a reshoot)

The journal is the only state: running against a session directory that already has one
continues where it stopped (that is what :mod:`capture.resume` prepares), so frames already
saved are not shot again, a ``matched`` frame whose object is still on the camera is
downloaded rather than shot again, and anything else is shot again and marked as a reshoot.

Public objects
--------------
- :class:`SessionRunner` — ``run() -> RunSummary`` (:mod:`capture.metrics`); its
  :class:`RunOptions` and :class:`Hooks` come from :mod:`capture.options`
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from typing import Any

from rigs.errors import SessionError
from rigs.model import CameraSpec, Rig
from rigs.session import FrameStatus, SessionState

from capture import release
from capture.collect import Collector
from capture.display import QuietDisplay
from capture.download import DiskFullError
from capture.errors import BracketError, CameraLostError, CardFullError
from capture.links import CameraLink, Connections
from capture.metrics import Metrics, RunSummary
from capture.options import Hooks, RunOptions
from capture.recorder import Key, Recorder, requested_exposure
from capture.resume import quarantine_orphans
from capture.shutterbox import ShutterBox

__all__ = ["Hooks", "RunOptions", "RunSummary", "SessionRunner"]


class SessionRunner:
    """Run (or continue) a capture session.

    Parameters
    ----------
    session_dir : path-like
        ``S``. If ``S/journal.jsonl`` exists the run continues it (its header must be for
        the same rig name and plan); otherwise a new session is started there.
    rig : Rig
        The validated rig; ``rig_toml`` its source text (kept in the journal for resume).
    plan : str or None
        The bracket plan name (``Rig.plan``); None = the rig's first plan.
    shots : int
        How many shots the session has.
    connect : callable
        ``connect(spec: CameraSpec) -> camera`` opens (or reopens) a camera with the
        interface of ``capture.camera.PtpCamera``; raises when it is not there.
    open_box : callable or None
        ``open_box() -> ShutterBox``; needed when any camera is triggered by the box.
    hooks : Hooks
    display : object or None
        A :class:`capture.display.Display` (or anything with its methods).
    options : RunOptions
    header_extra : dict
        Extra fields for a new session's header (``simulate``, ``seed``, ``quick``).
    """

    def __init__(self, session_dir: str | os.PathLike[str], rig: Rig, *, rig_toml: str,
                 plan: str | None, shots: int, connect: Callable[[CameraSpec], Any],
                 open_box: Callable[[], ShutterBox] | None = None,
                 hooks: Hooks | None = None, display: Any = None,
                 options: RunOptions | None = None, header_extra: dict[str, Any] | None = None):
        self.rig = rig
        self.plan_name = plan or rig.plan_names[0]
        plans = rig.plan(self.plan_name)
        if shots < 1:
            raise SessionError(f"--shots: expected at least 1, got {shots}")
        self.shots = shots
        self.hooks = hooks or Hooks()
        self.opt = options or RunOptions()
        self.links = {c.id: CameraLink(c, plans[c.id]) for c in rig.cameras if c.id in plans}
        if not self.links:
            raise SessionError(f"plan {self.plan_name!r} has no bracket for any camera")
        if self._boxed and open_box is None:
            raise SessionError("the rig fires cameras by shutter box but no box was given")
        self.display = display if display is not None else QuietDisplay()
        self.metrics = Metrics()
        self.rec = Recorder(session_dir, self.display, self.metrics)
        self.dir = self.rec.dir
        self.conn = Connections(self.links, connect, open_box, self.rec, self.metrics,
                                reconnect_timeout_s=self.opt.reconnect_timeout_s,
                                reconnect_poll_s=self.opt.reconnect_poll_s)
        self.collector = Collector(self.conn, self.opt)
        self._tries: dict[Key, int] = {}  # releases of a frame in this run
        self._rig_toml = rig_toml
        self._header_extra = dict(header_extra or {})

    @property
    def _boxed(self) -> bool:
        return any(lk.spec.shutterbox_channel is not None for lk in self.links.values())

    @property
    def state(self) -> SessionState | None:
        """The session's state in memory (None before :meth:`run` opened the journal)."""
        return self.rec.state

    def _keys(self, shots: range | None = None) -> list[Key]:
        return [(s, f, cid) for s in (range(self.shots) if shots is None else shots)
                for f in range(max(lk.plan.frames for lk in self.links.values()))
                for cid, lk in self.links.items() if f < lk.plan.frames]

    # -- the run ------------------------------------------------------------------------
    def run(self) -> RunSummary:
        state = self.rec.open(self.rig, self._rig_toml, self.plan_name, self.shots,
                              self._header_extra)
        self.rec.log({"type": "resume" if len(state.frames) or state.shots else "note",
                      "level": "info", "message": "run started", "pid": os.getpid()})
        self.display.start(self)
        try:
            for link in self.links.values():
                self.conn.camera(link)
            if self._boxed:
                self.conn.box()
            for shot in range(self.shots):
                self._run_shot(shot)
            self._finish()
        finally:
            self.display.stop()
            self.conn.close()
            try:
                self.rec.write_session_json()
            except Exception:  # noqa: BLE001 - the journal is the truth; the snapshot can wait
                pass
            self.rec.close()
        return self.summary()

    def _run_shot(self, shot: int) -> None:
        keys = self._keys(range(shot, shot + 1))
        if all(self.rec.done(k) for k in keys):
            return
        self.rec.shot_started(shot, self.plan_name, self.hooks.shot_info(shot))
        n = max(k[1] for k in keys) + 1
        self.display.shot_started(shot, self.shots, n)
        for key in keys:  # saved by an earlier run whose deletion from the card is pending
            if self.rec.status(key) is FrameStatus.SAVED and self.links[key[2]].spec.delete_after_download:
                self.collector.delete(self.links[key[2]], key)
        t0 = time.perf_counter()
        for frame in range(n):
            self._run_frame(shot, frame)
        self.metrics.per_shot_s.append(time.perf_counter() - t0)
        self.rec.log({"type": "shot", "shot": shot, "complete": True})
        self.rec.write_session_json()

    def _run_frame(self, shot: int, frame: int) -> None:
        t_frame = time.perf_counter()
        fired_any = False
        for _ in range(self.opt.max_attempts + 1):
            todo = [cid for cid, lk in self.links.items()
                    if frame < lk.plan.frames and not self.rec.done((shot, frame, cid))]
            if not todo:
                break
            # releases of this frame in this run (a resume starts counting afresh)
            if max(self._tries.get((shot, frame, c), 0) for c in todo) >= self.opt.max_attempts:
                frames = self.rec.frames
                errs = "; ".join(e for c in todo if (shot, frame, c) in frames
                                 for e in frames[(shot, frame, c)].errors[-1:])
                raise BracketError(
                    f"shot {shot} frame {frame}: gave up after {self.opt.max_attempts} attempts "
                    f"({errs}); the session is safe: fix the cause, then `unlight capture resume {self.dir}`")
            todo = self._recover(shot, frame, todo)  # frames left half-way come first
            if not todo:
                break
            for c in todo:
                self._tries[(shot, frame, c)] = self._tries.get((shot, frame, c), 0) + 1
            self._shoot(shot, frame, todo)
            fired_any = True
        else:
            raise BracketError(f"shot {shot} frame {frame}: not captured after "
                               f"{self.opt.max_attempts} attempts")
        if fired_any:
            self.metrics.per_frame_s.append(time.perf_counter() - t_frame)

    def _recover(self, shot: int, frame: int, todo: list[str]) -> list[str]:
        """Bring frames left half-way to a state from which they can be shot: a matched
        frame is downloaded if its object is still on the camera; a fired one is failed
        (its object cannot be told apart safely); a failed one is planned again (reshoot)."""
        out = []
        for cid in todo:
            key = (shot, frame, cid)
            link = self.links[cid]
            if self.rec.status(key) is FrameStatus.MATCHED and self.collector.recover(link, key):
                self.metrics.recovered += 1
                continue
            if self.rec.status(key) is FrameStatus.FIRED:
                self.rec.frame(FrameStatus.FAILED, key, reshoot=True,
                               error="interrupted after the release: object not matched")
            if self.rec.status(key) is FrameStatus.FAILED:
                self.rec.frame(FrameStatus.PLANNED, key, reshoot=True,
                               requested=requested_exposure(link.plan, frame))
                self.metrics.reshoots += 1
            out.append(cid)
        return out

    def _shoot(self, shot: int, frame: int, cids: list[str]) -> None:
        """One synchronized release of ``cids`` and the collection of their frames."""
        requested = {cid: requested_exposure(self.links[cid].plan, frame) for cid in cids}
        for cid in cids:
            if self.rec.status((shot, frame, cid)) is None:
                self.rec.frame(FrameStatus.PLANNED, (shot, frame, cid), requested=requested[cid])
        for cid in cids:
            self._nd_filter(self.links[cid], shot, frame)
        self.hooks.before_frame(shot, frame, requested)
        self.display.frame_started(shot, frame, cids, requested)

        known = release.prepare(self.conn, shot, frame, cids)
        ready = [c for c in cids if c in known]
        if not ready:
            return
        triggers = release.fire(self.conn, shot, frame, ready, hold_ms=self.opt.hold_ms)
        fired = [cid for cid in ready if cid in triggers]
        for cid in fired:
            self.rec.frame(FrameStatus.FIRED, (shot, frame, cid), trigger=triggers[cid])
        if not fired:
            return
        sk = [t["skew_us"] for t in triggers.values() if t.get("skew_us") is not None]
        if sk and len(fired) > 1:
            self.metrics.trigger_skew_us.append(max(sk))

        results: dict[str, int | BaseException] = {}

        def collect(cid: str) -> None:
            try:
                results[cid] = self.collector.collect(shot, frame, cid, known[cid])
            except BaseException as exc:  # noqa: BLE001 - handled below, in this thread
                results[cid] = exc

        release.together(fired, collect, "collect")
        events = [r for r in results.values() if isinstance(r, int)]
        if len(events) > 1:
            self.metrics.event_skew_ms.append((max(events) - min(events)) / 1e6)
        fatal = None
        for cid in fired:
            r = results.get(cid)
            if isinstance(r, BaseException):
                if isinstance(r, (CardFullError, CameraLostError, DiskFullError)) or not isinstance(r, Exception):
                    fatal = fatal or r
                    continue
                self.conn.failed(self.links[cid], (shot, frame, cid), r, "collecting the frame")
        if fatal is not None:
            raise fatal
        self.display.frame_done(shot, frame, {cid: self.metrics.analysis.get(f"{shot}/{frame}/{cid}")
                                              for cid in fired})

    def _nd_filter(self, link: CameraLink, shot: int, frame: int) -> None:
        """Ask for the ND filter the frame needs (a resumed run asks once: nobody knows what
        the lens wore at the crash)."""
        nd = link.plan.nd[frame]
        if link.nd == nd:
            return
        if link.nd is not None or nd != 0 or self.rec.resumed:
            self.hooks.nd_change(link.spec.id, link.nd, nd)
        if link.nd is not None:
            self.rec.note(f"camera {link.spec.id}: ND {link.nd:g} → {nd:g} from shot {shot} "
                          f"frame {frame}", camera=link.spec.id)
        link.nd = nd

    # -- the end --------------------------------------------------------------------------
    def _finish(self) -> None:
        keys = self._keys()
        missing = [k for k in keys if not self.rec.done(k)]
        if missing:
            raise BracketError(f"{len(missing)} frames not captured, first {missing[0]}")
        moved = quarantine_orphans(self.dir, self.rec.session)
        if moved:
            self.rec.note(f"{len(moved)} file(s) under raw/ belonged to no saved frame: moved "
                          f"to quarantine/ ({moved[0]} …)", "warning", files=moved)
        self.rec.log({"type": "complete", "frames": len(keys)})
        self.rec.session.complete = True

    def summary(self) -> RunSummary:
        """What this run did (also after it stopped with an error)."""
        st = self.rec.state
        keys = self._keys()
        reach = [n["message"] for n in (st.notes if st else [])
                 if n.get("check") == "bracket-reach" and n["message"] not in self.rec.warnings]
        return RunSummary.of(self.metrics, session_dir=str(self.dir),
                             complete=bool(st and st.complete), shots=self.shots,
                             frames_planned=len(keys),
                             frames_saved=sum(1 for k in keys if st and k in st.frames
                                              and st.frames[k].state.on_disk),
                             warnings=reach + list(self.rec.warnings))
