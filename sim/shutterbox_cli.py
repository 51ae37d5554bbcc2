"""``unlight sim shutterbox``: a virtual shutter box on a pty; prints its device path and
serves protocol version 1 (docs/shutterbox.md) until Ctrl-C."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading


def register(s):
    p = s.add_parser(
        "shutterbox", help="a virtual serial shutter box on a pty; prints its path",
        description="Serve a virtual shutter box (protocol 1, docs/shutterbox.md) on a "
        "pseudo-terminal. Open the printed path like a serial port, e.g. "
        "`python -m serial.tools.miniterm /dev/pts/N 115200`. Ctrl-C stops it.")
    p.add_argument("--channels", type=int, default=4, help="channels the box reports (1-8, default 4)")
    p.add_argument("--json", action="store_true",
                   help='print {"path": ...} as JSON on the first line, then one JSON line per fire')
    p.set_defaults(func=cmd_shutterbox)


def cmd_shutterbox(args: argparse.Namespace) -> int:
    from rigs.errors import UsageError
    from sim.shutterbox import VirtualShutterBox

    if not 1 <= args.channels <= 8:
        raise UsageError(f"--channels: expected 1..8, got {args.channels}")
    box = VirtualShutterBox(channels=args.channels).start()
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    # Ctrl-C stops the box even when the shell or CI job that started it ignores SIGINT for
    # its children (inherited SIG_IGN: Python would never raise KeyboardInterrupt)
    signal.signal(signal.SIGINT, lambda *a: stop.set())
    if args.json:
        print(json.dumps({"path": box.path, "channels": args.channels}), flush=True)
    else:
        print(box.path, flush=True)
        print(f"virtual shutter box ({args.channels} channels) on {box.path}; Ctrl-C to stop",
              file=sys.stderr, flush=True)
    seen = 0
    try:
        while not stop.wait(0.1):
            while seen < len(box.fired):
                f = box.fired[seen]
                seen += 1
                if args.json:
                    print(json.dumps({"verb": f.verb, "mask": f.mask, "ms": f.hold_ms,
                                      "box_us": {str(k): v for k, v in f.box_us.items()}}), flush=True)
                else:
                    chans = ",".join(str(c) for c in f.box_us)
                    print(f"{f.verb} channels {chans} for {f.hold_ms} ms at box t="
                          f"{next(iter(f.box_us.values()))} us", file=sys.stderr, flush=True)
    except KeyboardInterrupt:
        pass
    finally:
        box.stop()
    return 0
