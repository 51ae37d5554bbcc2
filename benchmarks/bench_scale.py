#!/usr/bin/env python3
"""Solve scale: wall time and peak RSS against triangles (100 k → 10 M) and photo size (→ 24 MP).

Two sweeps of ``unlight solve`` on the virtual temple (sim.world), each configuration in
child processes so that every peak RSS is the solve's own:

- **triangles**: the temple at detail ``default`` (101 k triangles), ``high`` (897 k),
  ``ultra`` (3.58 M) and ``10m`` (9.9 M); three 600×400 photos under one sunny lighting;
- **pixels**: the default temple, one photo of 0.24, 1, 4, … 24 megapixels.

A first child renders the photos (sim ground truth at low spp: this benchmark measures cost,
not accuracy; cached under ``--work``) and writes scene.json; a second runs
``unlight solve --iterations N --spp S --json`` and the row takes its wall time and its
solve.json (``memory``: peak RSS per stage; ``timings``: geometry pass and iterations). Each
row also gives the memory estimate (:mod:`solve.memory`) the solve was admitted with, and
the scaling exponent against the previous row of its sweep (log Δcost / log Δsize: 1 =
linear). ``--workers 1,2`` instead runs the voxel solve (``--voxels K --workers N``) of one
configuration on each worker count: its row fills the "1 → N workers" column, with the load
average before and after each run (a shared machine's ratio is only as good as its load).

Usage::

    benchmarks/bench_scale.py [--sweep triangles|pixels|both] [--details default,high,ultra,10m]
                              [--megapixels 0.24,1,4,24] [--texture 2048] [--iterations 2]
                              [--spp 4] [--work DIR]
    benchmarks/bench_scale.py --workers 1,2 --details default --size 300x200 --views 3 --voxels 4 \\
                              --iterations 1 --texture 256

Writes benchmarks/results/scale.json (rows are merged by name: the sweeps can be run
separately); prints the table of docs/performance.md.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT)]
RESULTS = ROOT / "benchmarks" / "results" / "scale.json"
LIGHTING = "sunny-afternoon"
ASPECT = 1.5  # 3:2 photos (a 24-MP frame is 6000 × 4000)

PREPARE = r"""
import json, sys
from pathlib import Path
args = json.loads(sys.argv[1])
from calibrate.exr import write_exr
from sim.render import RenderSettings
from sim.world import VirtualWorld
out = Path(args["dir"])
st = RenderSettings(tuple(args["size"]), args["photo_spp"], (96, 72), 4, 16, 8, args["gt_texture"],
                    (256, 128), args["detail"])
world = VirtualWorld(st, cache_dir=Path(args["cache"]), schedule=[(v, args["lighting"]) for v in range(args["views"])])
gt = world.write_ground_truth(out)
(out / "photos").mkdir(exist_ok=True)
photos = []
for s in world.shots:
    rel = f"photos/{s.index:03d}.exr"
    write_exr(out / rel, world.radiance("structure", s.index))
    L = gt["lighting"][s.lighting]
    photos.append({"image": rel, "mask": None, "camera": world.camera("structure", s.index).to_dict(),
                   "lighting": {"env": str(Path(L["env"]).relative_to(out)),
                                "sun": str(Path(L["sun"]).relative_to(out)) if L["sun"] else None}})
doc = {"mesh": "mesh.ply", "texture": {"width": args["texture"], "height": args["texture"]},
       "bsdf": {"type": "diffuse"}, "photos": photos}
(out / "scene.json").write_text(json.dumps(doc))
print(json.dumps({"triangles": int(world.mesh.n_triangles)}))
"""

SOLVE = r"""
import json, resource, sys
import unlight_cli
rc = unlight_cli.main(json.loads(sys.argv[1]))
print(json.dumps({"rc": rc, "maxrss_kib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}), file=sys.stderr)
"""


def _child(code: str, args, timeout: float) -> tuple[str, str, float]:
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", code, json.dumps(args)], cwd=ROOT, capture_output=True,
                       text=True, timeout=timeout)
    dt = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"child failed ({r.returncode}): {r.stderr[-3000:]}")
    return r.stdout, r.stderr, dt


def photo_size(megapixels: float) -> tuple[int, int]:
    """A 3:2 photo of about ``megapixels`` (even sizes): 24 → 6000 × 4000."""
    h = math.sqrt(megapixels * 1e6 / ASPECT)
    return 2 * round(h * ASPECT / 2), 2 * round(h / 2)


def run_config(name: str, *, detail: str, size: tuple[int, int], views: int, texture: int,
               iterations: int, spp: int, work: Path, tile: int) -> dict:
    from solve.io import load_scene_json
    from solve.memory import estimate_solve_memory

    d = work / f"{detail}_{size[0]}x{size[1]}_v{views}_t{texture}"
    d.mkdir(parents=True, exist_ok=True)
    meta_path = d / "prepare.json"
    if not (d / "scene.json").is_file() or not meta_path.is_file():
        t0 = time.perf_counter()
        out, _, _ = _child(PREPARE, {"dir": str(d), "cache": str(work / "cache"), "size": list(size),
                                     "photo_spp": 4, "gt_texture": 512, "detail": detail,
                                     "views": views, "lighting": LIGHTING, "texture": texture},
                           timeout=6 * 3600)
        meta = json.loads(out.strip().splitlines()[-1])
        meta["prepare_s"] = time.perf_counter() - t0
        meta_path.write_text(json.dumps(meta))
    meta = json.loads(meta_path.read_text())
    inp = load_scene_json(d / "scene.json", load_images=False)
    est = estimate_solve_memory(inp, rays_per_axis=2, spp=spp, tile=tile)
    out_dir = d / f"out_i{iterations}_s{spp}_tile{tile}"
    argv = ["solve", str(d / "scene.json"), "-o", str(out_dir), "--iterations", str(iterations), "--spp",
            str(spp), "--tile", str(tile), "--json", "--max-memory", "1T"]
    print(f"  {name}: solving ({meta['triangles']} triangles, {views} × {size[0]}×{size[1]}) …", flush=True)
    _, err, wall = _child(SOLVE, argv, timeout=6 * 3600)
    child = json.loads(err.strip().splitlines()[-1])
    if child["rc"] != 0:
        raise SystemExit(f"{name}: solve failed: {err[-2000:]}")
    doc = json.loads((out_dir / "solve.json").read_text())
    t = doc["timings"]
    its = [h for h in doc["iterations"] if not h.get("final")]
    mp = views * size[0] * size[1] / 1e6
    row = {
        "name": name, "detail": detail, "triangles": meta["triangles"], "photos": views,
        "photo_size": list(size), "megapixels": round(mp, 3), "texture": texture, "iterations": len(its),
        "spp": spp, "tile": tile,
        "wall_s": round(wall, 2),
        "geometry_s": round(sum(t["raycast_s"]) + sum(t["splat_s"]), 2),
        "scene_build_s": round(t["scene_build_s"], 2),
        "iteration_s": round(t["iteration_mean_s"], 2) if t["iteration_mean_s"] else None,
        "render_s_per_mp_per_spp": round(
            t["render_mean_s"] / (size[0] * size[1] / 1e6) / spp, 4) if t["render_mean_s"] else None,
        "geometry_s_per_mp": round((sum(t["raycast_s"]) + sum(t["splat_s"])) / mp, 2),
        "peak_rss_bytes": doc["memory"]["peak_rss_bytes"],
        "peak_rss_child_bytes": int(child["maxrss_kib"]) * 1024,
        "stages_peak_rss_bytes": doc["memory"]["stages_peak_rss_bytes"],
        "kept_bytes_per_pixel": round(doc["memory"]["kept_bytes_per_pixel"], 1),
        "footprint_bytes_per_pixel": round(doc["memory"]["footprint_bytes_per_pixel"], 1),
        "estimate_bytes": est.total, "estimate_terms": est.terms,
        "workers_1_s": None, "workers_n_s": None, "speedup": None,  # filled by the Dask solve
    }
    print(f"    wall {row['wall_s']} s, geometry {row['geometry_s']} s, iteration {row['iteration_s']} s, "
          f"peak RSS {row['peak_rss_bytes'] / 2**30:.2f} GiB (estimate {est.total / 2**30:.2f} GiB)", flush=True)
    return row


def run_workers(name: str, *, detail: str, size: tuple[int, int], views: int, texture: int, iterations: int,
                spp: int, work: Path, tile: int, voxels: int, workers: list[int]) -> dict:
    """The voxel solve (``--voxels K --workers N``) of one configuration for each N: wall time,
    the 1-minute load average before and after each run, and the speed-up of the largest N
    over N = 1 (on a shared machine the ratio is only as good as the load was steady)."""
    d = work / f"{detail}_{size[0]}x{size[1]}_v{views}_t{texture}"
    if not (d / "scene.json").is_file():  # the photos and scene.json, as run_config prepares them
        run_config(name + "/monolithic", detail=detail, size=size, views=views, texture=texture,
                   iterations=iterations, spp=spp, work=work, tile=tile)
    meta = json.loads((d / "prepare.json").read_text())
    runs = []
    for n in workers:
        out_dir = d / f"out_voxels{voxels}_w{n}_i{iterations}_s{spp}"
        argv = ["solve", str(d / "scene.json"), "-o", str(out_dir), "--iterations", str(iterations), "--spp",
                str(spp), "--tile", str(tile), "--voxels", str(voxels), "--workers", str(n), "--json",
                "--max-memory", "1T"]
        print(f"  {name}: voxel solve, {voxels} cells on {n} worker(s) …", flush=True)
        load0 = os.getloadavg()[0]
        _, err, wall = _child(SOLVE, argv, timeout=6 * 3600)
        child = json.loads(err.strip().splitlines()[-1])
        if child["rc"] != 0:
            raise SystemExit(f"{name}: voxel solve failed: {err[-2000:]}")
        doc = json.loads((out_dir / "solve.json").read_text())
        t = doc["timings"]
        runs.append({"workers": n, "wall_s": round(wall, 2), "load_before": round(load0, 2),
                     "load_after": round(os.getloadavg()[0], 2),
                     "geometry_s": round(sum(t["raycast_s"]) + sum(t["splat_s"]), 2),
                     "iteration_s": round(t["iteration_mean_s"], 2) if t.get("iteration_mean_s") else None,
                     "client_peak_rss_bytes": int(child["maxrss_kib"]) * 1024})
        print(f"    wall {wall:.1f} s (load {load0:.1f} → {runs[-1]['load_after']:.1f})", flush=True)
    one, many = runs[0], runs[-1]
    mp = views * size[0] * size[1] / 1e6
    from solve.io import load_scene_json
    from solve.memory import estimate_solve_memory

    est = estimate_solve_memory(load_scene_json(d / "scene.json", load_images=False), rays_per_axis=2, spp=spp,
                                tile=tile)
    return {"name": name, "sweep": f"voxels ({voxels} cells)", "detail": detail, "triangles": meta["triangles"],
            "photos": views, "photo_size": list(size), "megapixels": round(mp, 3), "texture": texture,
            "iterations": iterations, "spp": spp, "tile": tile, "wall_s": one["wall_s"],
            "geometry_s": one["geometry_s"], "iteration_s": one["iteration_s"],
            "geometry_s_per_mp": round(one["geometry_s"] / mp, 2),
            "peak_rss_bytes": one["client_peak_rss_bytes"], "estimate_bytes": est.total,
            "kept_bytes_per_pixel": None, "voxels": voxels, "runs": runs,
            "workers_1_s": one["wall_s"], "workers_n_s": many["wall_s"], "workers_n": many["workers"],
            "speedup": round(one["wall_s"] / many["wall_s"], 2)}


def exponents(rows: list[dict], size_key: str) -> None:
    """Scaling exponent of wall time and of (peak RSS − base) against the previous row."""
    from solve.memory import BASE

    prev = None
    for r in rows:
        if prev is not None and r[size_key] > prev[size_key]:
            ds = math.log(r[size_key] / prev[size_key])
            r["time_exponent"] = round(math.log(r["wall_s"] / prev["wall_s"]) / ds, 2)
            a, b = r["peak_rss_bytes"] - BASE, prev["peak_rss_bytes"] - BASE
            r["rss_exponent"] = round(math.log(a / b) / ds, 2) if a > 0 and b > 0 else None
        prev = r


def machine() -> dict:
    model = platform.processor()
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
        for ln in out.splitlines():
            if ln.startswith("Model name:"):
                model = ln.split(":", 1)[1].strip()
    except (OSError, subprocess.SubprocessError):
        pass
    mem = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    return {"cpu": model, "cores": os.cpu_count(), "memory_gib": round(mem / 2**30, 1),
            "python": platform.python_version(), "load_average_1min": round(os.getloadavg()[0], 2)}


def table(rows: list[dict]) -> str:
    head = ("| sweep | triangles | photos × size | MP | texture | wall s | geometry s | s / iteration "
            "| geometry s/MP | peak RSS GiB | estimate GiB | B/px kept | time exp. | RSS exp. | 1 → N workers |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        w, h = r["photo_size"]
        sp = f"{r['speedup']}× (1 → {r.get('workers_n', 'N')})" if r.get("speedup") else "—"
        kept = f"{r['kept_bytes_per_pixel']:.0f}" if r.get("kept_bytes_per_pixel") else "—"
        lines.append(
            f"| {r['sweep']} | {r['triangles'] / 1e6:.2f} M | {r['photos']} × {w}×{h} | {r['megapixels']:g} "
            f"| {r['texture']}² | {r['wall_s']:.0f} | {r['geometry_s']:.1f} | {r['iteration_s'] or 0:.1f} "
            f"| {r['geometry_s_per_mp']:.1f} | {r['peak_rss_bytes'] / 2**30:.2f} | {r['estimate_bytes'] / 2**30:.2f} "
            f"| {kept} | {r.get('time_exponent', '—')} | {r.get('rss_exponent', '—')} "
            f"| {sp} |")
    return "\n".join(lines)


def print_table(work: Path) -> int:
    from solve.io import load_scene_json
    from solve.memory import estimate_solve_memory

    doc = json.loads(RESULTS.read_text())
    for r in doc["rows"]:
        w, h = r["photo_size"]
        scene = work / f"{r['detail']}_{w}x{h}_v{r['photos']}_t{r['texture']}" / "scene.json"
        if scene.is_file():
            inp = load_scene_json(scene, load_images=False)
            est = estimate_solve_memory(inp, rays_per_axis=2, spp=r["spp"], tile=r["tile"])
            r["estimate_bytes"], r["estimate_terms"] = est.total, est.terms
    doc["estimate_model"] = "solve.memory as of this --table run"
    RESULTS.write_text(json.dumps(doc, indent=1))
    print(table(doc["rows"]))
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sweep", choices=("triangles", "pixels", "both"), default="both",
                    help="which sweep to run (default both)")
    ap.add_argument("--details", default="default,high,ultra,10m",
                    help="temple details of the triangle sweep (sim.building.DETAIL_LEVELS)")
    ap.add_argument("--megapixels", default="0.24,1,4,24", help="photo sizes of the pixel sweep (MP)")
    ap.add_argument("--texture", type=int, default=2048, help="solve texture size (default 2048)")
    ap.add_argument("--iterations", type=int, default=2, help="solve iterations (default 2)")
    ap.add_argument("--spp", type=int, default=4, help="solve samples per pixel (default 4)")
    ap.add_argument("--tile", type=int, default=1024, help="solve --tile (default 1024)")
    ap.add_argument("--work", default="/tmp/unlight-bench-scale", help="scenes and outputs (cached)")
    ap.add_argument("--table", action="store_true",
                    help="only print the table of benchmarks/results/scale.json, its estimates re-computed "
                    "(and written back) with the current solve.memory model where the scenes are still under --work")
    ap.add_argument("--workers", default=None, metavar="N,M",
                    help="instead of the sweeps: the voxel solve of --details' first temple (--voxels cells, "
                    "--size photos) on each of these Dask worker counts (e.g. 1,2): the '1 → N workers' column")
    ap.add_argument("--voxels", type=int, default=4, help="cells of the --workers run (default 4)")
    ap.add_argument("--size", default="300x200", help="photo size of the --workers run (default 300x200)")
    ap.add_argument("--views", type=int, default=3, help="photos of the --workers run (default 3)")
    args = ap.parse_args()
    if args.table:
        return print_table(Path(args.work))
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    doc = json.loads(RESULTS.read_text()) if RESULTS.is_file() else {"rows": []}
    rows = {r["name"]: r for r in doc.get("rows", [])}
    common = dict(texture=args.texture, iterations=args.iterations, spp=args.spp, work=work, tile=args.tile)
    if args.workers:
        det = args.details.split(",")[0]
        w, h = (int(v) for v in args.size.lower().split("x"))
        name = f"workers/{det}_{w}x{h}_v{args.views}_k{args.voxels}"
        rows[name] = run_workers(name, detail=det, size=(w, h), views=args.views, voxels=args.voxels,
                                 workers=[int(v) for v in args.workers.split(",")], **common)
    if args.sweep in ("triangles", "both") and not args.workers:
        for det in [d for d in args.details.split(",") if d]:
            name = f"triangles/{det}"
            r = run_config(name, detail=det, size=(600, 400), views=3, **common)
            r["sweep"] = "triangles"
            rows[name] = r
    if args.sweep in ("pixels", "both") and not args.workers:
        for mp in [float(x) for x in args.megapixels.split(",") if x]:
            size = photo_size(mp)
            name = f"pixels/{size[0]}x{size[1]}"
            r = run_config(name, detail="default", size=size, views=1, **common)
            r["sweep"] = "pixels"
            rows[name] = r
    tri = sorted([r for r in rows.values() if r["sweep"] == "triangles"], key=lambda r: r["triangles"])
    pix = sorted([r for r in rows.values() if r["sweep"] == "pixels"], key=lambda r: r["megapixels"])
    vox = [r for r in rows.values() if r["sweep"].startswith("voxels")]
    exponents(tri, "triangles")
    exponents(pix, "megapixels")
    from solve.variant import variant_info

    out = {"benchmark": "scale", "machine": machine(), "variant": variant_info(),
           "settings": {"iterations": args.iterations, "spp": args.spp, "texture": args.texture,
                        "tile": args.tile, "rays_per_pixel": 2, "photo_spp": 4},
           "self_maxrss_kib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
           "rows": tri + pix + vox}
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(out, indent=1))
    print(table(tri + pix + vox))
    print(f"wrote {RESULTS}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
