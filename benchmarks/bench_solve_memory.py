#!/usr/bin/env python3
"""Solve memory: the peak RSS of small solves against :func:`solve.memory.estimate_solve_memory`.

Each configuration runs ``unlight solve`` in a child process on the corner scene of
tests/test_solve_support.py (photos rendered once per photo size), varying one quantity at
a time — texture size, photo size, rays per pixel (S), samples per pixel — and records the
child's peak resident set size (``ru_maxrss``). The coefficients of solve/memory.py were fitted
to these numbers (docs/solve.md, "Memory"): the baseline run gives the fixed cost, each
varied run the slope of its term. Re-run it after a change to the solver's data structures
and check that every estimate is above its measurement.

Usage: benchmarks/bench_solve_memory.py [--quick]
       benchmarks/bench_solve_memory.py --texels [--root OTHER_CHECKOUT]   # bytes per texel
Writes benchmarks/results/solve_memory.json (--texels: solve_memory_texels.json, or
solve_memory_texels_before.json for another checkout).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

CHILD = r"""
import json, resource, sys
sys.argv = ["unlight"] + json.loads(sys.argv[1])
import unlight_cli
rc = unlight_cli.main(sys.argv[1:])
print(json.dumps({"rc": rc, "maxrss_kib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}), file=sys.stderr)
"""


def _scene(tmp: Path, width: int, height: int) -> Path:
    from test_solve_support import build_corner, corner_cameras, corner_lightings, write_scene

    d = tmp / f"photos_{width}x{height}"
    d.mkdir()
    corner = build_corner(d)
    lights = corner_lightings()
    return write_scene(d, corner, corner_cameras(width, height)[:2], [lights[0]], spp=16)


def _with_texture(scene: Path, tw: int, th: int) -> Path:
    doc = json.loads(scene.read_text())
    doc["texture"] = {"width": tw, "height": th}
    out = scene.with_name(f"scene_{tw}x{th}.json")
    out.write_text(json.dumps(doc))
    return out


def _run(scene: Path, out: Path, *, spp: int, s: int, iterations: int, root: Path = ROOT) -> dict:
    args = ["solve", str(scene), "-o", str(out), "--iterations", str(iterations), "--spp", str(spp),
            "--rays-per-pixel", str(s), "--json", "--max-memory", "1T"]
    r = subprocess.run([sys.executable, "-c", CHILD, json.dumps(args)], cwd=root, capture_output=True,
                       text=True, timeout=1800)
    last = r.stderr.strip().splitlines()[-1]
    info = json.loads(last)
    if info["rc"] != 0:
        raise SystemExit(f"solve failed: {r.stderr[-2000:]}")
    return info


def texels(root: Path) -> int:
    """Peak RSS at three texture sizes; the slope between the smallest and the largest is the
    bytes per texel (solve.memory.PER_TEXEL must stay above it)."""
    rows = []
    with tempfile.TemporaryDirectory() as t:
        tmp = Path(t)
        base = _scene(tmp, 64, 48)
        for side in (1024, 2048, 4096):
            info = _run(_with_texture(base, side, side), tmp / f"out{side}", spp=16, s=2, iterations=3, root=root)
            rows.append({"texture": side, "peak_rss_mib": round(info["maxrss_kib"] / 1024, 1)})
            print(json.dumps(rows[-1]), flush=True)
    a, b = rows[0], rows[-1]
    per = (b["peak_rss_mib"] - a["peak_rss_mib"]) * 2**20 / (b["texture"] ** 2 - a["texture"] ** 2)
    res = {"machine": platform.platform(), "root": str(root), "iterations": 3, "rows": rows,
           "bytes_per_texel": round(per, 1)}
    out = ROOT / "benchmarks" / "results" / ("solve_memory_texels.json" if root == ROOT
                                             else "solve_memory_texels_before.json")
    out.write_text(json.dumps(res, indent=1) + "\n")
    print(f"{per:.0f} bytes per texel; wrote {out}")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer, smaller configurations")
    ap.add_argument("--texels", action="store_true",
                    help="only the bytes per texel: 64×48 photos, textures 1024², 2048², 4096² (3 iterations); "
                    "writes solve_memory_texels.json")
    ap.add_argument("--root", default=None,
                    help="with --texels: run the solves in this checkout instead (a before/after comparison)")
    args = ap.parse_args()
    if args.texels:
        return texels(Path(args.root).resolve() if args.root else ROOT)
    from solve.io import load_scene_json
    from solve.memory import estimate_solve_memory

    iterations = 2
    configs = [  # (photo w, h, texture w, h, S, spp)
        (64, 48, 64, 64, 2, 16),
        (64, 48, 1024, 1024, 2, 16),
        (64, 48, 2048, 2048, 2, 16),
        (320, 240, 64, 64, 2, 16),
        (320, 240, 64, 64, 6, 16),
        (320, 240, 64, 64, 2, 256),
    ]
    if args.quick:
        configs = configs[:2] + configs[3:4]
    rows = []
    with tempfile.TemporaryDirectory() as t:
        tmp = Path(t)
        scenes: dict[tuple[int, int], Path] = {}
        for pw, ph, tw, th, s, spp in configs:
            if (pw, ph) not in scenes:
                scenes[(pw, ph)] = _scene(tmp, pw, ph)
            sc = _with_texture(scenes[(pw, ph)], tw, th)
            info = _run(sc, tmp / "out", spp=spp, s=s, iterations=iterations)
            inp = load_scene_json(sc, load_images=False)
            est = estimate_solve_memory(inp, rays_per_axis=s, spp=spp)
            row = {"photo": [pw, ph], "photos": len(inp.photos), "texture": [tw, th], "rays_per_axis": s,
                   "spp": spp, "peak_rss_mib": round(info["maxrss_kib"] / 1024, 1),
                   "estimate_mib": round(est.total / 2**20, 1), "terms_mib": {k: round(v / 2**20, 1)
                                                                            for k, v in est.terms.items()}}
            rows.append(row)
            print(json.dumps(row), flush=True)
    res = {"machine": platform.platform(), "python": platform.python_version(), "iterations": iterations,
           "cpu_count": os.cpu_count(), "rows": rows,
           "self_maxrss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
    out = ROOT / "benchmarks" / "results" / "solve_memory.json"
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps(res, indent=1) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
