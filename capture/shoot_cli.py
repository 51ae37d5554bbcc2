"""``unlight capture devices`` and ``unlight capture shoot``.

``devices`` lists USB PTP cameras (interface class 6/1/1) through pyusb with
``libusb_package``'s libusb; ``--json`` for machines.

``shoot CAMERA -o DIR --exposure 1/125 --exposure 1/30 … [--f-number N] [--iso N]``: opens a
PTP session, and for each exposure sets it (snapped to what the camera allows), fires,
waits for ObjectAdded (matched by handle), downloads it in GetPartialObject chunks (a dropped
link is reopened and the download resumed from the bytes already written), checks the size
against ObjectInfo, and writes the file atomically as ``DIR/<shot:04d>_<frame:02d>.<ext>`` —
a name of our own: the camera's file name is never used as a path.
"""

from __future__ import annotations

import hashlib
import json
import re
import sys
import time
from pathlib import Path

from rigs.errors import UnlightError

MAX_RECONNECTS = 3


class ShootError(UnlightError):
    """A shoot failed in a way that is not the camera's (bad arguments, output folder)."""


# ------------------------------------------------------------------ devices
def cmd_devices(args) -> int:
    from capture.errors import TransportError
    from capture.transport.usb import list_devices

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


def _shutter_boxes() -> list[dict]:
    """USB serial ports (ttyUSB/ttyACM/usbserial) that answer the shutter box's HELLO
    within 0.5 s. Other serial ports are left alone (HELLO could disturb them)."""
    try:
        from serial.tools import list_ports

        from capture.shutterbox import ShutterBox
    except ImportError:
        return []
    found = []
    for port in list_ports.comports():
        dev = port.device
        if not any(k in dev for k in ("ttyUSB", "ttyACM", "usbserial", "usbmodem")):
            continue
        try:
            with ShutterBox.open(dev, timeout_s=0.5) as box:
                info = box.hello()
        except (UnlightError, OSError):
            continue
        found.append({"url": dev, "version": info.version, "channels": info.channels,
                      "firmware": info.firmware})
    return found


# ------------------------------------------------------------------ shoot
def _next_shot(out: Path) -> int:
    pat = re.compile(r"^(\d{4})_\d{2}\.[a-z0-9]+$")
    shots = [int(m.group(1)) for p in out.iterdir() if (m := pat.match(p.name))]
    return max(shots) + 1 if shots else 0


class _HashingWriter:
    """File-like sink: writes through, hashes, counts (the resume offset)."""

    def __init__(self, f):
        self.f, self.sha, self.written = f, hashlib.sha256(), 0

    def write(self, mv) -> int:
        self.f.write(mv)
        self.sha.update(mv)
        self.written += len(mv)
        return len(mv)


def _progress(enabled: bool):
    from rich.console import Console
    from rich.progress import BarColumn, DownloadColumn, Progress, TransferSpeedColumn

    return Progress("[progress.description]{task.description}", BarColumn(), DownloadColumn(),
                    TransferSpeedColumn(), console=Console(stderr=True), transient=False,
                    disable=not enabled)


def shoot(url: str, out_dir, exposures, *, f_number=None, iso=None, timeout_s: float = 30.0,
          delete: bool = False, usb_backend=None, progress: bool = False, log=None) -> dict:
    """Shoot one bracket; returns a summary dict (the ``--json`` output).

    Every frame: set exposure → trigger → wait ObjectAdded (by handle) → download with
    resume → size check → atomic write under ``<shot:04d>_<frame:02d>.<ext>``.
    """
    from capture.camera import PtpCamera
    from capture.errors import DisconnectedError
    from capture.ptp.codes import FORMAT_EXTENSIONS, format_name
    from rigs.atomic import atomic_open

    out = Path(out_dir)
    say = log or (lambda s: None)
    # open the camera before touching the output folder: a failed connection leaves nothing
    cam = PtpCamera.open(url, usb_backend=usb_backend, timeout_s=min(timeout_s, 10.0))
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        cam.close()
        raise ShootError(f"{out}: cannot create the output folder: {exc.strerror}") from None
    shot = _next_shot(out)
    frames = []
    summary = {"camera": url, "identity": cam.identity, "shot": shot, "frames": frames}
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
                ext = FORMAT_EXTENSIONS.get(obj.info.format, "raw")
                name = f"{shot:04d}_{i:02d}.{ext}"
                task = bar.add_task(name, total=size)
                with atomic_open(out / name) as f:
                    sink = _HashingWriter(f)
                    for attempt in range(MAX_RECONNECTS + 1):
                        try:
                            cam.download(obj.handle, sink, offset=sink.written, size=size,
                                         progress=lambda d, n: bar.update(task, completed=d))
                            break
                        except DisconnectedError as exc:
                            if attempt == MAX_RECONNECTS:
                                raise
                            say(f"{name}: {exc}; reconnecting to resume at byte {sink.written}")
                            cam.close()
                            time.sleep(0.2 * (attempt + 1))
                            cam = PtpCamera.open(url, usb_backend=usb_backend, timeout_s=min(timeout_s, 10.0))
                    if sink.written != size:
                        raise ShootError(f"{name}: downloaded {sink.written} bytes, camera's ObjectInfo says {size}")
                if delete:
                    cam.delete(obj.handle)
                from rigs.exposure import format_exposure
                frames.append({
                    "file": name, "bytes": size, "sha256": sink.sha.hexdigest(), "handle": obj.handle,
                    "format": format_name(obj.info.format),
                    "camera_filename": repr(obj.info.filename),   # untrusted: recorded, never used
                    "requested": {"exposure_s": format_exposure(t), "f_number": f_number, "iso": iso},
                    "reported": rep.to_dict(), "trigger_ns": trigger_ns,
                    "object_event_ns": obj.event_time_ns})
                say(f"{name}: {format_exposure(rep.exposure_s)} s f/{rep.f_number:g} ISO {rep.iso} "
                    f"({size} bytes, handle 0x{obj.handle:08X})")
            summary["events"] = [{"code": e.code, "params": list(e.params)} for e in cam.drain_events()]
    finally:
        cam.close()
    return summary


def cmd_shoot(args) -> int:
    from rigs.exposure import parse_exposure

    try:
        exposures = [parse_exposure(e) for e in (args.exposure or ["1/125"])]
    except ValueError as exc:
        raise ShootError(f"--exposure: {exc}") from None
    for name in ("f_number", "iso"):
        v = getattr(args, name)
        if v is not None and v <= 0:
            raise ShootError(f"--{name.replace('_', '-')}: must be > 0, got {v}")
    out = Path(args.output)
    if out.exists() and not out.is_dir():
        raise ShootError(f"-o {out}: exists and is not a directory")
    log = (lambda s: print(s, file=sys.stderr)) if args.json else print
    summary = shoot(args.camera, out, exposures, f_number=args.f_number, iso=args.iso,
                    timeout_s=args.timeout, delete=args.delete, progress=not args.json, log=log)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(f"{len(summary['frames'])} frame(s) written to {out}/")
    return 0


def register(s):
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
    p.add_argument("-o", "--output", required=True, metavar="DIR", help="output folder")
    p.add_argument("--exposure", action="append", metavar="T", help="exposure time, e.g. 1/125 (repeat for a bracket)")
    p.add_argument("--f-number", type=float, default=None, help="f-number, e.g. 8")
    p.add_argument("--iso", type=int, default=None, help="ISO, e.g. 100")
    p.add_argument("--timeout", type=float, default=30.0, help="seconds to wait for each new object")
    p.add_argument("--delete", action="store_true", help="delete each frame from the camera after download")
    p.add_argument("--json", action="store_true", help="print a JSON summary")
    p.set_defaults(func=cmd_shoot)
