#!/usr/bin/env python3
"""Benchmark the virtual world: building, texture, sky, ground-truth renders, DNG exposure.

    python benchmarks/bench_sim.py [--quick] [--detail-levels low,default,high]

Times (wall clock, this machine's cores shared) for
- the temple mesh at each detail level (triangles, charts) and its albedo texture;
- the Preetham sky + sun at the quality's env size;
- one structure view and one probe view at the quality's sizes ("default": structure
  600×400 @ 100 spp, probe 512×384 @ 64 spp with 256 spp on the sphere crops; "--quick": the
  demo's quick sizes), each rendered fresh (empty cache) after a JIT warm-up render;
- exposing one DNG frame from the cached radiance.

Prints a table and writes benchmarks/results/sim.json ({"rows": [...], ...}).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from fractions import Fraction
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


CPU: list[float] = [0.0]


def _t(fn):
    """Wall seconds of fn(); the process CPU seconds (all threads) go to CPU[0]: on a
    shared machine CPU time says more than wall time."""
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    CPU[0] = time.process_time() - c0
    return out, time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="the demo's quick sizes")
    ap.add_argument("--detail-levels", default=None,
                    help="comma-separated building detail levels (default: low,default,high; quick: low,default)")
    args = ap.parse_args()
    from sim.building import build_temple
    from sim.render import QUALITY
    from sim.sky import lighting
    from sim.texture import albedo_texture
    from sim.world import VirtualWorld
    from solve.variant import use_variant, variant_info

    variant = use_variant()
    quality = "quick" if args.quick else "default"
    st = QUALITY[quality]
    levels = (args.detail_levels or ("low,default" if args.quick else "low,default,high")).split(",")
    rows = []
    for lvl in levels:
        m, dt = _t(lambda: build_temple(lvl if not lvl.isdigit() else int(lvl)))
        rows.append({"what": f"build_temple({lvl})", "size": f"{m.n_triangles} tris, {len(m.charts)} charts",
                     "seconds": round(dt, 3), "cpu_s": round(CPU[0], 3)})
    mesh = build_temple(st.detail)
    _, dt = _t(lambda: albedo_texture(mesh, st.texture_px))
    rows.append({"what": "albedo_texture", "size": f"{st.texture_px}²", "seconds": round(dt, 3),
                 "cpu_s": round(CPU[0], 3)})
    w, h = st.env_size
    _, dt = _t(lambda: lighting("sunny-afternoon", width=w, height=h))
    rows.append({"what": "lighting(sunny-afternoon)", "size": f"{w}×{h}", "seconds": round(dt, 3),
                 "cpu_s": round(CPU[0], 3)})

    with tempfile.TemporaryDirectory(prefix="bench-sim-") as cache:
        warm = VirtualWorld("test", cache_dir=cache)
        warm.radiance("structure", 3)  # JIT warm-up (compiles the kernels once)
        world = VirtualWorld(quality, cache_dir=cache)
        _ = world.albedo, world.mesh_path, world.lighting(3)
        img, dt = _t(lambda: world.radiance("structure", 3))
        W, H = st.structure_size
        rows.append({"what": "structure view (sunny-afternoon)",
                     "size": f"{W}×{H} @ {st.spp} spp, depth {st.max_depth}",
                     "seconds": round(dt, 2), "cpu_s": round(CPU[0], 2),
                     "msamples_per_s": round(W * H * st.spp / dt / 1e6, 2)})
        _, dt = _t(lambda: world.radiance("structure", 6))
        rows.append({"what": "structure view (overcast)", "size": f"{W}×{H} @ {st.spp} spp, depth {st.max_depth}",
                     "seconds": round(dt, 2), "cpu_s": round(CPU[0], 2),
                     "msamples_per_s": round(W * H * st.spp / dt / 1e6, 2)})
        _, dt = _t(lambda: world.radiance("probe", 3))
        PW, PH = st.probe_size
        rows.append({"what": "probe view (sunny-afternoon)",
                     "size": f"{PW}×{PH} @ {st.probe_spp} spp, spheres {st.probe_sphere_spp} spp",
                     "seconds": round(dt, 2), "cpu_s": round(CPU[0], 2)})
        _, dt = _t(lambda: world.radiance("structure", 3))
        rows.append({"what": "structure view, cached", "size": f"{W}×{H}", "seconds": round(dt, 3)})
        world.set_shot(3)
        src = world.frame_source("structure")
        src({"exposure_s": Fraction(1, 250), "f_number": 8, "iso": 100})  # camera signal cached
        blob, dt = _t(lambda: src({"exposure_s": Fraction(1, 250), "f_number": 8, "iso": 100}))
        rows.append({"what": "expose one DNG frame", "size": f"{W}×{H}, {len(blob[0])} bytes",
                     "seconds": round(dt, 3)})

    width = max(len(r["what"]) for r in rows)
    print(f"sim benchmark ({quality} sizes, {variant}, {os.cpu_count()} CPUs, "
          f"load average {os.getloadavg()[0]:.1f})")
    for r in rows:
        extra = f"  {r['msamples_per_s']} Msamples/s" if "msamples_per_s" in r else ""
        cpu = f"  (cpu {r['cpu_s']} s)" if "cpu_s" in r else ""
        print(f"  {r['what']:<{width}}  {r['size']:<44} {r['seconds']:>8} s{cpu}{extra}")
    res = {"stage": "sim", "quick": args.quick, "quality": quality, "variant": variant_info(),
           "cpus": os.cpu_count(), "load_average_1min": round(os.getloadavg()[0], 2), "rows": rows}
    out = ROOT / "benchmarks" / "results" / "sim.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
