#!/usr/bin/env python3
"""Capture benchmark: wall time per synchronized frame and per bracket on the virtual rig.

The rig is ``rigs/virtual.toml`` (structure camera over the pyusb backend, probe camera over
PTP/IP on loopback, both fired by the virtual shutter box on a pty) with a 9-frame bracket on
*both* cameras, so every frame is a two-camera synchronized release. The session runner is
the real one (journal fsyncs, atomic writes into a temporary directory); the virtual world's
radiance is rendered (or read from the cache) before the timed frames.

Where the time goes (seconds summed over the run): exposure setting (with the listing of the
card before the release; all cameras in parallel), trigger (including the
wait for the previous release's contacts to open: ``hold_ms``), object event wait, download,
fsync (the file's fsync + rename + directory fsync) and journal (a record appended and
fsynced per frame step), analyze (rawpy check of every frame for the display).

Usage: benchmarks/bench_capture.py [--quick] [--shots N] [--quality Q]
Writes benchmarks/results/capture.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

BRACKET = '''
[[bracket]]
name = "bench9"
exposures_s = ["1/8000", "1/4000", "1/2000", "1/1000", "1/500", "1/250", "1/125", "1/60", "1/30"]
f_number = 8
iso = 100
'''


def bench(quality: str, shots: int, hold_ms: int, seed: int = 1) -> dict:
    import tomllib

    from capture.runner import RunOptions, SessionRunner
    from rigs.model import parse_rig
    from sim.rig import SimulatedRig

    text = (ROOT / "rigs" / "virtual.toml").read_text()
    text = text.split("[[bracket]]")[0] + BRACKET
    rig = parse_rig(tomllib.loads(text), source="bench-rig")
    sim = SimulatedRig(rig, seed=seed, quality=quality)
    for s in range(shots):  # render or load radiance before timing
        sim.hooks.shot_info(s)
    with tempfile.TemporaryDirectory(prefix="bench-capture-") as d:
        runner = SessionRunner(Path(d) / "S", rig, rig_toml=text, plan="bench9", shots=shots,
                               connect=sim.connect, open_box=sim.open_box, hooks=sim.hooks,
                               options=RunOptions(hold_ms=hold_ms))
        t0 = time.perf_counter()
        try:
            s = runner.run()
        finally:
            sim.close()
        wall = time.perf_counter() - t0
        sizes = [f.size for f in runner.state.saved()]
    assert s.complete and s.frames_saved == 2 * 9 * shots, s
    frames = len(s.per_frame_s)
    row = {
        "quality": quality, "hold_ms": hold_ms, "shots": shots, "frames": frames,
        "dng_kb": round(statistics.mean(sizes) / 1024, 1),
        "frame_ms_mean": round(statistics.mean(s.per_frame_s) * 1000, 1),
        "frame_ms_median": round(statistics.median(s.per_frame_s) * 1000, 1),
        "bracket_s_mean": round(statistics.mean(s.per_shot_s), 3),
        "run_wall_s": round(wall, 2),
        "trigger_skew_us_max": max(s.trigger_skew_us) if s.trigger_skew_us else None,
        "event_skew_ms_median": round(statistics.median(s.event_skew_ms), 2) if s.event_skew_ms else None,
    }
    for k, v in s.timings_s.items():
        row[f"{k}_ms_per_frame"] = round(v / frames * 1000, 2)
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="tiny images, one shot")
    ap.add_argument("--shots", type=int, default=None)
    ap.add_argument("--quality", default=None, help="virtual world quality (test, quick, default)")
    args = ap.parse_args()
    quality = args.quality or ("test" if args.quick else "quick")
    shots = args.shots or (1 if args.quick else 3)
    rows = [bench(quality, shots, hold_ms) for hold_ms in (100, 10)]
    if not args.quick and args.quality is None:
        rows.append(bench("default", 1, 100))
    cols = ["quality", "hold_ms", "frames", "dng_kb", "frame_ms_mean", "bracket_s_mean",
            "exposure_ms_per_frame", "trigger_ms_per_frame", "event_wait_ms_per_frame",
            "download_ms_per_frame", "fsync_ms_per_frame", "journal_ms_per_frame",
            "analyze_ms_per_frame", "trigger_skew_us_max", "event_skew_ms_median"]
    print(" | ".join(cols))
    for r in rows:
        print(" | ".join(str(r.get(c)) for c in cols))
    out = ROOT / "benchmarks" / "results" / "capture.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    doc = {"benchmark": "capture", "machine": platform.platform(), "cpus": os.cpu_count(),
           "python": platform.python_version(),
           "note": "two cameras (usb backend + PTP/IP loopback), virtual shutter box, 9-frame "
                   "brackets; per-phase times are summed over both cameras' threads and divided "
                   "by synchronized frames", "rows": rows}
    out.write_text(json.dumps(doc, indent=2) + "\n")
    print(f"wrote {out.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
