"""``unlight sim camera --ptpip HOST:PORT [--vendor generic|canon|nikon]``: a virtual PTP
camera served over PTP/IP until Ctrl-C (prints its address first, as one line; ``--json``
prints it as JSON)."""

from __future__ import annotations

import json
import signal
import sys
import time

from rigs.errors import SimError, UsageError


class SimCameraError(UsageError):
    """Bad ``unlight sim camera`` arguments (the ``--ptpip`` address)."""


class SimCameraServeError(SimError):
    """The virtual camera cannot serve where it was asked to (the port is in use)."""


def _address(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) < 65536:
        raise SimCameraError(f"--ptpip {text!r}: expected HOST:PORT, e.g. 127.0.0.1:15740 (port 0 picks a free one)")
    if host not in ("127.0.0.1", "localhost", "::1"):
        raise SimCameraError(f"--ptpip {text!r}: the virtual camera serves on loopback only (127.0.0.1)")
    return ("127.0.0.1" if host == "localhost" else host), int(port)


def run(args) -> int:
    from sim.ptp_camera import VirtualPtpCamera, default_frame_source
    from sim.ptpip_server import PtpIpServer

    host, port = _address(args.ptpip)
    camera = VirtualPtpCamera(args.vendor, default_frame_source(args.vendor, args.width, args.height, args.seed),
                              serial=args.serial)
    server = PtpIpServer(camera, host, port)
    try:
        host, port = server.start()
    except OSError as exc:
        raise SimCameraServeError(f"--ptpip {args.ptpip}: cannot listen: {exc.strerror or exc}") from None
    url = f"ptpip://{host}:{port}"
    if args.json:
        print(json.dumps({"url": url, "host": host, "port": port, "vendor": args.vendor,
                          "model": camera.device_info().model, "serial": camera.serial}), flush=True)
    else:
        print(f"virtual {args.vendor} camera serving PTP/IP at {url} "
              f"(gphoto2 --port ptpip:{host}:{port}:{port}); Ctrl-C stops", flush=True)
    # Ctrl-C stops the server even when it was started from a shell or CI job that ignores
    # SIGINT for its children (a background job inherits SIG_IGN, and Python then never
    # raises KeyboardInterrupt); SIGTERM stops it the same way
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        deadline = time.monotonic() + args.for_s if args.for_s else None
        while deadline is None or time.monotonic() < deadline:
            time.sleep(0.2)
    except KeyboardInterrupt:
        print("stopped", file=sys.stderr)
    finally:
        server.stop()
    return 0


def register(s):
    p = s.add_parser("camera", help="a virtual PTP camera (PTP/IP server)",
                     description="Serve a virtual PTP camera over PTP/IP on loopback until Ctrl-C.")
    p.add_argument("--ptpip", required=True, metavar="HOST:PORT",
                   help="listen address, e.g. 127.0.0.1:15740 (port 0: any)")
    p.add_argument("--vendor", choices=("generic", "canon", "nikon"), default="generic", help="personality")
    p.add_argument("--serial", default="UNL0001", help="serial number it reports")
    p.add_argument("--width", type=int, default=96, help="frame width (sensor model)")
    p.add_argument("--height", type=int, default=64, help="frame height")
    p.add_argument("--seed", type=int, default=0, help="noise seed")
    p.add_argument("--for-s", type=float, default=0.0, help="stop after this many seconds (0: until Ctrl-C)")
    p.add_argument("--json", action="store_true", help="print the address as JSON")
    p.set_defaults(func=run)
