"""The runner's connections: each camera and the shutter box, opened, lost and waited for.

A camera that goes away (a pulled cable, a camera switched off) is not an error of the frame:
:meth:`Connections.camera` keeps reopening it every ``reconnect_poll_s`` (the display shows
WAITING) until ``reconnect_timeout_s`` has passed, then raises :class:`CameraLostError`; the
session stays safe for ``unlight capture resume``. The same holds for the shutter box.

Public objects
--------------
- :class:`CameraLink` — one camera of the rig at run time
- :class:`Connections` — ``camera``, ``drop``, ``box``, ``drop_box``, ``failed``, ``close``
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rigs.errors import UnlightError
from rigs.jsonio import to_jsonable
from rigs.model import BracketPlan, CameraSpec
from rigs.session import FrameStatus

from capture.errors import CameraLostError, CardFullError, StoreFullError, is_link_error
from capture.metrics import Metrics
from capture.recorder import Key, Recorder
from capture.shutterbox import ShutterBox, ShutterBoxError


class CameraFailedError(CameraLostError):
    """Opening a camera failed with an error that is no link or camera error of ours (a
    hostile or broken camera broke the protocol code): the run stops, naming the camera and
    the exception type; the session stays resumable."""


@dataclass
class CameraLink:
    """One camera of the rig at run time."""

    spec: CameraSpec
    plan: BracketPlan
    cam: Any = None
    state: str = "closed"       # closed, connecting, connected, waiting, error
    message: str = ""
    nd: float | None = None     # the ND filter the camera wears now (as last announced)
    ever_connected: bool = False


def ident_line(ident: Any) -> str:
    """A camera's identity in one line (manufacturer, model, serial)."""
    if isinstance(ident, dict):
        parts = [str(ident.get(k)) for k in ("manufacturer", "model", "serial_number", "serial")
                 if ident.get(k)]
        return " ".join(parts)
    return str(ident or "")


class Connections:
    """Opens and reopens the rig's cameras and its shutter box.

    Parameters
    ----------
    links : dict of str to CameraLink
    connect : callable(CameraSpec) -> camera
        Opens a camera (``capture.camera.PtpCamera``'s interface); raises when it is not there.
    open_box : callable() -> ShutterBox, or None
    rec : Recorder
    metrics : Metrics
    reconnect_timeout_s, reconnect_poll_s : float
        How long to wait for a device that went away, and how often to try it meanwhile.
    """

    def __init__(self, links: dict[str, CameraLink], connect: Callable[[CameraSpec], Any],
                 open_box: Callable[[], ShutterBox] | None, rec: Recorder, metrics: Metrics, *,
                 reconnect_timeout_s: float, reconnect_poll_s: float):
        self.links = links
        self.connect = connect
        self.open_box = open_box
        self.rec = rec
        self.display = rec.display
        self.metrics = metrics
        self.timeout_s = reconnect_timeout_s
        self.poll_s = reconnect_poll_s
        self.shutterbox: ShutterBox | None = None
        self.box_free_at = 0.0  # monotonic time when the last release's contacts open

    @property
    def dir(self) -> Path:
        return self.rec.dir

    def camera(self, link: CameraLink) -> Any:
        """The link's open camera; (re)opens it, waiting for it as long as the options say.

        Raises
        ------
        CameraLostError
            It did not come back within the reconnect timeout.
        """
        if link.cam is not None:
            return link.cam
        cid, url = link.spec.id, link.spec.url
        with self.metrics.timed("connect"):
            deadline = time.monotonic() + self.timeout_s
            first_error = None
            while True:
                link.state = "connecting"
                self.display.camera_state(cid, "connecting", "")
                try:
                    cam = self.connect(link.spec)
                    break
                except UnlightError as exc:
                    err = str(exc)
                except OSError as exc:
                    err = f"{type(exc).__name__}: {exc}"
                except Exception as exc:  # noqa: BLE001 - any failure of a camera: one line, not retried
                    err = f"{type(exc).__name__}: {exc}"
                    link.state, link.message = "error", err
                    self.display.camera_state(cid, "error", err)
                    self.rec.note(f"camera {cid}: opening it failed: {err}", "warning", camera=cid)
                    raise CameraFailedError(
                        f"camera {cid} ({url}): opening it failed: {err} (the camera sent "
                        f"something unlight cannot handle); the session is safe: fix the camera, "
                        f"then `unlight capture resume {self.dir}`") from exc
                if first_error is None:
                    first_error = err
                    self.rec.note(f"camera {cid} is not answering ({err}); waiting for it",
                                  level="warning", camera=cid)
                link.state, link.message = "waiting", err
                self.display.camera_state(
                    cid, "waiting", f"camera {cid} ({url}) is gone: reconnect it or switch it "
                    f"on; retrying every {self.poll_s:g} s")
                if time.monotonic() + self.poll_s > deadline:
                    link.state = "error"
                    self.display.camera_state(cid, "error", err)
                    how = "did not come back within" if link.ever_connected else "is not connected: waited"
                    raise CameraLostError(
                        f"camera {cid} ({url}) {how} {self.timeout_s:g} s ({err}); the session is "
                        f"safe: run `unlight capture resume {self.dir}` when it is back")
                time.sleep(self.poll_s)
            link.cam = cam
            link.ever_connected = True
            link.state, link.message = "connected", ""
            ident = to_jsonable(getattr(cam, "identity", None))
            self.rec.log({"type": "camera", "camera": cid, "role": link.spec.role, "url": url,
                          "trigger": link.spec.trigger, "identity": ident})
            if first_error is not None:
                self.rec.note(f"camera {cid} is back", camera=cid)
            self.display.camera_state(cid, "connected", ident_line(ident))
        return cam

    def drop(self, link: CameraLink, why: str) -> None:
        """Close the link's camera (it went away); the next :meth:`camera` reopens it."""
        cam, link.cam = link.cam, None
        link.state, link.message = "waiting", why
        self.display.camera_state(link.spec.id, "waiting", why)
        if cam is not None:
            try:
                cam.close()
            except Exception:  # noqa: BLE001 - it is gone already; closing is a courtesy
                pass

    def box(self) -> ShutterBox:
        """The open shutter box; (re)opens it like :meth:`camera`."""
        if self.shutterbox is not None:
            return self.shutterbox
        if self.open_box is None:
            raise ShutterBoxError("the rig fires cameras by shutter box but no box was given")
        deadline = time.monotonic() + self.timeout_s
        first = None
        while True:
            try:
                box = self.open_box()
                break
            except ShutterBoxError as exc:
                if first is None:
                    first = str(exc)
                    self.rec.note(f"shutter box is not answering ({exc}); waiting for it", "warning")
                self.display.camera_state("shutterbox", "waiting",
                                          f"shutter box: {exc}; check its USB cable")
                if time.monotonic() + self.poll_s > deadline:
                    raise CameraLostError(
                        f"{exc}; it did not come back within {self.timeout_s:g} s; "
                        f"the session is safe: run `unlight capture resume {self.dir}`") from None
                time.sleep(self.poll_s)
        self.shutterbox = box
        info = box.info
        self.rec.log({"type": "note", "level": "info", "message": "shutter box connected",
                      "shutterbox": {"port": box.name, "version": info.version if info else None,
                                     "channels": info.channels if info else None,
                                     "firmware": info.firmware if info else None}})
        self.display.camera_state("shutterbox", "connected",
                                  f"{box.name} fw {info.firmware if info else '?'}")
        return box

    def drop_box(self, why: str) -> None:
        """Close the shutter box (it stopped answering); the next :meth:`box` reopens it."""
        box, self.shutterbox = self.shutterbox, None
        self.display.camera_state("shutterbox", "waiting", why)
        if box is not None:
            box.close()

    def failed(self, link: CameraLink, key: Key, exc: BaseException, doing: str) -> None:
        """Journal a frame failure (→ reshoot) and decide what the camera needs.

        Raises
        ------
        CardFullError
            The camera's card is full: the run stops.
        """
        cid = link.spec.id
        msg = f"{type(exc).__name__}: {exc}"
        st = self.rec.status(key)
        if st is not None and not st.on_disk and st is not FrameStatus.FAILED:
            self.rec.frame(FrameStatus.FAILED, key, error=f"{doing}: {msg}", reshoot=True)
        self.display.message("warning", f"camera {cid}: {doing}: {exc}")
        if isinstance(exc, StoreFullError):
            self.rec.note(f"camera {cid}: card full", "warning", camera=cid)
            raise CardFullError(
                f"camera {cid}: the card is full (shot {key[0]} frame {key[1]}); free "
                f"space or swap the card, then `unlight capture resume {self.dir}`")
        if is_link_error(exc):
            self.drop(link, msg)

    def close(self) -> None:
        """Close every camera and the box (the end of a run)."""
        for link in self.links.values():
            if link.cam is not None:
                try:
                    link.cam.close()
                except Exception:  # noqa: BLE001 - the run is over either way
                    pass
                link.cam = None
        if self.shutterbox is not None:
            self.shutterbox.close()
            self.shutterbox = None
