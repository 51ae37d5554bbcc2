"""One synchronized release: every camera's exposure, then all fired together.

:func:`prepare` sets each camera's exposure and lists its card, all cameras at once (one
thread each): the new object after the release is the one whose handle was not there.
:func:`fire` then releases them together: one shutter-box ``FIRE`` for every camera triggered
by ``shutterbox:<n>`` (every channel closes in the same instant, by the box's clock) and PTP
``InitiateCapture`` for the cameras triggered by ``ptp``, from threads held by one barrier so
that they leave at once; the box's thread waits at the same barrier.

A camera that fails here fails its frame (journaled, shot again later); a lost camera or a
full card stops the release (:class:`CameraLostError`, :class:`CardFullError`).

Public objects
--------------
- :func:`prepare` → the handles on each camera's card before the release
- :func:`fire` → each fired camera's trigger record (method, host and box times, skew)
- :func:`together` — one thread per camera, joined
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

from rigs.jsonio import to_jsonable
from rigs.session import FrameStatus

from capture.errors import CameraLostError, CardFullError
from capture.links import Connections
from capture.shutterbox import ShutterBoxError, ShutterBoxRemoteError

BUSY = 5          # the box's "busy" error code (docs/shutterbox.md): a channel still held
BARRIER_S = 10.0  # how long a release thread waits for the others


def together(cids: list[str], work: Callable[[str], None], name: str) -> None:
    """Run ``work(cid)`` for every camera at once, one thread each, and wait for all."""
    threads = [threading.Thread(target=work, args=(c,), name=f"{name}-{c}") for c in cids]
    for t in threads:
        t.start()
    for t in threads:
        t.join()


def _fatal(errors: list[BaseException]) -> None:
    """Raise the first error that stops the run (a lost camera, a full card, an interrupt)."""
    for exc in errors:
        if isinstance(exc, (CameraLostError, CardFullError)) or not isinstance(exc, Exception):
            raise exc


def prepare(conn: Connections, shot: int, frame: int, cids: list[str]) -> dict[str, set[int]]:
    """Set the frame's exposure on every camera and list its card; the cameras that are ready.

    Returns
    -------
    dict of camera id to the set of object handles on its card right before the release.
    """
    known: dict[str, set[int]] = {}
    errs: dict[str, tuple[BaseException, str]] = {}

    def one(cid: str) -> None:
        link = conn.links[cid]
        doing = "setting the exposure"
        try:
            cam = conn.camera(link)
            p = link.plan
            rep = cam.set_exposure(exposure_s=p.exposures_s[frame], f_number=p.f_number, iso=p.iso)
            conn.rec.frame(FrameStatus.EXPOSURE_SET, (shot, frame, cid), reported=to_jsonable(rep))
            doing = "listing the card"
            cam.drain_events()
            known[cid] = set(cam.handles())
        except BaseException as exc:  # noqa: BLE001 - sorted out after the join
            errs[cid] = (exc, doing)

    with conn.metrics.timed("exposure"):
        together(cids, one, "prepare")
    _fatal([e for e, _ in errs.values()])
    for cid, (exc, doing) in errs.items():
        conn.failed(conn.links[cid], (shot, frame, cid), exc, doing)
    return known


def fire(conn: Connections, shot: int, frame: int, cids: list[str], *,
         hold_ms: int) -> dict[str, dict[str, Any]]:
    """Release ``cids`` together; the trigger record of each camera that fired."""
    with conn.metrics.timed("trigger"):
        out, errors = _release(conn, cids, hold_ms)
    _fatal(list(errors.values()))
    box_error = None
    for c, exc in errors.items():
        key = (shot, frame, c)
        if isinstance(exc, ShutterBoxError):
            conn.rec.frame(FrameStatus.FAILED, key, error=f"shutter box: {exc}", reshoot=True)
            conn.display.message("warning", f"shutter box: {exc}")
            box_error = box_error or exc
        else:
            conn.failed(conn.links[c], key, exc, "triggering")
    if box_error is not None:
        conn.drop_box(str(box_error))
    return out


def _release(conn: Connections, cids: list[str], hold_ms: int
             ) -> tuple[dict[str, dict[str, Any]], dict[str, BaseException]]:
    out: dict[str, dict[str, Any]] = {}
    errors: dict[str, BaseException] = {}
    boxed = [c for c in cids if conn.links[c].spec.shutterbox_channel is not None]
    ptp = [c for c in cids if conn.links[c].spec.shutterbox_channel is None]
    barrier = threading.Barrier(len(ptp) + (1 if boxed else 0)) if ptp else None

    def fire_box(_: str) -> None:
        chans = {ch: c for c in boxed if (ch := conn.links[c].spec.shutterbox_channel) is not None}
        try:
            box = conn.box()
            # the contacts of the last release are held for hold_ms: fire after they open
            wait = conn.box_free_at - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            if barrier is not None:
                barrier.wait(timeout=BARRIER_S)
            try:
                res = box.fire(sorted(chans), hold_ms=hold_ms)
            except ShutterBoxRemoteError as exc:
                if exc.code != BUSY:  # a real refusal
                    raise
                time.sleep(hold_ms / 1000 + 0.01)
                res = box.fire(sorted(chans), hold_ms=hold_ms)
            conn.box_free_at = time.monotonic() + hold_ms / 1000 + 0.002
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
            assert barrier is not None
            barrier.wait(timeout=BARRIER_S)
            t_ns = conn.links[c].cam.trigger()
            out[c] = {"method": "ptp", "host_ns": int(t_ns)}
        except BaseException as exc:  # noqa: BLE001 - sorted out after the join
            if barrier is not None:
                barrier.abort()
            errors[c] = exc

    threads = [threading.Thread(target=fire_ptp, args=(c,), name=f"fire-{c}") for c in ptp]
    if boxed:
        threads.append(threading.Thread(target=fire_box, args=("box",), name="fire-box"))
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    # PTP cameras: the skew is the spread of the host times (with the box's: of all)
    times = [out[c]["host_ns"] for c in (out if boxed else ptp) if c in out]
    host_skew_us = (max(times) - min(times)) / 1000 if len(times) > 1 else 0.0
    for c in ptp:
        if c in out:
            out[c]["skew_us"] = host_skew_us
    return out, errors
