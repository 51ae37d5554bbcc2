"""``unlight capture devices`` and ``unlight capture shoot``.

``devices`` lists USB PTP cameras (interface class 6/1/1) through pyusb with
``libusb_package``'s libusb; ``--json`` for machines.

``shoot CAMERA -o DIR --exposure 1/125 --exposure 1/30 … [--f-number N] [--iso N]``: opens a
PTP session, and for each exposure sets it (snapped to what the camera allows), fires,
waits for ObjectAdded (matched by handle), and downloads it the way the session runner does
(:func:`capture.download.download_object`: GetPartialObject chunks, a dropped link reopened
and the download resumed from the bytes already written, the size checked against
ObjectInfo, the file written atomically) as ``DIR/<shot:04d>_<frame:02d>.<ext>`` — a name of
our own: the camera's file name is never used as a path.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
import time
from pathlib import Path
from typing import Any

from rigs.errors import CaptureError, UsageError
from rigs.exposure import format_exposure, parse_exposure

from capture.camera import PtpCamera
from capture.download import MAX_OBJECT_BYTES, MIN_FREE_BYTES, download_object, object_ext
from capture.errors import TransportError
from capture.ptp.codes import format_name
from capture.shutterbox import find_shutterboxes
from capture.transport.usb import list_devices

MAX_RECONNECTS = 3
PROBE_TIMEOUT_S = 0.5  # `capture devices`: how long a serial port has to answer HELLO


class ShootError(CaptureError):
    """A shoot failed in a way that is not the camera's (bad arguments, output folder)."""


# ------------------------------------------------------------------ devices
def cmd_devices(args: argparse.Namespace) -> int:
    try:
        devices = list_devices()
        error = None
    except TransportError as exc:
        devices, error = [], str(exc)
    boxes = [] if args.no_serial else _shutter_boxes()
    if args.json:
        print(json.dumps({"usb": devices, "error": error, "shutterboxes": boxes}, indent=2))
        return 0
    for b in boxes:
        print(f"{b['url']:32s} shutter box v{b['version']} ({b['channels']} channels, firmware {b['firmware']})")
    if not boxes and not args.no_serial:
        print("no shutter boxes found on USB serial ports")
    if error:
        print(f"USB: cannot enumerate: {error}")
    elif not devices:
        print("no USB PTP cameras found (PTP/IP cameras are not discovered: give "
              "ptpip://HOST[:PORT]; `unlight sim camera --ptpip 127.0.0.1:0` serves a virtual one)")
    for d in devices:
        print(f"{d['url']:32s} {d['manufacturer']} {d['product']} (bus {d['bus']} address {d['address']})")
    return 0


def _shutter_boxes() -> list[dict[str, Any]]:
    """USB serial ports that answer the shutter box's HELLO (other serial ports are left
    alone: HELLO could disturb them)."""
    return [{"url": port, "version": info.version, "channels": info.channels,
             "firmware": info.firmware}
            for port, info in find_shutterboxes(open_timeout_s=PROBE_TIMEOUT_S)]


# ------------------------------------------------------------------ shoot
def _next_shot(out: Path) -> int:
    pat = re.compile(r"^(\d{4})_\d{2}\.[a-z0-9]+$")
    shots = [int(m.group(1)) for p in out.iterdir() if (m := pat.match(p.name))]
    return max(shots) + 1 if shots else 0


def _progress(enabled: bool) -> Any:
    from rich.console import Console
    from rich.progress import BarColumn, DownloadColumn, Progress, TransferSpeedColumn

    return Progress("[progress.description]{task.description}", BarColumn(), DownloadColumn(),
                    TransferSpeedColumn(), console=Console(stderr=True), transient=False,
                    disable=not enabled)


def shoot(url: str, out_dir, exposures, *, f_number=None, iso=None, timeout_s: float = 30.0,
          delete: bool = False, usb_backend=None, progress: bool = False, log=None,
          max_object_bytes: int = MAX_OBJECT_BYTES, min_free_bytes: int = MIN_FREE_BYTES) -> dict:
    """Shoot one bracket; returns a summary dict (the ``--json`` output).

    Every frame: set exposure → trigger → wait ObjectAdded (by handle) → download with
    resume → size check → atomic write under ``<shot:04d>_<frame:02d>.<ext>``.
    """
    out = Path(out_dir)
    say = log or (lambda s: None)

    def connect() -> PtpCamera:
        try:
            return PtpCamera.open(url, usb_backend=usb_backend, timeout_s=min(timeout_s, 10.0))
        except (CaptureError, OSError):
            raise
        except Exception as exc:  # noqa: BLE001 - any failure of a camera: one line naming it
            raise ShootError(f"{url}: opening the camera failed: {type(exc).__name__}: {exc} "
                             f"(the camera sent something unlight cannot handle)") from exc

    # open the camera before touching the output folder: a failed connection leaves nothing
    cam = connect()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        cam.close()
        raise ShootError(f"{out}: cannot create the output folder: {exc.strerror}") from None
    shot = _next_shot(out)
    frames: list[dict[str, Any]] = []
    summary = {"camera": url, "identity": cam.identity, "shot": shot, "frames": frames}
    link = [cam]  # the open camera: a lost link during a download reopens it

    def reopen(attempt: int) -> PtpCamera:
        if attempt > 1:
            time.sleep(0.2 * (attempt - 1))
            link[0] = connect()
        return link[0]

    try:
        say(f"{url}: {cam.identity['manufacturer']} {cam.identity['model']} "
            f"(serial {cam.identity['serial'] or '?'}, {cam.vendor} PTP)")
        with _progress(progress) as bar:
            for i, t in enumerate(exposures):
                rep = cam.set_exposure(exposure_s=t, f_number=f_number, iso=iso)
                cam.drain_events()
                known = set(cam.handles())
                trigger_ns = cam.trigger()
                obj = cam.wait_object(timeout_s=timeout_s, known_handles=known)
                size = obj.info.compressed_size
                name = f"{shot:04d}_{i:02d}.{object_ext(obj.info.format)}"
                task = bar.add_task(name, total=size)

                def lost(exc: BaseException, on_disk: int, name: str = name) -> None:
                    say(f"{name}: {exc}; reconnecting to resume at byte {on_disk}")
                    link[0].close()

                def note(message: str, level: str, name: str = name) -> None:
                    say(f"{name}: {message}")

                def done(n: int, total: int, task: Any = task) -> None:
                    bar.update(task, completed=n)

                got = download_object(reopen, obj.handle, obj.info, out / name, progress=done,
                                      attempts=MAX_RECONNECTS + 1, lost=lost, say=note,
                                      max_bytes=max_object_bytes, min_free_bytes=min_free_bytes)
                if not got.ok:
                    if got.error is not None:
                        raise got.error
                    raise ShootError(f"{name}: {got.reason}")
                cam = link[0]
                if delete:
                    cam.delete(obj.handle)
                frames.append({
                    "file": name, "bytes": size, "sha256": got.sha256, "handle": obj.handle,
                    "format": format_name(obj.info.format),
                    "camera_filename": repr(obj.info.filename),   # untrusted: recorded, never used
                    "requested": {"exposure_s": format_exposure(t), "f_number": f_number, "iso": iso},
                    "reported": rep.to_dict(), "trigger_ns": trigger_ns,
                    "object_event_ns": obj.event_time_ns})
                say(f"{name}: {format_exposure(rep.exposure_s)} s f/{rep.f_number:g} ISO {rep.iso} "
                    f"({size} bytes, handle 0x{obj.handle:08X})")
            summary["events"] = [{"code": e.code, "params": list(e.params)} for e in cam.drain_events()]
    finally:
        link[0].close()
    return summary


def cmd_shoot(args: argparse.Namespace) -> int:
    # the option values are the user's typing: UsageError, exit status 2
    try:
        exposures = [parse_exposure(e) for e in (args.exposure or ["1/125"])]
    except ValueError as exc:
        raise UsageError(f"--exposure: {exc}") from None
    for name in ("f_number", "iso"):
        v = getattr(args, name)
        if v is not None and not (math.isfinite(v) and v > 0):
            raise UsageError(f"--{name.replace('_', '-')}: must be a finite number > 0, got {v}")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ShootError(f"-o {out}: exists and is not a directory")
    from capture.session_cli import megabytes

    max_bytes = megabytes("max-object-mb", args.max_object_mb, positive=True)
    min_free = megabytes("min-free-mb", args.min_free_mb, positive=False)
    log = (lambda s: print(s, file=sys.stderr)) if args.json else print
    summary = shoot(args.camera, out, exposures, f_number=args.f_number, iso=args.iso,
                    timeout_s=args.timeout, delete=args.delete, progress=not args.json, log=log,
                    max_object_bytes=max_bytes, min_free_bytes=min_free)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(f"{len(summary['frames'])} frame(s) written to {out}/")
    return 0


def register(s: Any) -> None:
    p = s.add_parser("devices", help="list USB PTP cameras and shutter boxes",
                     description="List USB PTP cameras (Still Image interface 6/1/1) via pyusb, "
                     "and shutter boxes answering HELLO on USB serial ports.")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.add_argument("--no-serial", action="store_true", help="do not probe serial ports for shutter boxes")
    p.set_defaults(func=cmd_devices)

    p = s.add_parser("shoot", help="one camera, one bracket, files downloaded",
                     description="Open CAMERA, set each exposure, capture, wait for the new object, "
                     "download it and write DIR/<shot>_<frame>.<ext> atomically.")
    p.add_argument("camera", metavar="CAMERA",
                   help="ptpip://HOST[:PORT], usb://VENDOR:PRODUCT[/SERIAL] (hex) or virtual://NAME")
    o = p.add_mutually_exclusive_group(required=True)
    o.add_argument("-o", "--out", dest="out", metavar="DIR", help="output folder")
    o.add_argument("--output", dest="out", metavar="DIR", help=argparse.SUPPRESS)  # the old name
    p.add_argument("--exposure", action="append", metavar="T", help="exposure time, e.g. 1/125 (repeat for a bracket)")
    p.add_argument("--f-number", type=float, default=None, help="f-number, e.g. 8")
    p.add_argument("--iso", type=int, default=None, help="ISO, e.g. 100")
    p.add_argument("--timeout", type=float, default=30.0, help="seconds to wait for each new object")
    p.add_argument("--delete", action="store_true", help="delete each frame from the camera after download")
    p.add_argument("--max-object-mb", type=float, default=2048.0, metavar="MB",
                   help="refuse camera objects larger than this (default 2048; a RAW is tens of MB)")
    p.add_argument("--min-free-mb", type=float, default=64.0, metavar="MB",
                   help="free disk space to keep beyond each download (default 64)")
    p.add_argument("--json", action="store_true", help="print a JSON summary")
    p.set_defaults(func=cmd_shoot)
