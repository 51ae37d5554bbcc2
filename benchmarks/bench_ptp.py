"""PTP stack throughput and per-operation overhead.

Downloads one large object (default 256 MiB; ``--quick`` 32 MiB) from the virtual camera
with ``PtpCamera.download`` (GetPartialObject chunks) over the in-memory transport
(generic-container bytes, no copies beyond the sink), the pyusb virtual backend (USB
transfer semantics: every byte copied into pyusb's buffers, as libusb does), and PTP/IP on
loopback TCP (server thread in the same process: both ends share the 2 cores), and times
small round trips (GetDevicePropValue) on each. The sink is a counting no-op (disk speed is
not what is measured). Prints a table; writes ``benchmarks/results/ptp.json``.

Usage: ``python benchmarks/bench_ptp.py [--quick] [--size-mb N] [--chunk-mb N]``
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from capture.camera import PtpCamera  # noqa: E402
from sim.ptp_camera import VirtualPtpCamera, serve  # noqa: E402


class Null:
    def __init__(self):
        self.n = 0

    def write(self, mv):
        self.n += len(mv)
        return len(mv)


def bench(transport: str, size: int, chunk: int, rounds: int) -> dict:
    cam = VirtualPtpCamera("generic")
    h = cam.add_object(os.urandom(1 << 20) * (size >> 20))
    with serve(cam, transport) as (url, backend), PtpCamera.open(url, usb_backend=backend) as c:
        c.download(h, Null(), chunk_size=chunk, size=4 << 20)       # warm up
        best = None
        for _ in range(rounds):
            sink = Null()
            t0 = time.perf_counter()
            n = c.download(h, sink, chunk_size=chunk)
            dt = time.perf_counter() - t0
            assert n == size == sink.n
            best = dt if best is None else min(best, dt)
        ops = 300
        t0 = time.perf_counter()
        for _ in range(ops):
            c.client.get_device_prop_value(0x500F, 4)
        rtt = (time.perf_counter() - t0) / ops
    return {"transport": transport, "bytes": size, "chunk_bytes": chunk, "seconds": best,
            "MB_per_s": size / best / 1e6, "round_trip_us": rtt * 1e6}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="32 MiB, one round")
    ap.add_argument("--size-mb", type=int, default=256)
    ap.add_argument("--chunk-mb", type=int, default=8)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--transports", default="memory,usb,ptpip")
    args = ap.parse_args(argv)
    size = (32 if args.quick else args.size_mb) << 20
    rounds = 1 if args.quick else args.rounds
    rows = [bench(t, size, args.chunk_mb << 20, rounds) for t in args.transports.split(",")]
    print(f"{'transport':10s} {'object':>10s} {'chunk':>8s} {'MB/s':>9s} {'round trip':>12s}")
    for r in rows:
        print(f"{r['transport']:10s} {r['bytes'] >> 20:>7d} MiB {r['chunk_bytes'] >> 20:>5d} MiB "
              f"{r['MB_per_s']:>9.0f} {r['round_trip_us']:>9.0f} µs")
    out = Path(__file__).resolve().parent / "results" / "ptp.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"machine": platform.platform(), "python": platform.python_version(),
                               "cpus": os.cpu_count(), "quick": args.quick, "results": rows}, indent=2) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
