#!/usr/bin/env python3
"""Fuzzing at a long budget: every Hypothesis target of tests/test_fuzz.py, N examples each.

The default test run gives each target 60 examples (``UNLIGHT_FUZZ_EXAMPLES``); this runs
the same targets — the PTP/IP and USB container parsers, the PTP datasets, the PTP/IP client
loop, the exposure properties, the session journal (records of any shape and raw bytes),
mutated real DNGs, the rig and scene loaders — at ``--examples`` (default 5000) and reports,
per target, the examples run, the wall time and the outcome. The invariant is h11's: any
input parses or raises the layer's one-line error. A failure prints Hypothesis's falsifying
example; make it a regression test beside the code it broke.

Usage: benchmarks/bench_fuzz.py [--examples N] [--quick] [--json PATH]
Writes benchmarks/results/fuzz.json (--quick: 500 examples, fuzz_quick.json).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--examples", type=int, default=5000, help="examples per target (default 5000)")
    ap.add_argument("--quick", action="store_true", help="500 examples per target, written to fuzz_quick.json")
    ap.add_argument("--json", metavar="PATH", default=None, help="results file (default benchmarks/results/fuzz.json)")
    args = ap.parse_args(argv)
    n = 500 if args.quick else args.examples
    if n < 1:
        print("bench_fuzz: error: --examples: expected at least 1", file=sys.stderr)
        return 2
    out = Path(args.json) if args.json else RESULTS / ("fuzz_quick.json" if args.quick else "fuzz.json")
    with tempfile.TemporaryDirectory(prefix="unlight-fuzz-") as tmp:
        xml = Path(tmp) / "junit.xml"
        env = {**os.environ, "UNLIGHT_FUZZ_EXAMPLES": str(n)}
        t0 = time.perf_counter()
        r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                            str(ROOT / "tests" / "test_fuzz.py"), f"--junitxml={xml}"],
                           cwd=ROOT, env=env, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if not xml.exists():
            print(r.stdout[-3000:], r.stderr[-3000:], sep="\n", file=sys.stderr)
            print("bench_fuzz: error: pytest wrote no report", file=sys.stderr)
            return 1
        rows = []
        for case in ET.parse(xml).getroot().iter("testcase"):
            failure = case.find("failure")
            if failure is None:
                failure = case.find("error")
            outcome = "skipped" if case.find("skipped") is not None else ("FAILED" if failure is not None else "ok")
            rows.append({"target": case.get("name"), "examples": n, "wall_s": round(float(case.get("time", 0)), 2),
                         "outcome": outcome,
                         **({"failure": (failure.get("message") or "")[:2000]} if failure is not None else {})})
    width = max(len(r["target"]) for r in rows)
    print(f"{'target':<{width}}  examples  wall (s)  outcome")
    for row in rows:
        print(f"{row['target']:<{width}}  {row['examples']:>8}  {row['wall_s']:>8.2f}  {row['outcome']}")
    failed = [row for row in rows if row["outcome"] == "FAILED"]
    print(f"{len(rows)} targets, {len(failed)} failed, {wall:.0f} s")
    RESULTS.mkdir(exist_ok=True)
    out.write_text(json.dumps({"rows": rows, "examples": n, "wall_s": round(wall, 1),
                               "machine": {"platform": platform.platform(), "python": platform.python_version(),
                                           "cpus": os.cpu_count()}}, indent=2) + "\n", encoding="utf-8")
    print(f"wrote {out}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
