"""The session runner: synchronized, bracketed capture that loses no frame.

For every shot and every bracket position (frame) the runner sets each camera's exposure,
fires the cameras together (one shutter-box ``FIRE`` for every camera triggered by
``shutterbox:<n>``, and PTP ``trigger()`` issued to all PTP-triggered cameras at once from
threads released by one barrier), waits for each camera's new object (matched by handle
against the handles the camera had just before the release, never by file name), downloads
it, checks its size, writes it atomically to ``raw/<camera>/<shot:04d>_<frame:02d>.<ext>``
(the extension from the object format) and journals every step with an fsync
(:class:`rigs.session.Journal`). Then the next frame.

Each frame walks the state machine of :mod:`rigs.session`::

    planned → exposure_set → fired → matched → saved [→ deleted]
    any state before saved → failed → planned (a reshoot)

The journal is the only state: running against a session directory that already has one
continues where it stopped (that is what :mod:`capture.resume` does), so frames already saved
are not shot again, a ``matched`` frame whose object is still on the camera is downloaded
rather than shot again, and anything else is shot again and marked as a reshoot.

Public objects
--------------
- :class:`SessionRunner` — ``run() -> RunSummary``
- :class:`RunOptions`, :class:`RunSummary`, :class:`Hooks`
- :class:`BracketError` (a frame could not be captured), :class:`CameraLostError` (a camera
  did not come back in time), :class:`CardFullError` (a camera's card is full)
- :func:`requested_exposure`, :func:`session_header`
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import os
import platform
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

from rigs.atomic import fsync_dir
from rigs.errors import SessionError, UnlightError
from rigs.exposure import format_exposure
from rigs.model import BracketPlan, CameraSpec, Rig
from rigs.session import (
    JOURNAL,
    SCHEMA_VERSION,
    apply_frame_record,
    Journal,
    SessionState,
    raw_path,
    read_journal,
    rebuild,
    write_session_json,
)

from capture.shutterbox import ShutterBox, ShutterBoxError, ShutterBoxRemoteError


class BracketError(UnlightError):
    """A frame could not be captured (after its retries)."""


class CameraLostError(UnlightError):
    """A camera (or the shutter box) went away and did not come back in time."""


class CardFullError(UnlightError):
    """A camera's card is full: the run stops; free space or swap the card, then resume."""


# ---------------------------------------------------------------------------------------
# options, hooks, summary
# ---------------------------------------------------------------------------------------


@dataclass
class RunOptions:
    """How patient and how careful the runner is.

    hold_ms: how long the shutter box holds the release contacts closed.
    object_timeout_s: how long to wait for a camera's new object after the release.
    reconnect_timeout_s: how long to wait for a camera (or box) that went away.
    reconnect_poll_s: how often to try reopening it meanwhile.
    max_attempts: shots of one frame before the run gives up on it (a reshoot is an attempt).
    download_attempts: downloads of one object before the frame is shot again.
    analyze: decode every saved frame for the display's clipped/black fractions.
    """

    hold_ms: int = 100
    object_timeout_s: float = 20.0
    reconnect_timeout_s: float = 300.0
    reconnect_poll_s: float = 1.0
    max_attempts: int = 4
    download_attempts: int = 3
    analyze: bool = True


class Hooks:
    """What the runner tells the outside world; :mod:`sim.rig` uses these to move the
    virtual world along (ND filters, shot schedule, poses). The defaults do nothing."""

    def shot_info(self, shot: int) -> dict[str, Any]:
        """Extra fields for the shot's journal record (simulate: poses and lighting)."""
        return {}

    def before_frame(self, shot: int, frame: int, requested: dict[str, dict[str, Any]]) -> None:
        """Called before the exposures of a frame are set (also before a reshoot)."""

    def nd_change(self, camera: str, nd_from: float | None, nd_to: float) -> None:
        """A camera's bracket needs a different ND filter from this frame on (called before
        the frame's exposure is set; a field rig asks the operator to change the filter)."""


class FieldHooks(Hooks):
    """Real rigs: ask the operator to change ND filters when the bracket says so.

    Parameters
    ----------
    ask : callable(str) -> None
        Shows the request and returns once the filter is on (the display's ``prompt``);
        None: only journal and show a note (filters on motorised wheels, or unattended).
    """

    def __init__(self, ask=None):
        self.ask = ask

    def nd_change(self, camera: str, nd_from: float | None, nd_to: float) -> None:
        if self.ask is None:
            return
        what = "remove the ND filter from" if nd_to == 0 else f"put the ND {nd_to:g} filter on"
        self.ask(f"{what} camera {camera}, then press Enter")


@dataclass
class RunSummary:
    session_dir: str
    complete: bool
    shots: int
    frames_planned: int
    frames_saved: int
    frames_this_run: int
    reshoots: int
    downloads_recovered: int
    timings_s: dict[str, float]
    per_frame_s: list[float]
    per_shot_s: list[float]
    trigger_skew_us: list[float]
    event_skew_ms: list[float]
    warnings: list[str]
    analysis: dict[str, dict[str, Any]] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


# ---------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------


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


def _jsonable(x: Any) -> Any:
    if isinstance(x, Fraction):
        return format_exposure(x)
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return {k: _jsonable(v) for k, v in dataclasses.asdict(x).items()}
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple, set)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (bytes, bytearray)):
        return x.hex()
    if isinstance(x, float) and x != x:
        return None
    if hasattr(x, "isoformat"):
        return x.isoformat()
    if isinstance(x, (str, int, float, bool)) or x is None:
        return x
    if hasattr(x, "__dict__"):
        return {k: _jsonable(v) for k, v in vars(x).items() if not k.startswith("_")}
    return str(x)


def _object_ext(fmt: int) -> str:
    try:
        from capture.ptp.codes import FORMAT_EXTENSIONS
        ext = FORMAT_EXTENSIONS.get(fmt)
    except ImportError:  # pragma: no cover - the PTP layer is part of the package
        ext = None
    return ext or f"fmt{fmt:04x}"


def _is_card_full(exc: BaseException) -> bool:
    try:
        from capture.errors import StoreFullError
    except ImportError:  # pragma: no cover
        return False
    return isinstance(exc, StoreFullError)


def _is_link_error(exc: BaseException) -> bool:
    """The camera (or its link) went away: wait for it and reopen, rather than reshoot."""
    try:
        from capture.errors import DisconnectedError, TransportError, TransportTimeout
    except ImportError:  # pragma: no cover
        return isinstance(exc, (OSError, ConnectionError))
    if isinstance(exc, TransportTimeout):
        return False
    return isinstance(exc, (DisconnectedError, TransportError, ConnectionError, BrokenPipeError))


class _HashingWriter:
    """A file-like sink that hashes and counts what passes to the real file."""

    def __init__(self, f):
        self.f = f
        self.h = hashlib.sha256()
        self.n = 0

    def write(self, data) -> int:
        mv = memoryview(data)
        self.h.update(mv)
        self.f.write(mv)
        self.n += len(mv)
        return len(mv)

    def flush(self) -> None:
        self.f.flush()


def sha256_file(path: str | os.PathLike) -> tuple[str, int]:
    h = hashlib.sha256()
    n = 0
    with open(path, "rb") as f:
        while True:
            b = f.read(1 << 20)
            if not b:
                break
            h.update(b)
            n += len(b)
    return h.hexdigest(), n


def session_header(rig: Rig, rig_toml: str, plan: str, shots: int, **extra: Any) -> dict[str, Any]:
    """The journal's first record: everything resume needs to carry on (the rig text too)."""
    try:
        from importlib.metadata import version
        unlight_version = version("unlight")
    except Exception:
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


# ---------------------------------------------------------------------------------------
# the runner
# ---------------------------------------------------------------------------------------


@dataclass
class _Link:
    """One camera of the rig at run time."""

    spec: CameraSpec
    plan: BracketPlan
    cam: Any = None
    state: str = "closed"       # closed, connecting, connected, waiting, error
    message: str = ""
    nd: float | None = None     # the ND filter the camera wears now (as last announced)
    ever_connected: bool = False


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

    def __init__(self, session_dir, rig: Rig, *, rig_toml: str, plan: str | None, shots: int,
                 connect: Callable[[CameraSpec], Any],
                 open_box: Callable[[], ShutterBox] | None = None,
                 hooks: Hooks | None = None, display: Any = None,
                 options: RunOptions | None = None, header_extra: dict | None = None):
        self.dir = Path(session_dir)
        self.rig = rig
        self.plan_name = plan or rig.plan_names[0]
        self.plans = rig.plan(self.plan_name)
        if shots < 1:
            raise SessionError(f"--shots: expected at least 1, got {shots}")
        self.shots = shots
        self.connect = connect
        self.open_box = open_box
        self.hooks = hooks or Hooks()
        self.opt = options or RunOptions()
        self.links = {c.id: _Link(c, self.plans[c.id]) for c in rig.cameras if c.id in self.plans}
        if not self.links:
            raise SessionError(f"plan {self.plan_name!r} has no bracket for any camera")
        if any(l.spec.shutterbox_channel is not None for l in self.links.values()) and open_box is None:
            raise SessionError("the rig fires cameras by shutter box but no box was given")
        from capture.display import Display, QuietDisplay  # noqa: F401  (interface)
        self.display = display if display is not None else QuietDisplay()
        self.box: ShutterBox | None = None
        self._box_free_at = 0.0
        self._tries: dict[tuple[int, int, str], int] = {}
        self._resumed = False
        self._jlock = threading.RLock()  # journal + in-memory state move together
        self._rig_toml = rig_toml
        self._header_extra = dict(header_extra or {})
        self.timings: dict[str, float] = {k: 0.0 for k in
                                          ("exposure", "trigger", "event_wait", "download",
                                           "fsync", "journal", "analyze", "connect")}
        self.per_frame_s: list[float] = []
        self.per_shot_s: list[float] = []
        self.trigger_skew_us: list[float] = []
        self.event_skew_ms: list[float] = []
        self.warnings: list[str] = []
        self.analysis: dict[str, dict[str, Any]] = {}
        self.frames_this_run = 0
        self.reshoots = 0
        self.recovered = 0
        self.journal: Journal | None = None
        self.state: SessionState | None = None

    # -- journal ------------------------------------------------------------------------
    def _log(self, rec: dict[str, Any]) -> None:
        t0 = time.perf_counter()
        with self._jlock:
            assert self.journal is not None
            self.journal.append(rec)
        self.timings["journal"] += time.perf_counter() - t0

    def _frame(self, typ: str, fs_key: tuple[int, int, str], **fields: Any) -> None:
        shot, frame, cam = fs_key
        with self._jlock:
            self._log({"type": typ, "shot": shot, "frame": frame, "camera": cam, **fields})
            self._apply(typ, fs_key, fields)

    def _apply(self, typ: str, key, fields: dict[str, Any]) -> None:
        """Keep the in-memory state in step with the journal (the same code as rebuild)."""
        assert self.state is not None
        apply_frame_record(self.state.frames, typ, key, fields, where=f"{self.dir}: runner")

    def _note(self, message: str, level: str = "info", **fields: Any) -> None:
        self._log({"type": "note", "level": level, "message": message, **fields})
        if level == "warning":
            self.warnings.append(message)
        self.display.message(level, message)

    def _write_session_json(self) -> None:
        records, _ = read_journal(self.dir / JOURNAL)
        write_session_json(self.dir, rebuild(records, source=str(self.dir / JOURNAL)))

    def _open_journal(self) -> None:
        jpath = self.dir / JOURNAL
        records = read_journal(jpath)[0] if jpath.exists() else []
        if records:  # (a journal torn before its header was whole counts as none)
            state = rebuild(records, source=str(jpath))
            h = state.header
            if h.get("rig", {}).get("name") != self.rig.name or h.get("plan") != self.plan_name:
                raise SessionError(
                    f"{self.dir}: already a session of rig {h.get('rig', {}).get('name')!r} plan "
                    f"{h.get('plan')!r}; use `unlight capture resume {self.dir}` or another --out")
            self.journal = Journal(jpath)
            self.state = state
            self._resumed = True
        else:
            self.dir.mkdir(parents=True, exist_ok=True)
            self.journal = Journal(jpath)
            hdr = session_header(self.rig, self._rig_toml, self.plan_name, self.shots,
                                 **self._header_extra)
            self.journal.append(hdr)
            self.state = rebuild([hdr])

    # -- connections --------------------------------------------------------------------
    def _ensure_camera(self, link: _Link) -> Any:
        if link.cam is not None:
            return link.cam
        t0 = time.perf_counter()
        deadline = time.monotonic() + self.opt.reconnect_timeout_s
        first_error = None
        while True:
            link.state = "connecting"
            self.display.camera_state(link.spec.id, "connecting", "")
            try:
                cam = self.connect(link.spec)
                break
            except UnlightError as exc:
                err = str(exc)
            except OSError as exc:
                err = f"{type(exc).__name__}: {exc}"
            if first_error is None:
                first_error = err
                self._note(f"camera {link.spec.id} is not answering ({err}); waiting for it",
                           level="warning", camera=link.spec.id)
            link.state, link.message = "waiting", err
            self.display.camera_state(
                link.spec.id, "waiting",
                f"camera {link.spec.id} ({link.spec.url}) is gone: reconnect it or switch it on; "
                f"retrying every {self.opt.reconnect_poll_s:g} s")
            if time.monotonic() + self.opt.reconnect_poll_s > deadline:
                link.state = "error"
                self.display.camera_state(link.spec.id, "error", err)
                how = ("did not come back within" if link.ever_connected
                       else "is not connected: waited")
                raise CameraLostError(
                    f"camera {link.spec.id} ({link.spec.url}) {how} "
                    f"{self.opt.reconnect_timeout_s:g} s ({err}); the session is safe: run "
                    f"`unlight capture resume {self.dir}` when it is back")
            time.sleep(self.opt.reconnect_poll_s)
        link.cam = cam
        link.ever_connected = True
        link.state, link.message = "connected", ""
        ident = _jsonable(getattr(cam, "identity", None))
        self._log({"type": "camera", "camera": link.spec.id, "role": link.spec.role,
                   "url": link.spec.url, "trigger": link.spec.trigger, "identity": ident})
        if first_error is not None:
            self._note(f"camera {link.spec.id} is back", camera=link.spec.id)
        self.display.camera_state(link.spec.id, "connected", _ident_line(ident))
        self.timings["connect"] += time.perf_counter() - t0
        return cam

    def _drop_camera(self, link: _Link, why: str) -> None:
        cam, link.cam = link.cam, None
        link.state, link.message = "waiting", why
        self.display.camera_state(link.spec.id, "waiting", why)
        if cam is not None:
            try:
                cam.close()
            except Exception:
                pass

    def _ensure_box(self) -> ShutterBox:
        if self.box is not None:
            return self.box
        assert self.open_box is not None
        deadline = time.monotonic() + self.opt.reconnect_timeout_s
        first = None
        while True:
            try:
                self.box = self.open_box()
                break
            except ShutterBoxError as exc:
                if first is None:
                    first = str(exc)
                    self._note(f"shutter box is not answering ({exc}); waiting for it", "warning")
                self.display.camera_state("shutterbox", "waiting",
                                          f"shutter box: {exc}; check its USB cable")
                if time.monotonic() + self.opt.reconnect_poll_s > deadline:
                    raise CameraLostError(
                        f"{exc}; it did not come back within {self.opt.reconnect_timeout_s:g} s; "
                        f"the session is safe: run `unlight capture resume {self.dir}`") from None
                time.sleep(self.opt.reconnect_poll_s)
        info = self.box.info
        self._log({"type": "note", "level": "info", "message": "shutter box connected",
                   "shutterbox": {"port": self.box.name, "version": info.version if info else None,
                                  "channels": info.channels if info else None,
                                  "firmware": info.firmware if info else None}})
        self.display.camera_state("shutterbox", "connected",
                                  f"{self.box.name} fw {info.firmware if info else '?'}")
        return self.box

    def _drop_box(self, why: str) -> None:
        box, self.box = self.box, None
        self.display.camera_state("shutterbox", "waiting", why)
        if box is not None:
            box.close()

    # -- the run ------------------------------------------------------------------------
    def run(self) -> RunSummary:
        self._open_journal()
        assert self.state is not None
        self._log({"type": "resume" if len(self.state.frames) or self.state.shots else "note",
                   "level": "info", "message": "run started", "pid": os.getpid()})
        self.display.start(self)
        try:
            for link in self.links.values():
                self._ensure_camera(link)
            if any(l.spec.shutterbox_channel is not None for l in self.links.values()):
                self._ensure_box()
            for shot in range(self.shots):
                self._run_shot(shot)
            self._finish()
        finally:
            self.display.stop()
            for link in self.links.values():
                if link.cam is not None:
                    try:
                        link.cam.close()
                    except Exception:
                        pass
                    link.cam = None
            if self.box is not None:
                self.box.close()
                self.box = None
            try:
                self._write_session_json()
            except Exception:
                pass
            if self.journal is not None:
                self.journal.close()
        return self.summary()

    def _frames_of_shot(self, shot: int) -> int:
        return max(l.plan.frames for l in self.links.values())

    def _done(self, key) -> bool:
        fs = self.state.frames.get(key)
        return fs is not None and fs.state in ("saved", "deleted")

    def _run_shot(self, shot: int) -> None:
        n = self._frames_of_shot(shot)
        keys = [(shot, f, cid) for f in range(n) for cid, l in self.links.items() if f < l.plan.frames]
        if all(self._done(k) for k in keys):
            return
        if shot not in self.state.shots or "started" not in self.state.shots[shot]:
            rec = {"type": "shot", "shot": shot, "plan": self.plan_name, "started": time.time(),
                   **self.hooks.shot_info(shot)}
            self._log(rec)
            self.state.shots.setdefault(shot, {}).update(
                {k: v for k, v in rec.items() if k not in ("type", "shot")})
        else:
            info = self.hooks.shot_info(shot)  # simulate: put the world back at this shot
            if info and "cameras" not in self.state.shots[shot]:
                self._log({"type": "shot", "shot": shot, **info})
        self.display.shot_started(shot, self.shots, n)
        for key in keys:  # saved by an earlier run whose deletion from the card is pending
            fs = self.state.frames.get(key)
            if fs is not None and fs.state == "saved" and self.links[key[2]].spec.delete_after_download:
                self._delete(self.links[key[2]], key)
        t0 = time.perf_counter()
        for frame in range(n):
            self._run_frame(shot, frame)
        self.per_shot_s.append(time.perf_counter() - t0)
        self._log({"type": "shot", "shot": shot, "complete": True})
        self._write_session_json()

    def _run_frame(self, shot: int, frame: int) -> None:
        t_frame = time.perf_counter()
        fired_any = False
        for attempt in range(self.opt.max_attempts + 1):
            todo = [cid for cid, l in self.links.items()
                    if frame < l.plan.frames and not self._done((shot, frame, cid))]
            if not todo:
                break
            # releases of this frame in this run (a resume starts counting afresh)
            if max(self._tries.get((shot, frame, c), 0) for c in todo) >= self.opt.max_attempts:
                errs = "; ".join(e for c in todo if (shot, frame, c) in self.state.frames
                                 for e in self.state.frames[(shot, frame, c)].errors[-1:])
                raise BracketError(
                    f"shot {shot} frame {frame}: gave up after {self.opt.max_attempts} attempts "
                    f"({errs}); the session is safe: fix the cause, then `unlight capture resume {self.dir}`")
            # first: frames left half-way by an earlier run or attempt
            todo = self._recover(shot, frame, todo)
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
            self.per_frame_s.append(time.perf_counter() - t_frame)

    def _recover(self, shot: int, frame: int, todo: list[str]) -> list[str]:
        """Bring frames left half-way to a state from which they can be shot: a matched
        frame is downloaded if its object is still on the camera; a fired one is failed
        (its object cannot be told apart safely); a failed one is planned again (reshoot);
        a saved one that still has to be deleted from the card is deleted."""
        out = []
        for cid in todo:
            key = (shot, frame, cid)
            link = self.links[cid]
            fs = self.state.frames.get(key)
            st = fs.state if fs else None
            if st == "matched":
                if self._download_existing(link, key):
                    self.recovered += 1
                    continue
                st = self.state.frames[key].state
            if st == "fired":
                self._frame("failed", key, error="interrupted after the release: object not matched",
                            reshoot=True)
                st = "failed"
            if st == "failed":
                self._frame("planned", key, requested=requested_exposure(link.plan, frame), reshoot=True)
                self.reshoots += 1
            out.append(cid)
        return out

    def _download_existing(self, link: _Link, key) -> bool:
        """A matched frame from an earlier run or attempt: download its object if the camera
        still has it (same handle, same size and format); else fail it (→ reshoot)."""
        fs = self.state.frames[key]
        cam = self._ensure_camera(link)
        want = fs.object or {}
        try:
            info = cam.object_info(fs.handle)
        except Exception as exc:  # noqa: BLE001 - any answer but the object means: not there
            if _is_link_error(exc):
                self._drop_camera(link, f"{type(exc).__name__}: {exc}")
                return self._download_existing(link, key) if self._reconnect(link) else False
            self._frame("failed", key, error=f"object {fs.handle} no longer on the camera ({exc})",
                        reshoot=True)
            return False
        if (getattr(info, "compressed_size", None) != want.get("size")
                or getattr(info, "format", None) != want.get("format")
                or str(getattr(info, "capture_date", "")) != str(want.get("capture_date", ""))):
            self._frame("failed", key, error=f"object {fs.handle} on the camera is not the one "
                        f"matched (size/format/date differ)", reshoot=True)
            return False
        self._note(f"shot {key[0]} frame {key[1]} {key[2]}: object {fs.handle} still on the "
                   f"camera: downloading it instead of shooting again", camera=key[2])
        try:
            return self._download(link, key, fs.handle, info)
        except (CameraLostError, CardFullError, SessionError):
            raise
        except Exception as exc:  # noqa: BLE001 - the camera refused: shoot the frame again
            if self.state.frames[key].state == "matched":
                self._frame("failed", key, error=f"downloading object {fs.handle}: "
                            f"{type(exc).__name__}: {exc}", reshoot=True)
            if _is_link_error(exc):
                self._drop_camera(link, str(exc))
            return False

    def _reconnect(self, link: _Link) -> bool:
        self._ensure_camera(link)
        return True

    # -- one synchronized release ---------------------------------------------------------
    def _shoot(self, shot: int, frame: int, cids: list[str]) -> None:
        requested = {cid: requested_exposure(self.links[cid].plan, frame) for cid in cids}
        for cid in cids:
            key = (shot, frame, cid)
            if key not in self.state.frames:
                self._frame("planned", key, requested=requested[cid])
        for cid in cids:
            link = self.links[cid]
            nd = link.plan.nd[frame]
            if link.nd != nd:
                # a resumed run does not know which filter the lens wears after the crash
                if link.nd is not None or nd != 0 or self._resumed:
                    self.hooks.nd_change(cid, link.nd, nd)
                if link.nd is not None:
                    self._note(f"camera {cid}: ND {link.nd:g} → {nd:g} from shot {shot} frame {frame}",
                               camera=cid)
                link.nd = nd
        self.hooks.before_frame(shot, frame, requested)
        self.display.frame_started(shot, frame, cids, requested)

        # 1-2. every camera at once: its exposure, then the handles it has right before the
        # release (events drained first) — the new object is the one not among them
        t0 = time.perf_counter()
        known: dict[str, set[int]] = {}
        errs: dict[str, tuple[BaseException, str]] = {}

        def prepare(cid: str) -> None:
            link, key = self.links[cid], (shot, frame, cid)
            doing = "setting the exposure"
            try:
                cam = self._ensure_camera(link)
                p = link.plan
                rep = cam.set_exposure(exposure_s=p.exposures_s[frame], f_number=p.f_number, iso=p.iso)
                self._frame("exposure_set", key, reported=_jsonable(rep))
                doing = "listing the card"
                cam.drain_events()
                known[cid] = set(cam.handles())
            except BaseException as exc:  # noqa: BLE001 - sorted out after the join
                errs[cid] = (exc, doing)

        threads = [threading.Thread(target=prepare, args=(c,), name=f"prepare-{c}") for c in cids]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        self.timings["exposure"] += time.perf_counter() - t0
        for exc, _ in errs.values():
            if isinstance(exc, (CameraLostError, CardFullError)) or not isinstance(exc, Exception):
                raise exc
        for cid, (exc, doing) in errs.items():
            self._camera_failed(self.links[cid], (shot, frame, cid), exc, doing)
        ready = [c for c in cids if c in known]
        if not ready:
            return

        # 3. fire together
        t0 = time.perf_counter()
        triggers = self._fire(shot, frame, ready)
        self.timings["trigger"] += time.perf_counter() - t0
        fired = [cid for cid in ready if cid in triggers]
        for cid in fired:
            self._frame("fired", (shot, frame, cid), trigger=triggers[cid])
        if not fired:
            return
        sk = [t.get("skew_us") for t in triggers.values() if t.get("skew_us") is not None]
        if sk and len(fired) > 1:
            self.trigger_skew_us.append(max(sk))

        # 4. each camera: wait for its new object, download, verify, write (in parallel)
        results: dict[str, Any] = {}

        def worker(cid: str) -> None:
            try:
                results[cid] = self._collect(shot, frame, cid, known[cid])
            except BaseException as exc:  # noqa: BLE001 - handled below, in this thread
                results[cid] = exc

        threads = [threading.Thread(target=worker, args=(cid,), name=f"collect-{cid}") for cid in fired]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        events = [r for r in results.values() if isinstance(r, int)]
        if len(events) > 1:
            self.event_skew_ms.append((max(events) - min(events)) / 1e6)
        fatal = None
        for cid in fired:
            r = results.get(cid)
            if isinstance(r, BaseException):
                if isinstance(r, (CardFullError, CameraLostError)) or not isinstance(r, Exception):
                    fatal = fatal or r
                    continue
                self._camera_failed(self.links[cid], (shot, frame, cid), r, "collecting the frame")
        if fatal is not None:
            raise fatal
        self.display.frame_done(shot, frame, {cid: self.analysis.get(f"{shot}/{frame}/{cid}")
                                              for cid in fired})

    def _fire(self, shot: int, frame: int, cids: list[str]) -> dict[str, dict[str, Any]]:
        out: dict[str, dict[str, Any]] = {}
        boxed = [c for c in cids if self.links[c].spec.shutterbox_channel is not None]
        ptp = [c for c in cids if self.links[c].spec.shutterbox_channel is None]
        barrier = threading.Barrier(len(ptp) + (1 if boxed else 0)) if ptp else None
        errors: dict[str, BaseException] = {}

        def fire_box() -> None:
            chans = {self.links[c].spec.shutterbox_channel: c for c in boxed}
            try:
                box = self._ensure_box()
                # the contacts of the last release are held for hold_ms: fire after they open
                wait = self._box_free_at - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
                if barrier is not None:
                    barrier.wait(timeout=10)
                try:
                    res = box.fire(sorted(chans), hold_ms=self.opt.hold_ms)
                except ShutterBoxRemoteError as exc:
                    if exc.code != 5:  # not "busy": a real refusal
                        raise
                    time.sleep(self.opt.hold_ms / 1000 + 0.01)
                    res = box.fire(sorted(chans), hold_ms=self.opt.hold_ms)
                self._box_free_at = time.monotonic() + self.opt.hold_ms / 1000 + 0.002
            except BaseException as exc:  # noqa: BLE001 - sorted out after the join
                if barrier is not None:
                    barrier.abort()
                for c in boxed:
                    errors[c] = exc
                return
            for ch, c in chans.items():
                out[c] = {"method": "shutterbox", "channel": ch, "box_us": res.box_us[ch],
                          "host_send_ns": res.host_send_ns, "host_reply_ns": res.host_reply_ns,
                          "host_ns": (res.host_send_ns + res.host_reply_ns) // 2,
                          "hold_ms": res.hold_ms, "skew_us": res.skew_us}

        def fire_ptp(c: str) -> None:
            try:
                barrier.wait(timeout=10)
                t_ns = self.links[c].cam.trigger()
                out[c] = {"method": "ptp", "host_ns": int(t_ns)}
            except BaseException as exc:  # noqa: BLE001
                if barrier is not None:
                    barrier.abort()
                errors[c] = exc

        threads = [threading.Thread(target=fire_ptp, args=(c,)) for c in ptp]
        if boxed:
            threads.append(threading.Thread(target=fire_box))
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        ptp_times = [out[c]["host_ns"] for c in ptp if c in out]
        host_skew_us = (max(ptp_times) - min(ptp_times)) / 1000 if len(ptp_times) > 1 else 0.0
        if boxed and ptp:
            all_t = [out[c]["host_ns"] for c in out]
            host_skew_us = (max(all_t) - min(all_t)) / 1000
        for c in ptp:
            if c in out:
                out[c]["skew_us"] = host_skew_us
        for exc in errors.values():
            if isinstance(exc, (CameraLostError, CardFullError)) or not isinstance(exc, Exception):
                raise exc
        for c, exc in errors.items():
            key = (shot, frame, c)
            if isinstance(exc, ShutterBoxError):
                self._frame("failed", key, error=f"shutter box: {exc}", reshoot=True)
                self.display.message("warning", f"shutter box: {exc}")
            else:
                self._camera_failed(self.links[c], key, exc, "triggering")
        if any(isinstance(e, ShutterBoxError) for e in errors.values()):
            self._drop_box(str(next(e for e in errors.values() if isinstance(e, ShutterBoxError))))
        return out

    def _collect(self, shot: int, frame: int, cid: str, known: set[int]) -> int:
        """Wait for the camera's new object, journal the match, download it. Returns the
        host time of the object event (ns)."""
        link, key = self.links[cid], (shot, frame, cid)
        cam = link.cam
        t0 = time.perf_counter()
        obj = cam.wait_object(timeout_s=self.opt.object_timeout_s, known_handles=known)
        self.timings["event_wait"] += time.perf_counter() - t0
        info = obj.info
        try:
            cam_time = _jsonable(cam.camera_time())
        except Exception:  # noqa: BLE001 - a camera without a clock property still captures
            cam_time = None
        obj_rec = {"format": int(info.format), "size": int(info.compressed_size),
                   "filename": str(getattr(info, "filename", "")),
                   "capture_date": str(getattr(info, "capture_date", "")),
                   "storage_id": int(getattr(info, "storage_id", 0)),
                   "event_time_ns": int(obj.event_time_ns) if obj.event_time_ns else None,
                   "camera_time": cam_time}
        self._frame("matched", key, handle=int(obj.handle), object=obj_rec)
        self._download(link, key, int(obj.handle), info)
        return int(obj.event_time_ns or 0)

    def _download(self, link: _Link, key, handle: int, info) -> bool:
        """Download ``handle`` to the frame's path, journal ``saved``, delete it from the card
        when the rig says so.

        The bytes go to a temporary file beside the target while being hashed; the size is
        checked against the ObjectInfo, then fsync, rename, fsync of the directory (a reader
        never sees half a file). After a disconnect the camera is waited for and the download
        continues where it stopped (GetPartialObject from the bytes already on disk), after
        checking that the handle still names the same object."""
        shot, frame, cid = key
        ext = _object_ext(int(info.format))
        rel = raw_path(cid, shot, frame, ext)
        dest = self.dir / rel
        expected = int(info.compressed_size)
        dest.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{dest.name}.", suffix=".part", dir=dest.parent)
        f = os.fdopen(fd, "wb")
        w = _HashingWriter(f)

        def progress(done, total=expected, *_):
            self.display.download_progress(cid, int(done), int(total or expected))

        try:
            for attempt in range(1, self.opt.download_attempts + 1):
                cam = self._ensure_camera(link)
                if attempt > 1:  # after a reconnect: does the handle still name this object?
                    again = cam.object_info(handle)
                    if (int(again.compressed_size), int(again.format)) != (expected, int(info.format)):
                        self._note(f"camera {cid}: object {handle} changed while it was away "
                                   f"(size/format); shooting the frame again", "warning", camera=cid)
                        break
                    if w.n:
                        self._note(f"camera {cid}: continuing the download of shot {shot} frame "
                                   f"{frame} at byte {w.n} of {expected}", camera=cid)
                t0 = time.perf_counter()
                self.display.download_progress(cid, w.n, expected)
                try:
                    cam.download(handle, w, offset=w.n, progress=progress, size=expected)
                except Exception as exc:  # noqa: BLE001
                    self.timings["download"] += time.perf_counter() - t0
                    if not _is_link_error(exc):
                        raise
                    self._drop_camera(link, f"disconnected during download: {exc}")
                    self._note(f"camera {cid}: disconnected while downloading shot {shot} frame "
                               f"{frame} ({w.n} of {expected} bytes on disk: {exc}); will continue "
                               f"when it is back", "warning", camera=cid)
                    continue
                t1 = time.perf_counter()
                self.timings["download"] += t1 - t0
                if w.n != expected:
                    self._note(f"camera {cid}: object {handle}: downloaded {w.n} bytes, the camera "
                               f"announced {expected}; downloading again", "warning", camera=cid)
                    f.seek(0)
                    f.truncate()
                    w = _HashingWriter(f)
                    continue
                f.flush()
                os.fsync(f.fileno())
                f.close()
                os.replace(tmp, dest)
                fsync_dir(dest.parent)
                self.timings["fsync"] += time.perf_counter() - t1
                self._frame("saved", key, file=rel, sha256=w.h.hexdigest(), size=w.n, ext=ext)
                self.frames_this_run += 1
                self.display.download_progress(cid, expected, expected)
                if self.opt.analyze:
                    t0 = time.perf_counter()
                    self.analysis[f"{shot}/{frame}/{cid}"] = _analyze_quietly(dest)
                    self.timings["analyze"] += time.perf_counter() - t0
                    self._check_reach(shot, frame, cid)
                if link.spec.delete_after_download:
                    self._delete(link, key)
                return True
            self._frame("failed", key, error=f"download of object {handle} failed "
                        f"{self.opt.download_attempts} times", reshoot=True)
            return False
        finally:
            if not f.closed:
                f.close()
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)

    def _check_reach(self, shot: int, frame: int, cid: str) -> None:
        """Right after the frame that decides it: does the bracket reach the sun (the probe's
        darkest frame has no clipped photosite — approximately: the sun on the mirror ball)
        and the shadows (at most 1 % black photosites in the structure's brightest frame)?"""
        w = _reach_warning(self.links[cid], shot, frame, self.analysis.get(f"{shot}/{frame}/{cid}"))
        if w:
            self._note(w, "warning", camera=cid, shot=shot, frame=frame, check="bracket-reach")

    def _delete(self, link: _Link, key) -> None:
        """Delete a saved frame's object from the card, only after checking the file on disk
        against the journaled size and sha256."""
        fs = self.state.frames[key]
        path = self.dir / fs.file
        try:
            digest, size = sha256_file(path)
        except OSError as exc:
            raise SessionError(f"{path}: cannot verify before deleting from the card: {exc}") from None
        if digest != fs.sha256 or size != fs.size:
            raise SessionError(f"{path}: does not match its journaled sha256/size; "
                               f"not deleting object {fs.handle} from camera {key[2]}")
        cam = self._ensure_camera(link)
        try:
            cam.delete(fs.handle)
        except Exception as exc:  # noqa: BLE001 - keep the object; note it
            if _is_link_error(exc):
                self._drop_camera(link, str(exc))
            self._note(f"camera {key[2]}: could not delete object {fs.handle} from the card ({exc}); "
                       f"it stays there", "warning", camera=key[2])
            return
        self._frame("deleted", key, handle=fs.handle)

    def _camera_failed(self, link: _Link, key, exc: BaseException, doing: str) -> None:
        """Journal a frame failure (→ reshoot) and decide what the camera needs."""
        fs = self.state.frames.get(key)
        msg = f"{type(exc).__name__}: {exc}"
        if fs is not None and fs.state in ("planned", "exposure_set", "fired", "matched"):
            self._frame("failed", key, error=f"{doing}: {msg}", reshoot=True)
        self.display.message("warning", f"camera {link.spec.id}: {doing}: {exc}")
        if _is_card_full(exc):
            self._note(f"camera {link.spec.id}: card full", "warning", camera=link.spec.id)
            raise CardFullError(
                f"camera {link.spec.id}: the card is full (shot {key[0]} frame {key[1]}); free "
                f"space or swap the card, then `unlight capture resume {self.dir}`")
        if _is_link_error(exc):
            self._drop_camera(link, msg)

    # -- the end --------------------------------------------------------------------------
    def _finish(self) -> None:
        keys = [(s, f, cid) for s in range(self.shots) for cid, l in self.links.items()
                for f in range(l.plan.frames)]
        missing = [k for k in keys if not self._done(k)]
        if missing:
            raise BracketError(f"{len(missing)} frames not captured, first {missing[0]}")
        from capture.resume import quarantine_orphans
        moved = quarantine_orphans(self.dir, self.state)
        if moved:
            self._note(f"{len(moved)} file(s) under raw/ belonged to no saved frame: moved to "
                       f"quarantine/ ({moved[0]} …)", "warning", files=moved)
        self._log({"type": "complete", "frames": len(keys)})
        self.state.complete = True

    def summary(self) -> RunSummary:
        st = self.state
        keys = [(s, f, cid) for s in range(self.shots) for cid, l in self.links.items()
                for f in range(l.plan.frames)]
        return RunSummary(
            session_dir=str(self.dir), complete=bool(st and st.complete), shots=self.shots,
            frames_planned=len(keys),
            frames_saved=sum(1 for k in keys if st and k in st.frames
                             and st.frames[k].state in ("saved", "deleted")),
            frames_this_run=self.frames_this_run, reshoots=self.reshoots,
            downloads_recovered=self.recovered, timings_s=dict(self.timings),
            per_frame_s=list(self.per_frame_s), per_shot_s=list(self.per_shot_s),
            trigger_skew_us=list(self.trigger_skew_us),
            event_skew_ms=list(self.event_skew_ms),
            warnings=[n["message"] for n in (st.notes if st else [])
                      if n.get("check") == "bracket-reach" and n["message"] not in self.warnings]
            + list(self.warnings),
            analysis=dict(self.analysis))


def _ident_line(ident: Any) -> str:
    if isinstance(ident, dict):
        parts = [str(ident.get(k)) for k in ("manufacturer", "model", "serial_number", "serial")
                 if ident.get(k)]
        return " ".join(parts)
    return str(ident or "")


def _analyze_quietly(path: Path) -> dict[str, Any] | None:
    from capture.display import analyze_raw

    try:
        return analyze_raw(path)
    except Exception as exc:  # noqa: BLE001 - analysis is advice; a capture never fails on it
        return {"error": f"{type(exc).__name__}: {exc}"}


def _reach_warning(link: _Link, shot: int, frame: int, a: dict[str, Any] | None) -> str | None:
    """The warning for ``frame`` if it is the one that shows the bracket falls short."""
    if not a or "clipped" not in a:
        return None
    p, cid = link.plan, link.spec.id
    eff = [float(p.exposures_s[i]) * p.nd_transmittance(i) / p.f_number ** 2 for i in range(p.frames)]
    darkest, brightest = eff.index(min(eff)), eff.index(max(eff))
    if link.spec.role == "probe" and frame == darkest and a["clipped"] > 0:
        return (f"shot {shot}: probe {cid}'s darkest frame ({frame}) is still clipped "
                f"({a['clipped']:.3%} of photosites): the bracket does not reach the sun "
                f"(add ND or a shorter exposure)")
    if link.spec.role == "structure" and frame == brightest and a["black"] > 0.01:
        return (f"shot {shot}: {cid}'s brightest frame ({frame}) still has {a['black']:.2%} "
                f"black photosites: the bracket does not reach the shadows (add a longer exposure)")
    return None
