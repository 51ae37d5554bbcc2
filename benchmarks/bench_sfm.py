"""Benchmark (not a test): structure-from-motion of 30 photos at 24 MP on 2 cores.

The photos are the virtual temple photographed for photogrammetry (:mod:`sim.sfm_views`: 30
views on two rings, direct sun + uniform sky, 4 spp). Rendering 30 × 24 MP with Mitsuba on
two shared cores takes longer than the SfM itself, so by default the views are rendered at
1/``--upsample`` of the size and resized up bicubically to 6000 × 4000 (written as JPEG, q95):
the photos have the full pixel count COLMAP must process, but less fine detail than a real
24 MP photo — said in the results. SfM runs through :func:`scene.sfm.run_sfm` (SIFT,
exhaustive matching, incremental mapping, intrinsics fixed) pinned to ``--cores`` cores;
wall time per stage and the process's peak resident memory (VmHWM, and the peak sampled
during each stage) go to a table and ``benchmarks/results/sfm.json``.

Run::

    nice python benchmarks/bench_sfm.py                       # 30 × 6000×4000, 2 cores
    nice python benchmarks/bench_sfm.py --width 3000 --height 2000 --upsample 4
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _rss_kib(field: str = "VmRSS") -> int:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    return 0


class _Sampler:
    """Samples VmRSS every 0.1 s; ``peak(stage)`` is the largest seen during a stage."""

    def __init__(self):
        self.stage = "setup"
        self.peaks: dict[str, int] = {}
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self):
        while not self._stop.is_set():
            v = _rss_kib()
            self.peaks[self.stage] = max(self.peaks.get(self.stage, 0), v)
            time.sleep(0.1)

    def stop(self):
        self._stop.set()
        self._t.join()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--views", type=int, default=30, help="number of photos (default 30)")
    ap.add_argument("--width", type=int, default=6000, help="photo width (default 6000)")
    ap.add_argument("--height", type=int, default=4000, help="photo height (default 4000)")
    ap.add_argument("--upsample", type=int, default=8, help="render at 1/N size and resize up (default 8)")
    ap.add_argument("--cores", type=int, default=2, help="CPU cores to pin to (default 2)")
    ap.add_argument("--work", default="/tmp/unlight-bench-sfm", help="folder for the photos")
    ap.add_argument("-o", "--out", default=str(ROOT / "benchmarks" / "results" / "sfm.json"),
                    help="results JSON")
    args = ap.parse_args()

    cores = sorted(os.sched_getaffinity(0))[: args.cores]
    os.sched_setaffinity(0, cores)
    os.environ.setdefault("OMP_NUM_THREADS", str(args.cores))

    from sim.sfm_views import render_sfm_views
    from sim.world import VirtualWorld

    sampler = _Sampler()
    photos_dir = Path(args.work) / f"{args.views}x{args.width}x{args.height}u{args.upsample}"
    world = VirtualWorld("quick", views=1, lightings=("sunny-morning",))
    t0 = time.perf_counter()
    sampler.stage = "render"
    truth = render_sfm_views(world, args.views, width=args.width, height=args.height, out_dir=photos_dir,
                             fmt="jpg", upsample=args.upsample,
                             progress=lambda d, n: print(f"  rendered {d}/{n}", file=sys.stderr, flush=True))
    t_render = time.perf_counter() - t0

    from scene.sfm import run_sfm
    from scene.similarity import umeyama

    def stage(name, done, total):
        if done == 0 or name == "photos":
            sampler.stage = name
        print(f"  {name} {done}/{total}  {time.strftime('%H:%M:%S')}", file=sys.stderr, flush=True)

    photos = sorted(str(p) for p in photos_dir.glob("sfm_*.jpg"))
    cam = next(iter(truth.values()))
    t0 = time.perf_counter()
    from scene.sfm import SfmError

    try:
        res = run_sfm(photos, cam, threads=args.cores, progress=stage)
    except SfmError as exc:  # a failed reconstruction is a result too: record it
        print(f"SfM failed: {exc}", file=sys.stderr)
        res = None
    t_sfm = time.perf_counter() - t0
    if res is None:
        from scene.sfm import SfmResult

        res = SfmResult({}, {}, None, None, unregistered=[Path(p).name for p in photos])
    sampler.stage = "done"
    sampler.stop()

    import numpy as np

    st = sorted(res.cameras)
    acc = {}
    if len(st) >= 3:
        A = np.array([res.cameras[s].position for s in st])
        B = np.array([truth[s].position for s in st])
        S = umeyama(A, B)
        rot = []
        for s in st:
            dR = S.apply_pose(res.cameras[s].world_from_camera)[:3, :3].T @ truth[s].world_from_camera[:3, :3]
            rot.append(float(np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))))
        acc = {"rotation_max_deg": max(rot), "centre_max_m": float(np.linalg.norm(S.apply(A) - B, axis=1).max())}
    out = {
        "benchmark": "sfm", "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "photos": args.views, "width": args.width, "height": args.height,
        "megapixels": args.width * args.height / 1e6, "cores": cores, "threads": args.cores,
        "photos_made": f"sim.sfm_views rendered at {args.width // args.upsample}×{args.height // args.upsample}, "
                       f"bicubic ×{args.upsample} to {args.width}×{args.height}, JPEG q95",
        "render_s": t_render, "sfm_wall_s": t_sfm, "stages_s": res.timings,
        "peak_rss_mib": _rss_kib("VmHWM") / 1024,
        "stage_peak_rss_mib": {k: v / 1024 for k, v in sampler.peaks.items()},
        "registered": len(res.cameras), "unregistered": res.unregistered,
        "mean_reprojection_px": res.mean_reprojection_px,
        "points": 0 if res.points is None else len(res.points), "accuracy": acc,
        "machine": {"python": platform.python_version(), "cpu": platform.processor() or platform.machine()},
        "note": "2 cores shared with other work while it ran (wall times are upper bounds)",
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2) + "\n")
    print(f"\nSfM benchmark: {args.views} photos {args.width}×{args.height} on {args.cores} cores")
    print(f"{'stage':<12}{'wall s':>10}{'peak RSS MiB':>15}")
    for k, v in res.timings.items():
        print(f"{k:<12}{v:>10.1f}{out['stage_peak_rss_mib'].get(k, 0):>15.0f}")
    print(f"{'total':<12}{t_sfm:>10.1f}{out['peak_rss_mib']:>15.0f}")
    print(f"registered {len(res.cameras)}/{args.views}, mean reprojection {res.mean_reprojection_px}, {acc}")
    print(f"→ {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
